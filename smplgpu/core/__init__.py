"""The body model and what every layer above needs of it: model data and its loaders,
the family tables, the free body, random models, input checks, limits, rotations and
atomic file writes. Imports nothing above it."""
