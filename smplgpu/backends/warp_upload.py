"""Large NumPy arrays onto a Warp device through two reused staging buffers.

`wp.array(numpy_array, device="cuda")` copies from pageable memory: the driver stages it
through its own small pinned buffers one after another (a large part of a fit call's
time at batch 4096: bench/RESULTS.md, 2026-12-25). Here a few host threads copy
rows into one pinned buffer (casting and making them contiguous in the same pass) while
the other buffer's copy to the device runs.

    upload(host, dtype, device, stage_bytes=None) -> Warp array on device (STAGE_BYTES stages)
"""
from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor, wait

import numpy as np

# Bytes of each of the two staging buffers of a device; arrays under two of them go
# up through wp.array directly (the staging would not overlap anything).
STAGE_BYTES = 32 << 20
COPY_THREADS = max(1, min(8, os.cpu_count() or 1))

_lock = threading.Lock()
_stages: dict = {}  # (device alias, stage bytes): _Staging
_pool: ThreadPoolExecutor | None = None


def _forget_after_fork():
    # a forked child has none of the parent's pool threads, and a lock held at the fork
    # stays held there: it starts afresh (its pinned buffers are the parent's pages)
    global _lock, _pool
    _lock, _pool = threading.Lock(), None
    _stages.clear()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_after_fork)


def _copy_pool() -> ThreadPoolExecutor:
    global _pool
    with _lock:
        if _pool is None:
            _pool = ThreadPoolExecutor(COPY_THREADS, thread_name_prefix="smplgpu-upload")
        return _pool


class _Staging:
    """A device's two staging buffers, the events of their last copies, and the lock
    that gives them to one upload at a time."""

    def __init__(self, wp, device, stage_bytes):
        # pinned (page-locked) memory lets the device copy run while the host fills the
        # other buffer; Warp's CPU device has no use for it
        self.buffers = [wp.empty(stage_bytes, dtype=wp.uint8, device="cpu", pinned=device.is_cuda)
                        for _ in range(2)]
        self.events = [None, None]
        self.lock = threading.Lock()


def _staging(wp, device, stage_bytes) -> _Staging:
    key = (device.alias, stage_bytes)
    with _lock:
        if key not in _stages:
            _stages[key] = _Staging(wp, device, stage_bytes)
        return _stages[key]


def _scalar_dtype(wp, dtype) -> np.dtype:
    """The NumPy scalar type of a Warp dtype (Python's int and float as Warp reads them)."""
    if dtype is int:
        return np.dtype(np.int32)
    if dtype is float:
        return np.dtype(np.float32)
    return np.dtype(wp.dtype_to_numpy(getattr(dtype, "_wp_scalar_type_", dtype)))


def _copy_rows(stage, host, first, a, b):
    """Rows first+a..first+b of host into stage[a:b] (cast as NumPy casts; a value beyond
    float32's range becomes Inf, which the fit's scan on the device names)."""
    with np.errstate(over="ignore"):  # errstate is per thread: set here, in the copying one
        np.copyto(stage[a:b], host[first + a:first + b], casting="unsafe")


def upload(host: np.ndarray, dtype, device, stage_bytes: int | None = None):
    """`host` (any layout, any real dtype: cast to dtype's scalar type) as a new Warp
    array of `dtype` on `device`; a vector dtype takes host's last axis. The copy is
    queued on the device's stream, so kernels launched after it see the data."""
    import warp as wp
    device = wp.get_device(device)
    stage_bytes = STAGE_BYTES if stage_bytes is None else stage_bytes
    if wp.types.type_is_vector(dtype):
        if host.ndim < 2 or host.shape[-1] != dtype._length_:
            raise ValueError(f"upload: an array for {dtype.__name__} must end in an axis of "
                             f"{dtype._length_}, got shape {host.shape}")
        shape = host.shape[:-1]
    elif wp.types.type_is_scalar(dtype):
        shape = host.shape
    else:
        raise TypeError(f"upload takes scalar and vector dtypes, got {dtype}")
    scalar = _scalar_dtype(wp, dtype)
    row_bytes = scalar.itemsize * int(np.prod(host.shape[1:], dtype=np.int64))
    nbytes = row_bytes * host.shape[0] if host.ndim else 0
    if host.ndim == 0 or nbytes < 2 * stage_bytes or row_bytes > stage_bytes:
        with np.errstate(over="ignore"):  # as staged: beyond float32's range becomes Inf
            return wp.array(np.ascontiguousarray(host, dtype=scalar), dtype=dtype, device=device)
    out = wp.empty(shape, dtype=dtype, device=device)
    assert out.capacity == nbytes, (out.capacity, nbytes)
    out_bytes = wp.array(ptr=out.ptr, dtype=wp.uint8, shape=(nbytes,), device=device)
    staging = _staging(wp, device, stage_bytes)
    with staging.lock:
        _staged_copy(wp, host, out_bytes, row_bytes, scalar, staging, device, stage_bytes)
    return out


def _staged_copy(wp, host, out_bytes, row_bytes, scalar, staging, device, stage_bytes):
    buffers, events = staging.buffers, staging.events
    rows_per_stage = stage_bytes // row_bytes
    pool = _copy_pool()
    stream = device.stream if device.is_cuda else None
    for i, first in enumerate(range(0, host.shape[0], rows_per_stage)):
        slot = i % 2
        if events[slot] is not None:
            wp.synchronize_event(events[slot])  # its previous copy to the device is done
            events[slot] = None
        rows = min(rows_per_stage, host.shape[0] - first)
        stage = buffers[slot].numpy()[:rows * row_bytes].view(scalar).reshape((rows,) + host.shape[1:])
        cuts = np.linspace(0, rows, min(COPY_THREADS, rows) + 1).astype(int)
        copies = [pool.submit(_copy_rows, stage, host, first, a, b) for a, b in zip(cuts[:-1], cuts[1:])]
        wait(copies)  # every thread done with the buffer before anything (an error too) goes on
        for done in copies:
            done.result()
        wp.copy(out_bytes, buffers[slot], dest_offset=first * row_bytes, count=rows * row_bytes, stream=stream)
        if stream is not None:
            events[slot] = stream.record_event()
        # Warp's CPU copy is synchronous: the buffer is free again at once
