"""What decides the bytes a job computes, for the fingerprints of cache and synth runs:
outputs are byte-identical across machines and runs for equal fingerprints."""
from __future__ import annotations

import hashlib
import json
import os

from . import __version__


def compute_identity(engine) -> dict:
    """The backend, the device's architecture, the precision and kernel tile it runs
    with, and the versions of the code that computes."""
    identity = {"backend": engine.backend, "device": str(getattr(engine, "device_info", engine.device)),
                "precision": getattr(engine, "precision", "fp32"), "smplgpu": __version__}
    if engine.backend == "warp":
        import warp as wp
        identity["warp"] = wp.config.version
        identity["tile"] = os.environ.get("SMPLGPU_WARP_TILE", "")
        if str(engine.device).startswith("cuda"):
            identity["arch"] = wp.get_device(engine.device).arch
    elif engine.backend == "opencl":
        import pyopencl
        identity["pyopencl"] = pyopencl.VERSION_TEXT
    return identity


def digest(what: dict) -> str:
    return hashlib.sha256(json.dumps(what, sort_keys=True, default=list).encode()).hexdigest()[:16]
