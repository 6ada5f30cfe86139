"""Issue 30's fresh adversarial pass over `smplgpu cache`, `smplgpu synth` and `smplgpu
fit`: each test shows a data-loss or silently-wrong finding on today's code (strict
xfail until fixed). Public command line only, on a small model and short motions."""
import os
import subprocess
import sys
import time

import numpy as np
import pytest

import smplgpu

N_VERTS = 200  # a small model: every job here takes about a second


@pytest.fixture(scope="module")
def model_path(tmp_path_factory):
    path = tmp_path_factory.mktemp("model") / "small.npz"
    smplgpu.synthetic_model(n_verts=N_VERTS, seed=4).save_npz(path)
    return path


def _motion(path, frames=5, seed=0):
    rng = np.random.default_rng(seed)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    np.savez(path, poses=rng.normal(0, 0.3, (frames, 72)), trans=rng.normal(0, 0.5, (frames, 3)),
             betas=rng.normal(0, 1, 10), gender=np.array("neutral"), mocap_framerate=np.array(30.0))
    return path


def _smplgpu(*args):
    return subprocess.run([sys.executable, "-m", "smplgpu", *map(str, args), "--backend", "numpy", "-q"],
                          capture_output=True, text=True)


def test_cache_rerun_never_deletes_an_edited_frame_file(model_path, tmp_path):
    _motion(tmp_path / "in" / "walk.npz", frames=4)
    out = tmp_path / "out"
    assert _smplgpu("cache", tmp_path / "in", "-o", out, "--model", model_path, "--format", "obj").returncode == 0
    frame = out / "walk.obj.d" / "frame_000002.obj"
    frame.write_text("# the user's own edit of this frame\n")  # same name: the folder keeps inode and names
    _smplgpu("cache", tmp_path / "in", "-o", out, "--model", model_path, "--format", "obj", "--fps", "60")
    assert frame.read_text() == "# the user's own edit of this frame\n"


@pytest.mark.parametrize("damage", ["removed", "overwritten"])
def test_cache_resume_restores_or_fails_on_damaged_topology_files(model_path, tmp_path, damage):
    _motion(tmp_path / "in" / "walk.npz")
    out = tmp_path / "out"
    args = ("cache", tmp_path / "in", "-o", out, "--model", model_path)
    assert _smplgpu(*args).returncode == 0
    topology = out / "topology-small.obj"
    before = topology.read_bytes()
    if damage == "removed":
        topology.unlink()
    else:
        topology.write_bytes(b"x" * len(before))
    rerun = _smplgpu(*args, "--verify")
    # either the job writes the topology again, or it says that it could not
    assert (topology.exists() and topology.read_bytes() == before) or rerun.returncode != 0


def test_cache_resume_sees_an_output_overwritten_with_another_of_the_same_size(model_path, tmp_path):
    _motion(tmp_path / "in" / "walk.npz", frames=5, seed=1)
    _motion(tmp_path / "in" / "run.npz", frames=5, seed=2)
    out = tmp_path / "out"
    args = ("cache", tmp_path / "in", "-o", out, "--model", model_path)
    assert _smplgpu(*args).returncode == 0
    walk = (out / "walk.pc2").read_bytes()
    with open(out / "walk.pc2", "r+b") as f:  # as `cp out/run.pc2 out/walk.pc2` does: same inode, new bytes
        f.write((out / "run.pc2").read_bytes())
    rerun = _smplgpu(*args)
    # the file is no longer the one the manifest records: redone, or the input fails
    assert (out / "walk.pc2").read_bytes() == walk or rerun.returncode != 0


def _motions(folder, seed, n=3, frames=20):
    os.makedirs(folder, exist_ok=True)
    for i in range(n):
        _motion(os.path.join(folder, f"m{i}.npz"), frames=frames, seed=seed * 10 + i)


def _shards(folder):
    return [(folder / name).read_bytes() for name in sorted(os.listdir(folder)) if name.startswith("shard_")]


def test_synth_motion_files_rewritten_mid_run_never_give_a_mixed_dataset(model_path, tmp_path):
    def synth(motion, out, wait=True):
        args = [sys.executable, "-m", "smplgpu", "synth", "-o", str(out), "--motion", str(motion), "--model",
                str(model_path), "--count", "2000", "--shard-size", "50", "--backend", "numpy", "-q"]
        if wait:
            return subprocess.run(args, capture_output=True, text=True)
        return subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

    _motions(tmp_path / "old", seed=1)
    _motions(tmp_path / "new", seed=2)
    _motions(tmp_path / "live", seed=1)
    assert synth(tmp_path / "old", tmp_path / "clean_old").returncode == 0
    assert synth(tmp_path / "new", tmp_path / "clean_new").returncode == 0
    job = synth(tmp_path / "live", tmp_path / "mixed", wait=False)
    while not (tmp_path / "mixed" / "shard_00002.npz").exists() and job.poll() is None:
        time.sleep(0.01)
    for i in range(3):  # the user refreshes the motion folder (same names and sizes)
        os.replace(tmp_path / "new" / f"m{i}.npz", tmp_path / "live" / f"m{i}.npz")
    assert job.wait() != 0 or _shards(tmp_path / "mixed") in (_shards(tmp_path / "clean_old"),
                                                             _shards(tmp_path / "clean_new"))


