"""smplgpu.training against a known model: registrations posed from a ground truth
(the free body's geometry, exactly symmetric, with smooth pose blend shapes), training
started from the paper's degraded parameters (diffused weights, ring regressor, no 𝒫)."""
import numpy as np
import pytest

import smplgpu
from smplgpu import training, training_data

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
    seen = training.evaluate(result.model, seen_clean, seen_subjects)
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
    own = training.posed_vertices(result.model, pose, betas, trans)
    np.testing.assert_allclose(out.vertices, own, atol=1e-5, rtol=0)


def test_nnls_matches_scipy():
    scipy_nnls = pytest.importorskip("scipy.optimize").nnls
    rng = np.random.default_rng(7)
    a, b = rng.normal(size=(30, 20)), rng.normal(size=30)
    np.testing.assert_allclose(training.nnls(a, b), scipy_nnls(a, b)[0], atol=1e-9)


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


def test_cli_degraded_start_writes_model_report_and_pictures(truth, tmp_path):
    pytest.importorskip("matplotlib")
    from smplgpu import cli
    truth.save_npz(tmp_path / "truth.npz")
    verts, subjects, *_ = training_data.pose_set(truth, 2, 6, seed=9)
    paths = []
    for s in range(2):
        paths.append(str(tmp_path / f"s{s}.npy"))
        np.save(paths[-1], verts[subjects == s].astype(np.float32))
    # --degrade takes the parts from the template given, not from its diffused weights
    # (those lose the toes, whose joints then have no ring of vertices)
    out = tmp_path / "out.npz"
    assert cli.main(["train", *paths, "-o", str(out), "--init", str(tmp_path / "truth.npz"), "--degrade",
                     "--iterations", "1", "--betas", "1", "-q", "--pictures", str(tmp_path / "pics")]) == 0
    assert smplgpu.load_model(str(out)).n_verts == truth.n_verts
    assert (tmp_path / "out.report.json").exists()
    assert (tmp_path / "pics" / "weights.png").stat().st_size > 0
    assert (tmp_path / "pics" / "correctives.png").stat().st_size > 0
