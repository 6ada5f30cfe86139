"""Ground truth for training: a known body model, registrations posed from it, and the
errors of a learned model against it (the recovery test the training issue asks for,
since no real registrations can be shipped).

The geometry is the free body's (real parts and a near-symmetric mesh, so segmentation
rings, diffusion and E_Y are defined): `subset_model` takes evenly spread vertices of it
and makes the result exactly left-right symmetric; `ground_truth` gives it smooth,
local pose blend shapes; `pose_set` and `shape_set` pose it with the float64 reference.
"""
from __future__ import annotations

import numpy as np

from smplgpu import reference
from smplgpu.core.model import BodyModel
from smplgpu.core.rotations import rodrigues
from smplgpu.synth import procedural
from smplgpu.training.init import joint_symmetry, mesh_edges, ring_regressor, symmetry_map

MIRROR = np.array([-1.0, 1.0, 1.0])
# Radians per axis added to every joint of the procedural poses: the most the fitter
# (`smplgpu.fitting.fit`, which also scores the held-out sets) poses reliably on a
# few hundred vertices: on the true model itself it scores 0.20 mm mean at 0.1 rad,
# 0.32 at 0.2 and 3.3 at 0.3 (frames in local minima 690 mm off; 477 vertices). Small rotations leave the pose
# blend shapes weakly identifiable: 𝒫 acts on the 9 entries of R − I per joint, a
# small rotation moves only the 3 skew ones (at 0.1 rad 118 of the 207 eigenvalues
# of the features' Gram matrix over 400 poses lie below λ_P), and a skinning-weight
# change moves a vertex by δw (R_k − R_parent) x, first order in the same features.
POSE_SPREAD = 0.1


def _farthest_points(points, n, rng):
    """n indices of `points` spread evenly (farthest-point sampling)."""
    chosen = [int(rng.integers(len(points)))]
    dist = np.linalg.norm(points - points[chosen[0]], axis=1)
    for _ in range(n - 1):
        chosen.append(int(np.argmax(dist)))
        dist = np.minimum(dist, np.linalg.norm(points - points[chosen[-1]], axis=1))
    return np.array(chosen)


