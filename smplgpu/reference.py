"""The NumPy float64 reference: the specification every backend is held to.

Short and direct, loops over joints allowed (the shared float64 primitives are
`smplgpu.core.lbs`'s). Same outputs as `Engine.forward`.
"""
from __future__ import annotations

import numpy as np

from .core.lbs import forward_kinematics, linear_blend, pose_feature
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
    v_posed = v_shaped
    if model.has_pose_blend:  # the free body's are all zero: nothing to add
        v_posed = v_shaped + np.einsum("vcp,bp->bvc", model.posedirs.astype(np.float64),
                                       pose_feature(rot), optimize=True)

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
