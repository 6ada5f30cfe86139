"""The Gauss-Newton loop of `smplgpu.fit` on a Warp device (backend "warp"): fitting's
host loop (two closed-form Kabsch starts and shape steps, then the pose steps, then the
errors) with every per-step quantity in Warp arrays. The inputs go up once; the
parameters (float64), the kinematics, the per-vertex passes (passes.WarpPass,
float32), the normal equations and their solve (solve.WarpSolver, float64) and the
update stay on the device, and only the fitted parameters and errors come back. Every
array is sized once per fit, so a step costs the host a fixed number of launches per
chunk of frames (one chunk unless the frames outgrow the chunk budget).

    DeviceLoop(prep, context)         once per Fitter: the model's arrays on the device
    loop.fit(mom, target, weights, betas, groups, fit_shape, iterations)
        -> (pose B×3K axis-angle, betas B×S, trans B×3, error B, max_error B), NumPy float64

The kernels of the parameters are kernels/warp_fit_params.py.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .inputs import refuse_nonfinite
from .normal_equations import shape_pairs
from .passes import WarpPass
from .solve import WarpSolver

# Working set of one chunk of frames on a Warp device (a chunk holds a whole batch of
# 4096 SMPL frames, about 0.4 MB each, in one)
DEVICE_CHUNK_BYTES = 2 << 30
# Device bytes of the arrays a Warp fit keeps for every frame at once (parameters,
# kinematics, the solver's per-frame rows): beyond it the frames are fitted in runs of
# whole shape groups, one after the other, each run a fit of its own (groups share
# nothing), so a long corpus or a 300-component model does not exhaust the device.
DEVICE_FIT_BYTES = 16 << 30


class DeviceLoop:
    """The loop for one Fitter on a Warp Context: the model's arrays uploaded once (the
    per-vertex pass's and the parameters'), and the solver's constants of the last
    moments fitted with (the Fitter hands out one moments object per model for
    uniform vertex weights, so they are uploaded once too)."""

    checks_targets = True  # the targets' scan for NaN and Inf runs on the device

    def __init__(self, prep, context):
        import warp as wp
        self.prep, self.context, self.device = prep, context, context.native
        self.pass_data = WarpPass.model_data(prep, context)
        f64 = lambda a: wp.array(np.ascontiguousarray(a, dtype=np.float64), dtype=wp.float64,  # noqa: E731
                                 device=self.device)
        i32 = lambda a: wp.array(np.ascontiguousarray(a, dtype=np.int32), dtype=int, device=self.device)  # noqa: E731
        # each small upload waits for the device: a dozen of them cost a fit call milliseconds
        self.parents, self.enough = i32(prep.parents), i32(prep.enough)
        self.J_template, self.J_shapedirs = f64(prep.J_template), f64(prep.J_shapedirs)
        self._solver_constants = (None, None)  # (moments, their constants on the device)

    def solver_constants(self, mom, pairs):
        if self._solver_constants[0] is not mom:
            self._solver_constants = (mom, WarpSolver.constants(self.device, self.prep, mom, pairs))
        return self._solver_constants[1]

    def fit(self, mom, target, weights, betas, groups, fit_shape, iterations):
        """The fit, the targets' scan for NaN and Inf on the device too; in runs of whole
        shape groups when every frame at once would hold more than DEVICE_FIT_BYTES."""
        pairs, parts = shape_pairs(self.prep, mom), []
        constants = self.solver_constants(mom, pairs)
        for run in group_runs(groups, DEVICE_FIT_BYTES // WarpSolver.frame_bytes(self.prep)):
            _, local = np.unique(groups[run], return_inverse=True)  # the run's groups from 0
            fitter = DeviceFit(self, mom, constants, target[run], weights[run], betas[run], local.reshape(-1),
                               fit_shape, DEVICE_CHUNK_BYTES)
            if not fitter.vertex_pass.targets_finite():
                refuse_nonfinite("vertices", target, as_float32=True)  # raises, naming the first
            parts.append(fitter.fit(iterations))
            del fitter  # its device arrays go before the next run's are made
        return tuple(np.concatenate(a) for a in zip(*parts))


def group_runs(groups, max_frames: int) -> list:
    """Slices of consecutive frames, each of whole shape groups (`groups` B, a group's
    frames consecutive) and at most max_frames frames unless one group alone has more."""
    bounds = np.flatnonzero(np.diff(groups)) + 1  # where a group starts
    starts, runs, first = np.concatenate([[0], bounds]), [], 0
    ends = np.concatenate([bounds, [len(groups)]])
    for start, end in zip(starts, ends):
        if end - first > max_frames and start > first:
            runs.append(slice(first, int(start)))
            first = int(start)
    runs.append(slice(first, len(groups)))
    return runs


@dataclass
class DeviceKinematics:
    """Kinematics of a chunk's frames on the device (views of the fit's arrays; layouts
    as kernels/warp_solve.py's): transforms b×K×12, world_pos b×K×3, world_rot and rot
    b×K×9, shape_d b×K×3×S (float64); shape_of b, each frame's distinct shape;
    transforms32 b×K mat34 and trans32 b vec3, the residual pass's float32 copies."""

    transforms: object
    world_pos: object
    world_rot: object
    rot: object
    shape_d: object
    shape_of: object
    transforms32: object
    trans32: object


