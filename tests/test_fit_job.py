"""`smplgpu fit` end to end: motion -> cache -> fit -> cache through float32 caches gives
the same meshes; resume, bad caches and reruns as the cache job does."""
import os
import subprocess
import sys

import numpy as np
import pytest

import smplgpu
from smplgpu.jobs.cache import CacheSettings, run_cache
from smplgpu.jobs.fit import FitSettings, run_fit
from smplgpu.synth.procedural import generate, write_amass_npz


@pytest.fixture(scope="module")
def round_trip(tmp_path_factory):
    root = tmp_path_factory.mktemp("fitjob")
    model = smplgpu.synthetic_model(n_verts=400, n_joints=24, n_betas=10, seed=7)
    model.save_npz(root / "SMPL_NEUTRAL.npz")
    for i, kind in enumerate(("walk", "wave")):
        seq = generate(kind, seconds=0.5, fps=20.0, seed=i)
        write_amass_npz(seq, root / "motion" / f"sub{i}" / f"{kind}.npz")
    return root, model


@pytest.mark.parametrize("fmt", ["pc2", "npy", "mdd", "obj"])
def test_motion_cache_fit_cache_round_trip(round_trip, tmp_path, fmt):
    root, model = round_trip
    base = dict(model=str(root / "SMPL_NEUTRAL.npz"), backend="numpy", progress=False)
    assert run_cache([root / "motion"], CacheSettings(outdir=str(tmp_path / "c1"), format=fmt, **base)).ok
    summary = run_fit([tmp_path / "c1"], FitSettings(outdir=str(tmp_path / "fit"), fps=20.0, iterations=10, **base))
    assert summary.ok and summary.sequences == 2, summary.report()
    assert "error mean" in summary.report()
    for sub, kind in (("sub0", "walk"), ("sub1", "wave")):
        with np.load(tmp_path / "fit" / sub / f"{kind}.npz") as d:
            assert d["poses"].shape[1] == 72 and float(d["mocap_framerate"]) == 20.0
            assert d["fit_error"].max() < 1e-4  # float32 caches: the fit is exact to rounding
    assert run_cache([tmp_path / "fit"], CacheSettings(outdir=str(tmp_path / "c2"), format="npy", **base)).ok
    ref = smplgpu.reference
    for sub, kind in (("sub0", "walk"), ("sub1", "wave")):
        seq = smplgpu.formats.motion.read_motion(root / "motion" / sub / f"{kind}.npz")
        truth = ref.forward(model, seq.pose, np.tile(seq.betas[:10], (seq.n_frames, 1)), seq.trans).vertices
        again = np.load(tmp_path / "c2" / sub / f"{kind}.npy")
        np.testing.assert_allclose(again, truth, atol=2e-4)


def test_rerun_resumes_and_gives_identical_outputs(round_trip, tmp_path):
    root, model = round_trip
    base = dict(model=str(root / "SMPL_NEUTRAL.npz"), backend="numpy", progress=False)
    run_cache([root / "motion"], CacheSettings(outdir=str(tmp_path / "c"), format="pc2", **base))
    run_fit([tmp_path / "c"], FitSettings(outdir=str(tmp_path / "a"), **base))
    first = (tmp_path / "a" / "sub0" / "walk.npz").read_bytes()
    assert run_fit([tmp_path / "c"], FitSettings(outdir=str(tmp_path / "a"), **base)).skipped == 2
    os.unlink(tmp_path / "a" / "sub0" / "walk.npz")
    again = run_fit([tmp_path / "c"], FitSettings(outdir=str(tmp_path / "a"), **base))
    assert again.sequences == 1 and (tmp_path / "a" / "sub0" / "walk.npz").read_bytes() == first


def test_bad_caches_fail_alone_and_named(round_trip, tmp_path):
    root, model = round_trip
    (tmp_path / "in").mkdir()
    np.save(tmp_path / "in" / "wrong_count.npy", np.zeros((3, 17, 3), np.float32))
    np.save(tmp_path / "in" / "nan.npy", np.full((3, 400, 3), np.nan, np.float32))
    (tmp_path / "in" / "short.pc2").write_bytes(b"POINTCACHE2\0" + bytes(8))
    # files that USD and trimesh raise other errors on (Tf.ErrorException, IndexError, KeyError)
    (tmp_path / "in" / "garbage.usda").write_text("#usda 1.0\n(\n garbage")
    (tmp_path / "in" / "empty.usd").write_bytes(b"")
    for name, text in (("badface.obj.d/f0.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 99\n"),
                       ("noz.ply.d/f0.ply", "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n"
                                             "property float y\nproperty float z\nend_header\n0 0\n"),
                       ("nothing.obj.d/f0.obj", "")):
        (tmp_path / "in" / name).parent.mkdir()
        (tmp_path / "in" / name).write_text(text)
    np.save(tmp_path / "in" / "good.npy", smplgpu.reference.forward(model, np.zeros((2, 72))).vertices
            .astype(np.float32))
    r = subprocess.run([sys.executable, "-m", "smplgpu", "fit", str(tmp_path / "in"), "-o", str(tmp_path / "o"),
                        "--model", str(root / "SMPL_NEUTRAL.npz"), "--backend", "numpy", "-q"],
                       capture_output=True, text=True)
    assert r.returncode == 1, r.stderr
    for name in ("wrong_count.npy", "nan.npy", "short.pc2", "garbage.usda", "empty.usd", "badface.obj.d", "noz.ply.d",
                 "nothing.obj.d"):
        assert f"FAILED {tmp_path / 'in' / name}" in r.stdout
    assert (tmp_path / "o" / "good.npz").exists()


