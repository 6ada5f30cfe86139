"""smplgpu: batch skinning of SMPL-family body models on GPUs and CPUs."""
from . import old_paths, reference
from .core.loaders import load_model
from .core.model import BodyModel
from .core.outputs import ForwardOutput
from .core.random_model import synthetic_model, write_published_pkl
from .core.version import __version__
from .engine import Engine
from .fitting.fitter import FitResult, Fitter, fit
from .jobs import dataset
from .training.trainer import train

old_paths.install()
__all__ = ["Engine", "BodyModel", "ForwardOutput", "Fitter", "FitResult", "load_model", "synthetic_model",
           "write_published_pkl", "fit", "train", "dataset", "reference", "__version__"]
