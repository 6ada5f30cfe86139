"""`smplgpu fit` end to end: motion -> cache -> fit -> cache through float32 caches gives
the same meshes; resume, bad caches and reruns as the cache job does."""
import os
import subprocess
import sys

import numpy as np
import pytest
from conftest import TOLERANCE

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


def _usd_points(path):
    from pxr import Usd, UsdGeom
    stage = Usd.Stage.Open(str(path))
    points = UsdGeom.Mesh(stage.GetPrimAtPath("/Body/Mesh")).GetPointsAttr()
    return str(UsdGeom.GetStageUpAxis(stage)), np.array([np.array(points.Get(t)) for t in points.GetTimeSamples()])


def test_a_usd_cache_keeps_its_declared_up_axis_through_fit_and_cache(round_trip, tmp_path):
    """A Y-up USD (`cache --up y`) fits to up_axis y, so that re-caching it declares
    upAxis Y around the same points; the fit once wrote z (its --up default), and the
    re-cache declared Z around Y-up points (a body lying on its back in USD readers)."""
    pytest.importorskip("pxr")
    root, model = round_trip
    base = dict(model=str(root / "SMPL_NEUTRAL.npz"), backend="numpy", progress=False)
    assert run_cache([root / "motion"], CacheSettings(outdir=str(tmp_path / "c1"), format="usd", up="y", **base)).ok
    summary = run_fit([tmp_path / "c1"], FitSettings(outdir=str(tmp_path / "fit"), iterations=10, **base))
    assert summary.ok and summary.sequences == 2, summary.report()
    for up in ("source", "y"):  # `y` must not turn an already Y-up fit again
        out = tmp_path / f"c2-{up}"
        assert run_cache([tmp_path / "fit"], CacheSettings(outdir=str(out), format="usd", up=up, **base)).ok
        for sub, kind in (("sub0", "walk"), ("sub1", "wave")):
            with np.load(tmp_path / "fit" / sub / f"{kind}.npz") as d:
                assert str(d["up_axis"]) == "y"
                fit_error = float(d["fit_max_error"].max())
            first_axis, first = _usd_points(tmp_path / "c1" / sub / f"{kind}.usd")
            axis, again = _usd_points(out / sub / f"{kind}.usd")
            assert first_axis == axis == "Y"
            np.testing.assert_allclose(again, first, rtol=0, atol=fit_error + TOLERANCE["vertices"])


def _cache_inputs(model, rng, usd_dir, pc2_dir):
    """usd_dir/walk.usd (upAxis Y, as written), usd_dir/noaxis.usd (upAxis left
    unauthored) and pc2_dir/walk.pc2 (no axis of its own): the same random-pose frames."""
    from pxr import Usd

    from smplgpu.formats.writers import FORMATS
    frames = smplgpu.reference.forward(model, rng.normal(0, 0.2, (3, 72))).vertices.astype(np.float32)
    for path, fmt in ((usd_dir / "walk.usd", "usd"), (usd_dir / "noaxis.usd", "usd"), (pc2_dir / "walk.pc2", "pc2")):
        path.parent.mkdir(parents=True, exist_ok=True)
        writer = FORMATS[fmt].open(str(path), 3, model.n_verts, 30.0, model.faces, np.float32, "y")
        writer.write(frames)
        writer.finish()
    stage = Usd.Stage.Open(str(usd_dir / "noaxis.usd"))
    stage.ClearMetadata("upAxis")
    stage.Save()


def _up_axes(outdir):
    found = {}
    for name in ("walk.npz", "noaxis.npz"):
        if (outdir / name).exists():
            with np.load(outdir / name) as d:
                found[name] = str(d["up_axis"])
    return found


