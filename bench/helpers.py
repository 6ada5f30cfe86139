"""Helpers of the bench/ scripts, beside them (not what `smplgpu bench` runs, which is
smplgpu.benchmark): the provenance a result records and the host's own rates."""
from __future__ import annotations

import os
import tempfile
import time

import numpy as np

from smplgpu.benchmark import versions


def provenance() -> dict:
    """What every benchmark row records of where it ran: package versions and the date."""
    return {"versions": versions(), "date": time.strftime("%Y-%m-%d")}


def disk_write_rate(folder: str, nbytes: int = 1 << 30, block: int = 8 << 20) -> float:
    """The disk's sequential write rate in bytes/s, as `dd bs=8M conv=fsync` measures it:
    `nbytes` of random bytes (not compressible, not sparse) written to a file in
    `folder` and fsynced, the file removed after."""
    chunk = np.random.default_rng(0).integers(0, 256, block, dtype=np.uint8).tobytes()
    fd, path = tempfile.mkstemp(prefix=".smplgpu-disk-rate-", dir=folder)
    try:
        t0 = time.perf_counter()
        with os.fdopen(fd, "wb", buffering=0) as f:
            for _ in range(max(1, nbytes // block)):
                f.write(chunk)
            os.fsync(f.fileno())
        return max(1, nbytes // block) * block / (time.perf_counter() - t0)
    finally:
        os.remove(path)


def hash_rate(nbytes: int = 1 << 28) -> float:
    """SHA-256 bytes/s on one thread (what one output's hash can keep up with)."""
    import hashlib
    data = bytes(nbytes)
    t0 = time.perf_counter()
    hashlib.sha256(data).digest()
    return nbytes / (time.perf_counter() - t0)


def host_profile(run, top=12):
    """run() under cProfile (this thread): (its result, wall seconds, the `top` functions
    by time of their own as [(seconds, "file:line(function)", calls)]); time the thread
    spends waiting (for a device, a queue, a lock) shows where it waits."""
    import cProfile
    import pstats
    profiler = cProfile.Profile()
    start = time.perf_counter()
    profiler.enable()
    try:
        result = run()
    finally:
        profiler.disable()
    wall = time.perf_counter() - start
    own = sorted(((stat[2], f"{func[0].split('/')[-1]}:{func[1]}({func[2]})", stat[1])
                  for func, stat in pstats.Stats(profiler).stats.items()), reverse=True)
    return result, wall, own[:top]
