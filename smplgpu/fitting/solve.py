"""The Gauss-Newton solve of `smplgpu.fit`: frame unknowns (joint turns, trans) per
frame, β per shape group. HostSolver (float64 NumPy, the numpy and opencl backends':
the specification) takes the blocks normal_equations.normal_equations builds, chunk by chunk:

    HostSolver(groups, n_betas)         once per fit: groups B, a shape group per frame
    start(n_frame_unknowns, with_shape) before each step's chunks
    add(sl, h_ff, h_fs, h_ss, g_f, g_s) a chunk's blocks (h_fs, h_ss, g_s None when β
                                        is held fixed)
    solve() -> (step B×F, dβ G×S or None)  the step that adds to the parameters

WarpSolver (float64 Warp kernels) builds the blocks itself on the device from what
the device loop leaves there, and leaves its step there.

Shape couples the frames of a group (a sequence sharing β), so the frames are not
solved alone: each frame's block is eliminated (Schur complement), x_g = H_ff⁻¹ g_f,
X_s = H_ff⁻¹ H_fs; the group's reduced system Σ_frames (H_ss - H_sf X_s) dβ =
-Σ_frames (g_s - H_sf x_g) is summed over its frames and solved, S×S, once per group;
then each frame back-substitutes its step, -(x_g + X_s dβ). The frame blocks never
meet, so a frame costs one F×F factorisation, on the host (HostSolver, float64 NumPy:
the specification) or on the device in Warp (WarpSolver, float64 too).
"""
from __future__ import annotations

import numpy as np

# Marquardt damping relative to the diagonal, plus an absolute floor: keeps steps of
# joints that no vertex constrains (a marker subset, a part without vertices) at zero.
DAMPING = 1e-9
DAMPING_FLOOR = 1e-12


def damped(h):
    diag = np.einsum("...ii->...i", h)
    return h + (DAMPING * diag + DAMPING_FLOOR)[..., None] * np.eye(h.shape[-1])


