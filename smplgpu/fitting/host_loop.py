"""The fit's host loop (backends "numpy" and "opencl"): the per-vertex passes on the
backend (smplgpu.fitting.passes), everything else in float64 NumPy: two closed-form
starts (Kabsch, then a shape and trans step), the Gauss-Newton pose steps, the errors.
These functions are the specification of the device loop's kernels
(kernels/warp_fit_params.py)."""
from __future__ import annotations

import numpy as np

from ..core.lbs import world_rotations
from ..core.rotations import axis_angle_from_matrix, rodrigues
from .normal_equations import Kinematics, Prepared, ShapeMoments, blend_features, normal_equations, shape_moments
from .solve import HostSolver

# Working set of one chunk of frames in the per-vertex passes on the host, in bytes
CHUNK_BYTES = 128 << 20


class HostLoop:
    """The loop for one Fitter on a numpy or opencl Context: what its pass reads of the
    model (made here once: the Fitter keeps this loop), then any number of fits."""

    checks_targets = False  # the fit checks the targets for NaN and Inf before it starts

    def __init__(self, prep: Prepared, context):
        self.prep, self.context = prep, context
        self.pass_class = context.feature("fit_pass")
        self.pass_data = self.pass_class.model_data(prep, context)

    def fit(self, mom, target, weights, betas, groups, fit_shape, iterations):
        """(pose B×3K axis-angle, betas, trans, error, max_error), float64 NumPy."""
        prep = self.prep
        target = target.astype(np.float64, copy=False)
        vertex_pass = self.pass_class(prep, self.pass_data, target, weights, self.context)
        state = State(len(target), prep.n_joints, betas, groups)
        frames = chunks(len(target), vertex_pass.frame_bytes)
        solver = HostSolver(groups, prep.n_betas)
        for _ in range(2):
            kabsch(prep, vertex_pass, state, frames)
            step(prep, mom, vertex_pass, solver, state, frames, False, fit_shape)
        for _ in range(iterations):
            step(prep, mom, vertex_pass, solver, state, frames, True, fit_shape)
        error, max_error = errors(prep, vertex_pass, state, frames)
        pose = axis_angle_from_matrix(state.rot).reshape(len(target), -1)
        return pose, state.betas, state.trans, error, max_error


class State:
    """Parameters being fitted: local rotations per frame, β per shape group, trans per frame."""

    def __init__(self, n_frames, n_joints, betas, groups):
        self.rot = np.tile(np.eye(3), (n_frames, n_joints, 1, 1))
        self.trans = np.zeros((n_frames, 3))
        self.betas = betas  # B×S
        self.groups = groups


def chunks(n_frames, per_frame_bytes):
    size = max(1, int(CHUNK_BYTES // max(per_frame_bytes, 1)))
    return [slice(i, min(i + size, n_frames)) for i in range(0, n_frames, size)]


def kabsch(prep: Prepared, vertex_pass, state: State, frames):
    """World rotation of every part from its vertices (rest → target), turned into local
    rotations; parts with too few vertices keep their parent's world rotation."""
    parent = prep.parents
    for sl in frames:
        c, f = vertex_pass.part_moments(sl, blend_features(state.rot[sl], state.betas[sl]))
        mass = np.maximum(f[..., 3], 1e-300)
        # Σ ω (y - ȳ)(x - x̄)ᵀ = Σ ω y xᵀ - (Σ ω y) x̄ᵀ
        cov = c[..., :3] - c[..., 3, None] * (f[..., None, :3] / mass[..., None, None])
        u, _, vt = np.linalg.svd(cov)
        d = np.sign(np.linalg.det(u @ vt))
        world = u @ (np.concatenate([np.ones_like(d)[..., None].repeat(2, -1), d[..., None]], -1)[..., None] * vt)
        for j in range(prep.n_joints):
            if not prep.enough[j]:
                world[:, j] = world[:, parent[j]] if parent[j] >= 0 else np.eye(3)
        local = world.copy()
        local[:, 1:] = np.swapaxes(world[:, parent[1:]], -1, -2) @ world[:, 1:]
        state.rot[sl] = local


def step(prep, mom, vertex_pass, solver, state, frames, with_pose, with_shape):
    """One Gauss-Newton step on every frame; shape shared per group through the Schur
    complement (solve.py)."""
    n_frames = len(state.trans)
    shapes, of_frame = np.unique(state.betas, axis=0, return_inverse=True)
    sm = shape_moments(mom, shapes)
    of_frame = of_frame.reshape(-1)
    solver.start(3 * prep.n_joints + 3 if with_pose else 3, with_shape)
    for sl in frames:
        kin = Kinematics(prep, state.rot[sl], state.betas[sl])
        ev = vertex_pass.residual(sl, blend_features(state.rot[sl], state.betas[sl]), kin.transforms,
                                  state.trans[sl], with_pose)
        pick = of_frame[sl]
        frame_sm = ShapeMoments(Z=sm.Z[pick], Y=sm.Y[pick], single=sm.single[pick])
        solver.add(sl, *normal_equations(prep, mom, frame_sm, kin, ev, with_pose, with_shape))
    step, d_beta = solver.solve()
    if with_shape:
        state.betas = state.betas + d_beta[state.groups]
    state.trans = state.trans + step[:, -3:]
    if with_pose:
        rotate(state, prep, step[:, :-3].reshape(n_frames, -1, 3))


def errors(prep, vertex_pass, state, frames):
    n_frames = len(state.trans)
    error, max_error = np.empty(n_frames), np.empty(n_frames)
    for sl in frames:
        kin = Kinematics(prep, state.rot[sl], state.betas[sl])
        ev = vertex_pass.residual(sl, blend_features(state.rot[sl], state.betas[sl]), kin.transforms,
                                  state.trans[sl], False)
        error[sl], max_error[sl] = ev.dist_sum / prep.n_verts, ev.dist_max
    return error, max_error


def rotate(state, prep, delta):
    """Apply world-frame turns δ_j at each joint: R_j ← R_j exp(R_world_jᵀ δ_j)."""
    world_rot = world_rotations(prep.parents, state.rot)
    local_delta = (np.swapaxes(world_rot, -1, -2) @ delta[..., None])[..., 0]
    state.rot = state.rot @ rodrigues(local_delta)
