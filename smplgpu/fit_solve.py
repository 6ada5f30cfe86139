"""The Gauss-Newton solve of `smplgpu.fit`: frame unknowns (joint turns, trans) per
frame, β per shape group, one protocol for every backend:

    Solver(vertex_pass, prep, mom, groups, shape_pairs)   once per fit: fitting's model
                        data and pair moments, groups B (a shape group per frame),
                        shape_pairs what fitting.shape_pairs gives (the shape block's)
    device_blocks       the blocks the solver builds itself: "frame" (H_ff with pose),
                        "coupling" (H_fs), "shape" (H_ss); add() gets None for those
    start(n_frame_unknowns, with_shape, sm)   before each step's chunks, with the
                        step's shape moments of its distinct shapes
    add(sl, kin, shape_of, h_ff, h_fs, h_ss, g_f, g_s)   a chunk's kinematics, each
                        frame's shape (an index into sm) and blocks
                        (fitting._normal_equations; h_fs, h_ss, g_s None when β is
                        held fixed)
    solve() -> (step B×F, dβ G×S or None)  the step that adds to the parameters

Shape couples the frames of a group (a sequence sharing β), so the frames are not
solved alone: each frame's block is eliminated (Schur complement), x_g = H_ff⁻¹ g_f,
X_s = H_ff⁻¹ H_fs; the group's reduced system Σ_frames (H_ss - H_sf X_s) dβ =
-Σ_frames (g_s - H_sf x_g) is summed over its frames and solved, S×S, once per group;
then each frame back-substitutes its step, -(x_g + X_s dβ). The frame blocks never
meet, so a frame costs one F×F factorisation, on the host (HostSolver, float64 NumPy:
the specification) or on the device in Warp (WarpSolver, float64 too).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Marquardt damping relative to the diagonal, plus an absolute floor: keeps steps of
# joints that no vertex constrains (a marker subset, a part without vertices) at zero.
DAMPING = 1e-9
DAMPING_FLOOR = 1e-12


def damped(h):
    diag = np.einsum("...ii->...i", h)
    return h + (DAMPING * diag + DAMPING_FLOOR)[..., None] * np.eye(h.shape[-1])


@dataclass
class DeviceKinematics:
    """fitting's _Kinematics of a chunk as Warp arrays (WarpSolver.kinematics)."""

    transforms: object
    world_pos: object
    world_rot: object
    rot: object
    shape_d: object
    shape_of: object  # b: each frame's shape, an index into the step's distinct shapes


class HostSolver:
    """The solve in float64 NumPy, chunk by chunk (the numpy and opencl backends')."""

    device_blocks = ()

    def __init__(self, vertex_pass, prep, mom, groups, shape_pairs):
        self.groups, self.n_betas = groups, shape_pairs[1].shape[-1]

    def start(self, n_frame_unknowns, with_shape, sm):
        n_frames, s = len(self.groups), self.n_betas
        self.with_shape = with_shape
        self.solved_g = np.empty((n_frames, n_frame_unknowns))
        if with_shape:
            n_groups = int(self.groups.max()) + 1
            self.solved_s = np.empty((n_frames, n_frame_unknowns, s))
            self.reduced_h, self.reduced_g = np.zeros((n_groups, s, s)), np.zeros((n_groups, s))

    def add(self, sl, kin, shape_of, h_ff, h_fs, h_ss, g_f, g_s):
        if not self.with_shape:
            self.solved_g[sl] = np.linalg.solve(damped(h_ff), g_f[..., None])[..., 0]
            return
        x = np.linalg.solve(damped(h_ff), np.concatenate([g_f[..., None], h_fs], axis=2))
        self.solved_g[sl], self.solved_s[sl] = x[..., 0], x[..., 1:]
        h_sf = np.swapaxes(h_fs, 1, 2)
        np.add.at(self.reduced_h, self.groups[sl], h_ss - h_sf @ x[..., 1:])
        np.add.at(self.reduced_g, self.groups[sl], g_s - (h_sf @ x[..., :1])[..., 0])

    def solve(self):
        if not self.with_shape:
            return -self.solved_g, None
        d_beta = -np.linalg.solve(damped(self.reduced_h), self.reduced_g[..., None])[..., 0]
        return -(self.solved_g + (self.solved_s @ d_beta[self.groups][..., None])[..., 0]), d_beta


