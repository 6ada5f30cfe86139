"""Training never silently makes the model worse (issue 28, "What to deliver" 2): every
alternation is scored on held-out registrations (a slice of the registrations when
none are given), a step that raises that error is rejected and named, and when no step
improved on the initial model `smplgpu train` writes the best model it had and exits
1. The issue's scenario at CI size: the free body with its own regressor (drawing on
vertices far from the joints) and pose blend shapes as the truth, a few subjects in
poses of about 0.2 rad per axis, the paper's degraded start."""
import json
import logging

import numpy as np
import pytest
import training_data

import smplgpu
from smplgpu import cli, training
from smplgpu.training import solve, trainer
from smplgpu.training.init import part_indices

N_VERTS = 300
SPREAD = 0.2  # radians per axis on every joint: the "wide poses"


@pytest.fixture(scope="module")
def truth():
    base = training_data.subset_model(smplgpu.load_model("default"), N_VERTS, seed=0, regressor="own")
    return training_data.ground_truth(base, seed=1)


def _degraded(truth):
    seg = part_indices(truth, None)
    return training.initial_model(truth, seg), seg


def test_degraded_start_plus_training_never_ends_worse_held_out(truth, rng):
    """The issue's finding at CI size: training took the degraded start from 24 mm to
    79 mm held out (500 vertices, 4 × 12 poses) while its energy fell and it exited
    normally. Now every step is scored on the kept-out registrations and the best
    model is the one returned."""
    seed = int(rng.integers(1 << 30))
    verts, subjects, _, _, betas, _ = training_data.pose_set(truth, 4, 12, seed=seed, spread=SPREAD)
    _, held_subjects, held, *_ = training_data.pose_set(truth, 4, 2, seed=seed + 1, betas=betas, spread=SPREAD)
    init, seg = _degraded(truth)
    result = training.train(verts, subjects, init, segmentation=seg, iterations=2, n_betas=3,
                            diffusion_steps=2)
    report = result.report
    validation = report["validation"]
    assert validation["frames"] == 4 and "1 in 8 registrations" in validation["source"]
    assert report["sizes"]["registrations"] == 44  # the kept-out frames are not trained on
    assert validation["written_score"]["mean_mm"] <= validation["initial"]["mean_mm"] + trainer.HELD_OUT_TOLERANCE_MM
    for row in report["iterations"]:
        assert {"E", "E_D", "held_out_mm", "accepted"} <= row.keys()
    named = [r["step"] for r in validation["rejected"]]
    assert named == [f"iteration {row['iteration']}" for row in report["iterations"] if not row["accepted"]]
    # and on registrations training never saw (new poses of its subjects), within the
    # scoring fits' spread between frame sets
    initial = trainer.evaluate(init, held, held_subjects)["mean_mm"]
    trained = trainer.evaluate(result.model, held, held_subjects)["mean_mm"]
    assert trained <= 1.2 * initial, (trained, initial, report["iterations"])


