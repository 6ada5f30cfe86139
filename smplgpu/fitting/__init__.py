"""Fitting meshes back to pose, shape and translation (`smplgpu.fit`, `Fitter`)."""
from .fitter import BACKENDS, FitResult, Fitter, fit, fitter_for, resolve_backend

__all__ = ["BACKENDS", "FitResult", "Fitter", "fit", "fitter_for", "resolve_backend"]