class WarpSolver:
    """The same solve as Warp kernels (kernels/warp_solve.py) on the Warp pass's device,
    H_ss built there too from the chunk's kinematics: a thread per entry of a frame's
    H_ss sums the joint pairs, a block per frame factors its damped H_ff and eliminates
    it, a thread per entry of a group's reduced system sums it over the group's frames
    in order, a block per group solves it, a thread per frame unknown back-substitutes."""

    BLOCK_DIM = 64  # threads per block of the eliminate kernels on CUDA
    device_blocks = ("frame", "coupling", "shape")

    @staticmethod
    def system_shapes(n_joints, n_betas):
        """(unknowns, right-hand sides) of every eliminate kernel a fit of this size
        launches: the frame blocks without and with pose, β fixed or fitted, and the
        groups' shape systems."""
        return [(f, rhs) for f in (3, 3 * n_joints + 3) for rhs in (1, 1 + n_betas)] + [(n_betas, 1)]

    def __init__(self, vertex_pass, prep, mom, groups, shape_pairs):
        from .kernels import warp_solve
        self.wp, self.kernels, self.device = vertex_pass.wp, warp_solve, vertex_pass.device
        phi, psi, zeta, count = shape_pairs
        n_pairs, s = psi.shape[0], psi.shape[-1]
        self.n_frames, self.n_betas, self.n_groups = len(groups), s, int(groups.max()) + 1
        up = self._up
        self.group = up(groups, int)
        order = np.argsort(groups, kind="stable")  # each group's frames in frame order
        self.group_start = up(np.searchsorted(groups[order], np.arange(self.n_groups + 1)), int)
        self.group_frames = up(order, int)
        self.pair_joints = (up(prep.pairs[:, 0], int), up(prep.pairs[:, 1], int))
        self.pairs = (*self.pair_joints, up(phi.reshape(n_pairs, 3, s, 3 * s)), up(psi), up(zeta), up(count))
        self.below, self.mass = up(prep.below, int), float(mom.mass)
        self.joint_single = up(mom.single[:, :3 * s].reshape(prep.n_joints, 3, s))
        k = prep.n_joints
        self.posedirs_gram = up(prep.posedirs_gram.reshape(9 * (k - 1), 9 * (k - 1)))
        z = self._zeros
        self.h_ss, self.g_s = z(self.n_frames, s, s), z(self.n_frames, s)
        self.reduced_h, self.reduced_g = z(self.n_groups, s, s), z(self.n_groups, s, 1)
        self.beta_solution, self.beta_products = z(self.n_groups, s, 1), z(self.n_groups, 1, 1)
        self.solved = None  # per step (start): b×F×(1+S), sized by the step's kind

    def _up(self, a, dtype=None):
        wp = self.wp
        if dtype is int:
            return wp.array(np.ascontiguousarray(a, dtype=np.int32), dtype=int, device=self.device)
        return wp.array(np.ascontiguousarray(a, dtype=np.float64), dtype=wp.float64, device=self.device)

    def _zeros(self, *shape):
        return self.wp.zeros(shape, dtype=self.wp.float64, device=self.device)

    def start(self, n_frame_unknowns, with_shape, sm):
        self.with_shape, self.n_frame_unknowns = with_shape, n_frame_unknowns
        n_rhs = 1 + self.n_betas if with_shape else 1
        shape = (self.n_frames, n_frame_unknowns, n_rhs)
        if self.solved is None or self.solved.shape != shape:
            self.solved, self.products = self._zeros(*shape), self._zeros(self.n_frames, n_rhs, n_rhs)
            self.step = self._zeros(self.n_frames, n_frame_unknowns)
        n_shapes, n_pairs = sm.Z.shape[:2]
        self.Z, self.single = self._up(sm.Z.reshape(n_shapes, n_pairs, 16)), self._up(sm.single)
        self.Y = self._up(sm.Y.reshape(n_shapes, n_pairs, 12, self.n_betas))

    def _eliminate(self, h, rhs, solved, products):
        wp, k = self.wp, self.kernels
        n, f = h.shape[:2]
        wp.launch(k.damp_diagonal, dim=(n, f), inputs=[h, DAMPING, DAMPING_FLOOR], device=self.device)
        wp.launch_tiled(k.eliminate_kernel(f, rhs.shape[2]), dim=n, inputs=[h, rhs, solved, products],
                        device=self.device, block_dim=self.BLOCK_DIM if self.device.is_cuda else 1)

    def frame_block(self, kin):
        """H_ff with pose (b×F×F) on the device from the chunk's kinematics
        (`kinematics`): the pairs through their transforms, then the subtrees' sums with
        the pose blend curvature, then the translation rows."""
        wp, kern = self.wp, self.kernels
        b, k = kin.world_rot.shape[:2]
        n_pairs = self.Z.shape[1]
        transforms, world_pos, world_rot, shape_of = kin.transforms, kin.world_pos, kin.world_rot, kin.shape_of
        pair_x, jac = self._zeros(b, n_pairs, 16), self._zeros(b, k, 9, 3)
        h_ff = self._zeros(b, 3 * k + 3, 3 * k + 3)
        wp.launch(kern.pair_transforms, dim=(b, n_pairs), device=self.device,
                  inputs=[transforms, self.Z, shape_of, *self.pair_joints, pair_x])
        wp.launch(kern.pose_blend_jacobian, dim=(b, k - 1), device=self.device,
                  inputs=[kin.rot, world_rot, jac])
        wp.launch(kern.rotation_block, dim=(b, k, k), device=self.device,
                  inputs=[pair_x, *self.pair_joints, self.below, world_pos, jac, self.posedirs_gram, h_ff])
        wp.launch(kern.translation_rows, dim=(b, k), device=self.device,
                  inputs=[transforms, world_pos, self.single, shape_of, self.below, self.mass, h_ff])
        return h_ff

    def kinematics(self, kin, shape_of):
        """A chunk's kinematics (fitting's) and its frames' shapes (indices into start()'s
        shapes) on the device: transforms b×K×12, world_pos b×K×3, world_rot and rot
        b×K×9, shape_d b×K×3×S (float64), shape_of b."""
        b, k = kin.world_rot.shape[:2]
        return DeviceKinematics(self._up(kin.transforms.reshape(b, k, 12)), self._up(kin.world_pos),
                                self._up(kin.world_rot.reshape(b, k, 9)), self._up(kin.rot.reshape(b, k, 9)),
                                self._up(kin.shape_d), self._up(shape_of, int))

    def right_hand_sides(self, kin, g_f):
        """[g_f | H_fs] (b×F×(1+S), or b×F×1 with β fixed) on the device: H_fs's rotation
        rows (with pose) through the pairs and the tree, then its translation rows."""
        wp, kern = self.wp, self.kernels
        b, k = kin.world_rot.shape[:2]
        f, s = g_f.shape[1], self.n_betas
        rhs = self._zeros(b, f, 1 + s if self.with_shape else 1)
        wp.launch(kern.gradient_column, dim=(b, f), device=self.device, inputs=[self._up(g_f), rhs])
        if not self.with_shape:
            return rhs
        transforms, world_pos, world_rot, shape_d = kin.transforms, kin.world_pos, kin.world_rot, kin.shape_d
        shape_of = kin.shape_of
        if f > 3:
            per_joint = self._zeros(b, k, 12, s)
            wp.launch(kern.joint_coupling, dim=(b, k, s), device=self.device,
                      inputs=[world_rot, shape_d, self.Y, self.Z, shape_of, *self.pair_joints, per_joint])
            wp.launch(kern.coupling_rows, dim=(b, k, s), device=self.device,
                      inputs=[transforms, world_pos, per_joint, self.below, rhs])
        wp.launch(kern.translation_coupling, dim=(b, s), device=self.device,
                  inputs=[world_rot, shape_d, self.joint_single, self.single, shape_of, f - 3, rhs])
        return rhs

    def add(self, sl, kin, shape_of, h_ff, h_fs, h_ss, g_f, g_s):
        rows = slice(sl.start, sl.stop)
        kin = self.kinematics(kin, shape_of)
        h_ff = self.frame_block(kin) if h_ff is None else self._up(h_ff)
        self._eliminate(h_ff, self.right_hand_sides(kin, g_f), self.solved[rows], self.products[rows])
        if self.with_shape:
            self.shape_block(kin, self.h_ss[rows])
            self.g_s[rows].assign(g_s)

    def shape_block(self, kin, out):
        """H_ss of the chunk's frames (kinematics on the device) into `out` (b×S×S on
        the device), unsymmetrised (reduce_groups takes its symmetric part)."""
        b = len(kin.world_rot)
        self.wp.launch(self.kernels.shape_block, dim=(b, self.n_betas, self.n_betas), device=self.device,
                       inputs=[kin.world_rot, kin.shape_d, *self.pairs, out])

    def solve(self):
        wp, k, s = self.wp, self.kernels, self.n_betas
        if self.with_shape:
            wp.launch(k.reduce_groups, dim=(self.n_groups, s * (s + 1)), device=self.device, inputs=[
                self.h_ss, self.g_s, self.products, self.group_start, self.group_frames,
                self.reduced_h, self.reduced_g.reshape((self.n_groups, s))])
            self._eliminate(self.reduced_h, self.reduced_g, self.beta_solution, self.beta_products)
        wp.launch(k.back_substitute, dim=self.step.shape, device=self.device,
                  inputs=[self.solved, self.beta_solution.reshape((self.n_groups, s)), self.group, self.step])
        d_beta = -self.beta_solution.numpy()[..., 0] if self.with_shape else None
        return self.step.numpy(), d_beta


# backend name: its solver
SOLVERS = {"numpy": HostSolver, "opencl": HostSolver, "warp": WarpSolver}