class HostSolver:
    """The solve in float64 NumPy, chunk by chunk (the numpy and opencl backends')."""

    def __init__(self, groups, n_betas):
        self.groups, self.n_betas = groups, n_betas

    def start(self, n_frame_unknowns, with_shape):
        n_frames, s = len(self.groups), self.n_betas
        self.with_shape = with_shape
        self.solved_g = np.empty((n_frames, n_frame_unknowns))
        if with_shape:
            n_groups = int(self.groups.max()) + 1
            self.solved_s = np.empty((n_frames, n_frame_unknowns, s))
            self.reduced_h, self.reduced_g = np.zeros((n_groups, s, s)), np.zeros((n_groups, s))

    def add(self, sl, h_ff, h_fs, h_ss, g_f, g_s):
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
    device-resident: every block built there from the kinematics and the per-vertex
    pass's results that the device loop leaves on the device, the step (B×F) and the groups'
    dβ (-beta_solution, G×S) left there for its update. A thread per entry of a frame's
    H_ss sums the joint pairs, a block per frame factors its damped H_ff and eliminates
    it, a thread per entry of a group's reduced system sums it over the group's frames
    in order, a block per group solves it, a thread per frame unknown back-substitutes.
    Every array is sized once per fit (chunk-sized where a chunk's frames use it)."""

    BLOCK_DIM = 64  # threads per block of the eliminate kernels on CUDA

    @staticmethod
    def system_shapes(n_joints, n_betas):
        """(unknowns, right-hand sides) of every eliminate kernel a fit of this size
        launches: the frame blocks without and with pose, β fixed or fitted, and the
        groups' shape systems."""
        return [(f, rhs) for f in (3, 3 * n_joints + 3) for rhs in (1, 1 + n_betas)] + [(n_betas, 1)]

    @staticmethod
    def frame_bytes(prep):
        """Device bytes a frame costs at most: its share of the chunk workspaces (pair_x,
        jac, per_joint, h_ff, rhs), its rows of the fit's arrays (solved, products, h_ss,
        g_s, step, shape_d) and a shape's moments (one a frame when β is per frame)."""
        k, s, n_pairs = prep.n_joints, prep.n_betas, len(prep.pairs)
        f = 3 * k + 3
        return 8 * (n_pairs * (16 + 16 + 12 * s) + 27 * k + 15 * k * s + f * f + 2 * f * (1 + s)
                    + (1 + s) ** 2 + s * s + s + f + 4 * k)

    def __init__(self, warp_pass, prep, mom, constants, groups, slots, with_shape, chunk):
        """constants: WarpSolver.constants' of prep and mom on the pass's device; groups
        B: each frame's shape group; slots (slot_of B, slot_frame Gs): each frame's
        distinct shape and a frame of each (its β), the shapes whose moments a step
        builds; with_shape: β is fitted; chunk: the most frames a chunk has."""
        from ..kernels import warp_solve
        self.wp, self.kernels, self.device = warp_pass.wp, warp_solve, warp_pass.device
        n_pairs, s, k = len(prep.pairs), prep.n_betas, prep.n_joints
        self.n_frames, self.n_betas, self.n_groups = len(groups), s, int(groups.max()) + 1
        self.n_joints, self.with_shape = k, with_shape
        up, z = self._up, self._zeros
        self.pair_joints, self.pairs = constants["pair_joints"], constants["pairs"]
        self.pair_moments, self.joint_moments = constants["pair_moments"], constants["joint_moments"]
        self.below, self.mass = constants["below"], float(mom.mass)
        self.joint_single, self.posedirs_gram = constants["joint_single"], constants["posedirs_gram"]
        self.group = up(groups, int)
        order = np.argsort(groups, kind="stable")  # each group's frames in frame order
        self.group_start = up(np.searchsorted(groups[order], np.arange(self.n_groups + 1)), int)
        self.group_frames = up(order, int)
        self.slot_of, self.slot_frame = up(slots[0], int), up(slots[1], int)
        n_slots = len(slots[1])
        self.Z, self.Y, self.single = z(n_slots, n_pairs, 16), z(n_slots, n_pairs, 12, s), z(n_slots, k, 4)
        self.h_ss, self.g_s = z(self.n_frames, s, s), z(self.n_frames, s)
        self.reduced_h, self.reduced_g = z(self.n_groups, s, s), z(self.n_groups, s, 1)
        self.beta_solution, self.beta_products = z(self.n_groups, s, 1), z(self.n_groups, 1, 1)
        # the same as G×S rows, for the kernels that read them so
        self.beta_rows, self.reduced_rows = (a.reshape((self.n_groups, s))
                                             for a in (self.beta_solution, self.reduced_g))
        self.pair_x, self.jac = z(chunk, n_pairs, 16), z(chunk, k, 9, 3)
        self.per_joint = z(chunk, k, 12, s)
        # frame unknowns (without pose, with pose): that kind of step's arrays; the
        # products' shape is the same for both, so they share one
        n_rhs = 1 + s if with_shape else 1
        products = z(self.n_frames, n_rhs, n_rhs)
        self._kinds = {f: dict(h_ff=z(chunk, f, f), rhs=z(chunk, f, n_rhs), solved=z(self.n_frames, f, n_rhs),
                               products=products, step=z(self.n_frames, f))
                       for f in (3, 3 * k + 3)}

    @staticmethod
    def constants(device, prep, mom, shape_pairs) -> dict:
        """The model's and its moments' arrays on Warp `device`, the same for every fit
        with these moments (the fit's loop keeps them with the moments they were made of)."""
        import warp as wp
        up = lambda a, dtype=None: _upload(wp, device, a, dtype)  # noqa: E731
        phi, psi, zeta, count = shape_pairs
        n_pairs, s, k = psi.shape[0], psi.shape[-1], prep.n_joints
        pair_joints = (up(prep.pairs[:, 0], int), up(prep.pairs[:, 1], int))
        return dict(pair_joints=pair_joints,
                    pairs=(*pair_joints, up(phi.reshape(n_pairs, 3, s, 3 * s)), up(psi), up(zeta), up(count)),
                    pair_moments=up(mom.pair), joint_moments=up(mom.single), below=up(prep.below, int),
                    joint_single=up(mom.single[:, :3 * s].reshape(k, 3, s)),
                    posedirs_gram=up(prep.posedirs_gram.reshape(9 * (k - 1), 9 * (k - 1))))

    def _up(self, a, dtype=None):
        return _upload(self.wp, self.device, a, dtype)

    def _zeros(self, *shape):
        return self.wp.zeros(shape, dtype=self.wp.float64, device=self.device)

    def _launch(self, kernel, dim, inputs):
        self.wp.launch(kernel, dim=dim, inputs=inputs, device=self.device)

    def start(self, with_pose, betas):
        """Before a step's chunks: its kind's arrays and, when they are read, the shape
        moments of the distinct shapes from betas (B×S on the device)."""
        self.with_pose = with_pose
        self.arrays = self._kinds[3 * self.n_joints + 3 if with_pose else 3]
        self.step = self.arrays["step"]
        if with_pose or self.with_shape:
            kern, n_slots, n_pairs = self.kernels, self.Z.shape[0], self.Z.shape[1]
            self._launch(kern.shape_moments, (n_slots, n_pairs, 16 + 12 * self.n_betas),
                         [self.pair_moments, betas, self.slot_frame, self.Z, self.Y])
            self._launch(kern.shape_singles, (n_slots, self.n_joints, 4),
                         [self.joint_moments, betas, self.slot_frame, self.single])

    def add(self, first, kin, res):
        """A chunk's frames first.. (kin: their kinematics, views; res: the per-vertex
        pass's moments, sums and transposed product): blocks built, frames eliminated."""
        b = kin.world_rot.shape[0]
        rhs = self.arrays["rhs"][:b]
        self._launch(self.kernels.gradient_rows, (b, self.n_joints if self.with_pose else 1), [
            kin.transforms, kin.world_pos, kin.world_rot, kin.rot, res.moments, res.sums, res.grad,
            self.below, int(self.with_pose), rhs])
        h_ff = self.frame_block(kin) if self.with_pose else self.arrays["h_ff"][:b]
        if not self.with_pose:
            self._launch(self.kernels.mass_block, h_ff.shape, [self.mass, h_ff])
        rows = slice(first, first + b)
        if self.with_shape:
            self.right_hand_sides(kin, rhs)
            self.shape_block(kin, self.h_ss[rows])
            self._launch(self.kernels.shape_gradient, (b, self.n_betas),
                         [kin.shape_d, res.moments, res.grad, res.n_pose, self.g_s[rows]])
        self.eliminate_frames(first, h_ff, rhs)

    def eliminate_frames(self, first, h_ff, rhs):
        """H_ff⁻¹ [g_f | H_fs] of the frames first.. (h_ff damped in place)."""
        rows = slice(first, first + h_ff.shape[0])
        self._eliminate(h_ff, rhs, self.arrays["solved"][rows], self.arrays["products"][rows])

    def _eliminate(self, h, rhs, solved, products):
        wp, k = self.wp, self.kernels
        n, f = h.shape[:2]
        wp.launch(k.damp_diagonal, dim=(n, f), inputs=[h, DAMPING, DAMPING_FLOOR], device=self.device)
        wp.launch_tiled(k.eliminate_kernel(f, rhs.shape[2]), dim=n, inputs=[h, rhs, solved, products],
                        device=self.device, block_dim=self.BLOCK_DIM if self.device.is_cuda else 1)

    def frame_block(self, kin):
        """H_ff with pose (b×F×F, a view of the chunk's workspace) from the chunk's
        kinematics: the pairs through their transforms, then the subtrees' sums with the
        pose blend curvature, then the translation rows."""
        kern = self.kernels
        b, k = kin.world_rot.shape[:2]
        n_pairs = self.Z.shape[1]
        pair_x, jac, h_ff = self.pair_x[:b], self.jac[:b], self.arrays["h_ff"][:b]
        self._launch(kern.pair_transforms, (b, n_pairs),
                     [kin.transforms, self.Z, kin.shape_of, *self.pair_joints, pair_x])
        self._launch(kern.pose_blend_jacobian, (b, k - 1), [kin.rot, kin.world_rot, jac])
        self._launch(kern.rotation_block, (b, k, k),
                     [pair_x, *self.pair_joints, self.below, kin.world_pos, jac, self.posedirs_gram, h_ff])
        self._launch(kern.translation_rows, (b, k), [kin.transforms, kin.world_pos, self.single, kin.shape_of,
                                                     self.below, self.mass, h_ff])
        return h_ff

    def right_hand_sides(self, kin, rhs):
        """H_fs into rhs's columns 1.. (b×F×(1+S)): its rotation rows (with pose) through
        the pairs and the tree, then its translation rows."""
        kern = self.kernels
        b, k = kin.world_rot.shape[:2]
        f, s = rhs.shape[1], self.n_betas
        if f > 3:
            per_joint = self.per_joint[:b]
            self._launch(kern.joint_coupling, (b, k, s), [kin.world_rot, kin.shape_d, self.Y, self.Z, kin.shape_of,
                                                         *self.pair_joints, per_joint])
            self._launch(kern.coupling_rows, (b, k, s), [kin.transforms, kin.world_pos, per_joint, self.below, rhs])
        self._launch(kern.translation_coupling, (b, s), [kin.world_rot, kin.shape_d, self.joint_single, self.single,
                                                          kin.shape_of, f - 3, rhs])

    def shape_block(self, kin, out):
        """H_ss of the chunk's frames into `out` (b×S×S on the device), unsymmetrised
        (reduce_groups takes its symmetric part)."""
        b = kin.world_rot.shape[0]
        self._launch(self.kernels.shape_block, (b, self.n_betas, self.n_betas),
                     [kin.world_rot, kin.shape_d, *self.pairs, out])

    def solve(self):
        """The step (self.step, B×F) and the groups' shape solutions (self.beta_solution,
        G×S×1, or beta_rows G×S: dβ = -it), on the device."""
        k, s = self.kernels, self.n_betas
        solved = self.arrays["solved"]
        if self.with_shape:
            self._launch(k.reduce_groups, (self.n_groups, s * (s + 1)), [
                self.h_ss, self.g_s, self.arrays["products"], self.group_start, self.group_frames,
                self.reduced_h, self.reduced_rows])
            self._eliminate(self.reduced_h, self.reduced_g, self.beta_solution, self.beta_products)
        self._launch(k.back_substitute, self.step.shape,
                     [solved, self.beta_rows, self.group, self.step])


def _upload(wp, device, a, dtype=None):
    """`a` on the device as int32 (dtype int) or float64."""
    if dtype is int:
        return wp.array(np.ascontiguousarray(a, dtype=np.int32), dtype=int, device=device)
    return wp.array(np.ascontiguousarray(a, dtype=np.float64), dtype=wp.float64, device=device)