def shape_slots(groups, fixed_betas):
    """(slot_of B, slot_frame Gs): each frame's distinct shape and one frame of each;
    shape groups when β is fitted (equal within a group), distinct rows of the fixed β
    otherwise."""
    key = groups if fixed_betas is None else fixed_betas
    _, first, slot_of = np.unique(key, axis=0, return_index=True, return_inverse=True)
    return slot_of.reshape(-1), first


class DeviceFit:
    """One fit's parameters, kinematics, pass and solver on the loop's Warp device: betas
    B×S the start (or the fixed shape unless fit_shape), groups B the shape groups."""

    def __init__(self, loop, mom, constants, target, weights, betas, groups, fit_shape, chunk_bytes):
        from ..kernels import warp_fit_params
        prep = loop.prep
        self.kernels, self.prep, self.fit_shape = warp_fit_params, prep, fit_shape
        self.vertex_pass = WarpPass(prep, loop.pass_data, target, weights, loop.context)
        wp, self.wp, self.device = self.vertex_pass.wp, self.vertex_pass.wp, self.vertex_pass.device
        n, k, s = len(target), prep.n_joints, prep.n_betas
        self.n_frames = n
        per_frame = self.vertex_pass.frame_bytes + WarpSolver.frame_bytes(prep)
        chunk = int(max(1, min(n, chunk_bytes // per_frame)))
        self.vertex_pass.allocate(chunk)
        self.solver = WarpSolver(self.vertex_pass, prep, mom, constants, groups,
                                 shape_slots(groups, None if fit_shape else betas), fit_shape, chunk)
        f64 = lambda a: wp.array(np.ascontiguousarray(a, dtype=np.float64), dtype=wp.float64,  # noqa: E731
                                 device=self.device)
        z = lambda *shape, dtype=wp.float64: wp.zeros(shape, dtype=dtype, device=self.device)  # noqa: E731
        self.parents, self.enough = loop.parents, loop.enough
        self.J_template, self.J_shapedirs = loop.J_template, loop.J_shapedirs
        self.rot = wp.empty((n, k, 9), dtype=wp.float64, device=self.device)
        self._launch(warp_fit_params.identity_rotations, self.rot.shape, [self.rot])
        self.betas, self.trans = f64(betas), z(n, 3)
        self.rest_joints, self.world_rot, self.world_pos = z(n, k, 3), z(n, k, 9), z(n, k, 3)
        self.transforms, self.shape_d = z(n, k, 12), z(n, k, 3, s)
        self.transforms32, self.trans32 = z(n, k, dtype=self.vertex_pass.kernels.mat34), z(n, dtype=wp.vec3)
        self.error, self.max_error, self.pose = z(n), z(n), z(n, 3 * k)
        # each chunk's (first frame, frames, kinematics views), made once
        self.chunks = []
        for first in range(0, n, chunk):
            rows = slice(first, min(first + chunk, n))
            self.chunks.append((first, rows.stop - first, DeviceKinematics(
                self.transforms[rows], self.world_pos[rows], self.world_rot[rows], self.rot[rows],
                self.shape_d[rows], self.solver.slot_of[rows], self.transforms32[rows], self.trans32[rows])))

    def _launch(self, kernel, dim, inputs):
        self.wp.launch(kernel, dim=dim, inputs=inputs, device=self.device)

    def kabsch(self):
        """Every part's world rotation from its vertices (rest → target), turned into local
        rotations (host_loop.kabsch)."""
        kern, k = self.kernels, self.prep.n_joints
        for first, b, kin in self.chunks:
            self.vertex_pass.rest(first, b, self.rot, self.betas, kern.features)
            moments = self.vertex_pass.part_moments(first, b)
            # the chunk's world rotations are free until the next step's kinematics
            self._launch(kern.kabsch_parts, (b, k), [moments, kin.world_rot])
            self._launch(kern.kabsch_tree, b, [kin.world_rot, self.parents, self.enough, first, self.rot])

    def kinematics(self, with_shape):
        """Every frame's kinematics (and their shape derivative with_shape)."""
        kern = self.kernels
        self._launch(kern.kinematics, self.n_frames, [
            self.rot, self.betas, self.trans, self.parents, self.J_template, self.J_shapedirs, self.rest_joints,
            self.world_rot, self.world_pos, self.transforms, self.transforms32, self.trans32])
        if with_shape:
            self._launch(kern.shape_derivative, (self.n_frames, self.prep.n_betas),
                         [self.world_rot, self.parents, self.J_shapedirs, self.shape_d])

    def step(self, with_pose):
        """One Gauss-Newton step on every frame (host_loop.step)."""
        with_shape, solver = self.fit_shape, self.solver
        self.kinematics(with_shape)
        solver.start(with_pose, self.betas)
        for first, b, kin in self.chunks:
            self.vertex_pass.rest(first, b, self.rot, self.betas, self.kernels.features)
            res = self.vertex_pass.residual(first, b, kin.transforms32, kin.trans32, with_pose, with_shape)
            solver.add(first, kin, res)
        solver.solve()
        self._launch(self.kernels.update, (self.n_frames, self.prep.n_joints if with_pose else 1), [
            solver.step, solver.beta_rows, solver.group, self.world_rot, int(with_pose), int(with_shape),
            self.rot, self.betas, self.trans])

    def errors(self):
        """Each frame's mean and max vertex distance into self.error, self.max_error."""
        self.kinematics(False)
        for first, b, kin in self.chunks:
            self.vertex_pass.rest(first, b, self.rot, self.betas, self.kernels.features)
            res = self.vertex_pass.residual(first, b, kin.transforms32, kin.trans32, False, False)
            self._launch(self.kernels.store_errors, b, [res.sums, first, self.prep.n_verts, self.error,
                                                        self.max_error])

    def results(self):
        """(pose B×3K axis-angle, betas, trans, error, max_error) in NumPy."""
        self._launch(self.kernels.axis_angle, (self.n_frames, self.prep.n_joints), [self.rot, self.pose])
        return (self.pose.numpy(), self.betas.numpy(), self.trans.numpy(), self.error.numpy(),
                self.max_error.numpy())

    def fit(self, iterations):
        """The closed-form start (twice: Kabsch, then a shape and trans step), the pose
        iterations and the errors: results()."""
        for _ in range(2):
            self.kabsch()
            self.step(False)
        for _ in range(iterations):
            self.step(True)
        self.errors()
        return self.results()
