"""Training a body model from registrations (`smplgpu.train`, SMPL paper Section 4)."""
from .trainer import Lambdas, TrainResult, initial_model, train, write_report

__all__ = ["Lambdas", "TrainResult", "initial_model", "train", "write_report"]
