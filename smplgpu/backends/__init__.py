"""Backends: one small protocol, found through a registry of lazy imports.

A backend is built as `Backend(model, device)` and offers
    name, device                      strings
    forward(inputs: ForwardInputs, skin=True) -> ForwardOutput of its own device arrays
                                      (skin=False: joints and transforms only)
    to_numpy(array) -> np.ndarray     a copy on the host
    nonfinite({name: array}) -> names of its own arrays holding NaN or Inf
    wrap_output(array, kind)          its array as `kind` ('torch', 'dlpack', ...)
and may offer
    submit(inputs) -> object with result() -> ForwardOutput of NumPy arrays
                                      (NumPy in: start a batch, finish it later)
"""
from __future__ import annotations

import importlib

# name: (module, class, what to install when it is missing)
REGISTRY = {
    "warp": ("smplgpu.backends.warp_backend", "WarpBackend", "pip install warp-lang"),
    "opencl": ("smplgpu.backends.opencl_backend", "OpenCLBackend",
               "pip install 'smplgpu[opencl]' (pyopencl with PoCL for the CPU)"),
    "numpy": ("smplgpu.backends.numpy_backend", "NumpyBackend", "pip install numpy"),
}


class Ready:
    """A submitted batch that is already computed."""

    def __init__(self, value):
        self.value = value

    def result(self):
        return self.value


def backend_class(name: str):
    if name not in REGISTRY:
        raise ValueError(f"backend must be one of {['auto', *REGISTRY]}, got {name!r}")
    module, cls, install = REGISTRY[name]
    try:
        return getattr(importlib.import_module(module), cls)
    except ImportError as e:
        raise ImportError(f"backend {name!r} is not available ({e}); install it with: "
                          f"{install}") from e


def auto_choice() -> list[tuple[str, str | None]]:
    """(backend, device) in order of preference: Warp on CUDA, OpenCL, Warp CPU, NumPy."""
    order = []
    try:
        import warp as wp
        wp.init()
        if wp.get_cuda_device_count() > 0:
            order.append(("warp", "cuda:0"))
    except ImportError:
        pass
    order += [("opencl", None), ("warp", "cpu"), ("numpy", None)]
    return order
