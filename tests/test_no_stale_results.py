"""Nothing silently wrong or stale (issue 30, items 4 to 7): a sequence is posed by the model
its outputs name, and a resumed job never takes an output made from an input that has
changed since (rewritten while the job ran, one frame of a per-frame folder, a motion file
of synth edited in place) as done. Through the command line; where an input must change
between its read and its commit, the format's reader table (a public, stable point) is
wrapped."""
import os
import struct

import numpy as np
import pytest
from conftest import run_cli

import smplgpu
import smplgpu.formats.motion
import smplgpu.formats.readers


def write_motion(path, seed, frames=4, joints=52, gender="male"):
    rng = np.random.default_rng(seed)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    np.savez(path, poses=rng.normal(0, 0.3, (frames, 3 * joints)), trans=rng.normal(0, 0.5, (frames, 3)),
             betas=rng.normal(0, 1, 16), gender=np.array(gender), mocap_framerate=np.array(30.0))


def rewrite_in_place(path, seed, frames=4):
    """New content of the same size (the same shapes), and a later mtime."""
    before = os.stat(path)
    write_motion(path, seed, frames)
    assert os.path.getsize(path) == before.st_size
    os.utime(path, ns=(before.st_atime_ns, before.st_mtime_ns + 10**9))


def read_pc2(path):
    with open(path, "rb") as f:
        head = f.read(32)
        n_points, n_samples = struct.unpack("<i", head[16:20])[0], struct.unpack("<i", head[28:32])[0]
        return np.frombuffer(f.read(), np.float32).reshape(n_samples, n_points, 3)


def obj_vertices(path):
    return np.array([[float(x) for x in line.split()[1:4]] for line in open(path) if line.startswith("v ")])


def same_fit(got_path, want_path):
    with np.load(got_path) as got, np.load(want_path) as want:
        for key in ("poses", "trans", "betas"):
            np.testing.assert_array_equal(got[key], want[key], err_msg=f"{key} fitted to an old take")


@pytest.fixture(scope="module")
def small_model(tmp_path_factory):
    path = tmp_path_factory.mktemp("model") / "small.npz"
    smplgpu.synthetic_model(n_verts=200, n_joints=52, n_betas=16, seed=4).save_npz(path)
    return path


def save(model, path):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    if path.suffix == ".pkl":
        smplgpu.write_published_pkl(model, path)
    else:
        model.save_npz(path)


@pytest.mark.parametrize("first, second", [("smpl/female.npz", "smpl_female.npz"), ("female.npz", "female.pkl")])
def test_model_files_whose_keys_collide_never_pose_with_another_models_data(capsys, tmp_path, first, second):
    # both files of a pair get one key today ("smpl_female", "female")
    models = tmp_path / "models"
    first_model = smplgpu.synthetic_model(n_verts=120, n_joints=24, n_betas=10, seed=1)
    second_model = smplgpu.synthetic_model(n_verts=120, n_joints=24, n_betas=10, seed=2)
    save(first_model, models / first)
    save(second_model, models / second)
    write_motion(tmp_path / "in" / "walk.npz", seed=0, frames=3, joints=24, gender="female")
    out = tmp_path / "out"
    rc, said = run_cli(capsys, "cache", tmp_path / "in", "-o", out, "--model", models, "--backend", "numpy")
    if rc == 2:  # a collision refused: both files named
        assert first in said and second in said, said
        return
    assert rc == 0, said
    seq = smplgpu.formats.motion.read_motion(tmp_path / "in" / "walk.npz")
    cached = read_pc2(out / "walk.pc2")
    posed_by = [m for m in (first_model, second_model) if np.allclose(
        cached, smplgpu.reference.forward(m, seq.pose, seq.betas[:10], seq.trans).vertices, atol=1e-4)]
    assert len(posed_by) == 1, "the cache is posed by neither model file"
    # the rest mesh shipped beside the cache is the one that posed it
    topologies = [f for f in os.listdir(out) if f.startswith("topology-")]
    assert len(topologies) == 1, topologies
    np.testing.assert_allclose(obj_vertices(out / topologies[0]), posed_by[0].v_template, atol=1e-5)


