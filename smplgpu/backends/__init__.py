"""Backends: one small protocol, found through one registry of lazy imports
(registry.py: every backend's classes per feature, and the one "auto" order), run on a
Context per (backend, device) (context.py: the queue or stream, the built programs).

An engine backend is built as `Backend(models, context, precision)` from a ModelStack
(one model or several of one topology) and a Context of its backend, and offers
    name, device                      strings
    native_device                     its own handle for making arrays (or None)
    tile                              its skinning kernel's tile shape (or None)
    device_info                       {"name", "type", ...} of its device
    forward(inputs: ForwardInputs, skin=True, vertex_dtype="float32", out=None)
                                      -> ForwardOutput of its own device arrays (skin=False:
                                      joints and transforms only); `out`: a ForwardOutput of
                                      its arrays to write into (device inputs only);
                                      inputs.model_index: each body's model, or None (one)
    to_numpy(array) -> np.ndarray     a copy on the host
    nonfinite({name: array}) -> names of its own arrays holding NaN or Inf
    wrap_output(array, kind)          its array as `kind` ('torch', 'dlpack', ...)
    workspaces                        the `Workspaces` of its per-call buffers
and may offer
    submit(inputs, vertex_dtype) -> object with result() -> ForwardOutput of NumPy arrays
                                      (NumPy in: start a batch, finish it later)
"""
from __future__ import annotations

from collections import OrderedDict
from typing import NamedTuple

from .context import Context, auto_context, device_context
from .registry import REGISTRY, auto_candidates, backend_names, check_backend, feature_class

__all__ = ["Context", "PRECISIONS", "REGISTRY", "Ready", "VERTEX_DTYPES", "WORKSPACE_LIMIT", "WorkspaceKey",
           "Workspaces", "auto_candidates", "auto_context", "backend_names", "check_backend", "device_context",
           "feature_class"]

PRECISIONS = ("fp32", "tf32", "fp16", "bf16")
VERTEX_DTYPES = ("float32", "float16")

# Workspaces kept per backend: enough for a few shapes in alternation (forward and
# forward_kinematics, two batch sizes), few enough that old ones are freed.
WORKSPACE_LIMIT = 4


class WorkspaceKey(NamedTuple):
    """Everything that shapes a call's device buffers."""

    batch: int
    pose_is_matrix: bool
    n_betas: int  # 0: no betas given
    shared_betas: bool
    has_trans: bool  # False: the kernels read a zeroed trans buffer
    host: bool  # NumPy in and out: inputs staged and outputs kept in the workspace
    skin: bool  # False: forward kinematics only
    vertex_dtype: str  # "float32" | "float16", as the kernel writes them
    precision: str  # the engine's precision mode

    @classmethod
    def of(cls, inputs, skin: bool, vertex_dtype: str, precision: str) -> WorkspaceKey:
        n_betas = 0 if inputs.betas is None else int(inputs.betas.shape[-1])
        return cls(inputs.batch, inputs.pose_is_matrix, n_betas, inputs.shared_betas and n_betas > 0,
                   inputs.trans is not None, inputs.kind == "numpy", skin, vertex_dtype, precision)


class Workspaces:
    """Workspaces built by `build(key)` on first use, the WORKSPACE_LIMIT most recently
    used kept: a new shape evicts the oldest, so memory stays bounded whatever callers
    alternate."""

    def __init__(self, build, limit: int = WORKSPACE_LIMIT):
        self._build, self._limit, self._held = build, limit, OrderedDict()

    def get(self, key):
        """The value for `key`, built on first use."""
        value = self.find(key)
        return self.put(key, self._build(key)) if value is None else value

    def find(self, key):
        """The value held for `key` (now the most recently used), or None."""
        value = self._held.pop(key, None)
        if value is not None:
            self._held[key] = value
        return value

    def put(self, key, value):
        """Hold `value` for `key`, evicting the least recently used beyond the limit."""
        self._held.pop(key, None)
        self._held[key] = value
        while len(self._held) > self._limit:
            self._held.popitem(last=False)
        return value

    def clear(self) -> None:
        """Drop every value (their buffers are freed once nothing else holds them)."""
        self._held.clear()

    def keys(self) -> tuple:
        """Keys held, least recently used first."""
        return tuple(self._held)


class Ready:
    """A submitted batch that is already computed."""

    def __init__(self, value):
        self.value = value

    def result(self):
        return self.value
