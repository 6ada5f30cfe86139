"""Nothing of a user's is lost (issue 30, items 1, 2 and demo's half of 14): whatever sits at
an output path is the job's only if it is the very file the manifest records; a link, a
folder, a user's file there or inside a per-frame folder fails that input, named, and
nothing at the path or behind it is written or removed. Through the command line only."""
import os

import numpy as np
import pytest
from conftest import run_cli

import smplgpu
import smplgpu.formats.motion
from smplgpu.cli import main

USER_BYTES = b"a user's own file: never overwritten, never removed\n"


@pytest.fixture(scope="module")
def small_model(tmp_path_factory):
    path = tmp_path_factory.mktemp("model") / "small.npz"
    smplgpu.synthetic_model(n_verts=200, n_joints=52, n_betas=16, seed=4).save_npz(path)
    return path


@pytest.fixture
def motion_dir(tmp_path):
    rng = np.random.default_rng(0)
    folder = tmp_path / "in"
    folder.mkdir()
    np.savez(folder / "wave.npz", poses=rng.normal(0, 0.3, (4, 156)), trans=rng.normal(0, 0.5, (4, 3)),
             betas=rng.normal(0, 1, 16), gender=np.array("male"), mocap_framerate=np.array(30.0))
    return folder


def cache(capsys, motion_dir, out, model, *extra):
    """(exit status, stdout + stderr) of `smplgpu cache` run in this process."""
    capsys.readouterr()
    rc = main(["cache", str(motion_dir), "-o", str(out), "--model", str(model), "--backend", "numpy", "-q",
               *extra])
    captured = capsys.readouterr()
    return rc, captured.out + captured.err


def test_output_link_to_a_users_file_is_never_written(capsys, tmp_path, motion_dir, small_model):
    out = tmp_path / "out"
    assert cache(capsys, motion_dir, out, small_model)[0] == 0
    keep = out / "keep"
    keep.mkdir()
    (keep / "important.pc2").write_bytes(USER_BYTES)
    os.unlink(out / "wave.pc2")
    os.symlink(os.path.join("keep", "important.pc2"), out / "wave.pc2")  # a link inside -o
    rc, said = cache(capsys, motion_dir, out, small_model)
    assert (keep / "important.pc2").read_bytes() == USER_BYTES
    assert sorted(os.listdir(keep)) == ["important.pc2"]  # no topology written behind the link
    assert os.path.islink(out / "wave.pc2")
    assert rc == 1 and "wave" in said and "1 failed" in said, said


def test_user_files_inside_a_per_frame_folder_are_never_deleted(capsys, tmp_path, motion_dir, small_model):
    out = tmp_path / "out"
    assert cache(capsys, motion_dir, out, small_model, "--format", "obj")[0] == 0
    frames = out / "wave.obj.d"
    (frames / "NOTES.txt").write_bytes(USER_BYTES)
    (frames / "my_renders").mkdir()
    (frames / "my_renders" / "r.png").write_bytes(USER_BYTES)
    rc, said = cache(capsys, motion_dir, out, small_model, "--format", "obj")
    assert (frames / "NOTES.txt").read_bytes() == USER_BYTES
    assert (frames / "my_renders" / "r.png").read_bytes() == USER_BYTES
    assert rc == 1 and "wave" in said, said


def test_a_users_folder_at_an_output_path_is_never_deleted(capsys, tmp_path, motion_dir, small_model):
    out = tmp_path / "out"
    assert cache(capsys, motion_dir, out, small_model)[0] == 0
    os.unlink(out / "wave.pc2")
    (out / "wave.pc2").mkdir()  # a folder where the job's file was
    (out / "wave.pc2" / "mine.txt").write_bytes(USER_BYTES)
    rc, said = cache(capsys, motion_dir, out, small_model)
    assert (out / "wave.pc2" / "mine.txt").read_bytes() == USER_BYTES
    assert rc == 1 and "wave.pc2" in said, said


