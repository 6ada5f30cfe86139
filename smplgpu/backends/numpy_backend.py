"""The float64 NumPy reference as a backend (for checking; float32 outputs)."""
import platform

import numpy as np

from .. import reference
from ..outputs import ForwardOutput


class NumpyBackend:
    name = "numpy"

    def __init__(self, model, device=None):
        if device not in (None, "cpu"):
            raise ValueError(f"device for the numpy backend must be None or 'cpu', got {device!r}")
        self.model, self.device, self.native_device, self.tile = model, "cpu", None, None
        self.device_info = {"name": platform.processor() or "cpu", "type": "cpu"}

    def forward(self, inputs, skin=True):
        host = [None if a is None else _host(a) for a in (inputs.pose, inputs.betas, inputs.trans)]
        out = reference.forward(self.model, *host)
        return ForwardOutput(vertices=out.vertices.astype(np.float32) if skin else None,
                             joints=out.joints.astype(np.float32),
                             transforms=out.transforms.astype(np.float32))

    def to_numpy(self, array):
        return np.asarray(array)

    def nonfinite(self, named):
        with np.errstate(over="ignore"):  # as float32, what every other backend computes in
            return [n for n, a in named.items() if not np.all(np.isfinite(_host(a).astype(np.float32)))]

    def wrap_output(self, array, kind):
        if kind == "torch":
            import torch
            return torch.from_numpy(array)
        return array


def _host(a):
    """NumPy and torch CPU arrays as they are; other CPU arrays through DLPack."""
    if isinstance(a, np.ndarray) or type(a).__module__.split(".")[0] == "torch":
        return np.asarray(a)
    try:
        return np.from_dlpack(a)
    except (TypeError, RuntimeError, BufferError) as e:
        raise TypeError(f"the numpy backend takes CPU arrays; cannot read a {type(a).__name__} "
                        f"({e})") from None
