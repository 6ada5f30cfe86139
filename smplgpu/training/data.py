"""The data term E_D of training's model step under fixed poses: the registrations in
chunks and the protocol every data term follows (`NumpyData`, float64 NumPy, the
specification; `data_warp.WarpData` beside it on a Warp device), and the backends'
data terms by backend name (the "training" feature of `smplgpu.backends.registry`)."""
from __future__ import annotations

import numpy as np

from ..core.lbs import pose_feature, world_rotations
from ..core.model import BodyModel
from ..core.rotations import rodrigues

# Registrations handled at once in a pass over the data: bounds the blended 3×3 per
# vertex and the joint Jacobians (chunk × N × 9 and chunk × (3K)² float64).
CHUNK_BYTES = 64 << 20


def joint_jacobian(parents, world_rot):
    """C (B×K×3×K×3): the skinning translations t_k = g_k − R_k j_k as a linear map of
    the rest joints j (g_k the posed joint: g_k = g_p + R_p (j_k − j_p))."""
    b, k = world_rot.shape[:2]
    dg = np.zeros((b, k, 3, k, 3))
    eye = np.broadcast_to(np.eye(3), (b, 3, 3))
    for j in range(k):
        p = parents[j]
        if p < 0:
            dg[:, j, :, j] = eye
        else:
            dg[:, j] = dg[:, p]
            dg[:, j, :, j] += world_rot[:, p]
            dg[:, j, :, p] -= world_rot[:, p]
    for j in range(k):
        dg[:, j, :, j] -= world_rot[:, j]
    return dg


def rotate_per_vertex(mats, vecs):
    """Per-vertex 3×3 products: b×N×3×3 times b×N×3."""
    return np.einsum("bnij,bnj->bni", mats, vecs)


def blend_per_vertex(weights, per_joint):
    """Σ_k w_ik x_k for every vertex: N×K weights, b×K×D per-joint values -> b×N×D."""
    return np.einsum("nk,bkd->bnd", weights, per_joint, optimize=True)


class RegistrationChunk:
    """A block of registrations under fixed poses: everything the linear step reads."""

    def __init__(self, parents, weights, rot, trans, target, subj):
        b, k = len(rot), len(parents)
        world = world_rotations(parents, rot)
        self.jac = joint_jacobian(parents, world).reshape(b, 3 * k, 3 * k)
        self.feat = pose_feature(rot)
        self.offset = target - trans[:, None]  # the mesh the model must give before trans
        self.subj, self.world = subj, world
        self.reweight(weights)

    def reweight(self, weights):
        """Blend Σ_k w_ik R_k (b×N×3×3) for new skinning weights; the rest is 𝒲-free."""
        b, k = self.world.shape[:2]
        self.blend = blend_per_vertex(weights, self.world.reshape(b, k, 9)).reshape(b, -1, 3, 3)

    def candidate_points(self, candidates, templates, joints, posedirs):
        """b×N×C×3: vertex i of each registration moved by candidate joint c alone
        (G_c (T̂ + 𝒫 f) + t_c): the posed mesh is Σ_c w_ic times these."""
        b, n = self.blend.shape[:2]
        rest = templates[self.subj] + (self.feat @ posedirs.T).reshape(b, n, 3)
        t = (self.jac @ joints[self.subj].reshape(b, -1, 1)).reshape(b, -1, 3)
        return np.einsum("bnkij,bnj->bnki", self.world[:, candidates], rest) + t[:, candidates]

    def forward(self, weights, templates, joints, posedirs):
        """Skinned meshes (b×N×3, trans left out) of rest meshes T̂_s + 𝒫 f_j."""
        b, n = self.blend.shape[:2]
        rest = templates[self.subj] + (self.feat @ posedirs.T).reshape(b, n, 3)
        t = (self.jac @ joints[self.subj].reshape(b, -1, 1)).reshape(b, -1, 3)
        return rotate_per_vertex(self.blend, rest) + blend_per_vertex(weights, t)

    def adjoint(self, weights, resid, n_subjects):
        """(∂/∂T̂, ∂/∂Ĵ, ∂/∂𝒫) of Σ resid·forward: the transposed map."""
        b, n = resid.shape[:2]
        back = np.einsum("bnij,bni->bnj", self.blend, resid)  # Aᵀ r per vertex
        onehot = np.zeros((n_subjects, b))
        onehot[self.subj, np.arange(b)] = 1.0
        d_t = (onehot @ back.reshape(b, -1)).reshape(n_subjects, n, 3)
        d_p = back.reshape(b, -1).T @ self.feat
        per_joint = np.einsum("nk,bnc->bkc", weights, resid, optimize=True).reshape(b, -1, 1)
        d_j = (onehot @ (np.swapaxes(self.jac, 1, 2) @ per_joint)[..., 0]).reshape(n_subjects, -1, 3)
        return d_t, d_j, d_p


