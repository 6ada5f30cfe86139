"""OpenCL devices: naming them ('opencl:P:D'), finding the default, the probe that tells
whether a device compiles OpenCL C at all (PoCL on a CPU its LLVM does not know), and
Intel's CPU runtime from PyPI (the smplgpu[opencl-intel] extra) shown to the ICD loader.

Importing this module lists that runtime's library in OCL_ICD_FILENAMES when it is
installed: the ICD loader reads the variable once, at the first platform query of the
process, and every platform query of smplgpu goes through this module."""
from __future__ import annotations

import contextlib
import ctypes
import importlib.metadata
import os
import pathlib
import threading
import warnings

import pyopencl as cl

INTEL_EXTRA = "pip install 'smplgpu[opencl-intel]'"
INTEL_CPU_PLATFORM = "Intel(R) OpenCL"  # the platform name of Intel's CPU runtime
# A one-line kernel that every device able to compile OpenCL C builds.
PROBE_SOURCE = "__kernel void probe(__global float *a) { a[get_global_id(0)] = 1.0f; }"
_cannot_build: dict = {}  # device handle: why its probe build failed (failures only)
_building = threading.RLock()  # warnings.catch_warnings is process-wide: one build at a time


def intel_cpu_library() -> pathlib.Path | None:
    """libintelocl.so of the installed intel-opencl-rt distribution, or None. Found in
    the distribution's file list (it installs into the environment's lib/, wherever the
    environment is); the .icd file it ships names a conda build path that does not exist."""
    try:
        files = importlib.metadata.distribution("intel-opencl-rt").files or ()
    except importlib.metadata.PackageNotFoundError:
        return None
    for file in files:
        if file.name == "libintelocl.so":
            path = pathlib.Path(file.locate()).resolve()
            if path.is_file():
                return path
    return None


def loader_icds() -> list:
    """The ICD libraries the loader loads without smplgpu: OCL_ICD_FILENAMES's entries,
    then the first line of each .icd of the vendors folder (OCL_ICD_VENDORS: a folder,
    an .icd file or a library; else OPENCL_VENDOR_PATH, else /etc/OpenCL/vendors).
    PyOpenCL's wheels add the ICDs they ship (PoCL) on top of these."""
    icds = [name for name in os.environ.get("OCL_ICD_FILENAMES", "").split(":") if name]
    vendors = pathlib.Path(os.environ.get("OCL_ICD_VENDORS") or os.environ.get("OPENCL_VENDOR_PATH")
                           or "/etc/OpenCL/vendors")
    if vendors.is_dir():
        files = sorted(vendors.glob("*.icd"))
    elif vendors.suffix == ".icd":
        files = [vendors]
    else:
        return icds + [str(vendors)] if vendors.is_file() else icds
    for file in files:
        with contextlib.suppress(OSError, UnicodeDecodeError, IndexError):
            icds.append(file.read_text().splitlines()[0].strip())
    return icds


def intel_cpu_registered(icds) -> bool:
    """Whether one of the ICD libraries `icds` is a loadable Intel CPU runtime (a bare
    name is left to the dynamic linker's search; a path must exist)."""
    for icd in icds:
        path = pathlib.Path(icd)
        if path.name.startswith("libintelocl.so") and (path.name == icd or path.is_file()):
            return True
    return False


def show_intel_cpu_runtime() -> pathlib.Path | None:
    """List the Intel CPU runtime's library (intel_cpu_library) in OCL_ICD_FILENAMES, after
    any value already there, unless it is listed there already (by the user, or by
    smplgpu in a parent process) or the loader finds another Intel CPU runtime. The
    loaders PyOpenCL runs on (ocl-icd, the one its wheels bundle, Khronos') load these
    files as well as the vendors folder's, so no other platform is hidden (listing PoCL
    here too would show it twice). The library, when OCL_ICD_FILENAMES lists it; else None."""
    library = intel_cpu_library()
    if library is None:
        return None
    listed = os.environ.get("OCL_ICD_FILENAMES", "")
    # listed by path, or by bare name (the loader then finds it on the library path)
    if any(entry == library.name or ("/" in entry and pathlib.Path(entry).resolve() == library)
           for entry in listed.split(":")):
        return library
    if intel_cpu_registered(loader_icds()):
        return None
    os.environ["OCL_ICD_FILENAMES"] = f"{listed}:{library}" if listed else str(library)
    return library


INTEL_CPU_LISTED = show_intel_cpu_runtime()  # before this process's first platform query


def platforms() -> list:
    """The OpenCL platforms in the order 'opencl:P:D' counts them: the loader's, with
    Intel's CPU runtime last however it was found (OCL_ICD_FILENAMES, which the loader
    puts first, or the vendors folder), so that installing it renames no device, and a
    child process (which inherits the variable) names every device as its parent does."""
    found = cl.get_platforms()
    intel = [p for p in found if p.name == INTEL_CPU_PLATFORM]
    return [p for p in found if p not in intel] + intel