def test_demo_never_replaces_a_users_file_put_where_its_motion_was(capsys, tmp_path, monkeypatch):
    # the demo writes (and records) its motion files first, then runs its cache jobs: a
    # reader that refuses every motion ends each run there, in a second instead of a minute
    def refuse(path):
        raise ValueError("stopped by the test after the demo's motion files")

    monkeypatch.setitem(smplgpu.formats.motion.READERS, ".npz", refuse)
    out = tmp_path / "demo"
    main(["demo", "-o", str(out), "--backend", "numpy", "-q"])
    mine = out / "motion" / "walk_000.npz"
    assert mine.exists()
    # the user replaces the demo's file by one of their own (not the file the manifest
    # records) and reruns the demo
    os.unlink(mine)
    mine.write_bytes(USER_BYTES)
    capsys.readouterr()
    rc = main(["demo", "-o", str(out), "--backend", "numpy", "-q"])
    said = capsys.readouterr().err
    assert mine.read_bytes() == USER_BYTES
    assert rc == 2 and "walk_000.npz" in said, said


def link_to_a_users_file(path, keep):
    """Replace the output at `path` by a link to a user's file in folder `keep`."""
    keep.mkdir()
    (keep / ("important" + path.suffix)).write_bytes(USER_BYTES)
    os.unlink(path)
    os.symlink(os.path.join(keep.name, "important" + path.suffix), path)
    return keep / ("important" + path.suffix)


def fit(capsys, caches, out, model, *extra):
    return run_cli(capsys, "fit", caches, "-o", out, "--model", model, "--backend", "numpy", "-q",
               "--iterations", "0", *extra)


def synth(capsys, out, *extra):
    return run_cli(capsys, "synth", "-o", out, "--count", "10", "--shard-size", "10", "--backend", "numpy", "-q",
               *extra)


def test_fit_output_link_to_a_users_file_is_never_written(capsys, tmp_path, motion_dir, small_model):
    assert cache(capsys, motion_dir, tmp_path / "caches", small_model)[0] == 0
    out = tmp_path / "fits"
    assert fit(capsys, tmp_path / "caches", out, small_model)[0] == 0
    mine = link_to_a_users_file(out / "wave.npz", out / "keep")
    rc, said = fit(capsys, tmp_path / "caches", out, small_model, "--iterations", "1")  # other settings
    assert mine.read_bytes() == USER_BYTES and os.path.islink(out / "wave.npz")
    assert rc == 1 and "wave.pc2" in said and "1 failed" in said, said


def test_fit_never_removes_a_users_folder_at_its_output_path(capsys, tmp_path, motion_dir, small_model):
    assert cache(capsys, motion_dir, tmp_path / "caches", small_model)[0] == 0
    out = tmp_path / "fits"
    assert fit(capsys, tmp_path / "caches", out, small_model)[0] == 0
    os.unlink(out / "wave.npz")
    (out / "wave.npz").mkdir()
    (out / "wave.npz" / "mine.txt").write_bytes(USER_BYTES)
    rc, said = fit(capsys, tmp_path / "caches", out, small_model)
    assert (out / "wave.npz" / "mine.txt").read_bytes() == USER_BYTES
    assert rc == 1 and "wave.npz" in said, said


@pytest.mark.parametrize("make", ["link", "folder"])
def test_synth_never_writes_through_or_removes_what_replaced_a_shard(capsys, tmp_path, make):
    out = tmp_path / "d"
    assert synth(capsys, out)[0] == 0
    shard = out / "shard_00000.npz"
    if make == "link":
        mine = link_to_a_users_file(shard, out / "keep")
    else:
        os.unlink(shard)
        shard.mkdir()
        mine = shard / "mine.txt"
        mine.write_bytes(USER_BYTES)
    rc, said = synth(capsys, out)
    assert mine.read_bytes() == USER_BYTES and os.path.islink(shard) == (make == "link")
    assert rc == 1 and "shard_00000.npz" in said, said


