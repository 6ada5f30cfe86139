"""The float64 NumPy reference as a backend (for checking; float32 outputs)."""
import platform

import numpy as np

from .. import reference
from ..core.inputs import out_of_range
from ..core.outputs import ForwardOutput


class NumpyBackend:
    name = "numpy"

    def __init__(self, models, context, precision="fp32"):
        self.models, self.device, self.native_device, self.tile = models, context.device, None, None
        self.device_info = {"name": platform.processor() or "cpu", "type": "cpu"}

    def forward(self, inputs, skin=True, vertex_dtype="float32", out=None):
        """The reference in float64 (whatever the precision mode), outputs rounded to
        their dtypes; `out` (torch CPU or DLPack arrays) gets a copy."""
        host = [None if a is None else _host(a) for a in (inputs.pose, inputs.betas, inputs.trans)]
        # the engine's inputs: coefficients in the stack's layout, any mean hand pose added
        ref = reference.forward_stacked(self.models, inputs.model_index, *host)
        # float16 from the float32 values, as the kernels round them
        result = ForwardOutput(vertices=ref.vertices.astype(np.float32).astype(vertex_dtype) if skin else None,
                               joints=ref.joints.astype(np.float32),
                               transforms=ref.transforms.astype(np.float32))
        if out is not None:
            for name in ("vertices", "joints", "transforms"):
                if getattr(result, name) is not None:
                    np.copyto(_host(getattr(out, name)), getattr(result, name))
        return result

    def to_numpy(self, array, into=None):
        if into is None:
            return np.asarray(array)
        np.copyto(into, array)
        return into

    def nonfinite(self, named):
        return [n for n, a in named.items() if out_of_range(n, _host(a))]

    def wrap_output(self, array, kind):
        if kind == "torch":
            import torch
            return torch.from_numpy(array)
        return array


def _host(a):
    """NumPy and torch CPU arrays as they are; other CPU arrays through DLPack."""
    if isinstance(a, np.ndarray):
        return a
    if type(a).__module__.split(".")[0] == "torch":  # graph-free, and a dtype NumPy has
        return a.detach().cpu().float().numpy()
    try:
        return np.from_dlpack(a)
    except (TypeError, RuntimeError, BufferError) as e:
        raise TypeError(f"the numpy backend takes CPU arrays; cannot read a {type(a).__name__} "
                        f"({e})") from None
