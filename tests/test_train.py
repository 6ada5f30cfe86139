"""smplgpu.training against a known model: registrations posed from a ground truth
(the free body's geometry, exactly symmetric, with smooth pose blend shapes), training
started from the paper's degraded parameters (diffused weights, ring regressor, no 𝒫)."""
import re

import numpy as np
import pytest
import training_data
from conftest import TRAIN_TOLERANCE

import smplgpu
from smplgpu import training
from smplgpu.training import data, solve, trainer

MM = 1e-3


@pytest.fixture(scope="module")
def truth():
    base = training_data.subset_model(smplgpu.load_model("default"), 500, seed=0)
    return training_data.ground_truth(base, seed=1)


@pytest.fixture(scope="module")
def trained(truth):
    verts, subjects, _, _, betas, _ = training_data.pose_set(truth, 10, 30, seed=2)
    _, seen_subjects, seen_clean, seen_pose, *_ = training_data.pose_set(truth, 10, 2, seed=3, betas=betas)
    _, new_subjects, new_clean, *_ = training_data.pose_set(truth, 10, 2, seed=6)
    shapes, _, _ = training_data.shape_set(truth, 20, seed=4)
    seg = np.argmax(truth.weights, axis=1)
    init = training.initial_model(truth, seg, steps=2)
    result = training.train(verts, subjects, init, segmentation=seg, shapes=shapes,
                            held_out=(new_clean, new_subjects), iterations=3,
                            fit_iterations=5, diffusion_steps=2, max_cg=30)
    seen = trainer.evaluate(result.model, seen_clean, seen_subjects)
    return init, result, seen, seen_pose


def test_learned_model_recovers_held_out_registrations(trained):
    init, result, seen, _ = trained
    new = result.report["held_out"]
    # measured (10 subjects × 30 poses, 477 vertices, 3 iterations, noise-free):
    # unseen poses of the subjects 1.2 mm mean (initial model 7.3), unseen subjects
    # 1.3 mm (7.3); the true model itself scores 0.2 and 0.3 through the same fitter.
    # The 1 mm is not reached at this size (4 iterations on 10 × 40: 1.06 / 1.23);
    # the paper's counts at 671 vertices reach 0.88 / 0.90 (bench/RESULTS.md, Training).
    assert seen["mean_mm"] < 1.5, seen
    assert new["trained"]["mean_mm"] < 1.6, new
    assert new["trained"]["mean_mm"] < 0.25 * new["initial"]["mean_mm"], new
    rows = result.report["iterations"]
    assert all(b["E"] <= a["E"] for a, b in zip(rows, rows[1:]))  # block descent is monotone
    assert rows[-1]["rms_mm"] < 0.9


def test_parameters_move_toward_truth(truth, trained):
    init, result, _, seen_pose = trained
    betas = np.random.default_rng(5).normal(0, 1, (20, truth.n_betas))
    start = training_data.recovery(init, truth, seen_pose, betas)
    got = training_data.recovery(result.model, truth, seen_pose, betas)
    assert got["weights_error"] < start["weights_error"] - 0.01, (got, start)
    assert got["joint_error_mm"] < start["joint_error_mm"], (got, start)
    # 𝒫 starts at zero (error 1); where the held-out poses put the correctives, most
    # of them are recovered, while the whole 𝒫 is not (see training_data.POSE_SPREAD)
    assert got["correctives_error"] < 0.85, got
    assert got["shape_captured"] > 0.99, got
    # the regressor is sparse and non-negative
    model = result.model
    assert model.J_regressor.min() >= 0
    assert (model.J_regressor > 0).sum(axis=1).max() <= 64


def test_saved_model_loads_and_matches_engine(trained, tmp_path):
    result = trained[1]
    path = tmp_path / "trained.npz"
    result.model.save_npz(path)
    loaded = smplgpu.load_model(str(path))
    rng = np.random.default_rng(6)
    pose = rng.normal(0, 0.4, (4, 72))
    betas = rng.normal(0, 1, (4, loaded.n_betas))
    trans = rng.normal(0, 0.5, (4, 3))
    out = smplgpu.Engine(loaded, backend="numpy").forward(pose, betas, trans)
    own = data.posed_vertices(result.model, pose, betas, trans)
    np.testing.assert_allclose(out.vertices, own, atol=1e-5, rtol=0)


