"""The package version, in core so that every layer may name it (fingerprints, reports)."""
__version__ = "0.1.0"
