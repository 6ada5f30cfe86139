"""The NumPy float64 reference: the specification every backend is held to.

Short and direct, loops over joints allowed (the shared float64 primitives are
`smplgpu.core.lbs`'s). Same outputs as `Engine.forward`.
"""
from __future__ import annotations

import numpy as np

from .core.lbs import forward_kinematics, linear_blend, pose_feature
from .core.model import BodyModel
from .core.model_stack import ModelStack
from .core.outputs import ForwardOutput
from .core.rotations import rodrigues


def forward(model: BodyModel, pose, betas=None, trans=None, *, expression=None) -> ForwardOutput:
    """Posed meshes in float64.

    pose:  B×3K axis-angle or B×K×3×3 rotation matrices; with the model's
           flat_hand_mean=False, axis-angle relative to its mean hand pose
    betas: B×n or n (shared), n <= model.n_betas shape components; None means zeros
    trans: B×3 or None
    expression: B×e or e (shared), e <= model.n_expressions (SMPL-X); None means zeros
    """
    pose = relative_pose(model.pose_mean, np.asarray(pose, dtype=np.float64))
    b = pose.shape[0]
    betas = components("betas", betas, model, b)
    if expression is not None:
        expression = components("expression", expression, model, b)
        betas = np.concatenate([np.pad(betas, [(0, 0), (0, model.n_betas - betas.shape[1])]), expression], axis=1)
    return forward_coefficients(model, pose, betas, trans)


def components(name: str, values, model: BodyModel, batch: int) -> np.ndarray:
    """`betas` or `expression` as batch×n float64, n at most the model's; ValueError
    naming `name` otherwise (betas wider than the shape components are not read on
    as expression: that is what `expression` is for)."""
    values = np.zeros((batch, 0)) if values is None else np.asarray(values, dtype=np.float64)
    limit = model.n_betas if name == "betas" else model.n_expressions
    if values.shape[-1] > limit:
        raise ValueError(width_message(name, values.shape[-1], model.n_betas, model.n_expressions))
    return np.broadcast_to(values, (batch, values.shape[-1]))


def width_message(name: str, given: int, n_betas: int, n_expressions: int) -> str:
    """Why `given` components of `name` (betas or expression) are too many."""
    if name == "betas":
        extra = (f" and {n_expressions} expression components: pass those as expression="
                 if n_expressions else "")
        return f"betas has {given} components but the model has {n_betas} shape components{extra}"
    return f"expression has {given} components but the model has {n_expressions} expression components"


MATRIX_POSE_MEAN = ("pose must be axis-angle for a model with flat_hand_mean=False (its mean hand "
                    "pose adds to axis-angle), got rotation matrices")


def relative_pose(pose_mean, pose: np.ndarray) -> np.ndarray:
    """`pose` with `pose_mean` (3K axis-angle, None: flat hands) added, as smplx adds
    its mean hand pose with flat_hand_mean=False; rotation matrices are refused then
    (a mean axis-angle added to them has no meaning)."""
    if pose_mean is None:
        return pose
    if pose.ndim == 4:
        raise ValueError(MATRIX_POSE_MEAN)
    return pose + np.asarray(pose_mean, np.float64).reshape(pose.shape[1:] if pose.ndim == 3 else -1)


def forward_coefficients(model: BodyModel, pose, coefficients=None, trans=None) -> ForwardOutput:
    """The forward pass on what the kernels take: the pose as it is skinned (any mean
    hand pose added) and one coefficient vector, B×n or n, of the shape then the
    expression components (n <= n_betas + n_expressions)."""
    pose = np.asarray(pose, dtype=np.float64)
    b, k = pose.shape[0], model.n_joints
    rot = pose if pose.ndim == 4 else rodrigues(pose.reshape(b, k, 3))
    betas = np.zeros((b, 0)) if coefficients is None else np.asarray(coefficients, dtype=np.float64)
    betas = np.broadcast_to(betas, (b, betas.shape[-1]))
    n = betas.shape[1]
    trans = np.zeros((b, 3)) if trans is None else np.asarray(trans, dtype=np.float64)

    dirs = model.shapedirs if n <= model.n_betas else np.concatenate([model.shapedirs, model.exprdirs], axis=2)
    shapedirs = dirs[:, :, :n].astype(np.float64)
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


def forward_mixed(models, model_index, pose, betas=None, trans=None, *, expression=None) -> ForwardOutput:
    """Bodies of several models of one topology in float64: body b posed by
    models[model_index[b]]. Betas (and expression) may be as wide as the widest
    model's; a narrower model's missing components are zero, so its bodies' extra
    components change nothing."""
    pose = np.asarray(pose, dtype=np.float64)
    b = pose.shape[0]
    betas = np.zeros((b, 0)) if betas is None else np.asarray(betas, dtype=np.float64)
    betas = np.broadcast_to(betas, (b, betas.shape[-1]))
    if expression is not None:
        expression = np.asarray(expression, dtype=np.float64)
        expression = np.broadcast_to(expression, (b, expression.shape[-1]))
    return _by_model(model_index, b, lambda m, rows: forward(
        models[m], pose[rows], betas[rows, :models[m].n_betas], None if trans is None else np.asarray(trans)[rows],
        expression=None if expression is None else expression[rows, :models[m].n_expressions]))


def forward_stacked(stack: ModelStack, model_index, pose, coefficients=None, trans=None) -> ForwardOutput:
    """`forward_coefficients` for a ModelStack's bodies: coefficients in the stack's
    layout (its shape columns, then its expression columns), body b posed by model
    model_index[b] (None: the stack's one model)."""
    if model_index is None:
        return forward_coefficients(stack.models[0], pose, coefficients, trans)
    pose = np.asarray(pose, dtype=np.float64)
    b = pose.shape[0]
    coefficients = np.zeros((b, 0)) if coefficients is None else np.asarray(coefficients, dtype=np.float64)
    coefficients = np.broadcast_to(coefficients, (b, coefficients.shape[-1]))

    def one(m, rows):
        model = stack.models[m]
        shape, expression = stack.model_coefficients(coefficients[rows], m)
        full = np.concatenate([np.pad(shape, [(0, 0), (0, model.n_betas - shape.shape[1])]), expression], axis=1)
        return forward_coefficients(model, pose[rows], full if expression.shape[1] else shape,
                                    None if trans is None else np.asarray(trans)[rows])
    return _by_model(model_index, b, one)


def _by_model(model_index, batch, pose_rows) -> ForwardOutput:
    """The outputs of pose_rows(m, rows) for each model m of `model_index`, in body order."""
    model_index = np.asarray(model_index)
    parts = {m: (rows, pose_rows(m, rows)) for m in np.unique(model_index)
             for rows in [model_index == m]}
    out = {}
    for name in ("vertices", "joints", "transforms"):
        first = getattr(next(iter(parts.values()))[1], name)
        out[name] = np.empty((batch, *first.shape[1:]))
        for rows, part in parts.values():
            out[name][rows] = getattr(part, name)
    return ForwardOutput(**out)