def test_a_harmful_step_is_rejected_named_and_train_exits_1_with_the_best_model(truth, rng, tmp_path, capsys):
    """A corrupted registration set (its vertices in another order than --init's, as a
    mix-up of topologies gives): the model step fits it, so its step raises the held-out
    error. It is rejected, the initial model (the best there was) written in both
    layouts, one line names the step, exit status 1."""
    seed = int(rng.integers(1 << 30))
    verts, subjects, *_ = training_data.pose_set(truth, 2, 6, seed=seed, spread=SPREAD)
    _, held_subjects, held, *_ = training_data.pose_set(truth, 2, 2, seed=seed + 1, spread=SPREAD)
    verts = verts[:, rng.permutation(verts.shape[1])]
    paths = []
    for s in range(2):
        paths.append(tmp_path / f"s{s}.npy")
        np.save(paths[-1], verts[subjects == s].astype(np.float32))
        np.save(tmp_path / f"held{s}.npy", held[held_subjects == s].astype(np.float32))
    truth.save_npz(tmp_path / "truth.npz")
    out = tmp_path / "out" / "trained.npz"
    rc = cli.main(["train", *map(str, paths), "-o", str(out), "--init", str(tmp_path / "truth.npz"), "--degrade",
                   "--held-out", str(tmp_path / "held0.npy"), str(tmp_path / "held1.npy"), "--iterations", "2",
                   "--betas", "1", "-q"])
    err = capsys.readouterr().err
    assert rc == 1, err
    failure = [line for line in err.splitlines() if "did not improve on the initial model" in line]
    assert len(failure) == 1 and "iteration 1 raised the held-out error" in failure[0], err
    report = json.loads(out.with_suffix(".report.json").read_text())
    assert [r["step"] for r in report["validation"]["rejected"]] == ["iteration 1"]
    assert report["validation"]["written"] == "initial model"
    assert report["held_out"]["trained"] == report["held_out"]["initial"]
    init, _ = _degraded(truth)
    for path in (out, out.parent / "SMPL_NEUTRAL.pkl"):
        written = smplgpu.load_model(path)
        for key in ("v_template", "posedirs", "J_regressor", "weights"):
            np.testing.assert_allclose(getattr(written, key), getattr(init, key), rtol=0, atol=1e-7, err_msg=key)


def test_hold_out_mask_spreads_over_each_subject_and_keeps_every_subject_training():
    subjects = np.array([0] * 17 + [1] * 3 + [2] * 8)
    mask = trainer.hold_out_mask(subjects)
    assert np.flatnonzero(mask).tolist() == [7, 15, 27]  # subject 0's 8th and 16th, subject 2's 8th
    small = trainer.hold_out_mask(np.array([0, 0, 0, 1, 2, 2]))
    assert np.flatnonzero(small).tolist() == [2, 5]  # the last of each subject with two or more
    assert not trainer.hold_out_mask(subjects, every=0).any()
    assert not trainer.hold_out_mask(np.array([0, 1, 2])).any()


def test_learned_regressor_represents_a_shipped_regressor(rng):
    """The free body's own regressor draws on vertices up to 465 mm from its joints (the
    collars' and shoulders' 190–240 mm); over the 64 nearest vertices learn_regressor
    missed it by up to 39 mm on new shapes. Over the nearest eighth it is reproduced,
    sparse (at most 3S + 1 vertices a joint) and non-negative."""
    model = smplgpu.load_model("default")
    shapedirs, reg = model.shapedirs.astype(np.float64), model.J_regressor.astype(np.float64)

    def bodies(n):
        t = model.v_template + np.einsum("ncs,bs->bnc", shapedirs, rng.normal(0, 1, (n, model.n_betas)))
        return t, np.einsum("kn,bnc->bkc", reg, t)

    templates, joints = bodies(16)
    learned = solve.learn_regressor(templates, joints)
    new_templates, new_joints = bodies(20)
    error = np.linalg.norm(np.einsum("kn,bnc->bkc", learned, new_templates) - new_joints, axis=-1)
    assert error.mean() < 0.2e-3 and error.max() < 3e-3, (error.mean(), error.max(0))
    assert learned.min() >= 0 and (learned > 0).sum(1).max() <= 3 * 16 + 1
    np.testing.assert_allclose(learned.sum(1), 1, rtol=0, atol=1e-12)


def test_a_regressor_that_cannot_represent_the_joints_is_a_warning(truth, rng, caplog):
    verts, subjects, *_ = training_data.pose_set(truth, 2, 3, seed=int(rng.integers(1 << 30)), spread=SPREAD)
    with caplog.at_level(logging.WARNING, logger="smplgpu"):
        result = training.train(verts, subjects, truth, iterations=1, n_betas=1, fit_iterations=1,
                                regressor_candidates=1, hold_out_every=0)
    warnings = result.report["warnings"]
    assert any(w.startswith("the learned joint regressor cannot represent the subjects' joints") for w in warnings)
    assert any("no step could be checked" in w for w in warnings)
    assert result.report["regressor"]["joint_error_max_mm"] > trainer.REGRESSOR_WARNING_MM
    assert [r.getMessage() for r in caplog.records] == warnings
