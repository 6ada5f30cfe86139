"""The data term of smplgpu.train's model step on a Warp device (kernels/warp_train.py,
float64), behind `data.NumpyData`'s protocol.

The registrations, their poses' world rotations, the blended rotations and every
per-vertex buffer live on the device, in chunks; per product only the conjugate
gradients' vectors go up (T̂, Ĵ, 𝒫, δ𝒲: S·N·3 + S·K·3 + 3N·P + N·C numbers) and their
transposed images come back, so the R·N·(P + K + C) work of an iteration stays there.
The preconditioner's small blocks (R·K³, once a solve) are built on the host from the
host copies of the rotations.
"""
from __future__ import annotations

import numpy as np

from ..core.lbs import pose_feature, world_rotations
from ..fitting.passes import csr

# Device memory a chunk of registrations may take (its buffers are about 24 float64 a
# vertex and registration: 1.3 MB at 6890 vertices, so the paper's 1786 fit in one).
DEVICE_CHUNK_BYTES = 8 << 30
FLOATS_PER_VERTEX = 24
FLOATS_PER_JOINT = 30


def _pad(n, to):
    return -(-n // to) * to


class WarpData:
    """E_D's map and its transpose in Warp kernels on "cuda:N" or "cpu" (float64).
    Registrations must come sorted by subject (`train` sorts them), so a chunk's
    subject sums run over contiguous rows. `device_bytes` is the device memory held."""

    name = "warp"

    def __init__(self, parents, weights, rot, trans, target, subj, n_subjects, device=None):
        import warp as wp

        from ..kernels import warp_train
        self.device = self.check_device(device)
        self.wp, self.kernels = wp, warp_train
        subj = np.asarray(subj, dtype=np.int64)
        if np.any(np.diff(subj) < 0):
            raise ValueError("subj must be sorted (registrations grouped by subject)")
        self.parents, self.rot, self.subj, self.n_subjects = parents, rot.copy(), subj.copy(), n_subjects
        self.feat = pose_feature(rot)
        r, n = target.shape[:2]
        k, p = len(parents), self.feat.shape[1]
        self.n_verts, self.n_joints, self.n_pose = n, k, p
        self.device_bytes = 0
        up = self._upload
        self._parents = up(np.asarray(parents), int)
        # the CG vectors' device copies, refilled per product
        self._templates = self._zeros(n_subjects, n, dtype=wp.vec3d)
        self._joints = self._zeros(n_subjects, k, dtype=wp.vec3d)
        self._posedirs_t = self._zeros(p, 3 * n)
        world = world_rotations(parents, rot)
        offset = target - trans[:, None]
        per_item = 8 * (FLOATS_PER_VERTEX * n + FLOATS_PER_JOINT * k + p)
        size = max(1, DEVICE_CHUNK_BYTES // per_item)
        self._chunks = [self._new_chunk(world[s:s + size], self.feat[s:s + size], offset[s:s + size],
                                        subj[s:s + size]) for s in range(0, r, size)]
        self._weights = None
        self.reweight(weights)

    @classmethod
    def check_device(cls, device):
        try:
            import warp  # noqa: F401
        except ImportError as e:
            raise ImportError(f"backend 'warp' is not available ({e}); install it with: "
                              "pip install warp-lang") from e
        from ..backends.warp_device import warp_device
        return warp_device(device)

    # --- device buffers ------------------------------------------------------------

    def _zeros(self, *shape, dtype=None):
        wp = self.wp
        a = wp.zeros(shape, dtype=dtype or wp.float64, device=self.device)
        self.device_bytes += a.capacity
        return a

    def _upload(self, a, dtype):
        wp = self.wp
        host = np.ascontiguousarray(a, dtype=np.int32 if dtype is int else np.float64)
        out = wp.array(host, dtype=dtype, device=self.device)
        self.device_bytes += out.capacity
        return out

    def _new_chunk(self, world, feat, offset, subj):
        """A chunk's inputs uploaded and its buffers; feat padded to whole ROWS (rows and
        columns) for the blocked products."""
        wp, rows = self.wp, self.kernels.ROWS
        b, n, k, s = len(world), self.n_verts, self.n_joints, self.n_subjects
        padded = np.zeros((_pad(b, rows), _pad(self.n_pose, rows)))
        padded[:b, :self.n_pose] = feat
        counts = np.bincount(subj, minlength=s)
        table = np.stack([np.searchsorted(subj, np.arange(s)), counts], axis=1)
        z = self._zeros
        v3 = wp.vec3d
        return dict(
            size=b, world=self._upload(world, wp.mat33d), feat=self._upload(padded, wp.float64),
            offset=self._upload(offset, v3), subj=self._upload(subj, int), rows=self._upload(table, int),
            blend=z(b, n, dtype=wp.mat33d), pose_off=z(padded.shape[0], 3 * n),
            translations=z(b, k, dtype=v3), posed=z(b, k, dtype=v3), moved=z(b, n, dtype=v3),
            back=z(b, 3 * n), per_joint=z(b, k, dtype=v3), posed_bar=z(b, k, dtype=v3),
            joint_bar=z(b, k, dtype=v3), joint_back=z(b, 3 * k), sum_t=z(s, 3 * n), sum_j=z(s, 3 * k),
            sum_p=z(3 * n, self.n_pose), partial=z(b, self.kernels.LANES),
            # the linearisation point of a weight step (candidate_points)
            rest=z(b, n, dtype=v3), rest_translations=z(b, k, dtype=v3))

    def _launch(self, kernel, dim, inputs):
        self.wp.launch(kernel, dim=dim, inputs=inputs, device=self.device)

    # --- parameters ------------------------------------------------------------------

    def _set_weights(self, weights):
        """𝒲 as each vertex's non-zero weights (padded with zeros to the most any vertex
        has) and as each joint's row over vertices (CSR), for the translation terms."""
        if weights is self._weights:
            return
        wp = self.wp
        nonzero = weights != 0
        most = max(int(nonzero.sum(1).max()), 1)
        joints = np.argsort(~nonzero, axis=1, kind="stable")[:, :most]
        self._skin_joints = wp.array(joints.astype(np.int32), dtype=int, device=self.device)
        self._skin_weights = wp.array(np.take_along_axis(weights, joints, 1), dtype=wp.float64,
                                      device=self.device)
        start, vertex, coef = csr(weights)
        self._rows = tuple(wp.array(a, dtype=d, device=self.device) for a, d in (
            (start.astype(np.int32), int), (vertex.astype(np.int32), int), (coef, wp.float64)))
        self._weights = weights

    def _set_parameters(self, templates, joints, posedirs):
        self._templates.assign(np.ascontiguousarray(templates, dtype=np.float64))
        self._joints.assign(np.ascontiguousarray(joints, dtype=np.float64))
        self._posedirs_t.assign(np.ascontiguousarray(np.asarray(posedirs, dtype=np.float64).T))

    def reweight(self, weights):
        self._set_weights(weights)
        for c in self._chunks:
            self._launch(self.kernels.blend_rotations, (c["size"], self.n_verts),
                         [c["world"], self._skin_joints, self._skin_weights, c["blend"]])

    # --- the map and its transpose on one chunk --------------------------------------

    def _rest_terms(self, c, translations):
        """The pose offsets 𝒫 f (c["pose_off"]) and skinning translations of the
        uploaded parameters."""
        kern = self.kernels
        self._launch(kern.pose_offsets, (c["pose_off"].shape[0] // kern.ROWS, 3 * self.n_verts),
                     [c["feat"], self._posedirs_t, c["pose_off"]])
        self._launch(kern.joint_translations, c["size"],
                     [c["world"], self._joints, c["subj"], self._parents, c["posed"], translations])

    def _map(self, c, subtract, points=None, dw=None):
        """c["moved"]: the chunk's skinned meshes of the uploaded parameters (less the
        registrations when `subtract`), plus the weight step dw (device N×C)."""
        kern = self.kernels
        self._rest_terms(c, c["translations"])
        dim = (c["size"], self.n_verts)
        self._launch(kern.skin, dim, [c["blend"], self._templates, c["pose_off"], c["subj"], c["translations"],
                                      self._skin_joints, self._skin_weights, c["offset"], int(subtract),
                                      c["moved"]])
        if dw is not None:
            self._launch(kern.add_weight_step, dim, [c["world"], c["rest"], c["rest_translations"],
                                                     points, dw, c["moved"]])

    def _adjoint(self, c, points=None):
        """The transposed map of c["moved"] on one chunk: host (∂/∂T̂, ∂/∂Ĵ, ∂/∂𝒫[, ∂/∂𝒲])."""
        kern = self.kernels
        b, n, k, s = c["size"], self.n_verts, self.n_joints, self.n_subjects
        self._launch(kern.skin_adjoint, (b, n), [c["blend"], c["moved"], c["back"]])
        self._launch(kern.subject_sums, (s, 3 * n), [c["back"], c["rows"], c["sum_t"]])
        self._launch(kern.pose_adjoint, (c["feat"].shape[1] // kern.ROWS, 3 * n),
                     [c["back"], c["feat"], b, c["sum_p"]])
        self._launch(kern.joint_sums, (b, k), [c["moved"], *self._rows, c["per_joint"]])
        self._launch(kern.joint_adjoint, b, [c["world"], c["per_joint"], self._parents, c["posed_bar"],
                                             c["joint_bar"], c["joint_back"]])
        self._launch(kern.subject_sums, (s, 3 * k), [c["joint_back"], c["rows"], c["sum_j"]])
        out = [c["sum_t"].numpy().reshape(s, n, 3), c["sum_j"].numpy().reshape(s, k, 3), c["sum_p"].numpy()]
        if points is not None:
            d_w = self.wp.zeros(points.shape, dtype=self.wp.float64, device=self.device)
            self._launch(kern.weight_adjoint, points.shape, [c["world"], c["rest"], c["rest_translations"],
                                                             points, c["moved"], d_w])
            out.append(d_w.numpy())
        return out

    @staticmethod
    def _add(total, part):
        return part if total is None else [t + a for t, a in zip(total, part)]

    # --- the protocol ----------------------------------------------------------------

    def forward(self, weights, templates, joints, posedirs, points=None, dw=None):
        self._set_weights(weights)
        self._set_parameters(templates, joints, posedirs)
        dw = None if dw is None else self.wp.array(np.asarray(dw, np.float64), device=self.device)
        out = []
        for c in self._chunks:
            self._map(c, False, points, dw)
            out.append(c["moved"].numpy())
        return np.concatenate(out)

    def adjoint(self, weights, resid, points=None):
        self._set_weights(weights)
        total, start = None, 0
        for c in self._chunks:
            c["moved"].assign(np.ascontiguousarray(resid[start:start + c["size"]], dtype=np.float64))
            total = self._add(total, self._adjoint(c, points))
            start += c["size"]
        return total

    def gradient(self, weights, templates, joints, posedirs, points=None):
        self._set_weights(weights)
        self._set_parameters(templates, joints, posedirs)
        total = None
        for c in self._chunks:
            self._map(c, True)
            total = self._add(total, self._adjoint(c, points))
        return total

    def normal_product(self, weights, d, points=None):
        self._set_weights(weights)
        self._set_parameters(*d[:3])
        dw = None if points is None else self.wp.array(np.asarray(d[3], np.float64), device=self.device)
        total = None
        for c in self._chunks:
            self._map(c, False, points, dw)
            total = self._add(total, self._adjoint(c, points))
        return total

    def frame_errors(self, weights, templates, joints, posedirs):
        self._set_weights(weights)
        self._set_parameters(templates, joints, posedirs)
        out = []
        for c in self._chunks:
            self._map(c, True)
            self._launch(self.kernels.squared_norms, (c["size"], self.kernels.LANES), [c["moved"], c["partial"]])
            out.append(c["partial"].numpy().sum(axis=1))
        return np.concatenate(out)

    def candidate_points(self, candidates, templates, joints, posedirs):
        """The device candidates (N×C); the chunks keep the rest meshes and translations
        of these parameters, which every later weight step reads."""
        self._set_parameters(templates, joints, posedirs)
        for c in self._chunks:
            self._rest_terms(c, c["rest_translations"])
            self._launch(self.kernels.rest_points, (c["size"], self.n_verts),
                         [self._templates, c["pose_off"], c["subj"], c["rest"]])
        return self.wp.array(np.asarray(candidates, dtype=np.int32), dtype=int, device=self.device)

    def weight_moments(self, points):
        n, cand = points.shape
        total = np.zeros((n, cand, cand + 1))
        moments = self.wp.zeros((n, cand, cand + 1), dtype=self.wp.float64, device=self.device)
        for c in self._chunks:
            self._launch(self.kernels.weight_moments, moments.shape, [c["world"], c["rest"],
                                                                       c["rest_translations"], points,
                                                                       c["offset"], moments])
            total += moments.numpy()
        return total[..., :cand], total[..., cand]