def compiler_output_wanted() -> bool:
    """Whether PYOPENCL_COMPILER_OUTPUT asks for the build logs (as PyOpenCL reads it)."""
    return os.environ.get("PYOPENCL_COMPILER_OUTPUT", "").strip().lower() in ("1", "y", "yes", "t", "true", "on")


@contextlib.contextmanager
def quiet_build_logs():
    """Around a program build: PyOpenCL's CompilerWarning for a build that succeeded with
    a non-empty log is dropped (Intel's runtime logs every build; PoCL logs "6 warnings
    generated.", which tore progress bars), unless PYOPENCL_COMPILER_OUTPUT asks for the
    logs. Failed builds raise as before."""
    if compiler_output_wanted():
        yield
        return
    with _building, warnings.catch_warnings():
        warnings.filterwarnings("ignore", category=cl.CompilerWarning)
        yield


def cannot_build(dev) -> str | None:
    """Why OpenCL device `dev` cannot compile OpenCL C, or None if it can. Only a build
    failure of the probe is remembered (once per device and process): a context that
    could not be made may be made later. PoCL built on an LLVM that does not know the
    host CPU (PoCL 3.0 on AMD Zen 5, for one) fails every build with "unknown target CPU"."""
    key = dev.int_ptr
    if key in _cannot_build:
        return _cannot_build[key]
    try:
        with quiet_build_logs():
            cl.Program(cl.Context([dev]), PROBE_SOURCE).build()
        return None
    except cl.Error as e:
        lines = [ln.strip() for ln in str(e).splitlines() if ln.strip().startswith("error")]
        why = lines[0] if lines else str(e).splitlines()[0]
        if isinstance(e, cl.RuntimeError) and "BUILD_PROGRAM_FAILURE" in str(e):
            _cannot_build[key] = why
        return why


def intel_cpu_hint() -> str:
    """What runs OpenCL on a CPU that PoCL cannot build for: Intel's CPU runtime, as the
    device it is here, or how to install it, or why it is installed but not listed."""
    listed = [p for p in platforms() if p.name == INTEL_CPU_PLATFORM and p.get_devices()]
    if listed:
        return f"Intel's CPU runtime is {device_name(listed[0].get_devices()[0])} here"
    library = intel_cpu_library()
    if library is None:
        return (f"Intel's CPU OpenCL runtime, which runs on AMD CPUs too, installs with `{INTEL_EXTRA}` "
                "(a proprietary licence)")
    try:
        ctypes.CDLL(str(library))
    except OSError as e:
        return f"Intel's CPU runtime at {library} does not load ({e}); `{INTEL_EXTRA}` installs what it needs"
    if INTEL_CPU_LISTED is None:  # not listed: the loader has an Intel CPU runtime of its own
        return (f"the Intel CPU runtime that the ICD loader lists shows no platform; OCL_ICD_FILENAMES={library} "
                "names the installed one")
    return (f"Intel's CPU runtime at {library} was listed after this process's first OpenCL platform "
            "query: import smplgpu before other OpenCL calls, or set OCL_ICD_FILENAMES to it yourself")


def unbuildable(dev, why) -> str:
    hint = (f" (PoCL's LLVM does not know this CPU. {intel_cpu_hint()}; a newer PoCL, another "
            "OpenCL platform, or backend 'warp' or 'numpy' runs here too)" if "target CPU" in why else "")
    return f"{dev.name.strip()!r}: {why}{hint}"


def find_device(device):
    """'opencl:P:D' (platform, device index) or None (the first GPU, else the first
    device, that compiles OpenCL C; Intel's CPU runtime of the extra last)."""
    try:
        found = platforms()
    except cl.LogicError:
        found = []
    if not found:
        raise RuntimeError("no OpenCL platform found; for the CPU install PoCL with "
                           "`pip install 'pyopencl[pocl]'` (or the smplgpu[opencl] extra), and where "
                           f"PoCL cannot build kernels (AMD Zen 5) Intel's CPU runtime: `{INTEL_EXTRA}`")
    if device is None:
        devices = [d for p in found for d in p.get_devices()]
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
    if p >= len(found) or d >= len(found[p].get_devices()):
        listing = [f"opencl:{i}:{j} {dev.name}" for i, pl in enumerate(found)
                   for j, dev in enumerate(pl.get_devices())]
        raise ValueError(f"device {device!r} is not available; available: {listing}")
    dev = found[p].get_devices()[d]
    why = cannot_build(dev)
    if why is not None:
        raise RuntimeError(f"OpenCL device {device!r} cannot compile kernels: {unbuildable(dev, why)}")
    return dev


def device_name(dev) -> str:
    """'opencl:P:D' of device `dev`."""
    found = platforms()
    pi = found.index(dev.platform)
    return f"opencl:{pi}:{found[pi].get_devices().index(dev)}"


def device_type(dev) -> str:
    # some runtimes (PoCL) report CPU | DEFAULT | ALL bits together
    for bit, name in ((cl.device_type.GPU, "gpu"), (cl.device_type.CPU, "cpu")):
        if dev.type & bit:
            return name
    return "accelerator"
