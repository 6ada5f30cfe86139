"""The command line speaks the user's names (issue 26, item 6): errors name the argument
as typed, not a Python parameter; choice names take any case; --device alone picks the
backend that has it; help names the manifest's real file and lists fit's backends."""
import importlib.util
import os
import re

import numpy as np
import pytest
from conftest import run_cli

import smplgpu
from smplgpu.cli import backend_and_device, build_parser, main
from smplgpu.jobs.manifest import NAME as MANIFEST_NAME

WARP = importlib.util.find_spec("warp") is not None
COMMANDS = ("info", "cache", "fit", "synth", "demo", "train", "bench")


def help_text(capsys, command):
    capsys.readouterr()
    with pytest.raises(SystemExit) as done:
        main([command, "--help"])
    assert done.value.code == 0
    return capsys.readouterr().out


@pytest.fixture
def model_file(tmp_path, rng):
    path = tmp_path / "small.npz"
    smplgpu.synthetic_model(n_verts=120, n_joints=24, n_betas=10, seed=int(rng.integers(1 << 16))).save_npz(path)
    return path


@pytest.fixture
def motion_dir(tmp_path, rng):
    folder = tmp_path / "motion"
    folder.mkdir()
    for i in range(2):
        frames = int(rng.integers(3, 8))
        np.savez(folder / f"m{i}.npz", poses=rng.normal(0, 0.3, (frames, 72)),
                 trans=rng.normal(0, 0.5, (frames, 3)), betas=rng.normal(0, 1, 10),
                 mocap_framerate=np.array(30.0))
    return folder


@pytest.mark.parametrize("argv, named", [
    (["info", "{missing}"], "MODEL"),
    (["bench", "--model", "{missing}", "--backend", "numpy", "--no-smplx"], "--model"),
    (["train", "{missing}.pc2", "-o", "{missing}.npz", "--init", "{missing}"], "--init"),
])
def test_a_missing_model_is_named_as_typed_not_as_a_python_parameter(capsys, tmp_path, argv, named):
    missing = str(tmp_path / "nonexistent")
    rc, text = run_cli(capsys, *(a.format(missing=missing) for a in argv))
    assert rc == 2, text
    assert f"error: {named} {missing!r}: no model file there" in text
    assert "path_or_name" not in text


def test_choice_names_take_any_case_and_mean_the_lower_case_name():
    cases = {
        ("cache", "m", "-o", "o", "--format", "PC2", "--up", "Y", "--dtype", "Float32", "--backend", "NumPy",
         "--precision", "TF32"): dict(format="pc2", up="y", dtype="float32", backend="numpy", precision="tf32"),
        ("fit", "c", "-o", "o", "--backend", "OpenCL", "--up", "Z"): dict(backend="opencl", up="z"),
        ("synth", "-o", "o", "--count", "1", "--outputs", "Vertices", "JOINTS2D", "--dtype", "FLOAT32"):
            dict(outputs=["vertices", "joints2d"], dtype="float32"),
        ("demo", "--backend", "WARP"): dict(backend="warp"),
        ("train", "r", "-o", "o.npz", "--init", "default", "--backend", "NUMPY"): dict(backend="numpy"),
        ("bench", "--backend", "Warp-CPU", "NUMPY", "--precision", "FP32,bf16", "--vertex-dtype", "Float16"):
            dict(backend=["warp-cpu", "numpy"], precision=["fp32", "bf16"], vertex_dtype=["float16"]),
    }
    for argv, expected in cases.items():
        args = build_parser().parse_args(list(argv))
        assert {key: getattr(args, key) for key in expected} == expected, argv


def test_an_unknown_choice_is_still_refused_and_quoted_as_typed(capsys):
    with pytest.raises(SystemExit) as done:
        build_parser().parse_args(["cache", "m", "-o", "o", "--format", "PCX"])
    assert done.value.code == 2
    assert "invalid choice: 'PCX'" in capsys.readouterr().err


