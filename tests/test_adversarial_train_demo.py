"""Issue 30's fresh adversarial pass over `smplgpu train` and `smplgpu demo`: each test
shows a data-loss or silently-wrong finding on today's code (strict xfail until fixed)."""
import contextlib
import hashlib
import json
import os
import subprocess
import sys

import numpy as np
import pytest

import smplgpu
from smplgpu.jobs.demo import run_demo

N_VERTS = 200  # a small model: a whole training takes a few seconds


def _digest(path) -> str:
    with open(path, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()


@pytest.fixture(scope="module")
def small_training(tmp_path_factory):
    """(folder, init model path, symmetry path, two subjects' registration paths)."""
    folder = tmp_path_factory.mktemp("train")
    model = smplgpu.synthetic_model(n_verts=N_VERTS, seed=1)
    init = folder / "init.npz"
    model.save_npz(init)
    symmetry = folder / "symmetry.npy"  # the synthetic model is not mirror-symmetric
    np.save(symmetry, np.arange(N_VERTS))
    engine = smplgpu.Engine(model, backend="numpy")
    rng = np.random.default_rng(0)
    subjects = []
    for s in range(2):
        path = folder / f"subject{s}.npy"
        np.save(path, engine.forward(rng.normal(0, 0.1, (4, 72)), betas=rng.normal(0, 1, 10)).vertices)
        subjects.append(path)
    return folder, init, symmetry, subjects


def _train(small_training, *args, cwd=None):
    _, init, symmetry, _ = small_training
    return subprocess.run([sys.executable, "-m", "smplgpu", "train", *map(str, args), "--init", str(init),
                           "--symmetry", str(symmetry), "--iterations", "1", "--fit-iterations", "1",
                           "--betas", "1", "-q"], capture_output=True, text=True, cwd=cwd)


def test_train_output_through_a_link_and_dotdot_never_replaces_its_input(small_training, tmp_path):
    inputs = tmp_path / "in"
    inputs.mkdir()
    (tmp_path / "elsewhere" / "sub").mkdir(parents=True)
    os.symlink(tmp_path / "elsewhere" / "sub", inputs / "link")
    subjects = []
    for path in small_training[3]:
        subjects.append(inputs / path.name)
        subjects[-1].write_bytes(path.read_bytes())
    before = _digest(subjects[0])
    # the kernel reads link/.. as elsewhere/: realpath agrees, os.path.abspath does not
    _train(small_training, *subjects, "-o", f"{inputs}/link/../{subjects[0].name}",
           "--report", tmp_path / "report.json")
    assert _digest(subjects[0]) == before


def test_demo_output_folder_through_a_link_and_dotdot_never_replaces_a_users_file(tmp_path):
    user = tmp_path / "user"
    (user / "motion").mkdir(parents=True)
    mine = user / "motion" / "walk_000.npz"
    mine.write_bytes(b"the user's own motion")
    (tmp_path / "elsewhere" / "sub").mkdir(parents=True)
    os.symlink(tmp_path / "elsewhere" / "sub", user / "link")
    with contextlib.suppress(OSError, ValueError, RuntimeError):  # refusing is fine; replacing the user's file is not
        run_demo(str(user / "link" / ".."), backend="numpy", sequences=1, seconds=0.5, progress=False, size=32)
    assert mine.read_bytes() == b"the user's own motion"


def test_demo_never_writes_outside_its_folder_through_a_link_inside_it(tmp_path):
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    out = tmp_path / "demo"
    out.mkdir()
    os.symlink(elsewhere, out / "motion")
    with contextlib.suppress(OSError, ValueError, RuntimeError):  # refusing is fine; writing outside -o is not
        run_demo(str(out), backend="numpy", sequences=1, seconds=0.5, progress=False, size=32)
    assert os.listdir(elsewhere) == []


def test_train_pictures_through_a_link_and_dotdot_never_replace_a_users_picture(small_training, tmp_path):
    user = tmp_path / "user"
    user.mkdir()
    (user / "weights.png").write_bytes(b"the user's own picture")
    (tmp_path / "elsewhere" / "sub").mkdir(parents=True)
    os.symlink(tmp_path / "elsewhere" / "sub", user / "link")
    _train(small_training, *small_training[3], "-o", tmp_path / "model.npz", "--pictures", f"{user}/link/..")
    assert (user / "weights.png").read_bytes() == b"the user's own picture"


def test_train_never_writes_a_model_that_misses_its_own_registrations_by_metres(small_training, tmp_path):
    # the fixture's identity --symmetry: valid indices, not a mirror map of the template
    subjects = small_training[3]
    report = tmp_path / "report.json"
    r = _train(small_training, *subjects, "--held-out", subjects[0], "-o", tmp_path / "model.npz",
               "--report", report)
    if r.returncode == 0:  # refusing the map is fine; a model metres off its own data is not
        held_out = json.loads(report.read_text())["held_out"]
        assert held_out["trained"]["mean_mm"] < 50, held_out