def test_nnls_matches_scipy():
    scipy_nnls = pytest.importorskip("scipy.optimize").nnls
    rng = np.random.default_rng(7)
    a, b = rng.normal(size=(30, 20)), rng.normal(size=30)
    np.testing.assert_allclose(solve.nnls(a, b), scipy_nnls(a, b)[0], atol=1e-9)


def test_bad_inputs_named(truth):
    verts, subjects, *_ = training_data.pose_set(truth, 2, 2, seed=8)
    with pytest.raises(ValueError, match="registrations must be R×477×3"):
        training.train(verts[:, :10], subjects, truth)
    with pytest.raises(ValueError, match="subjects must give one id per registration"):
        training.train(verts, subjects[:-1], truth)
    bad = verts.copy()
    bad[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="registrations holds NaN"):
        training.train(bad, subjects, truth)
    with pytest.raises(ValueError, match="influences must be"):
        training.train(verts, subjects, truth, influences=9)
    with pytest.raises(TypeError, match="lambdas must be a Lambdas"):
        training.train(verts, subjects, truth, lambdas={"P": 1})



def test_inputs_the_end_of_training_needs_checked_before_any_fit(truth, monkeypatch):
    """One pose subject without shapes, one shape mesh, NaN held-out registrations: each
    failed only after every iteration had run (held-out is fitted, 𝒮 learned, last)."""
    verts, subjects, *_ = training_data.pose_set(truth, 2, 2, seed=8)

    def no_fit(*args, **kwargs):
        raise AssertionError("fitted before the inputs were checked")
    monkeypatch.setattr(trainer, "fit", no_fit)
    one = subjects == subjects[0]
    with pytest.raises(ValueError, match="needs at least 2 subjects, got 1; pass shapes"):
        training.train(verts[one], subjects[one], truth)
    with pytest.raises(ValueError, match="shapes must hold at least 2 meshes"):
        training.train(verts, subjects, truth, shapes=verts[:1])
    bad = verts.copy()
    bad[0, 0, 0] = np.inf
    with pytest.raises(ValueError, match="held_out vertices holds NaN or Inf"):
        training.train(verts, subjects, truth, held_out=(bad, subjects))
    with pytest.raises(ValueError, match="held_out subjects must give one id per registration"):
        training.train(verts, subjects, truth, held_out=(verts, subjects[:1]))
    with pytest.raises(ValueError, match="held_out vertices must be R×477×3"):
        training.train(verts, subjects, truth, held_out=(verts[:, :10], subjects))

def _subject_caches(truth, folder, verts, subjects):
    """One float32 .npy cache per subject (s0.npy, s1.npy, ...) and the truth as
    folder/truth.npz, the CLI's inputs; returns the caches' paths."""
    truth.save_npz(folder / "truth.npz")
    paths = [str(folder / f"s{s}.npy") for s in np.unique(subjects)]
    for s, path in enumerate(paths):
        np.save(path, verts[subjects == s].astype(np.float32))
    return paths


def test_cli_degraded_start_writes_model_report_and_pictures(truth, tmp_path):
    pytest.importorskip("matplotlib")
    from smplgpu import cli
    verts, subjects, *_ = training_data.pose_set(truth, 2, 6, seed=9)
    paths = _subject_caches(truth, tmp_path, verts, subjects)
    # --degrade takes the parts from the template given, not from its diffused weights
    # (those lose the toes, whose joints then have no ring of vertices)
    out = tmp_path / "out.npz"
    assert cli.main(["train", *paths, "-o", str(out), "--init", str(tmp_path / "truth.npz"), "--degrade",
                     "--iterations", "1", "--betas", "1", "-q", "--pictures", str(tmp_path / "pics")]) == 0
    assert smplgpu.load_model(str(out)).n_verts == truth.n_verts
    assert (tmp_path / "out.report.json").exists()
    assert (tmp_path / "pics" / "weights.png").stat().st_size > 0
    assert (tmp_path / "pics" / "correctives.png").stat().st_size > 0



