"""The NumPy float64 reference: the specification every backend is held to.

Short and direct, loops over joints allowed. Same outputs as `Engine.forward`.
"""
from __future__ import annotations

import numpy as np

from .core.model import BodyModel
from .core.outputs import ForwardOutput
from .core.rotations import rodrigues


def forward(model: BodyModel, pose, betas=None, trans=None) -> ForwardOutput:
    """Posed meshes in float64.

    pose:  B×3K axis-angle or B×K×3×3 rotation matrices
    betas: B×n or n (shared), n <= model.n_betas; None means zeros
    trans: B×3 or None
    """
    pose = np.asarray(pose, dtype=np.float64)
    b, k = pose.shape[0], model.n_joints
    rot = pose if pose.ndim == 4 else rodrigues(pose.reshape(b, k, 3))
    betas = np.zeros((b, 0)) if betas is None else np.asarray(betas, dtype=np.float64)
    betas = np.broadcast_to(betas, (b, betas.shape[-1]))
    n = betas.shape[1]
    trans = np.zeros((b, 3)) if trans is None else np.asarray(trans, dtype=np.float64)

    shapedirs = model.shapedirs[:, :, :n].astype(np.float64)
    v_shaped = model.v_template + np.einsum("vcs,bs->bvc", shapedirs, betas, optimize=True)
    rest_joints = np.einsum("kn,bnc->bkc", model.J_regressor.astype(np.float64), v_shaped,
                            optimize=True)
    pose_feature = (rot[:, 1:] - np.eye(3)).reshape(b, -1)
    v_posed = v_shaped
    if model.has_pose_blend:  # the free body's are all zero: nothing to add
        v_posed = v_shaped + np.einsum("vcp,bp->bvc", model.posedirs.astype(np.float64),
                                       pose_feature, optimize=True)

    world_rot, world_pos, transforms = forward_kinematics(model.parents, rot, rest_joints)
    vertices = linear_blend(model.weights.astype(np.float64), transforms, v_posed) + trans[:, None]
    return ForwardOutput(vertices=vertices, joints=world_pos + trans[:, None], transforms=transforms)


def forward_mixed(models, model_index, pose, betas=None, trans=None) -> ForwardOutput:
    """Bodies of several models of one topology in float64: body b posed by
    models[model_index[b]]. Betas may be as wide as the widest model; a narrower
    model's missing components are zero, so its bodies' extra betas change nothing."""
    model_index = np.asarray(model_index)
    pose = np.asarray(pose, dtype=np.float64)
    b = pose.shape[0]
    betas = np.zeros((b, 0)) if betas is None else np.asarray(betas, dtype=np.float64)
    betas = np.broadcast_to(betas, (b, betas.shape[-1]))
    trans = np.zeros((b, 3)) if trans is None else np.asarray(trans, dtype=np.float64)
    parts = {}
    for m in np.unique(model_index):
        rows = model_index == m
        model = models[m]
        parts[m] = rows, forward(model, pose[rows], betas[rows, :model.n_betas], trans[rows])
    out = {}
    for name in ("vertices", "joints", "transforms"):
        first = getattr(next(iter(parts.values()))[1], name)
        out[name] = np.empty((b, *first.shape[1:]))
        for rows, part in parts.values():
            out[name][rows] = getattr(part, name)
    return ForwardOutput(**out)


def forward_kinematics(parents, rot, rest_joints):
    """World rotations B×K×3×3, joint positions B×K×3 and skinning transforms B×K×3×4
    ([R | t] with the rest pose removed: G'_k x = R_k (x - j_k) + g_k)."""
    b, k = rot.shape[:2]
    world_rot = np.zeros((b, k, 3, 3))
    world_pos = np.zeros((b, k, 3))
    for j in range(k):
        p = parents[j]
        if p < 0:
            world_rot[:, j], world_pos[:, j] = rot[:, j], rest_joints[:, j]
        else:
            offset = rest_joints[:, j] - rest_joints[:, p]
            world_rot[:, j] = world_rot[:, p] @ rot[:, j]
            world_pos[:, j] = world_pos[:, p] + np.einsum("bij,bj->bi", world_rot[:, p], offset)
    skin_t = world_pos - np.einsum("bkij,bkj->bki", world_rot, rest_joints)
    return world_rot, world_pos, np.concatenate([world_rot, skin_t[..., None]], axis=-1)


def linear_blend(weights, transforms, vertices):
    """Σ_k w_ik G'_k v_i for B×N×3 vertices, N×K weights and B×K×3×4 transforms."""
    blend = np.einsum("vk,bkij->bvij", weights, transforms, optimize=True)
    return np.einsum("bvij,bvj->bvi", blend[..., :3], vertices) + blend[..., 3]
