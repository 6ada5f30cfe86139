"""The float64 NumPy reference as a backend (for checking; float32 outputs)."""
import numpy as np

from .. import reference


class NumpyBackend:
    name = "numpy"

    def __init__(self, model, device=None):
        if device not in (None, "cpu"):
            raise ValueError(f"device for the numpy backend must be None or 'cpu', got {device!r}")
        self.model, self.device = model, "cpu"

    def forward(self, inputs, skin=True):
        out = reference.forward(self.model, inputs.pose, inputs.betas, inputs.trans)
        return reference.ForwardOutput(vertices=out.vertices.astype(np.float32) if skin else None,
                                       joints=out.joints.astype(np.float32),
                                       transforms=out.transforms.astype(np.float32))

    def to_numpy(self, array):
        return np.asarray(array)

    def nonfinite(self, named):
        return [n for n, a in named.items() if not np.all(np.isfinite(a))]

    def wrap_output(self, array, kind):
        if kind == "torch":
            import torch
            return torch.from_numpy(array)
        return array
