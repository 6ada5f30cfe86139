"""The one fingerprint rule of every job (cache, synth, fit): what decides the bytes a
job computes, its kind, settings, models and compute identity; outputs are
byte-identical across machines and runs for equal fingerprints, and a resume redoes
the units made under another."""
from __future__ import annotations

import hashlib
import importlib.resources
import json
import os
import pathlib
import time

from ..core.atomic import atomic_write, file_hash
from ..core.version import __version__


def code_digest() -> str:
    """A digest of the source that computes outputs: the kernels (Warp and OpenCL) and
    the backends that lay out their data. A kernel changed between a run and its rerun
    (same version string, another commit) changes the fingerprint, so the rerun redoes
    the outputs instead of mixing files of two kernels in one folder."""
    backends = pathlib.Path(__file__).parent.parent / "backends"
    kernels = pathlib.Path(str(importlib.resources.files("smplgpu.kernels")))
    files = sorted([*kernels.glob("*.cl"), *kernels.glob("*.py"), *backends.glob("*.py")])
    h = hashlib.sha256()
    for f in files:
        h.update(f.name.encode() + b"\0" + f.read_bytes())
    return h.hexdigest()[:16]


def compute_identity(engine) -> dict:
    """The backend, the device's architecture, the precision and kernel tile it runs
    with, and the versions of the code that computes."""
    identity = {"backend": engine.backend, "device": str(getattr(engine, "device_info", engine.device)),
                "precision": getattr(engine, "precision", "fp32"), "smplgpu": __version__,
                "code": code_digest()}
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


def job_fingerprint(kind: str, settings: dict, library, identity: dict) -> str:
    """The fingerprint of a job of `kind`: `settings`, what of its settings changes the
    outputs' bytes; `library`, the models it may use; `identity`, what computes them
    (compute_identity)."""
    return digest({"kind": kind, "settings": settings, "model": library.fingerprint(), "compute": identity})


def digest(what: dict) -> str:
    return hashlib.sha256(json.dumps(what, sort_keys=True, default=list).encode()).hexdigest()[:16]


# Beside a job's outputs: the SHA-256 of input files by (size, mtime_ns, inode), so that
# a rerun hashes only the files changed since. A reserved name (jobs.files.RESERVED_PREFIX):
# never an output, never an input.
CONTENT_DIGESTS = ".smplgpu-content-digests.json"
# A file modified this close to its hashing is hashed again next time: an edit within
# one tick of the file system's clock keeps size and mtime_ns.
RACY_NS = 2 * 10**9


def content_digests(paths, folder) -> list:
    """The SHA-256 of each file of `paths` (real paths), by content: copies on other
    machines match. Digests recorded in `folder`'s CONTENT_DIGESTS for a file of the same
    size, mtime_ns and inode are reused; the record is rewritten atomically when it
    changed, and holds only these files."""
    record_path = os.path.join(folder, CONTENT_DIGESTS)
    try:
        with open(record_path) as f:
            known = json.load(f)
    except (OSError, ValueError):  # none yet, or damaged: every file is hashed
        known = {}
    digests, record = [], {}
    for path in paths:
        st = os.stat(path)
        stat = [st.st_size, st.st_mtime_ns, st.st_ino]
        entry = known.get(path)
        if isinstance(entry, dict) and entry.get("stat") == stat and isinstance(entry.get("sha256"), str):
            sha = entry["sha256"]
        else:
            sha = file_hash(path)
        digests.append(sha)
        if time.time_ns() - st.st_mtime_ns > RACY_NS:
            record[path] = {"stat": stat, "sha256": sha}
    if record != known:
        atomic_write(record_path, lambda f: f.write(json.dumps(record, sort_keys=True).encode()))
    return digests
