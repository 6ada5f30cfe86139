"""The one backend registry and the one "auto" policy.

Each backend names, per feature, the class (or function) that implements it as a
"module:name" string, imported only when first asked for: a feature of a higher layer
(the fit's loop and passes, synth's sampler, training's data term) is named here by
string, so no import goes upward, and a backend whose library is missing costs nothing
until it is used (then an ImportError says how to install it).

    engine        the Engine's backend (protocol: smplgpu.backends)
    fit_loop      the fit's loop: host (numpy, opencl) or device-resident (warp)
    fit_pass      the fit's per-vertex passes (smplgpu.fitting.passes)
    synth         synth's sampler (smplgpu.synth.device)
    training      train's data term (smplgpu.training)
"""
from __future__ import annotations

import importlib
from dataclasses import dataclass, field


@dataclass(frozen=True)
class BackendEntry:
    """One backend: what to install when its library is missing, its features, and the
    device kinds on which "auto" may choose it for a feature (all, unless listed)."""

    install: str
    features: dict
    auto_kinds: dict = field(default_factory=dict)  # feature -> device kinds auto may use


REGISTRY = {
    "warp": BackendEntry(
        install="pip install warp-lang",
        features={"engine": "smplgpu.backends.warp_backend:WarpBackend",
                  "fit_loop": "smplgpu.fitting.device_loop:DeviceLoop",
                  "fit_pass": "smplgpu.fitting.passes:WarpPass",
                  "synth": "smplgpu.synth.device:WarpSampler",
                  "training": "smplgpu.training.data_warp:WarpData"},
        # Warp's CPU path is single-threaded: the fit's float64 NumPy loop (BLAS on every
        # core) is faster there, so "auto" fits with Warp on CUDA only
        auto_kinds={"fit_loop": ("cuda",)}),
    "opencl": BackendEntry(
        install="pip install 'smplgpu[opencl]' (pyopencl with PoCL for the CPU)",
        features={"engine": "smplgpu.backends.opencl_backend:OpenCLBackend",
                  "fit_loop": "smplgpu.fitting.host_loop:HostLoop",
                  "fit_pass": "smplgpu.fitting.passes:OpenCLPass",
                  "synth": "smplgpu.synth.device:OpenCLSampler"}),
    "numpy": BackendEntry(
        install="pip install numpy",
        features={"engine": "smplgpu.backends.numpy_backend:NumpyBackend",
                  "fit_loop": "smplgpu.fitting.host_loop:HostLoop",
                  "fit_pass": "smplgpu.fitting.passes:NumpyPass",
                  "synth": "smplgpu.synth.device:NumpySampler",
                  "training": "smplgpu.training.data:NumpyData"}),
}

# "auto": (backend, device kind) in order of preference. A kind is "cuda" (Warp's first
# CUDA device, when there is one), "cpu", or None (the backend's default device).
AUTO_ORDER = (("warp", "cuda"), ("opencl", None), ("warp", "cpu"), ("numpy", None))


def backend_names(feature: str = "engine") -> tuple:
    """The backends that implement `feature`, in registry order."""
    return tuple(name for name, entry in REGISTRY.items() if feature in entry.features)


def check_backend(backend, feature: str = "engine") -> None:
    """A ValueError naming the backends that have `feature` unless `backend` is one
    (nothing is imported)."""
    if not isinstance(backend, str):
        raise TypeError(f"backend must be a string, got {type(backend).__name__}")
    if backend not in REGISTRY or feature not in REGISTRY[backend].features:
        raise ValueError(f"backend must be one of {['auto', *backend_names(feature)]}, got {backend!r}")


def feature_class(backend: str, feature: str = "engine"):
    """The class (or function) of `backend` for `feature`, imported on first use; a
    ValueError names the backends that have it, an ImportError says what to install."""
    check_backend(backend, feature)
    entry = REGISTRY[backend]
    module, name = entry.features[feature].split(":")
    try:
        return getattr(importlib.import_module(module), name)
    except ImportError as e:
        raise ImportError(f"backend {backend!r} is not available ({e}); install it with: "
                          f"{entry.install}") from e


def auto_candidates(feature: str = "engine") -> list:
    """(backend, device kind) pairs "auto" tries for `feature`, best first."""
    out = []
    for backend, kind in AUTO_ORDER:
        entry = REGISTRY[backend]
        allowed = entry.auto_kinds.get(feature)
        if feature in entry.features and (allowed is None or kind in allowed):
            out.append((backend, kind))
    return out
