"""Intel's CPU OpenCL runtime (the smplgpu[opencl-intel] extra): found by itself, hiding,
doubling or renumbering no other platform, the one "auto" takes only where PoCL cannot
build, named in the error where neither runs; and the runtimes' build logs kept out of
the output (progress bars) without hiding a failed build."""
import collections
import importlib.util
import json
import os
import subprocess
import sys
import warnings

import pytest
from conftest import requires_opencl

if not importlib.util.find_spec("pyopencl"):
    pytest.skip("pyopencl is not installed", allow_module_level=True)

import pyopencl as cl  # noqa: E402

from smplgpu.backends import opencl_device  # noqa: E402

# Lists the platforms a fresh process sees: as the ICD loader alone shows them ("loader":
# smplgpu not imported), or in smplgpu's order ("smplgpu"), or so with the Intel runtime
# not installed ("no-intel": its distribution is not found).
LIST_PLATFORMS = """
import importlib.metadata, json, os, sys
mode = sys.argv[1]
if mode == "no-intel":
    found = importlib.metadata.distribution
    def distribution(name):
        if name == "intel-opencl-rt":
            raise importlib.metadata.PackageNotFoundError(name)
        return found(name)
    importlib.metadata.distribution = distribution
out = {}
if mode == "loader":
    import pyopencl as cl
    platforms = cl.get_platforms()
else:
    from smplgpu.backends import opencl_device
    platforms = opencl_device.platforms()
    listed = opencl_device.INTEL_CPU_LISTED
    out["listed"] = None if listed is None else str(listed)
    devices = [d for p in platforms for d in p.get_devices()]
    if devices:
        out["unknown_cpu"] = opencl_device.unbuildable(devices[0], "error: unknown target CPU 'znver5'")
        try:
            opencl_device.find_device(None)
        except RuntimeError as e:
            out["no_device"] = str(e)
out["variable"] = os.environ.get("OCL_ICD_FILENAMES")
out["platforms"] = [[p.name, p.version, [d.name for d in p.get_devices()]] for p in platforms]
print(json.dumps(out))
"""


def user_environment(**variables):
    """This process's environment as the user set it (without the Intel runtime that
    importing smplgpu listed in OCL_ICD_FILENAMES), with `variables` set."""
    env = dict(os.environ)
    ours = opencl_device.INTEL_CPU_LISTED
    listed = [e for e in env.pop("OCL_ICD_FILENAMES", "").split(":") if e and e != str(ours)]
    if listed:
        env["OCL_ICD_FILENAMES"] = ":".join(listed)
    env.update(variables)
    return env


def list_platforms(mode, env):
    run = subprocess.run([sys.executable, "-c", LIST_PLATFORMS, mode], env=env, capture_output=True,
                         text=True, timeout=120)
    assert run.returncode == 0, run.stderr[-2000:]
    return json.loads(run.stdout.splitlines()[-1])


def as_keys(listing):
    return [json.dumps(p) for p in listing["platforms"]]


def intel_cpu_platforms(listing):
    return [p for p in listing["platforms"] if p[0] == opencl_device.INTEL_CPU_PLATFORM]


def test_the_intel_runtime_hides_doubles_and_renumbers_no_platform():
    env = user_environment()
    alone, ours = list_platforms("loader", env), list_platforms("smplgpu", env)
    without, with_intel = as_keys(alone), as_keys(ours)
    # every platform the loader shows alone is there, as often, and first, in its order:
    # an 'opencl:P:D' of before names the same device
    assert with_intel[:len(without)] == without, (without, with_intel)
    added = collections.Counter(with_intel) - collections.Counter(without)
    if opencl_device.intel_cpu_library() is None or intel_cpu_platforms(alone):
        assert ours["listed"] is None and not added  # nothing to add, or the loader has it
    else:
        assert ours["listed"] == str(opencl_device.intel_cpu_library())
        assert [json.loads(k)[0] for k in added.elements()] == [opencl_device.INTEL_CPU_PLATFORM]