def subset_model(model: BodyModel, n_verts: int, influences: int = 4, seed: int = 0,
                 regressor: str = "ring") -> BodyModel:
    """About `n_verts` evenly spread vertices of `model`, closed under its mirror map and
    made exactly symmetric (template, shape space, weights, regressor averaged with their
    mirror images); weights kept on each vertex's `influences` largest joints. No faces
    (a point set): the training diffuses over its nearest-neighbour graph. The
    regressor mixes the ring average of the dominant-joint segmentation (where SMPL's
    learned joints sit) with each joint's 8 nearest kept vertices, convex; or, with
    regressor="own", is `model`'s own with each weight moved to the nearest kept vertex
    (as real regressors do, it draws on vertices far from the joint: the free body's up to
    465 mm away)."""
    if n_verts < 16 or n_verts > model.n_verts:
        raise ValueError(f"n_verts must be in 16..{model.n_verts}, got {n_verts}")
    if regressor not in ("ring", "own"):
        raise ValueError(f"regressor must be 'ring' or 'own', got {regressor!r}")
    rng = np.random.default_rng(seed)
    v = model.v_template.astype(np.float64)
    sym, plane, _ = symmetry_map(v)
    left = np.flatnonzero((v[:, 0] >= plane) & (sym[sym] == np.arange(len(v))))
    half = left[_farthest_points(v[left], max(1, n_verts // 2), rng)]
    keep = np.unique(np.concatenate([half, sym[half]]))
    where = np.full(len(v), -1)
    where[keep] = np.arange(len(keep))
    vsym = where[sym[keep]]
    jsym = joint_symmetry(model.joint_names, model.J_template, 0, plane)

    # points mirror across x = plane, directions (shape blend shapes) across x = 0
    template = v[keep]
    template = (template + (template[vsym] * MIRROR + np.array([2 * plane, 0, 0]))) / 2
    shapedirs = model.shapedirs[keep].astype(np.float64)
    shapedirs = (shapedirs + shapedirs[vsym] * MIRROR[:, None]) / 2
    w = model.weights[keep].astype(np.float64)
    w = (w + w[vsym][:, jsym]) / 2
    top = np.argsort(-w, axis=1, kind="stable")[:, :influences]
    trimmed = np.zeros_like(w)
    np.put_along_axis(trimmed, top, np.take_along_axis(w, top, 1), 1)
    trimmed = (trimmed + trimmed[vsym][:, jsym]) / 2  # ties can break either way per side
    weights = trimmed / trimmed.sum(1, keepdims=True)
    joints = model.J_template.astype(np.float64)
    reg = np.zeros((model.n_joints, len(keep)))
    if regressor == "own":
        nearest = np.argmin(((v[:, None] - template[None]) ** 2).sum(-1), axis=1)  # each vertex's kept one
        for k in range(model.n_joints):
            np.add.at(reg[k], nearest, model.J_regressor[k].astype(np.float64))
    else:
        for k in range(model.n_joints):
            near = np.argsort(((template - joints[k]) ** 2).sum(1))[:8]
            mix = rng.random(8) + 0.5
            reg[k, near] = mix / mix.sum()
        seg = np.argmax(weights, axis=1)
        reg = 0.7 * ring_regressor(seg, mesh_edges(np.zeros((0, 3)), template), model.parents) + 0.3 * reg
    reg = (reg + reg[jsym][:, vsym]) / 2
    return BodyModel(v_template=template, shapedirs=shapedirs, posedirs=np.zeros((len(keep), 3, model.n_pose_features)),
                     J_regressor=reg, weights=weights, parents=model.parents, faces=np.zeros((0, 3), np.int64),
                     joint_names=model.joint_names, name=f"{model.name}[{len(keep)}]")


def ground_truth(model: BodyModel, scale: float = 0.003, seed: int = 0) -> BodyModel:
    """`model` with smooth, local pose blend shapes: feature e of joint k moves vertex i
    by a_ik (c_ke + D_ke (v_i − j_k) / 0.1 m), a_ik = w_ik + w_i,parent(k) (zero away from
    the joint), c and D random at `scale` metres per unit of the feature."""
    rng = np.random.default_rng(seed)
    k, n = model.n_joints, model.n_verts
    v = model.v_template.astype(np.float64)
    w = model.weights.astype(np.float64)
    local = w[:, 1:] + w[:, model.parents[1:]]  # N×(K−1)
    rel = (v[:, None] - model.J_template[None, 1:]) / 0.1  # N×(K−1)×3
    c = rng.normal(0, scale, (k - 1, 9, 3))
    d = rng.normal(0, scale, (k - 1, 9, 3, 3))
    field = c[None] + np.einsum("jeab,njb->njea", d, rel)  # N×(K−1)×9×3
    posedirs = (local[:, :, None, None] * field).reshape(n, -1, 3).transpose(0, 2, 1)
    return BodyModel(v_template=v, shapedirs=model.shapedirs, posedirs=posedirs,
                     J_regressor=model.J_regressor, weights=w, parents=model.parents,
                     faces=model.faces, joint_names=model.joint_names, name=f"truth({model.name})")


def random_poses(n: int, rng, spread: float = POSE_SPREAD):
    """n×72 SMPL poses: frames of procedural motions (every kind) with each joint turned
    further by N(0, spread) radians per axis, so the pose features span their space;
    and their n×3 translations."""
    kinds = procedural.MOTIONS
    pose, trans = np.empty((n, 72)), np.empty((n, 3))
    for i in range(n):
        seq = procedural.generate(kinds[i % len(kinds)], seconds=1.0, fps=10,
                                  seed=int(rng.integers(1 << 30)))
        f = int(rng.integers(seq.n_frames))
        pose[i], trans[i] = seq.pose[f], seq.trans[f]
    pose[:, 3:] += rng.normal(0, spread, (n, 69))
    return pose, trans


def pose_set(model: BodyModel, n_subjects: int, n_poses: int, seed: int = 0, noise: float = 0.0,
             spread: float = POSE_SPREAD, betas=None):
    """Multi-pose registrations: `n_subjects` bodies (β ~ N(0, 1), or the S×n `betas`
    given: new poses of known subjects), `n_poses` poses each (`random_poses` with
    `spread`), posed by the float64 reference, plus N(0, noise) metres per axis. Returns
    (vertices R×N×3, subjects R, clean vertices, pose R×72, betas S×n, trans R×3)."""
    rng = np.random.default_rng(seed)
    drawn = rng.normal(0, 1, (n_subjects, model.n_betas))
    betas = drawn if betas is None else np.asarray(betas, dtype=np.float64).reshape(n_subjects, -1)
    subjects = np.repeat(np.arange(n_subjects), n_poses)
    pose, trans = random_poses(len(subjects), rng, spread)
    clean = reference.forward(model, pose, betas[subjects], trans).vertices
    return clean + rng.normal(0, noise, clean.shape), subjects, clean, pose, betas, trans


def shape_set(model: BodyModel, n_bodies: int, seed: int = 0, noise: float = 0.0, spread: float = 0.1):
    """Multi-shape registrations: one body each (β ~ N(0, 1)) in a near-rest pose (every
    joint turned by N(0, spread) radians), plus N(0, noise) metres per axis.
    Returns (vertices, clean vertices, betas)."""
    rng = np.random.default_rng(seed)
    betas = rng.normal(0, 1, (n_bodies, model.n_betas))
    pose = rng.normal(0, spread, (n_bodies, 72))
    clean = reference.forward(model, pose, betas, rng.normal(0, 0.1, (n_bodies, 3))).vertices
    return clean + rng.normal(0, noise, clean.shape), clean, betas


# --- errors against the truth ---------------------------------------------------------

def weights_error(weights, truth) -> float:
    """Mean over vertices of the total-variation distance ½ Σ_k |w_ik − w*_ik| (0..1)."""
    return float(0.5 * np.abs(np.asarray(weights) - np.asarray(truth)).sum(1).mean())


def posedirs_error(posedirs, truth) -> float:
    """‖𝒫 − 𝒫*‖_F / ‖𝒫*‖_F (1 for zero pose blend shapes)."""
    truth = np.asarray(truth, dtype=np.float64)
    return float(np.linalg.norm(np.asarray(posedirs, np.float64) - truth) / np.linalg.norm(truth))


def joint_error(regressor, truth: BodyModel, betas) -> float:
    """Mean distance (metres) between joints regressed by `regressor` and by the truth's
    on the truth's bodies of shapes `betas` (B×n)."""
    shaped = truth.v_template + np.einsum("ncs,bs->bnc", truth.shapedirs.astype(np.float64), betas)
    diff = np.einsum("kn,bnc->bkc", np.asarray(regressor, np.float64) - truth.J_regressor, shaped)
    return float(np.linalg.norm(diff, axis=-1).mean())


def shape_captured(shapedirs, truth) -> float:
    """Share of the true shape space's variance (its unit-variance directions) that lies
    in the span of the learned directions (1: all of it)."""
    learned = np.asarray(shapedirs, np.float64).reshape(-1, np.shape(shapedirs)[-1])
    true = np.asarray(truth, np.float64).reshape(-1, np.shape(truth)[-1])
    q = np.linalg.qr(learned)[0]
    return float((np.linalg.norm(q.T @ true) / np.linalg.norm(true)) ** 2)


def correctives_error(posedirs, truth, pose) -> float:
    """rms ‖(𝒫 − 𝒫*) f‖ / rms ‖𝒫* f‖ over the pose features f of `pose` (B×3K): the
    error of the pose correctives where those poses put them. Directions of 𝒫 that
    the poses never excite (see POSE_SPREAD) count for nothing here, unlike in
    `posedirs_error`."""
    truth = np.asarray(truth, dtype=np.float64)
    n, _, p = truth.shape
    rot = rodrigues(np.asarray(pose, np.float64).reshape(len(pose), -1, 3))
    feat = (rot[:, 1:] - np.eye(3)).reshape(len(pose), -1)
    diff = feat @ (np.asarray(posedirs, np.float64) - truth).reshape(-1, p).T
    return float(np.linalg.norm(diff) / np.linalg.norm(feat @ truth.reshape(-1, p).T))


def recovery(model: BodyModel, truth: BodyModel, pose, betas) -> dict:
    """A learned model's parameters against the truth's: weights (total variation),
    𝒫 (relative, whole and on `pose`), joints regressed on bodies of shapes `betas`
    (mm) and the share of the true shape space the learned one spans."""
    return {"weights_error": weights_error(model.weights, truth.weights),
            "posedirs_error": posedirs_error(model.posedirs, truth.posedirs),
            "correctives_error": correctives_error(model.posedirs, truth.posedirs, pose),
            "joint_error_mm": joint_error(model.J_regressor, truth, betas) * 1e3,
            "shape_captured": shape_captured(model.shapedirs, truth.shapedirs)}
