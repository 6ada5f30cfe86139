"""`smplgpu cache` with more shape or expression components than the model has (AMASS's
16 betas on a 10-component model): the model's are used, the rest are named in the
summary and the manifest, and --strict refuses the input; SMPL-X expression from
motion files drives the model's expression components (not its betas); AMASS DMPL
coefficients are named as not applied."""
import numpy as np
import pytest
from conftest import TOLERANCE

import smplgpu
from smplgpu.formats.motion import read_motion, resample
from smplgpu.jobs.cache import CacheSettings, run_cache
from smplgpu.jobs.errors import JobError
from smplgpu.jobs.manifest import Manifest

FRAMES = 7
# Z-up (AMASS) to Y-up: (x, y, z) -> (x, z, -y)
Z_TO_Y = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])


@pytest.fixture(scope="module")
def smpl_folder(tmp_path_factory):
    d = tmp_path_factory.mktemp("smpl")
    smplgpu.synthetic_model(n_verts=80, n_betas=10, seed=31).save_npz(d / "SMPL_NEUTRAL.npz")
    return d


@pytest.fixture(scope="module")
def smplx_folder(tmp_path_factory):
    """An SMPL-X model of 10 shape and 10 expression components (smplx's small layout)."""
    d = tmp_path_factory.mktemp("smplx")
    smplgpu.synthetic_model(n_verts=120, n_joints=55, n_betas=10, n_expressions=10, seed=32).save_npz(
        d / "SMPLX_NEUTRAL.npz")
    return d


def write_motion(path, rng, joints, betas, **extra):
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, poses=rng.normal(0, 0.4, (FRAMES, 3 * joints)), trans=rng.normal(0, 0.5, (FRAMES, 3)),
             betas=betas, mocap_framerate=30.0, gender="neutral", **extra)
    return path


def cached(outdir, name):
    return np.load(outdir / name)


def entries(outdir):
    manifest = Manifest(str(outdir), "cache", readonly=True)
    manifest.close()
    return manifest.entries


def test_betas_beyond_the_model_are_dropped_and_said(tmp_path, smpl_folder, rng):
    model = smplgpu.load_model(smpl_folder / "SMPL_NEUTRAL.npz")
    wide = rng.normal(0, 1, 16)
    padded = np.concatenate([rng.normal(0, 1, 10), np.zeros(6)])  # zeros beyond: nothing lost
    src = tmp_path / "in"
    write_motion(src / "wide.npz", rng, 24, wide, dmpls=rng.normal(0, 1, (FRAMES, 8)))
    write_motion(src / "padded.npz", rng, 24, padded, dmpls=np.zeros((FRAMES, 8)))
    out = tmp_path / "out"
    summary = run_cache([src], CacheSettings(outdir=str(out), model=str(smpl_folder), format="npy",
                                             backend="numpy", up="source", progress=False))
    assert summary.ok and summary.sequences == 2
    report = summary.report()
    notes = {rel: note for rel, _, _, _, note in summary.written}
    assert "6 shape components dropped (the model has 10 shape components)" in notes["wide.npy"]
    assert "DMPL soft-tissue coefficients (dmpls) not applied" in notes["wide.npy"]
    assert notes["padded.npy"] == ""
    assert "components beyond the models' dropped: 6 betas in 1 sequence" in report
    assert report.count("(dmpls) not applied") == 1
    recorded = entries(out)
    assert recorded["wide.npy"]["dropped"] == {"betas": 6} and "dropped" not in recorded["padded.npy"]
    for name, betas in (("wide", wide), ("padded", padded)):
        seq = read_motion(src / f"{name}.npz")
        ref = smplgpu.reference.forward(model, seq.pose, betas[:10], seq.trans)
        np.testing.assert_allclose(cached(out, f"{name}.npy"), ref.vertices, atol=TOLERANCE["vertices"], rtol=0)


def test_strict_refuses_dropped_components(tmp_path, smpl_folder, rng):
    src = tmp_path / "in"
    write_motion(src / "wide.npz", rng, 24, rng.normal(0, 1, 16))
    with pytest.raises(JobError, match=r"wide.npz: 6 shape components dropped \(the model has 10 shape "
                                         r"components\); --strict refuses"):
        run_cache([src], CacheSettings(outdir=str(tmp_path / "out"), model=str(smpl_folder), format="npy",
                                       backend="numpy", strict=True, progress=False))


