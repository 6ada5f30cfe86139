"""OpenCL devices: naming them ('opencl:P:D'), finding the default, and the probe that
tells whether a device compiles OpenCL C at all (PoCL on a CPU its LLVM does not know)."""
from __future__ import annotations

import pyopencl as cl

# A one-line kernel that every device able to compile OpenCL C builds.
PROBE_SOURCE = "__kernel void probe(__global float *a) { a[get_global_id(0)] = 1.0f; }"
_cannot_build: dict = {}  # device handle: why its probe build failed (failures only)


def cannot_build(dev) -> str | None:
    """Why OpenCL device `dev` cannot compile OpenCL C, or None if it can. Only a build
    failure of the probe is remembered (once per device and process): a context that
    could not be made may be made later. PoCL built on an LLVM that does not know the
    host CPU (PoCL 3.0 on AMD Zen 5, for one) fails every build with "unknown target CPU"."""
    key = dev.int_ptr
    if key in _cannot_build:
        return _cannot_build[key]
    try:
        cl.Program(cl.Context([dev]), PROBE_SOURCE).build()
        return None
    except cl.Error as e:
        lines = [ln.strip() for ln in str(e).splitlines() if ln.strip().startswith("error")]
        why = lines[0] if lines else str(e).splitlines()[0]
        if isinstance(e, cl.RuntimeError) and "BUILD_PROGRAM_FAILURE" in str(e):
            _cannot_build[key] = why
        return why


def unbuildable(dev, why) -> str:
    hint = (" (PoCL's LLVM does not know this CPU; a newer PoCL, another OpenCL platform, "
            "or backend 'warp' or 'numpy' runs here)" if "target CPU" in why else "")
    return f"{dev.name.strip()!r}: {why}{hint}"


def find_device(device):
    """'opencl:P:D' (platform, device index) or None (the first GPU, else the first
    device, that compiles OpenCL C)."""
    try:
        platforms = cl.get_platforms()
    except cl.LogicError:
        platforms = []
    if not platforms:
        raise RuntimeError("no OpenCL platform found; for the CPU install PoCL with "
                           "`pip install 'pyopencl[pocl]'` (or the smplgpu[opencl] extra)")
    if device is None:
        devices = [d for p in platforms for d in p.get_devices()]
        gpus = [d for d in devices if d.type & cl.device_type.GPU]
        reasons = []
        for dev in gpus + [d for d in devices if d not in gpus]:
            why = cannot_build(dev)
            if why is None:
                return dev
            reasons.append(unbuildable(dev, why))
        raise RuntimeError("no OpenCL device here can compile kernels: " + "; ".join(reasons))
    parts = str(device).split(":")
    if len(parts) != 3 or parts[0] != "opencl" or not all(x.isdigit() for x in parts[1:]):
        raise ValueError(f"device for the opencl backend must be 'opencl:P:D' or None, got {device!r}")
    p, d = int(parts[1]), int(parts[2])
    if p >= len(platforms) or d >= len(platforms[p].get_devices()):
        listing = [f"opencl:{i}:{j} {dev.name}" for i, pl in enumerate(platforms)
                   for j, dev in enumerate(pl.get_devices())]
        raise ValueError(f"device {device!r} is not available; available: {listing}")
    dev = platforms[p].get_devices()[d]
    why = cannot_build(dev)
    if why is not None:
        raise RuntimeError(f"OpenCL device {device!r} cannot compile kernels: {unbuildable(dev, why)}")
    return dev


def device_name(dev) -> str:
    """'opencl:P:D' of device `dev`."""
    platforms = cl.get_platforms()
    pi = platforms.index(dev.platform)
    return f"opencl:{pi}:{platforms[pi].get_devices().index(dev)}"


def device_type(dev) -> str:
    # some runtimes (PoCL) report CPU | DEFAULT | ALL bits together
    for bit, name in ((cl.device_type.GPU, "gpu"), (cl.device_type.CPU, "cpu")):
        if dev.type & bit:
            return name
    return "accelerator"
