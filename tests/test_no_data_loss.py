"""Nothing of a user's is lost (issue 30, items 1, 2 and demo's half of 14): whatever sits at
an output path is the job's only if it is the very file the manifest records; a link, a
folder, a user's file there or inside a per-frame folder fails that input, named, and
nothing at the path or behind it is written or removed. Through the command line only."""
import os

import numpy as np
import pytest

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


@pytest.mark.xfail(reason="issue 30 item 1: not fixed yet", strict=True)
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


@pytest.mark.xfail(reason="issue 30 item 2: not fixed yet", strict=True)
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


@pytest.mark.xfail(reason="issue 30 item 2: not fixed yet", strict=True)
def test_a_users_folder_at_an_output_path_is_never_deleted(capsys, tmp_path, motion_dir, small_model):
    out = tmp_path / "out"
    assert cache(capsys, motion_dir, out, small_model)[0] == 0
    os.unlink(out / "wave.pc2")
    (out / "wave.pc2").mkdir()  # a folder where the job's file was
    (out / "wave.pc2" / "mine.txt").write_bytes(USER_BYTES)
    rc, said = cache(capsys, motion_dir, out, small_model)
    assert (out / "wave.pc2" / "mine.txt").read_bytes() == USER_BYTES
    assert rc == 1 and "wave.pc2" in said, said


@pytest.mark.xfail(reason="issue 30 item 14 (demo -o): not fixed yet", strict=True)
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