def test_an_explicit_up_contradicting_a_usd_fails_it_named(round_trip, tmp_path, rng):
    """`--up z` on a USD that declares Y (by its upAxis, or by USD's fallback where it
    authors none) fails that input, naming the file and both axes; the PC2 beside it,
    which declares no axis, takes --up, and the job goes on; --strict stops at it."""
    pytest.importorskip("pxr")
    from smplgpu.jobs.errors import JobError
    root, model = round_trip
    base = dict(model=str(root / "SMPL_NEUTRAL.npz"), backend="numpy", progress=False)
    usd_dir, pc2_dir = tmp_path / "in" / "usd", tmp_path / "in" / "pc2"
    _cache_inputs(model, rng, usd_dir, pc2_dir)
    summary = run_fit([tmp_path / "in"], FitSettings(outdir=str(tmp_path / "z"), up="z", **base))
    failed = dict(summary.failures)
    assert sorted(failed) == [str(usd_dir / "noaxis.usd"), str(usd_dir / "walk.usd")], summary.report()
    assert "the file declares upAxis Y; --up says z" in failed[str(usd_dir / "walk.usd")]
    assert "authors no upAxis, so it is USD's fallback, Y, for every USD reader; --up says z" in \
        failed[str(usd_dir / "noaxis.usd")]
    assert summary.sequences == 1 and _up_axes(tmp_path / "z" / "pc2") == {"walk.npz": "z"}
    with pytest.raises(JobError, match=r"walk.usd: the file declares upAxis Y; --up says z"):
        run_fit([usd_dir / "walk.usd"], FitSettings(outdir=str(tmp_path / "strict"), up="z", strict=True, **base))
    # without --up each file's own axis: Y for both USDs, z (AMASS's convention) for the PC2
    summary = run_fit([tmp_path / "in"], FitSettings(outdir=str(tmp_path / "own"), **base))
    assert summary.ok and summary.sequences == 3, summary.report()
    assert _up_axes(tmp_path / "own" / "usd") == {"walk.npz": "y", "noaxis.npz": "y"}
    assert _up_axes(tmp_path / "own" / "pc2") == {"walk.npz": "z"}
    # an --up that agrees with the USDs: all three fitted, the PC2 taking it
    summary = run_fit([tmp_path / "in"], FitSettings(outdir=str(tmp_path / "y"), up="y", **base))
    assert summary.ok and summary.sequences == 3, summary.report()
    assert _up_axes(tmp_path / "y" / "pc2") == {"walk.npz": "y"}


def test_fit_cli_leaves_the_up_axis_to_each_cache_by_default():
    """The parser's default was z, which overrode every USD's own upAxis."""
    from smplgpu import cli
    assert cli.build_parser().parse_args(["fit", "c", "-o", "o"]).up is None
    assert cli.build_parser().parse_args(["fit", "c", "-o", "o", "--up", "y"]).up == "y"


def test_a_usd_is_read_in_world_space_and_metres(round_trip, tmp_path, rng):
    """An exporter's axis conversion as a turn of a root Xform (Blender's USD export
    with convert_orientation writes Z-up points under rotateX -90 on a Y-up stage) and a
    stage in centimetres: fit reads the points the stage shows, in metres, so a Y-up
    re-cache stands as the first did."""
    pytest.importorskip("pxr")
    from pxr import Gf, Usd, UsdGeom

    from smplgpu.formats.readers import read_cache
    root, model = round_trip
    usd_dir, pc2_dir = tmp_path / "in" / "usd", tmp_path / "in" / "pc2"
    _cache_inputs(model, rng, usd_dir, pc2_dir)
    source = usd_dir / "walk.usd"
    want = read_cache(source).vertices  # Y-up points, metres, no transform
    stage = Usd.Stage.Open(str(source))
    mesh = next(p for p in Usd.PrimRange(stage.GetPseudoRoot()) if p.IsA(UsdGeom.Mesh))
    points = UsdGeom.Mesh(mesh).GetPointsAttr()
    # the same world points as Z-up centimetres under a root turned -90° about X
    for t in points.GetTimeSamples():
        y_up = np.asarray(points.Get(t), np.float64)
        z_up = np.stack([y_up[:, 0], -y_up[:, 2], y_up[:, 1]], axis=1) * 100.0
        points.Set([Gf.Vec3f(*map(float, p)) for p in z_up], t)
    UsdGeom.Xformable(mesh.GetParent()).AddRotateXOp().Set(-90.0)
    UsdGeom.SetStageMetersPerUnit(stage, 0.01)
    moved = tmp_path / "moved.usda"
    stage.Export(str(moved))
    np.testing.assert_allclose(read_cache(moved).vertices, want, atol=TOLERANCE["vertices"], rtol=0)