def rewrite_after_reading(monkeypatch, times):
    """Make the .npz motion reader rewrite its file (a new take of the same size) right
    after the job read it, the first `times` reads; returns the paths rewritten."""
    read_npz = smplgpu.formats.motion.READERS[".npz"]
    rewritten = []

    def read_then_rewrite(path):
        seq = read_npz(path)
        if len(rewritten) < times:
            rewritten.append(path)
            rewrite_in_place(path, seed=len(rewritten))
        return seq

    monkeypatch.setitem(smplgpu.formats.motion.READERS, ".npz", read_then_rewrite)
    return rewritten


def test_cache_input_rewritten_while_the_job_runs_is_redone_in_that_run(capsys, tmp_path, small_model,
                                                                      monkeypatch):
    write_motion(tmp_path / "in" / "wave.npz", seed=0)
    args = ["cache", tmp_path / "in", "--model", small_model, "--backend", "numpy", "-q"]
    rewritten = rewrite_after_reading(monkeypatch, times=1)
    rc, said = run_cli(capsys, *args, "-o", tmp_path / "out")
    monkeypatch.undo()
    assert rewritten and rc == 0, said
    assert run_cli(capsys, *args, "-o", tmp_path / "clean")[0] == 0  # the input as it is now
    out, clean = tmp_path / "out" / "wave.pc2", tmp_path / "clean" / "wave.pc2"
    assert out.read_bytes() == clean.read_bytes(), "the old take's cache was kept as done"
    rc, said = run_cli(capsys, *args, "-o", tmp_path / "out", "--verify")
    assert rc == 0 and out.read_bytes() == clean.read_bytes(), said


def test_cache_input_that_keeps_changing_while_read_fails_named(capsys, tmp_path, small_model, monkeypatch):
    write_motion(tmp_path / "in" / "wave.npz", seed=0)
    rewrite_after_reading(monkeypatch, times=10)
    rc, said = run_cli(capsys, "cache", tmp_path / "in", "-o", tmp_path / "out", "--model", small_model,
                   "--backend", "numpy", "-q")
    assert rc == 1 and "1 failed" in said, said
    assert "wave.npz" in said and "changed while it was read" in said, said
    assert not (tmp_path / "out" / "wave.pc2").exists()


def test_with_verify_an_input_rewritten_keeping_size_and_mtime_is_redone(capsys, tmp_path, small_model,
                                                                         monkeypatch):
    write_motion(tmp_path / "in" / "wave.npz", seed=0)
    args = ["cache", tmp_path / "in", "--model", small_model, "--backend", "numpy", "-q", "--verify"]
    read_npz = smplgpu.formats.motion.READERS[".npz"]
    rewritten = []

    def read_then_rewrite(path):  # a new take in the same file, its mtime put back: only the hash tells
        seq = read_npz(path)
        if not rewritten:
            rewritten.append(path)
            st = os.stat(path)
            with open(path, "r+b") as f:
                f.write(_same_size_take(path, seed=5))
            os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns))
        return seq

    monkeypatch.setitem(smplgpu.formats.motion.READERS, ".npz", read_then_rewrite)
    rc, said = run_cli(capsys, *args, "-o", tmp_path / "out")
    monkeypatch.undo()
    assert rewritten and rc == 0, said
    assert run_cli(capsys, *args, "-o", tmp_path / "clean")[0] == 0
    assert (tmp_path / "out" / "wave.pc2").read_bytes() == (tmp_path / "clean" / "wave.pc2").read_bytes()


def _same_size_take(path, seed):
    """The bytes of another take of the motion file at `path`, of the same size."""
    other = os.path.join(os.path.dirname(path), ".other-take.npz")
    write_motion(other, seed)
    data = open(other, "rb").read()
    os.unlink(other)
    assert len(data) == os.path.getsize(path)
    return data


