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
    verts, subjects, *_ = training_data.pose_set(truth, 10, 40, seed=2)
    _, held_subjects, held_clean, *_ = training_data.pose_set(truth, 10, 2, seed=3)
    shapes, _, _ = training_data.shape_set(truth, 30, seed=4)
    seg = np.argmax(truth.weights, axis=1)
    init = training.initial_model(truth, seg, steps=2)
    result = training.train(verts, subjects, init, segmentation=seg, shapes=shapes,
                            held_out=(held_clean, held_subjects), iterations=3,
                            fit_iterations=5, diffusion_steps=2)
    return init, result


def test_symmetry_map_recovered(truth):
    rng = np.random.default_rng(0)
    perm = rng.permutation(truth.n_verts)
    sym, plane, worst = training.symmetry_map(truth.v_template)
    # on the exactly symmetric template every vertex's mirror image is a vertex
    assert worst < 1e-6
    assert np.all(sym[sym] == np.arange(truth.n_verts))
    # the map follows any vertex order
    shuffled, _, _ = training.symmetry_map(truth.v_template[perm])
    np.testing.assert_array_equal(perm[shuffled], sym[perm])
    mirrored = truth.v_template[sym] * [-1, 1, 1] + [2 * plane, 0, 0]
    np.testing.assert_allclose(mirrored, truth.v_template, atol=1e-6)


def test_learned_model_beats_initial_on_held_out(trained):
    init, result = trained
    held = result.report["held_out"]
    # measured (10 subjects × 40 poses, 477 vertices, 3 iterations): initial model 7.33 mm
    # mean / 92.0 mm max on unseen poses of the subjects, trained 4.66 mm / 30.9 mm; the
    # training registrations' rms 0.77 mm
    assert held["trained"]["mean_mm"] < 0.75 * held["initial"]["mean_mm"], held
    assert held["trained"]["max_mm"] < held["initial"]["max_mm"], held
    rows = result.report["iterations"]
    assert rows[-1]["E"] < rows[0]["E"] and rows[-1]["rms_mm"] < rows[0]["rms_mm"]
    assert rows[-1]["rms_mm"] < 3.0


def test_parameters_move_toward_truth(truth, trained):
    init, result = trained
    model = result.model
    assert (training_data.weights_error(model.weights, truth.weights)
            < training_data.weights_error(init.weights, truth.weights))
    betas = np.random.default_rng(5).normal(0, 1, (20, truth.n_betas))
    assert (training_data.joint_error(model.J_regressor, truth, betas)
            < training_data.joint_error(init.J_regressor, truth, betas))
    # 𝒫 starts at zero: the learned blend shapes point along the true ones
    learned, true = model.posedirs.ravel(), truth.posedirs.ravel()
    assert learned @ true / (np.linalg.norm(learned) * np.linalg.norm(true)) > 0.2
    assert training_data.shape_captured(model.shapedirs, truth.shapedirs) > 0.3
    # the regressor is sparse and non-negative
    assert model.J_regressor.min() >= 0
    assert (model.J_regressor > 0).sum(axis=1).max() <= 64


def test_saved_model_loads_and_matches_engine(trained, tmp_path):
    _, result = trained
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
