"""One registry, one "auto", a Context per (backend, device) that engines, fits and
samplers share; Warp's banner off stdout; the fit's kernels cite public spec names."""
import importlib
import pathlib
import re
import subprocess
import sys

import numpy as np
import pytest
from conftest import BACKENDS, requires_opencl

import smplgpu
from smplgpu.backends import device_context as context
from smplgpu.backends import registry
from smplgpu.fitting import fitter_for

HAS_WARP = any(b == "warp" for b, _ in BACKENDS)


def test_a_context_is_made_once_per_backend_and_device():
    assert context("numpy") is context("numpy", "cpu")
    engine = smplgpu.Engine(smplgpu.synthetic_model(n_verts=40, n_joints=4, n_betas=3), backend="numpy")
    assert engine.context is context("numpy")


@pytest.mark.skipif(not HAS_WARP, reason="no Warp")
def test_warp_engines_and_fits_of_one_device_share_its_context(small_model):
    engine = smplgpu.Engine(small_model, backend="warp", device="cpu")
    assert engine.context is context("warp", "cpu")
    assert engine.native_device is engine.context.native
    assert fitter_for(small_model, "warp", "cpu").context is engine.context


@pytest.mark.skipif(not HAS_WARP, reason="no Warp")
def test_engines_of_one_model_share_its_arrays_on_the_device():
    """The models' uploaded arrays are the context's, made once per model and device,
    and dropped with the model."""
    import gc
    import weakref
    model = smplgpu.synthetic_model(n_verts=40, n_joints=4, n_betas=3, seed=5)
    first = smplgpu.Engine(model, backend="warp", device="cpu")
    ctx = first.context

    def upload_again():
        raise AssertionError("uploaded twice")
    held = ctx.model_data(tuple(first.models.values()), "warp engine", upload_again)
    smplgpu.Engine(model, backend="warp", device="cpu", precision="fp16")
    assert ctx.model_data((model,), "warp engine", upload_again) is held
    gone = weakref.ref(held["v_template"])
    del first, held, model
    gc.collect()
    assert gone() is None


def test_an_explicit_context_is_the_engines(small_model):
    engine = smplgpu.Engine(small_model, context=context("numpy"))
    assert (engine.backend, engine.context) == ("numpy", context("numpy"))


def test_fit_auto_is_resolved_once(small_model, monkeypatch):
    """fit(backend="auto") probes the backends on its first call only, not per call
    (the fit job calls it once per sequence)."""
    verts = smplgpu.reference.forward(small_model, np.zeros((1, 3 * small_model.n_joints))).vertices
    smplgpu.fit(small_model, verts, iterations=0)

    def probe(*args):
        raise AssertionError("auto probed again")
    monkeypatch.setattr(sys.modules["smplgpu.backends.context"], "auto_context", probe)
    smplgpu.fit(small_model, verts, iterations=0)


def test_unknown_backend_names_the_choices():
    with pytest.raises(ValueError, match=r"backend must be one of \['auto', 'warp', 'opencl', 'numpy'\], got 'cuda'"):
        context("cuda")
    with pytest.raises(TypeError, match="backend must be a string"):
        context(3)
    with pytest.raises(ValueError, match="device must be None with backend='auto'"):
        context("auto", "cpu")


def test_a_missing_library_says_how_to_install_it(monkeypatch):
    entry = registry.BackendEntry(install="pip install nothing-here", features={"engine": "no_such_module:Backend"})
    monkeypatch.setitem(registry.REGISTRY, "missing", entry)
    with pytest.raises(ImportError, match="not available .*install it with: pip install nothing-here"):
        registry.feature_class("missing", "engine")


def test_every_feature_of_every_backend_is_named_by_string_and_imports():
    """Features of higher layers are strings in the registry (no import goes upward),
    and each names a class or function that exists (training's modules where present)."""
    for name, entry in registry.REGISTRY.items():
        for feature, target in entry.features.items():
            module, attr = target.split(":")
            if importlib.util.find_spec(module.rsplit(".", 1)[0]) is None:
                continue
            if module.startswith("smplgpu.training") and importlib.util.find_spec(module) is None:
                continue  # the training package's split lands apart from this registry
            if (name, module.split(".")[-1]) in (("warp", "warp_backend"), ("warp", "device_loop")) and not HAS_WARP:
                continue
            if name == "opencl" and importlib.util.find_spec("pyopencl") is None:
                continue
            assert hasattr(importlib.import_module(module), attr), target


def test_opencl_engines_fits_and_programs_share_one_context(small_model):
    requires_opencl()
    engine = smplgpu.Engine(small_model, backend="opencl")
    ctx = engine.context
    assert engine.native_device is ctx.queue
    fitter = fitter_for(small_model, "opencl")
    assert fitter.context is ctx
    verts = smplgpu.reference.forward(small_model, np.zeros((1, 3 * small_model.n_joints))).vertices
    fitter.fit(verts, iterations=0)
    assert fitter.whole_mesh_loop.pass_data["program"].context == ctx.cl_context
    options = ["-DK=1", "-DM=1", "-DT=1", "-DVB=64"]
    assert ctx.program("fit.cl", options) is ctx.program("fit.cl", options)
    with pytest.raises(RuntimeError, match=r"building .*fit\.cl with -DNOT_A_SIZE failed"):
        ctx.program("fit.cl", ["-DNOT_A_SIZE"])


@pytest.mark.skipif(not HAS_WARP, reason="no Warp")
def test_warps_banner_stays_off_stdout():
    """`-q` output and pipes get no "Warp x.y initialized" (it goes to stderr)."""
    script = ("import smplgpu; smplgpu.Engine(smplgpu.synthetic_model(n_verts=40, n_joints=4, n_betas=3), "
              "backend='warp', device='cpu'); print('done')")
    run = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    assert run.stdout.split() == ["done"]
    assert "initialized" in run.stderr


def test_the_kernels_cite_public_spec_names():
    """Comments in the fit's kernels name the NumPy specification by public names, and
    each exists."""
    kernels = pathlib.Path(smplgpu.__file__).parent.parent / "kernels"
    cited = set()
    for path in ("warp_solve.py", "warp_fit_params.py"):
        text = (kernels / path).read_text()
        assert not re.search(r"fitting\.\w*\._|\b_(Moments|ShapeMoments|vee|normal_equations|shape_moments)\b", text)
        cited |= set(re.findall(r"fitting\.(normal_equations|host_loop)\.(\w+)", text))
    assert cited
    for module, name in cited:
        assert hasattr(importlib.import_module(f"smplgpu.fitting.{module}"), name), (module, name)