def test_fit_input_rewritten_while_the_job_runs_is_redone_in_that_run(capsys, tmp_path, small_model,
                                                                     monkeypatch):
    write_motion(tmp_path / "in" / "wave.npz", seed=0)
    write_motion(tmp_path / "other" / "wave.npz", seed=1)
    base = ["--model", small_model, "--backend", "numpy", "-q"]
    assert run_cli(capsys, "cache", tmp_path / "in", "-o", tmp_path / "caches", *base)[0] == 0
    assert run_cli(capsys, "cache", tmp_path / "other", "-o", tmp_path / "new", *base)[0] == 0
    cache_file = tmp_path / "caches" / "wave.pc2"
    new_take = (tmp_path / "new" / "wave.pc2").read_bytes()
    assert len(new_take) == os.path.getsize(cache_file)
    read_pc2_cache = smplgpu.formats.readers.READERS[".pc2"]
    rewritten = []

    def read_then_rewrite(path):  # the cache is replaced by another take of equal size
        cache = read_pc2_cache(path)
        if not rewritten:
            rewritten.append(path)
            st = os.stat(path)
            with open(path, "r+b") as f:
                f.write(new_take)
            os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
        return cache

    fit = ["fit", tmp_path / "caches", *base, "--iterations", "2"]
    monkeypatch.setitem(smplgpu.formats.readers.READERS, ".pc2", read_then_rewrite)
    rc, said = run_cli(capsys, *fit, "-o", tmp_path / "fits")
    monkeypatch.undo()
    assert rewritten and rc == 0, said
    assert run_cli(capsys, *fit, "-o", tmp_path / "clean")[0] == 0
    same_fit(tmp_path / "fits" / "wave.npz", tmp_path / "clean" / "wave.npz")
    assert run_cli(capsys, *fit, "-o", tmp_path / "fits", "--verify")[0] == 0
    same_fit(tmp_path / "fits" / "wave.npz", tmp_path / "clean" / "wave.npz")


def test_fit_resume_sees_a_changed_frame_of_an_obj_folder(capsys, tmp_path, small_model):
    write_motion(tmp_path / "in" / "wave.npz", seed=0)
    base = ["--model", small_model, "--backend", "numpy", "-q"]
    assert run_cli(capsys, "cache", tmp_path / "in", "-o", tmp_path / "caches", "--format", "obj", *base)[0] == 0
    fit = ["fit", tmp_path / "caches", *base, "--iterations", "2"]
    assert run_cli(capsys, *fit, "-o", tmp_path / "fits")[0] == 0
    frames = tmp_path / "caches" / "wave.obj.d"
    # one frame rewritten in place: the folder's own size and mtime do not change
    (frames / "frame_000001.obj").write_bytes((frames / "frame_000003.obj").read_bytes())
    rc, said = run_cli(capsys, *fit, "-o", tmp_path / "fits")
    assert rc == 0, said
    assert run_cli(capsys, *fit, "-o", tmp_path / "clean")[0] == 0
    same_fit(tmp_path / "fits" / "wave.npz", tmp_path / "clean" / "wave.npz")


def shards(folder):
    return {f: (folder / f).read_bytes() for f in sorted(os.listdir(folder)) if f.endswith(".npz")}


def test_synth_resume_never_mixes_motions_edited_in_place(capsys, tmp_path):
    for i in range(2):
        write_motion(tmp_path / "motion" / f"m{i}.npz", seed=i, frames=8)
    args = ["synth", "--count", "20", "--shard-size", "10", "--seed", "3", "--motion", tmp_path / "motion",
            "--backend", "numpy", "-q"]
    assert run_cli(capsys, *args, "-o", tmp_path / "out")[0] == 0
    for i in range(2):  # new takes of the same size
        rewrite_in_place(tmp_path / "motion" / f"m{i}.npz", seed=10 + i, frames=8)
    first, *_ = shards(tmp_path / "out")
    os.unlink(tmp_path / "out" / first)  # as if the first run had stopped before this shard
    rc, said = run_cli(capsys, *args, "-o", tmp_path / "out")
    if rc == 2:  # the edited motions refused as other settings: nothing mixed in
        assert first not in shards(tmp_path / "out"), said
        return
    assert rc == 0, said
    assert run_cli(capsys, *args, "-o", tmp_path / "clean")[0] == 0
    assert shards(tmp_path / "out") == shards(tmp_path / "clean"), "old and new motions mixed in one dataset"
