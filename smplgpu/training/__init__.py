"""Training a body model from registrations (`smplgpu.train`, SMPL paper Section 4):
`init` (the degraded start), `data` (the data term; `data_warp` on a Warp device),
`solve` (the model step), `shape` (the shape space), `trainer` (the alternation),
`files` (the train command's inputs and outputs), `pictures`."""
from .init import initial_model
from .solve import Lambdas
from .trainer import TrainResult, train, write_report

__all__ = ["Lambdas", "TrainResult", "initial_model", "train", "write_report"]