def test_cli_refuses_bad_outputs_and_index_files_before_training(truth, tmp_path, monkeypatch, capsys):
    """--report naming the model file replaced the trained model by its JSON report (exit
    0); a folder as -o failed after training; an index .npy whose header lies made
    np.load allocate what it declares (30 GiB from 4 kB), an empty one was an EOFError
    traceback, a text file advice to load it with allow_pickle."""
    from smplgpu import cli

    def no_train(*args, **kwargs):
        raise AssertionError("trained before the arguments were checked")
    monkeypatch.setattr(training, "train", no_train)
    verts, subjects, *_ = training_data.pose_set(truth, 2, 2, seed=9)
    regs = _subject_caches(truth, tmp_path, verts, subjects)
    lying = tmp_path / "lying.npy"
    with open(lying, "wb") as f:
        np.lib.format.write_array_header_1_0(f, {"descr": "<i8", "fortran_order": False, "shape": (4 << 30,)})
        f.write(b"\0" * 8 * truth.n_verts)
    (tmp_path / "empty.npy").write_bytes(b"")
    (tmp_path / "text.npy").write_text("0 1 2\n")
    np.save(tmp_path / "objects.npy", np.array([None, 1], dtype=object), allow_pickle=True)
    (tmp_path / "folder.npz").mkdir()
    base = [*regs, "--init", str(tmp_path / "truth.npz"), "-q"]
    out = str(tmp_path / "m.npz")
    cases = [
        (["-o", out, "--report", out], "is the model file --output"),
        (["-o", out, "--report", str(tmp_path / "." / "m.npz")], "is the model file --output"),
        (["-o", str(tmp_path / "folder.npz")], "--output .*folder.npz is a folder"),
        (["-o", out, "--report", str(tmp_path)], "--report .* is a folder"),
        (["-o", out, "--segmentation", str(lying)], "--segmentation .*lying.npy: not a .npy of vertex indices "
                                                     r"\(its header declares"),
        (["-o", out, "--symmetry", str(lying)], "--symmetry .*lying.npy: not a .npy"),
        (["-o", out, "--segmentation", str(tmp_path / "empty.npy")], "empty.npy: not a .npy"),
        (["-o", out, "--segmentation", str(tmp_path / "text.npy")], "text.npy: not a .npy"),
        (["-o", out, "--segmentation", str(tmp_path / "objects.npy")], "objects.npy: not a .npy .*Python objects"),
    ]
    for extra, message in cases:
        assert cli.main(["train", *base, *extra]) == 2, extra
        err = capsys.readouterr().err
        assert re.search(message, err) and "allow_pickle" not in err, (extra, err)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        ["truth.npz", "s0.npy", "s1.npy", "lying.npy", "empty.npy", "text.npy", "objects.npy", "folder.npz"])


def test_far_or_non_finite_registrations_named_by_file(truth, tmp_path, monkeypatch, capsys):
    """1e30 m registrations (finite in float32) ended training in "SVD did not converge";
    NaN in one of several caches was "registrations holds NaN or Inf", naming no file."""
    from smplgpu import cli
    verts, subjects, *_ = training_data.pose_set(truth, 2, 2, seed=9)
    with pytest.raises(ValueError, match=r"registrations reach .*e\+30: beyond 100000 m"):
        training.train(verts * 1e30, subjects, truth)
    monkeypatch.setattr(training, "train", lambda *a, **k: pytest.fail("trained"))
    regs = _subject_caches(truth, tmp_path, verts, subjects)
    bad = verts[subjects == 1].astype(np.float32)
    bad[0, 0, 0] = np.nan
    np.save(tmp_path / "nan.npy", bad)
    np.save(tmp_path / "far.npy", bad * 0 + 3e30)
    for extra in (["nan.npy"], ["--held-out", "nan.npy"], ["--shapes", regs[0], "far.npy"]):
        extra = [str(tmp_path / e) if e.endswith("y") and "/" not in e else e for e in extra]
        assert cli.main(["train", *regs, *extra, "-o", str(tmp_path / "m.npz"),
                         "--init", str(tmp_path / "truth.npz"), "-q"]) == 2
        err = capsys.readouterr().err
        assert re.search(r"(nan|far)\.npy: vertices reach .* beyond 100000 m", err), (extra, err)

