"""Warp devices: Warp initialised without its banner on stdout, devices named, and
their memory pools set once."""
from __future__ import annotations

import contextlib
import sys

import warp as wp


def init_warp() -> None:
    """wp.init() with Warp's "Warp x.y initialized" banner sent to stderr: stdout is the
    caller's (a `-q` job's output, a pipe), and wp.config.quiet is the caller's too."""
    with contextlib.redirect_stdout(sys.stderr):
        wp.init()


def cuda_device_count() -> int:
    init_warp()
    return wp.get_cuda_device_count()


def warp_device(device=None):
    """The Warp device named `device` ("cuda:N", "cpu"; None: the first CUDA device, else
    the CPU), or a ValueError naming it and the devices Warp has."""
    init_warp()
    if device is None:
        device = "cuda:0" if wp.get_cuda_device_count() > 0 else "cpu"
    try:
        found = wp.get_device(device)
    except Exception as e:  # noqa: BLE001 (Warp raises RuntimeError/ValueError for unknown devices)
        available = [d.alias for d in wp.get_devices()]
        raise ValueError(f"device {device!r} is not available to Warp ({e}); "
                         f"available: {available}") from None
    keep_pool_memory(found)
    return found


# The share of a CUDA device's memory that its Warp memory pool keeps once freed.
POOL_KEEP_FRACTION = 0.25
_pools_set: set = set()


def keep_pool_memory(device):
    """Let the device's Warp memory pool keep up to POOL_KEEP_FRACTION of its memory
    after it is freed. CUDA's default, 0, hands freed memory back to the driver at every
    synchronisation, so each call that allocates (a fit's workspace, new outputs) maps
    its memory afresh. Done once per device, and only while the threshold is CUDA's
    default: a threshold the caller set is theirs."""
    if not device.is_cuda or device.alias in _pools_set:
        return
    _pools_set.add(device.alias)
    if wp.is_mempool_enabled(device) and wp.get_mempool_release_threshold(device) == 0:
        wp.set_mempool_release_threshold(device, POOL_KEEP_FRACTION)
