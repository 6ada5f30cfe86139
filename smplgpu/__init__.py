"""smplgpu: batch skinning of SMPL-family body models on GPUs and CPUs."""
from . import dataset, reference
from .engine import Engine
from .fitting import FitResult, fit
from .loaders import load_model
from .model import BodyModel
from .outputs import ForwardOutput
from .synthetic import synthetic_model, write_published_pkl
from .training import train

__version__ = "0.1.0"
__all__ = ["Engine", "BodyModel", "ForwardOutput", "FitResult", "load_model", "synthetic_model",
           "write_published_pkl", "fit", "train", "dataset", "reference", "__version__"]