# --- the Warp data term (model step) against the NumPy one ------------------------------

def _random_data_inputs(rng, n_regs=7, n_verts=40, n_subjects=3, n_cand=3):
    """Random chunk inputs of a small tree (5 joints): large and near-zero angles,
    sparse weights on up to 4 joints, registrations sorted by subject."""
    from smplgpu.core.rotations import rodrigues
    parents = np.array([-1, 0, 1, 0, 3])
    k = len(parents)
    angles = rng.normal(0, 1.2, (n_regs, k, 3))
    angles[0, 1:] *= 1e-7
    rot = rodrigues(angles)
    w = rng.random((n_verts, k)) * (rng.random((n_verts, k)) < 0.6)
    w[np.arange(n_verts), rng.integers(0, k, n_verts)] += 0.2
    w /= w.sum(axis=1, keepdims=True)
    return dict(
        parents=parents, weights=w, rot=rot, trans=rng.normal(size=(n_regs, 3)),
        target=rng.normal(size=(n_regs, n_verts, 3)),
        subj=np.sort(rng.integers(0, n_subjects, n_regs)), n_subjects=n_subjects,
        params=[rng.normal(size=(n_subjects, n_verts, 3)), rng.normal(size=(n_subjects, k, 3)),
                rng.normal(size=(3 * n_verts, 9 * (k - 1)))],
        candidates=np.argsort(-w, axis=1, kind="stable")[:, :n_cand],
        dw=rng.normal(size=(n_verts, n_cand)), resid=rng.normal(size=(n_regs, n_verts, 3)))


def _close(got, want, err_msg=""):
    scale = max(float(np.abs(want).max()), 1.0)
    np.testing.assert_allclose(got, want, rtol=0, atol=TRAIN_TOLERANCE["map"] * scale, err_msg=err_msg)


@pytest.mark.parametrize("chunk_bytes", [None, 1], ids=["one-chunk", "chunk-per-registration"])
def test_warp_data_term_matches_numpy_chunk(rng, monkeypatch, chunk_bytes):
    pytest.importorskip("warp")
    from smplgpu.training import data_warp as training_warp
    if chunk_bytes is not None:  # subjects then span chunks, whose sums add in order
        monkeypatch.setattr(training_warp, "DEVICE_CHUNK_BYTES", chunk_bytes)
    a = _random_data_inputs(rng)
    args = (a["parents"], a["weights"], a["rot"], a["trans"], a["target"], a["subj"], a["n_subjects"])
    chunk = data.RegistrationChunk(*args[:-1])
    dev = training_warp.WarpData(*args, device="cpu")
    w, params, s = a["weights"], a["params"], a["n_subjects"]
    _close(dev.forward(w, *params), chunk.forward(w, *params), "forward")
    for name, got, want in zip("TJP", dev.adjoint(w, a["resid"]), chunk.adjoint(w, a["resid"], s)):
        _close(got, want, f"adjoint d{name}")
    _close(dev.frame_errors(w, *params), ((chunk.forward(w, *params) - chunk.offset) ** 2).sum((1, 2)),
           "frame errors")
    # the weight step: candidate points' moments, their map and its transpose
    x = chunk.candidate_points(a["candidates"], *params)
    points = dev.candidate_points(a["candidates"], *params)
    h, g = dev.weight_moments(points)
    _close(h, np.einsum("bnka,bnla->nkl", x, x), "weight moments h")
    _close(g, np.einsum("bnka,bna->nk", x, chunk.offset), "weight moments g")
    other = [p[::-1].copy() for p in params]  # a step away from the linearisation point
    _close(dev.forward(w, *other, points, a["dw"]),
           chunk.forward(w, *other) + np.einsum("bnci,nc->bni", x, a["dw"]), "forward with δw")
    _close(dev.adjoint(w, a["resid"], points)[3], np.einsum("bnci,bni->nc", x, a["resid"]), "adjoint dW")
    # one reweighting later, the blend follows
    w2 = np.roll(w, 1, axis=1)
    dev.reweight(w2)
    chunk.reweight(w2)
    _close(dev.forward(w2, *params), chunk.forward(w2, *params), "forward after reweight")