def test_a_cache_frame_rate_out_of_range_fails_alone(round_trip, tmp_path):
    """The cache's own rate becomes the fit's mocap_framerate: held to the --fps range."""
    from smplgpu.formats.writers import FORMATS
    root, model = round_trip
    (tmp_path / "in").mkdir()
    frames = smplgpu.reference.forward(model, np.zeros((3, 72))).vertices.astype(np.float32)
    for name, fmt, fps in (("slow.mdd", "mdd", 1e-30), ("fast.usd", "usd", 1e39), ("good.mdd", "mdd", 30.0)):
        writer = FORMATS[fmt].open(str(tmp_path / "in" / name), 3, model.n_verts, fps, model.faces,
                                   np.float32, "y")
        writer.write(frames)
        writer.finish()
    summary = run_fit([tmp_path / "in"], FitSettings(outdir=str(tmp_path / "o"), model=str(root / "SMPL_NEUTRAL.npz"),
                                                     backend="numpy", progress=False))
    failed = {os.path.basename(p): r for p, r in summary.failures}
    assert set(failed) == {"slow.mdd", "fast.usd"} and summary.sequences == 1, failed
    assert all("frame rate" in r for r in failed.values())


def test_a_fit_that_overflows_is_a_failure_not_a_result(round_trip, tmp_path):
    import struct
    root, model = round_trip
    frames = smplgpu.reference.forward(model, np.zeros((2, 72))).vertices.astype("<f4")
    frames[0, :2] = 3e38  # finite in float32; the fit cannot stay finite
    (tmp_path / "in").mkdir()
    with open(tmp_path / "in" / "big.pc2", "wb") as f:
        f.write(struct.pack("<12siiffi", b"POINTCACHE2\0", 1, 400, 0.0, 1.0, 2) + frames.tobytes())
    summary = run_fit([tmp_path / "in"], FitSettings(outdir=str(tmp_path / "o"), model=str(root / "SMPL_NEUTRAL.npz"),
                                                     backend="numpy", progress=False))
    assert [os.path.basename(p) for p, _ in summary.failures] == ["big.pc2"] and summary.sequences == 0
    assert "vertices reach 3e+38: beyond 100000 m" in summary.failures[0][1]  # core.limits.check_extent


def test_another_device_architecture_redoes_the_fits(round_trip, tmp_path, monkeypatch):
    """The fit's fingerprint holds the compute identity, as cache's and synth's do: a
    rerun on another card (here its architecture patched) redoes the units instead of
    taking the first card's outputs as done."""
    from smplgpu.jobs import fingerprint
    root, model = round_trip
    base = dict(model=str(root / "SMPL_NEUTRAL.npz"), backend="numpy", progress=False)
    run_cache([root / "motion"], CacheSettings(outdir=str(tmp_path / "c"), format="npy", **base))
    settings = FitSettings(outdir=str(tmp_path / "a"), **base)
    assert run_fit([tmp_path / "c"], settings).sequences == 2
    assert run_fit([tmp_path / "c"], settings).skipped == 2
    identity = fingerprint.compute_identity
    monkeypatch.setattr(fingerprint, "compute_identity", lambda engine: {**identity(engine), "arch": "sm_90"})
    again = run_fit([tmp_path / "c"], settings)
    assert again.skipped == 0 and again.sequences == 2, again.report()


@pytest.mark.parametrize("bad", [np.nan, np.inf, -2e5])
def test_check_extent_is_the_one_bound_of_fit_and_train(bad):
    from smplgpu.core.limits import MAX_COORDINATE, check_extent
    check_extent("vertices", np.zeros((0, 3)))
    check_extent("vertices", np.full((2, 3), -MAX_COORDINATE))
    with pytest.raises(ValueError, match=r"^caches reach .*beyond 100000 m"):
        check_extent("caches", np.array([[0.0, bad, 1.0]]))