def test_cache_fails_the_second_of_two_outputs_equal_under_unicode_normalisation(model_path, tmp_path):
    _motion(tmp_path / "in" / "caf\u00e9.npz", seed=1)  # NFC, as Linux and Windows keep it
    _motion(tmp_path / "in" / "cafe\u0301.npz", seed=2)  # NFD, as macOS spells the same name
    run = _smplgpu("cache", tmp_path / "in", "-o", tmp_path / "out", "--model", model_path)
    assert run.returncode == 1 and "1 failed" in run.stdout


def test_fit_with_a_model_folder_records_the_gender_of_the_model_it_used(tmp_path):
    models = tmp_path / "M"
    models.mkdir()
    smplgpu.synthetic_model(n_verts=N_VERTS, seed=1).save_npz(models / "female.npz")
    smplgpu.synthetic_model(n_verts=N_VERTS, seed=2).save_npz(models / "male.npz")
    rng = np.random.default_rng(0)
    (tmp_path / "in").mkdir()
    np.savez(tmp_path / "in" / "bob.npz", poses=rng.normal(0, 0.3, (5, 72)), trans=rng.normal(0, 0.5, (5, 3)),
             betas=rng.normal(0, 1, 10), gender=np.array("male"), mocap_framerate=np.array(30.0))
    # the same --model for both jobs, as a user would: the cache poses bob with the male model
    cached = _smplgpu("cache", tmp_path / "in", "-o", tmp_path / "c", "--model", models, "--format", "npy")
    assert cached.returncode == 0
    run = _smplgpu("fit", tmp_path / "c", "-o", tmp_path / "f", "--model", models)
    if run.returncode == 0:  # it fitted: the file says which model's gender, and it is the one used
        used = run.stdout.split(", model ")[1].split()[0]
        assert str(np.load(tmp_path / "f" / "bob.npz")["gender"]) == used


@pytest.mark.parametrize("lookalike", [True, False])
def test_cache_takes_an_existing_file_with_glob_characters_as_that_file(model_path, tmp_path, lookalike):
    named = _motion(tmp_path / "in" / "take[2].npz", seed=1)
    _motion(tmp_path / "in" / "a.npz", seed=2)
    if lookalike:
        _motion(tmp_path / "in" / "take2.npz", seed=3)  # what the pattern take[2].npz matches
    run = _smplgpu("cache", tmp_path / "in" / "a.npz", named, "-o", tmp_path / "out", "--model", model_path)
    assert (tmp_path / "out" / "take[2].pc2").is_file() or run.returncode != 0


def test_cache_never_pairs_a_cache_with_another_models_topology(tmp_path):
    for folder, n_verts in (("a", N_VERTS), ("b", N_VERTS + 100)):
        (tmp_path / folder).mkdir()
        smplgpu.synthetic_model(n_verts=n_verts, seed=n_verts).save_npz(tmp_path / folder / "body.npz")
    _motion(tmp_path / "walks" / "walk.npz", seed=1)
    _motion(tmp_path / "runs" / "run.npz", seed=2)
    out = tmp_path / "out"
    first = ("cache", tmp_path / "walks", "-o", out, "--model", tmp_path / "a" / "body.npz")
    runs = [_smplgpu(*first),
            _smplgpu("cache", tmp_path / "runs", "-o", out, "--model", tmp_path / "b" / "body.npz"),
            _smplgpu(*first)]
    mesh_vertices = sum(line.startswith("v ") for line in (out / "topology-body.obj").read_text().splitlines())
    cache_points = int(np.frombuffer((out / "walk.pc2").read_bytes()[16:20], "<i4")[0])
    assert any(r.returncode != 0 for r in runs) or mesh_vertices == cache_points


def test_cache_float16_never_writes_vertices_that_are_not_finite(model_path, tmp_path):
    path = _motion(tmp_path / "in" / "far.npz")
    arrays = dict(np.load(path))
    arrays["trans"] = arrays["trans"] + [70000.0, 0.0, 0.0]  # finite in float32, accepted by the input check
    np.savez(path, **arrays)
    run = _smplgpu("cache", tmp_path / "in", "-o", tmp_path / "out", "--model", model_path, "--format", "npy",
                   "--dtype", "float16")
    assert run.returncode != 0 or np.isfinite(np.load(tmp_path / "out" / "far.npy")).all()