def test_an_upper_case_format_writes_that_format(capsys, tmp_path, model_file, motion_dir):
    rc, text = run_cli(capsys, "cache", motion_dir, "-o", tmp_path / "out", "--model", model_file,
                   "--format", "PC2", "--backend", "NUMPY", "-q")
    assert rc == 0, text
    assert {p for p in os.listdir(tmp_path / "out") if p.endswith(".pc2")} == {"m0.pc2", "m1.pc2"}


@pytest.mark.parametrize("feature, device, expected", [
    ("engine", "cpu", ("warp", "cpu") if WARP else ("numpy", None)),
    ("synth", "cpu", ("warp", "cpu") if WARP else ("numpy", None)),
    ("fit_loop", "cpu", ("numpy", None)),  # auto never fits on Warp's CPU device
    ("engine", "cuda:1", ("warp", "cuda:1")),
    ("engine", "CPU", ("warp", "cpu") if WARP else ("numpy", None)),  # device names take any case too
    ("fit_loop", "cuda", ("warp", "cuda")),
    ("engine", None, ("auto", None)),
])
def test_device_without_backend_picks_the_backend_that_has_it(feature, device, expected):
    if expected[0] == "warp" and not WARP:
        pytest.skip("warp is not installed")
    assert backend_and_device("auto", device, feature) == expected


def test_an_opencl_device_without_backend_is_opencl():
    pytest.importorskip("pyopencl")
    assert backend_and_device("auto", "opencl:0:1") == ("opencl", "opencl:0:1")


def test_the_numpy_backend_s_one_device_is_cpu():
    assert backend_and_device("numpy", "cpu", "fit_loop") == ("numpy", None)


@pytest.mark.parametrize("backend, device, message", [
    ("auto", "bogus", "--device 'bogus': expected cuda or cuda:N, cpu, opencl:P:D"),
    ("numpy", "cuda:0", "--device 'cuda:0' is not a device of --backend numpy (its devices: cpu;"),
    ("opencl", "cpu", "--device 'cpu' is not a device of --backend opencl (its devices: opencl:P:D;"),
])
def test_a_device_no_backend_has_is_named_as_typed(backend, device, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        backend_and_device(backend, device)


def test_device_cpu_alone_runs_cache_and_fit(capsys, tmp_path, model_file, motion_dir):
    rc, text = run_cli(capsys, "cache", motion_dir, "-o", tmp_path / "caches", "--model", model_file,
                   "--format", "npy", "--device", "cpu", "-q")
    assert rc == 0, text
    rc, text = run_cli(capsys, "fit", tmp_path / "caches", "-o", tmp_path / "fits", "--model", model_file,
                   "--device", "cpu", "--iterations", "1", "-q")
    assert rc == 0, text  # 1 if any sequence failed
    assert sorted(p for p in os.listdir(tmp_path / "fits") if p.endswith(".npz")) == ["m0.npz", "m1.npz"]


def test_help_names_the_manifest_s_real_file(capsys):
    assert MANIFEST_NAME in help_text(capsys, "synth")
    for command in COMMANDS:
        named = set(re.findall(r"manifest\.\w+", help_text(capsys, command)))
        assert named <= {MANIFEST_NAME}, (command, named)


def test_fit_lists_its_backends_and_refuses_others_at_once(capsys):
    from smplgpu.fitting import BACKENDS
    assert "{" + ",".join(BACKENDS) + "}" in help_text(capsys, "fit")
    with pytest.raises(SystemExit) as done:
        build_parser().parse_args(["fit", "c", "-o", "o", "--backend", "cuda"])
    assert done.value.code == 2
    assert "invalid choice: 'cuda'" in capsys.readouterr().err


def test_a_command_s_warning_handler_ends_with_it(capsys):
    """main() more than once in a process (scripts, tests): each call's stderr handler
    goes with it, or every later warning printed once per earlier call, under its name."""
    import logging
    handlers = list(logging.getLogger("smplgpu").handlers)
    for argv in (["info", "default"], ["info", "nonexistent-model"]):  # one that ends well, one that fails
        run_cli(capsys, *argv)
        assert logging.getLogger("smplgpu").handlers == handlers