@pytest.mark.parametrize("up", ["source", "y"])
def test_smplx_expression_drives_the_expression_components(tmp_path, smplx_folder, rng, up):
    """AMASS's 16 betas on a 10 + 10 SMPL-X model: 10 shape components used, 6 dropped
    (never read as expression); the file's expression (12, per frame) gives the
    model's 10 expression components, 2 dropped."""
    model = smplgpu.load_model(smplx_folder / "SMPLX_NEUTRAL.npz")
    betas, expression = rng.normal(0, 1, 16), rng.normal(0, 1, (FRAMES, 12))
    src = tmp_path / "in"
    write_motion(src / "face.npz", rng, 55, betas, expression=expression, surface_model_type="smplx")
    write_motion(src / "plain.npz", rng, 55, betas[:10], surface_model_type="smplx")
    out = tmp_path / "out"
    summary = run_cache([src], CacheSettings(outdir=str(out), model=str(smplx_folder), format="npy",
                                             backend="numpy", up=up, batch=5, progress=False))
    assert summary.ok and summary.sequences == 2
    assert entries(out)["face.npy"]["dropped"] == {"betas": 6, "expression": 2}
    assert "2 expression components dropped (the model has 10 expression components)" in summary.report()
    rotate = Z_TO_Y if up == "y" else np.eye(3)
    for name, given in (("face", expression[:, :10]), ("plain", None)):
        seq = read_motion(src / f"{name}.npz")
        ref = smplgpu.reference.forward(model, seq.pose, betas[:10], seq.trans, expression=given)
        np.testing.assert_allclose(cached(out, f"{name}.npy"), ref.vertices @ rotate.T,
                                   atol=TOLERANCE["vertices"], rtol=0)
    # the expression moved the face: without it, another mesh
    seq = read_motion(src / "face.npz")
    without = smplgpu.reference.forward(model, seq.pose, betas[:10], seq.trans).vertices @ rotate.T
    assert np.abs(cached(out, "face.npy") - without).max() > 1e-3


def test_expression_on_a_model_without_expression_is_dropped(tmp_path, smpl_folder, rng):
    src = tmp_path / "in"
    write_motion(src / "face.npz", rng, 24, rng.normal(0, 1, 10), expression=rng.normal(0, 1, (FRAMES, 10)))
    summary = run_cache([src], CacheSettings(outdir=str(tmp_path / "out"), model=str(smpl_folder), format="npy",
                                             backend="numpy", progress=False))
    assert summary.ok
    assert "10 expression components dropped (the model has 0 expression components)" in summary.report()


@pytest.mark.parametrize("key", ["expression", "expressions"])
def test_motion_files_carry_expression(tmp_path, rng, key):
    shared = rng.normal(0, 1, 10)  # one expression for every frame
    path = write_motion(tmp_path / "a.npz", rng, 55, rng.normal(0, 1, 16), **{key: shared})
    seq = read_motion(path)
    np.testing.assert_array_equal(seq.expression, np.tile(shared, (FRAMES, 1)))
    per_frame = rng.normal(0, 1, (FRAMES, 10))
    seq = read_motion(write_motion(tmp_path / "b.npz", rng, 55, np.zeros(10), **{key: per_frame}))
    half = resample(seq, 60.0)  # twice the frames: odd ones halfway between
    np.testing.assert_allclose(half.expression[::2], per_frame, atol=1e-12)
    np.testing.assert_allclose(half.expression[1::2], 0.5 * (per_frame[:-1] + per_frame[1:]), atol=1e-12)
    assert read_motion(write_motion(tmp_path / "c.npz", rng, 55, np.zeros(10))).expression is None


def test_bad_expression_fails_the_file(tmp_path, rng):
    from smplgpu.formats.motion import MotionError
    path = write_motion(tmp_path / "a.npz", rng, 55, np.zeros(10), expression=np.zeros((FRAMES + 1, 10)))
    with pytest.raises(MotionError, match=r"expression must be \(e,\) or per frame \(7, e\)"):
        read_motion(path)
    path = write_motion(tmp_path / "b.npz", rng, 55, np.zeros(10), expression=np.full(10, np.inf))
    with pytest.raises(MotionError, match="expression holds NaN or Inf"):
        read_motion(path)
