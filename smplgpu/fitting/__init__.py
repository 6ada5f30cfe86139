"""Fitting meshes back to pose, shape and translation (`smplgpu.fit`)."""
from .fitter import BACKENDS, FitResult, fit, resolve_backend

__all__ = ["BACKENDS", "FitResult", "fit", "resolve_backend"]