def test_warp_data_term_adjoint_is_transpose(rng):
    pytest.importorskip("warp")
    from smplgpu.training import data_warp as training_warp
    a = _random_data_inputs(rng)
    dev = training_warp.WarpData(a["parents"], a["weights"], a["rot"], a["trans"], a["target"], a["subj"],
                                 a["n_subjects"], device="cpu")
    w, x = a["weights"], a["params"] + [a["dw"]]
    points = dev.candidate_points(a["candidates"], *a["params"])
    ax = dev.forward(w, *x[:3], points, x[3])
    atr = dev.adjoint(w, a["resid"], points)
    lhs = float(np.vdot(ax, a["resid"]))
    rhs = sum(float(np.vdot(xi, gi)) for xi, gi in zip(x, atr))
    assert abs(lhs - rhs) <= TRAIN_TOLERANCE["adjoint"] * np.linalg.norm(ax) * np.linalg.norm(a["resid"]), (lhs, rhs)
    # the fused products are the same compositions
    for got, want in zip(dev.normal_product(w, x, points), dev.adjoint(w, ax, points)):
        _close(got, want, "normal product")


@pytest.fixture(scope="module")
def small_training(truth):
    verts, subjects, _, _, betas, _ = training_data.pose_set(truth, 3, 6, seed=10)
    # new poses of the same subjects: 3 subjects' shape space (2 components) spans them
    _, held_subjects, held_clean, *_ = training_data.pose_set(truth, 3, 2, seed=11, betas=betas)
    seg = np.argmax(truth.weights, axis=1)
    init = training.initial_model(truth, seg, steps=2)
    kwargs = dict(segmentation=seg, held_out=(held_clean, held_subjects), iterations=2, n_betas=2,
                  fit_iterations=3, diffusion_steps=2, max_cg=10)
    return verts, subjects, init, kwargs


def test_warp_train_matches_numpy_and_reruns_identically(small_training):
    pytest.importorskip("warp")
    verts, subjects, init, kwargs = small_training
    ref = training.train(verts, subjects, init, **kwargs)
    runs = [training.train(verts, subjects, init, backend="warp", device="cpu", **kwargs) for _ in range(2)]
    got, want = runs[0].report["held_out"]["trained"], ref.report["held_out"]["trained"]
    assert abs(got["mean_mm"] - want["mean_mm"]) <= TRAIN_TOLERANCE["held_out_mm"], (got, want)
    assert got["mean_mm"] < ref.report["held_out"]["initial"]["mean_mm"]
    # the device sums run in a fixed order: a rerun gives the same bits
    a, b = runs
    for name in ("v_template", "shapedirs", "posedirs", "weights", "J_regressor"):
        np.testing.assert_array_equal(getattr(a.model, name), getattr(b.model, name), err_msg=name)
    np.testing.assert_array_equal(a.templates, b.templates)
    assert [r["E"] for r in a.report["iterations"]] == [r["E"] for r in b.report["iterations"]]


def test_bad_backend_and_device_named(small_training):
    verts, subjects, init, _ = small_training
    with pytest.raises(ValueError, match="backend must be one of"):
        training.train(verts, subjects, init, backend="cuda")
    with pytest.raises(ValueError, match="device must be None for backend='numpy'"):
        training.train(verts, subjects, init, device="cpu")
    pytest.importorskip("warp")
    with pytest.raises(ValueError, match="device 'nowhere:3' is not available to Warp"):
        training.train(verts, subjects, init, backend="warp", device="nowhere:3")