def test_a_users_file_where_a_per_frame_folder_was_is_never_removed(capsys, tmp_path, motion_dir, small_model):
    out = tmp_path / "out"
    assert cache(capsys, motion_dir, out, small_model, "--format", "obj")[0] == 0
    frames = out / "wave.obj.d"
    for name in os.listdir(frames):
        os.unlink(frames / name)
    os.rmdir(frames)
    frames.write_bytes(USER_BYTES)  # a file where the job's folder was
    rc, said = cache(capsys, motion_dir, out, small_model, "--format", "obj")
    assert frames.read_bytes() == USER_BYTES
    assert rc == 1 and "wave.obj.d" in said, said


def test_a_link_to_a_users_folder_at_a_per_frame_output_is_never_written(capsys, tmp_path, motion_dir,
                                                                        small_model):
    out = tmp_path / "out"
    assert cache(capsys, motion_dir, out, small_model, "--format", "obj")[0] == 0
    frames = out / "wave.obj.d"
    keep = tmp_path / "renders"  # the user's folder, of frames named as the job's
    os.rename(frames, keep)
    os.symlink(keep, frames)
    before = {name: (keep / name).read_bytes() for name in os.listdir(keep)}
    rc, said = cache(capsys, motion_dir, out, small_model, "--format", "obj", "--up", "y")
    assert {name: (keep / name).read_bytes() for name in os.listdir(keep)} == before
    assert os.path.islink(frames) and rc == 1 and "wave.obj.d" in said, said


def test_the_jobs_own_per_frame_folder_is_replaced_when_settings_change(capsys, tmp_path, motion_dir,
                                                                        small_model):
    out = tmp_path / "out"
    assert cache(capsys, motion_dir, out, small_model, "--format", "obj")[0] == 0
    frames = sorted(os.listdir(out / "wave.obj.d"))
    rc, said = cache(capsys, motion_dir, out, small_model, "--format", "obj", "--up", "y")
    assert rc == 0 and "0 failed" in said, said
    assert sorted(os.listdir(out / "wave.obj.d")) == frames
    assert not [n for n in os.listdir(out) if n.startswith(".smplgpu-tmp")]


def test_a_link_at_a_topology_path_is_never_written_through(capsys, tmp_path, motion_dir, small_model):
    out = tmp_path / "out"
    assert cache(capsys, motion_dir, out, small_model)[0] == 0
    topology = next(n for n in os.listdir(out) if n.startswith("topology-"))
    mine = link_to_a_users_file(out / topology, tmp_path / "keep")
    rc, said = cache(capsys, motion_dir, out, small_model, "--up", "y")  # other settings: the unit is redone
    assert mine.read_bytes() == USER_BYTES and os.path.islink(out / topology)
    assert rc == 1 and topology in said, said


def test_distributed_workers_never_replace_a_users_file_with_a_damaged_manifest(tmp_path, motion_dir,
                                                                             small_model):
    from smplgpu.jobs.cache import CacheSettings, run_cache

    settings = dict(model=str(small_model), backend="numpy", progress=False)
    out = tmp_path / "out"
    assert run_cache([str(motion_dir)], CacheSettings(outdir=str(out), **settings)).ok
    with open(out / "manifest.jsonl", "ab") as f:
        f.write(b"{torn line\n")  # a damaged record: the workers once took every file as theirs
    os.unlink(out / "wave.pc2")
    (out / "wave.pc2").write_bytes(USER_BYTES)
    summary = run_cache([str(motion_dir)], CacheSettings(outdir=str(out), devices=("cpu", "cpu"), up="y",
                                                         **settings))
    assert (out / "wave.pc2").read_bytes() == USER_BYTES
    assert [os.path.basename(p) for p, _ in summary.failures] == ["wave.npz"], summary.failures
