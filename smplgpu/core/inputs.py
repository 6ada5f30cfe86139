"""Checking `forward` inputs at the public entry point, whatever array library they
come from (NumPy, Warp, PyOpenCL, torch, or anything with DLPack / CUDA array interface)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def array_kind(x) -> str:
    """'numpy', 'torch', 'warp', 'opencl' or 'dlpack' for a device array of another library."""
    kind = _KIND_OF_TYPE.get(type(x))
    if kind is None:  # once per type: the latency path asks a dozen times a call
        kind = _KIND_OF_TYPE[type(x)] = _kind_of_type(type(x))
    return kind


_KIND_OF_TYPE: dict = {}


def _kind_of_type(t) -> str:
    if issubclass(t, np.ndarray):
        return "numpy"
    module = t.__module__.split(".")[0]
    if module in ("torch", "warp"):
        return module
    if module == "pyopencl":
        return "opencl"
    if hasattr(t, "__dlpack__") or hasattr(t, "__cuda_array_interface__"):
        return "dlpack"
    return "numpy"  # lists, tuples, scalars: converted by np.asarray


def _dtype_kind(x) -> str:
    """'f' for a floating dtype, else a short description of the dtype."""
    dtype = getattr(x, "dtype", None)
    if isinstance(dtype, np.dtype):
        return "f" if dtype.kind == "f" else str(dtype)
    name = str(dtype)
    if "float" in name or "half" in name or "double" in name:
        return "f"
    return name


@dataclass
class ForwardInputs:
    """Checked inputs: shapes are known, kinds tell the backend how to read each array."""

    pose: object  # B×3K, B×K×3 or B×K×3×3
    betas: object  # B×n, n or None
    trans: object  # B×3 or None
    batch: int
    pose_is_matrix: bool
    shared_betas: bool
    kind: str  # array kind of `pose`: the kind of the outputs
    model_index: object = None  # (B,) int32 NumPy: each body's model in the engine's stack; None: one model


def check_forward_inputs(pose, betas, trans, n_joints: int, n_betas: int,
                         check_finite: bool = True) -> ForwardInputs:
    """Raise TypeError/ValueError naming the argument unless the inputs match the
    contract; NumPy and torch values are checked finite unless `check_finite` is False
    (device arrays are checked by the backend)."""
    kind = array_kind(pose)
    pose = _as_array("pose", pose, check_finite)
    shape = tuple(pose.shape)
    k = n_joints
    if len(shape) == 2 and shape[1] == 3 * k:
        is_matrix = False
    elif len(shape) == 3 and shape[1:] == (k, 3):
        is_matrix = False
    elif len(shape) == 4 and shape[1:] == (k, 3, 3):
        is_matrix = True
    else:
        raise ValueError(f"pose must be (B, {3 * k}) axis-angle or (B, {k}, 3, 3) rotation "
                         f"matrices, got shape {shape}")
    batch = shape[0]
    if batch < 1:
        raise ValueError(f"pose must hold at least one body, got shape {shape}")
    shared = False
    if betas is not None:
        betas = _as_array("betas", betas, check_finite)
        bshape = tuple(betas.shape)
        if len(bshape) == 1:
            shared = True
        elif len(bshape) != 2 or bshape[0] != batch:
            raise ValueError(f"betas must be ({batch}, n) or (n,) with n <= {n_betas}, got "
                             f"shape {bshape}")
        if bshape[-1] > n_betas:
            raise ValueError(f"betas has {bshape[-1]} components but the model has {n_betas}")
    for name, x in (("pose", pose), ("betas", betas), ("trans", trans)):
        if x is not None and array_kind(x) != array_kind(pose):
            raise TypeError(f"{name} is a {array_kind(x)} array but pose is {array_kind(pose)}: "
                            "pass all inputs from one array library")
    if betas is not None and betas.shape[-1] == 0:  # no components given: all zero, as None
        betas, shared = None, False
    if trans is not None:
        trans = _as_array("trans", trans, check_finite)
        if tuple(trans.shape) != (batch, 3):
            raise ValueError(f"trans must be ({batch}, 3), got shape {tuple(trans.shape)}")
        if array_kind(trans) != array_kind(pose):
            raise TypeError(f"trans is a {array_kind(trans)} array but pose is {array_kind(pose)}: "
                            "pass all inputs from one array library")
    return ForwardInputs(pose, betas, trans, batch, is_matrix, shared, kind)


FLOAT32_MAX = float(np.finfo(np.float32).max)
# Largest magnitudes the float32 kernels compute exactly enough: beyond them a value is
# finite but the result is not (sin of 1e19 rad, betas of 1e38 overflow the blend).
# Poses of everyday range are a few radians, betas a few units, bodies within metres.
VALUE_LIMITS = {"pose": 1e3, "betas": 1e4, "trans": 1e6}


def nonfinite_message(name) -> str:
    return (f"{name} holds NaN or Inf as float32, or values beyond ±{VALUE_LIMITS[name]:g} (every value "
            f"must be finite in float32, which the kernels compute in, and within that bound)")


def out_of_range(name, host) -> bool:
    """Whether NumPy array `host` (any float dtype) holds NaN, Inf or values beyond
    VALUE_LIMITS[name] once cast to float32, as the kernels read it."""
    with np.errstate(over="ignore", invalid="ignore"):  # overflow is what this reports
        return not bool(np.all(np.abs(np.asarray(host, dtype=np.float32)) <= VALUE_LIMITS[name]))


def _as_array(name, x, check_finite):
    """`x` checked for a floating dtype; NumPy input comes back as C-contiguous float32
    (the one cast every backend needs), and NumPy and torch input is checked to be
    finite after that cast: 1e300 in float64 is Inf in float32."""
    if array_kind(x) == "numpy" and not isinstance(x, np.ndarray):
        try:
            x = np.asarray(x)
        except (TypeError, ValueError) as e:
            raise TypeError(f"{name} must be an array, got {type(x).__name__} ({e})") from None
    if _dtype_kind(x) != "f":
        raise TypeError(f"{name} must have a floating dtype (float32 is native), got "
                        f"{_dtype_kind(x)}")
    if isinstance(x, np.ndarray):
        with np.errstate(over="ignore"):  # overflow is what the check below reports
            x = np.ascontiguousarray(x, dtype=np.float32)
        if check_finite and out_of_range(name, x):
            raise ValueError(nonfinite_message(name))
    elif array_kind(x) == "torch":
        check_no_grad(name, x)
        if check_finite and not bool((x.float().abs() <= VALUE_LIMITS[name]).all()):  # NaN compares false
            raise ValueError(nonfinite_message(name))
    return x


def check_no_grad(name, tensor) -> None:
    """A torch input `name` that requires grad, while grad mode is on, is a TypeError:
    the kernels give no gradients, and outputs silently cut from the autograd graph
    would train nothing. For every torch input of the forward (checked here for pose,
    betas and trans)."""
    import torch
    if tensor.requires_grad and torch.is_grad_enabled():
        raise TypeError(f"{name} requires grad, but the forward is not differentiable (its outputs "
                        "would be detached from the autograd graph): call it under torch.no_grad() "
                        f"or torch.inference_mode(), or pass {name}.detach()")