def chunk_slices(n_items, n_verts, n_joints):
    size = max(1, int(CHUNK_BYTES // (8 * (n_verts * 12 + 9 * n_joints * n_joints))))
    return [slice(s, min(s + size, n_items)) for s in range(0, n_items, size)]


def _chunks(parents, weights, rot, trans, target, subj):
    return [RegistrationChunk(parents, weights, rot[sl], trans[sl], target[sl], subj[sl])
            for sl in chunk_slices(len(rot), target.shape[1], len(parents))]


class NumpyData:
    """The data term E_D over every registration under fixed poses, in float64 NumPy
    chunks (`RegistrationChunk`): the specification of the device's (data_warp.WarpData).

    The protocol of a data term (R registrations sorted by subject, S subjects; lists
    are (∂/∂T̂ S×N×3, ∂/∂Ĵ S×K×3, ∂/∂𝒫 3N×P) and ∂/∂𝒲 N×C with candidate points):
        Data(parents, weights, rot R×K×3×3, trans R×3, target R×N×3, subj R, S, device)
        check_device(device)      the device, or a ValueError naming it (class method)
        parents, rot, feat R×P, subj R   host copies, for the preconditioner
        reweight(𝒲)               new skinning weights for the blended rotations
        forward(𝒲, T̂, Ĵ, 𝒫, points=None, dw=None) -> R×N×3 skinned meshes (trans left
                                  out), plus Σ_c δw_ic x_ic with the candidate points
        adjoint(𝒲, resid R×N×3, points=None) -> the transposed map's list
        gradient(𝒲, T̂, Ĵ, 𝒫, points=None)  adjoint of forward − registrations
        normal_product(𝒲, d, points=None)  adjoint of forward(d): Aᵀ A d
        frame_errors(𝒲, T̂, Ĵ, 𝒫) -> R squared errors
        device_bytes              device memory the data term holds
        candidate_points(candidates N×C, T̂, Ĵ, 𝒫) -> points: x_ic = R_c(T̂ + 𝒫f) + t_c
                                  at these parameters (a data term holds the latest)
        weight_moments(points) -> (Σ_j x_icᵀ x_il N×C×C, Σ_j x_icᵀ y_i N×C)
    The sums over registrations of the device data terms run in a fixed order, so a
    rerun gives identical bits."""

    name = "numpy"
    device_bytes = 0  # device memory held (none: everything is on the host)

    def __init__(self, parents, weights, rot, trans, target, subj, n_subjects, device=None):
        self.chunks = _chunks(parents, weights, rot, trans, target, subj)
        self.parents, self.rot, self.subj, self.n_subjects = parents, rot.copy(), subj.copy(), n_subjects
        self.feat = pose_feature(rot)

    @classmethod
    def check_device(cls, device):
        if device is not None:
            raise ValueError(f"device must be None for backend='numpy', got {device!r}")
        return None

    def reweight(self, weights):
        for c in self.chunks:
            c.reweight(weights)

    def _moved(self, c, x_c, weights, templates, joints, posedirs, dw):
        out = c.forward(weights, templates, joints, posedirs)
        if dw is not None:
            out += np.einsum("bnci,nc->bni", x_c, dw, optimize=True)
        return out

    def _adjoint(self, c, x_c, weights, resid):
        out = list(c.adjoint(weights, resid, self.n_subjects))
        if x_c is not None:
            out.append(np.einsum("bnci,bni->nc", x_c, resid, optimize=True))
        return out

    def _over_chunks(self, points, each):
        """Σ over chunks of each(chunk, its candidate points or None), list by list."""
        total = None
        for c, x_c in zip(self.chunks, points or [None] * len(self.chunks)):
            part = each(c, x_c)
            total = part if total is None else [t + a for t, a in zip(total, part)]
        return total

    def forward(self, weights, templates, joints, posedirs, points=None, dw=None):
        return np.concatenate([self._moved(c, x_c, weights, templates, joints, posedirs, dw)
                               for c, x_c in zip(self.chunks, points or [None] * len(self.chunks))])

    def adjoint(self, weights, resid, points=None):
        pieces = iter(np.split(resid, np.cumsum([len(c.subj) for c in self.chunks])[:-1]))
        return self._over_chunks(points, lambda c, x_c: self._adjoint(c, x_c, weights, next(pieces)))

    def gradient(self, weights, templates, joints, posedirs, points=None):
        return self._over_chunks(points, lambda c, x_c: self._adjoint(
            c, x_c, weights, c.forward(weights, templates, joints, posedirs) - c.offset))

    def normal_product(self, weights, d, points=None):
        dw = d[3] if points is not None else None
        return self._over_chunks(points, lambda c, x_c: self._adjoint(
            c, x_c, weights, self._moved(c, x_c, weights, *d[:3], dw)))

    def frame_errors(self, weights, templates, joints, posedirs):
        return np.concatenate([((c.forward(weights, templates, joints, posedirs) - c.offset) ** 2).sum((1, 2))
                               for c in self.chunks])

    def candidate_points(self, candidates, templates, joints, posedirs):
        return [c.candidate_points(candidates, templates, joints, posedirs) for c in self.chunks]

    def weight_moments(self, points):
        return tuple(self._over_chunks(points, lambda c, x: [
            np.einsum("bnka,bnla->nkl", x, x, optimize=True),
            np.einsum("bnka,bna->nk", x, c.offset, optimize=True)]))



def posed_vertices(model: BodyModel, pose, betas=None, trans=None):
    """Training's own float64 skinning of `model` (the path the energies use), for
    checking the saved model against the engine: B×N×3."""
    pose = np.asarray(pose, dtype=np.float64)
    b, k = len(pose), model.n_joints
    rot = rodrigues(pose.reshape(b, k, 3))
    betas = np.zeros((b, model.n_betas)) if betas is None else np.broadcast_to(betas, (b, model.n_betas))
    trans = np.zeros((b, 3)) if trans is None else np.asarray(trans, dtype=np.float64)
    shaped = model.v_template.astype(np.float64) + np.einsum(
        "ncs,bs->bnc", model.shapedirs.astype(np.float64), betas)
    joints = np.einsum("kn,bnc->bkc", model.J_regressor.astype(np.float64), shaped)
    w = model.weights.astype(np.float64)
    c = RegistrationChunk(model.parents, w, rot, trans, np.zeros_like(shaped), np.arange(b))
    posedirs = model.posedirs.astype(np.float64).reshape(-1, model.n_pose_features)
    return c.forward(w, shaped, joints, posedirs) + trans[:, None]