def test_a_users_own_icd_list_is_kept_and_names_the_intel_runtime_once(tmp_path):
    library = opencl_device.intel_cpu_library()
    if library is None:
        pytest.skip(f"Intel's CPU OpenCL runtime is not installed ({opencl_device.INTEL_EXTRA})")
    other = str(tmp_path / "libnot-a-driver.so")  # the loader skips what it cannot load
    kept = list_platforms("smplgpu", user_environment(OCL_ICD_FILENAMES=other))
    assert kept["variable"] == f"{other}:{library}"
    assert len(intel_cpu_platforms(kept)) == 1
    # listed by the user already: not listed again, so not shown twice
    theirs = list_platforms("smplgpu", user_environment(OCL_ICD_FILENAMES=f"{library}:{other}"))
    assert theirs["listed"] == str(library) and theirs["variable"] == f"{library}:{other}"
    assert len(intel_cpu_platforms(theirs)) == 1
    assert theirs["platforms"][-1][0] == opencl_device.INTEL_CPU_PLATFORM  # numbered last all the same


def test_a_child_process_names_every_device_as_its_parent_does():
    """A child inherits OCL_ICD_FILENAMES with the Intel runtime listed (Ray workers,
    --devices): it must number the platforms as this process does, not as the loader."""
    child = list_platforms("smplgpu", dict(os.environ))
    assert [p[0] for p in child["platforms"]] == [p.name for p in opencl_device.platforms()]
    assert child["variable"] == os.environ.get("OCL_ICD_FILENAMES")  # listed once, not again


def test_auto_takes_the_intel_runtime_only_where_pocl_cannot_build():
    requires_opencl()
    default = opencl_device.find_device(None)
    pocl = [d for p in opencl_device.platforms() if p.name == "Portable Computing Language"
            for d in p.get_devices() if d.type & cl.device_type.CPU]
    if pocl and opencl_device.cannot_build(pocl[0]) is None:
        assert default.platform.name != opencl_device.INTEL_CPU_PLATFORM or default.type & cl.device_type.GPU
    elif opencl_device.INTEL_CPU_LISTED is not None:
        assert default.platform.name == opencl_device.INTEL_CPU_PLATFORM
    else:
        pytest.skip("neither PoCL nor Intel's CPU runtime builds kernels here")


def test_where_pocl_cannot_build_and_intel_is_missing_the_error_names_the_extra():
    listing = list_platforms("no-intel", user_environment())
    if "unknown_cpu" not in listing:
        pytest.skip("no OpenCL device here")
    if intel_cpu_platforms(listing):
        pytest.skip("an Intel CPU runtime is registered with the ICD loader itself")
    assert listing["listed"] is None
    for said in [listing["unknown_cpu"]] + ([listing["no_device"]] if "no_device" in listing else []):
        assert "PoCL's LLVM does not know this CPU" in said, said
        assert opencl_device.INTEL_EXTRA in said and "proprietary licence" in said, said
        assert "runs on AMD CPUs too" in said, said


def build_with_a_warning(ctx, rng):
    """Builds a program whose log holds a warning on any runtime (Intel's logs every
    build), new to PyOpenCL's binary cache; the warnings it raised."""
    source = (f"#warning \"deliberate {rng.integers(1 << 62)}\"\n"
              "__kernel void fill(__global float *a) { a[get_global_id(0)] = 2.0f; }")
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        with opencl_device.quiet_build_logs():
            cl.Program(ctx, source).build()
    return [w for w in seen if issubclass(w.category, cl.CompilerWarning)]


def test_build_logs_are_quiet_and_failed_builds_still_raise(rng, monkeypatch):
    requires_opencl()
    ctx = cl.Context([opencl_device.find_device(None)])
    monkeypatch.delenv("PYOPENCL_COMPILER_OUTPUT", raising=False)
    assert build_with_a_warning(ctx, rng) == []
    monkeypatch.setenv("PYOPENCL_COMPILER_OUTPUT", "1")  # asked for: shown
    assert build_with_a_warning(ctx, rng) != []
    monkeypatch.delenv("PYOPENCL_COMPILER_OUTPUT")
    with pytest.raises(cl.RuntimeError, match="BUILD_PROGRAM_FAILURE"), opencl_device.quiet_build_logs():
        cl.Program(ctx, "__kernel void broken(__global float *a) { a[0] = undeclared; }").build()
