"""Training a body model from registrations, as the SMPL paper's Section 4 does
(`smplgpu.train`, `smplgpu train`).

Pose training, on a multi-pose set (registrations V_j of subjects s(j)), minimises

    E = E_D + λ_Y E_Y + λ_J E_J + λ_P E_P + λ_W E_W
    E_D = Σ_j ‖V_j − W(T̂_s + B_P(θ_j; 𝒫), Ĵ_s, θ_j, 𝒲) − trans_j‖²
    E_Y = Σ_s λ_U ‖Ĵ_s − U(Ĵ_s)‖² + ‖T̂_s − U(T̂_s)‖²     (U: mirror through the symmetry map)
    E_J = Σ_s ‖𝒥_I T̂_s − Ĵ_s‖²,  E_P = ‖𝒫‖²_F,  E_W = ‖𝒲 − 𝒲_I‖²_F

by alternating descent steps, each of which lowers E:

1. poses θ_j and trans_j by `smplgpu.fitting.fit` against each subject's current model
   (a frame whose new fit is worse keeps its pose);
2. given θ and 𝒲 the mesh is linear in (T̂, Ĵ, 𝒫) jointly: the regularised linear least
   squares in all three at once by conjugate gradients on the normal equations
   (matrix-free: one pass over the registrations per iteration, two GEMMs of
   R×P×3N), preconditioned with the exact Hessian of the case where every blended
   rotation is orthogonal: one (S+P)×(S+P) matrix shared by every vertex coordinate
   for (T̂, 𝒫), and one 3K×3K block per subject for Ĵ;
3. given the rest, 𝒲 per vertex over its `influences` candidate joints, non-negative
   and summing to one: a C×C quadratic programme per vertex, solved exactly by
   solving the equality-constrained problem on every support (2^C − 1 of them,
   batched over vertices) and keeping the best feasible one.

Steps 2 and 3 are taken together (`model_step`): a weight change moves a vertex by
δw (R_k − R_parent) x, first order in the pose features as 𝒫 is, so (𝒲, 𝒫) lie along a
shallow valley that exact block solves crawl down. The same conjugate gradients take
a Gauss-Newton step in (T̂, Ĵ, 𝒫, 𝒲) at once (𝒲 on its candidates, Σ δw = 0, with the
per-vertex C×C block in the preconditioner), step 3 projects 𝒲 back on the simplex,
and the pair is kept only if E fell; otherwise steps 2 and 3 run one after the other.
With the true poses the joint step reaches the regularised optimum in 2 iterations
(block solves: W error 0.105 -> 0.097 in 8). Every per-vertex solve (the C×C blocks,
the 2^C supports, the 3×3 blends) is one batched array operation over vertices, the
shape a Warp or OpenCL kernel with a thread per vertex would take.

The per-registration work of step 2 and 3 (the data term's map, its transpose, the
weights' moments) sits behind one small protocol (`NumpyData`): float64 NumPy here, or
float64 Warp kernels on a GPU (`backend="warp"`, smplgpu/training_warp.py), whose sums
over registrations run in a fixed order; the conjugate gradients' vectors, the
regularisers and the preconditioner stay on the host, O(S·N + N·P) an iteration.

Then the joint regressor 𝒥: per joint, non-negative least squares over the nearest
vertices of the mean template, reproducing every subject's Ĵ from its T̂ with a
sum-to-one row. Shape training, on a multi-shape set: pose each registration with the
mean template (round 1) or the learned shape space (later rounds), pose-normalise it
exactly (the posed mesh is an invertible linear map of the rest mesh once the pose and
𝒥 are fixed: per-vertex 3×3 blends plus a 3K-dimensional joint term, solved through a
3K×3K system), and take T̄ and 𝒮 from the PCA of the pose-normalised meshes.

Cost per alternation (R registrations, S subjects, N vertices, K joints, P = 9(K−1),
C candidate joints a vertex, G conjugate-gradient iterations):
    poses     the fitter's, O(R·N·K²) per Gauss-Newton step
    T̂, Ĵ, 𝒫, 𝒲  O(G·R·N·(P + K + C)) + O(R·K³ + (S+P)³), memory O(N·P + R·N·C)
    𝒲 alone     O(R·N·C²) + O(2^C·N·C³)
Regressor O(K·it·(3S + M)·M²) for M candidate vertices; shape O(R_shape·N·K) plus a
randomised PCA O(R_shape·N·k·q).
"""
from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from ..core.atomic import atomic_write
from ..core.limits import npy_file_shape
from ..core.loaders import load_model
from ..core.model import BodyModel
from ..core.rotations import rodrigues
from ..fitting.fitter import fit

# Registrations handled at once in a pass over the data: bounds the blended 3×3 per
# vertex and the joint Jacobians (chunk × N × 9 and chunk × (3K)² float64).
CHUNK_BYTES = 64 << 20
# Neighbours per vertex in the graph the segmentation is diffused over when the
# template has no faces (a point set).
GRAPH_NEIGHBOURS = 8
# A symmetric partner farther than this (metres) from a vertex's mirror image means
# the template is not symmetric enough for E_Y.
SYMMETRY_TOLERANCE = 0.02
# The data volume the paper's λs were set for (1786 registrations × 6890 vertices).
PAPER_RESIDUALS = 1786 * 6890
# Gauss-Newton iterations of the fits that score held-out registrations: the true model
# itself scores 1.03 mm mean after 3, 0.54 after 5, 0.18 after 10 (477 vertices).
HELD_OUT_FIT_ITERATIONS = 10
# Registrations are bodies in metres (smplgpu fit's MAX_COORDINATE): at 1e30 the first
# fits' squares overflow and training ended in "SVD did not converge".
MAX_COORDINATE = 1e5
# The regressor's sum-to-one row, weighted against the joint rows (metres).
SUM_ROW_WEIGHT = 1.0


@dataclass(frozen=True)
class Lambdas:
    """Weights of the energy terms (the SMPL paper's values; units: metres). E_P shrinks
    each corrective by about σ²/(σ² + λ_P), σ² its pose feature's energy over the
    registrations: set for captures whose poses range widely. On narrower poses choose
    λ_P and λ_W on held-out registrations (bench/train_lambdas.py; the recovery
    benchmark, 0.1 rad a joint, takes P=2.5, W=0.1: 0.76 mm held out against 1.50)."""

    Y: float = 100.0   # symmetry
    U: float = 100.0   # joints' share of the symmetry term
    J: float = 100.0   # joints near the initial regressor
    P: float = 25.0    # pose blend shapes' size
    W: float = 1.0     # weights near the initial weights

    def scaled(self, n_residuals: int) -> "Lambdas":
        """The λs that weigh the regularisers against a data term of `n_residuals`
        registration vertices as the paper's weigh against its 1786 × 6890 (λ_U is a
        ratio inside E_Y and stays)."""
        f = n_residuals / PAPER_RESIDUALS
        return Lambdas(Y=self.Y * f, U=self.U, J=self.J * f, P=self.P * f, W=self.W * f)


@dataclass
class TrainResult:
    """What `train` returns.

    model      the learned BodyModel (T̄, 𝒮 from shape training; 𝒫, 𝒲, 𝒥 from pose
               training), saved with `model.save_npz`
    report     JSON-ready dict: sizes, λs, energies per iteration, regressor and shape
               fit, held-out errors of the initial and the learned model, seconds
    templates  S×N×3 learned per-subject rest templates T̂_s (subjects in sorted id order)
    joints     S×K×3 their rest joints Ĵ_s
    subjects   the S subject ids in that order
    """

    model: BodyModel
    report: dict
    templates: np.ndarray
    joints: np.ndarray
    subjects: np.ndarray = field(repr=False)


# --- template structure: symmetry, graph, segmentation priors ---------------------------

def symmetry_map(vertices, axis: int = 0):
    """The vertex each vertex mirrors onto across the template's sagittal plane.

    vertices: N×3 rest template; axis: the coordinate the plane is normal to (0: X,
    the body's left in SMPL's frame). The plane sits at the mean of the coordinate.
    Returns (map N int64, plane offset, largest distance from a mirrored vertex to its
    partner in metres). O(N²) distances in row blocks."""
    v = np.asarray(vertices, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vertices must be N×3, got shape {v.shape}")
    plane = float(v[:, axis].mean())
    mirrored = v.copy()
    mirrored[:, axis] = 2 * plane - v[:, axis]
    out = np.empty(len(v), dtype=np.int64)
    dist = np.empty(len(v))
    sq = (v ** 2).sum(1)
    step = max(1, (16 << 20) // (8 * len(v)))
    for s in range(0, len(v), step):
        m = mirrored[s:s + step]
        d2 = (m ** 2).sum(1)[:, None] - 2 * m @ v.T + sq[None]
        out[s:s + step] = np.argmin(d2, axis=1)
        dist[s:s + step] = np.sqrt(np.maximum(d2[np.arange(len(m)), out[s:s + step]], 0))
    return out, plane, float(dist.max())


def joint_symmetry(joint_names, joints, axis: int = 0, plane: float = 0.0):
    """Joint each joint mirrors onto: by name (left_/right_) where every joint has a
    partner that way, else the nearest mirrored rest joint."""
    names = list(joint_names)
    swap = {n: n.replace("left", "\0").replace("right", "left").replace("\0", "right") for n in names}
    if all(swap[n] in names for n in names):
        return np.array([names.index(swap[n]) for n in names], dtype=np.int64)
    j = np.asarray(joints, dtype=np.float64)
    mirrored = j.copy()
    mirrored[:, axis] = 2 * plane - j[:, axis]
    return np.argmin(((mirrored[:, None] - j[None]) ** 2).sum(-1), axis=1)


def mesh_edges(faces, vertices):
    """Undirected edges (E×2, both directions) of the mesh, or of its k-nearest-neighbour
    graph when it has no faces."""
    faces = np.asarray(faces, dtype=np.int64)
    if len(faces):
        e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    else:
        v = np.asarray(vertices, dtype=np.float64)
        d2 = ((v[:, None] - v[None]) ** 2).sum(-1)
        near = np.argsort(d2, axis=1)[:, 1:GRAPH_NEIGHBOURS + 1]
        e = np.stack([np.repeat(np.arange(len(v)), near.shape[1]), near.ravel()], axis=1)
    e = np.concatenate([e, e[:, ::-1]])
    return np.unique(e, axis=0)


def diffused_weights(segmentation, edges, n_joints: int, steps: int = 8, influences: int = 4):
    """𝒲_I: the one-hot segmentation diffused over the mesh graph (`steps` rounds of
    averaging each vertex with its neighbours' mean), kept on each vertex's
    `influences` largest joints and normalised to sum to one (N×K)."""
    n = len(segmentation)
    w = np.zeros((n, n_joints))
    w[np.arange(n), segmentation] = 1.0
    degree = np.bincount(edges[:, 0], minlength=n).astype(np.float64)
    for _ in range(steps):
        mean = np.zeros_like(w)
        np.add.at(mean, edges[:, 0], w[edges[:, 1]])
        w = 0.5 * w + 0.5 * mean / np.maximum(degree, 1)[:, None]
    keep = np.argsort(-w, axis=1, kind="stable")[:, :influences]
    out = np.zeros_like(w)
    np.put_along_axis(out, keep, np.take_along_axis(w, keep, 1), 1)
    return out / out.sum(axis=1, keepdims=True)


def ring_regressor(segmentation, edges, parents):
    """𝒥_I: each joint the average of the ring of vertices where its part meets its
    parent's (the root: where it meets its children's), K×N."""
    parents = np.asarray(parents)
    k, n = len(parents), len(segmentation)
    a, b = segmentation[edges[:, 0]], segmentation[edges[:, 1]]
    reg = np.zeros((k, n))
    for j in range(k):
        partners = np.flatnonzero(parents == j) if parents[j] < 0 else [parents[j]]
        ring = np.unique(edges[(a == j) & np.isin(b, partners), 0])
        ring = np.union1d(ring, np.unique(edges[np.isin(a, partners) & (b == j), 0]))
        if len(ring) == 0:
            raise ValueError(f"segmentation: part {j} never meets its parent's or children's "
                             f"parts, so joint {j} has no ring of vertices")
        reg[j, ring] = 1.0 / len(ring)
    return reg


def initial_model(template: BodyModel, segmentation=None, steps: int = 8,
                  influences: int = 4, name: str = "initial") -> BodyModel:
    """The degraded start of training: `template`'s mesh, shape space and tree with
    weights diffused from the segmentation, the ring-average regressor and no pose
    blend shapes. segmentation: N part indices (default: each vertex's dominant joint)."""
    seg = _segmentation(template, segmentation)
    edges = mesh_edges(template.faces, template.v_template)
    return BodyModel(
        v_template=template.v_template, shapedirs=template.shapedirs,
        posedirs=np.zeros_like(template.posedirs),
        J_regressor=ring_regressor(seg, edges, template.parents),
        weights=diffused_weights(seg, edges, template.n_joints, steps, influences),
        parents=template.parents, faces=template.faces, joint_names=template.joint_names, name=name)


def _segmentation(model, segmentation):
    if segmentation is None:
        return np.argmax(model.weights, axis=1)
    seg = np.asarray(segmentation)
    if seg.shape != (model.n_verts,) or seg.dtype.kind not in "iu":
        raise ValueError(f"segmentation must be {model.n_verts} integer part indices, got shape "
                         f"{seg.shape} dtype {seg.dtype}")
    if seg.min() < 0 or seg.max() >= model.n_joints:
        raise ValueError(f"segmentation must index joints 0..{model.n_joints - 1}, got "
                         f"{seg.min()}..{seg.max()}")
    return seg.astype(np.int64)


# --- the linear model given the poses ---------------------------------------------------

def pose_features(rot):
    """B×P: (R_k − I) row-major for joints 1..K−1, the pose blend shapes' input."""
    return (rot[:, 1:] - np.eye(3)).reshape(len(rot), -1)


def world_rotations(parents, rot):
    """B×K×3×3 world rotations of B×K×3×3 local ones (parents precede children)."""
    world = rot.copy()
    for j in range(1, len(parents)):
        world[:, j] = world[:, parents[j]] @ rot[:, j]
    return world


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


def _apply(mats, vecs):
    """Per-vertex 3×3 products: b×N×3×3 times b×N×3."""
    return np.einsum("bnij,bnj->bni", mats, vecs)


def _per_vertex(weights, per_joint):
    """Σ_k w_ik x_k for every vertex: N×K weights, b×K×D per-joint values -> b×N×D."""
    return np.einsum("nk,bkd->bnd", weights, per_joint, optimize=True)


class _Chunk:
    """A block of registrations under fixed poses: everything the linear step reads."""

    def __init__(self, parents, weights, rot, trans, target, subj):
        b, k = len(rot), len(parents)
        world = world_rotations(parents, rot)
        self.jac = joint_jacobian(parents, world).reshape(b, 3 * k, 3 * k)
        self.feat = pose_features(rot)
        self.offset = target - trans[:, None]  # the mesh the model must give before trans
        self.subj, self.world = subj, world
        self.reweight(weights)

    def reweight(self, weights):
        """Blend Σ_k w_ik R_k (b×N×3×3) for new skinning weights; the rest is 𝒲-free."""
        b, k = self.world.shape[:2]
        self.blend = _per_vertex(weights, self.world.reshape(b, k, 9)).reshape(b, -1, 3, 3)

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
        return _apply(self.blend, rest) + _per_vertex(weights, t)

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


def _chunk_slices(n_items, n_verts, n_joints):
    size = max(1, int(CHUNK_BYTES // (8 * (n_verts * 12 + 9 * n_joints * n_joints))))
    return [slice(s, min(s + size, n_items)) for s in range(0, n_items, size)]


def _chunks(parents, weights, rot, trans, target, subj):
    return [_Chunk(parents, weights, rot[sl], trans[sl], target[sl], subj[sl])
            for sl in _chunk_slices(len(rot), target.shape[1], len(parents))]


def joint_blocks(parents, rot, subj, gram, n_subjects):
    """S×3K×3K: Σ over each subject's registrations of Cᵀ gram C (C the joint Jacobian of
    its pose), the preconditioner's Ĵ blocks; O(R·K³), once a solve, on the host."""
    k = len(parents)
    out = np.zeros((n_subjects, 3 * k, 3 * k))
    for sl in _chunk_slices(len(rot), 0, k):
        jac = joint_jacobian(parents, world_rotations(parents, rot[sl])).reshape(-1, 3 * k, 3 * k)
        np.add.at(out, subj[sl], np.swapaxes(jac, 1, 2) @ gram @ jac)
    return out


class NumpyData:
    """The data term E_D over every registration under fixed poses, in float64 NumPy
    chunks (`_Chunk`): the specification of the device's (training_warp.WarpData).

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
        self.feat = pose_features(rot)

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


def _warp_data():
    from .data_warp import WarpData
    return WarpData


# backend name: its data term's class (imported when asked for)
DATA_TERMS = {"numpy": lambda: NumpyData, "warp": _warp_data}


@dataclass
class _Priors:
    """What the regularisers read."""

    sym: np.ndarray        # N vertex symmetry map
    joint_sym: np.ndarray  # K joint symmetry map
    plane: float           # x of the sagittal plane
    regressor: np.ndarray  # 𝒥_I K×N
    weights: np.ndarray    # 𝒲_I N×K
    lam: Lambdas


_MIRROR = np.array([-1.0, 1.0, 1.0])


def _mirror_residual(x, sym, plane):
    """x − U(x) for S×M×3 points: U mirrors x[sym] across the plane x = plane."""
    return x - (x[:, sym] * _MIRROR + np.array([2 * plane, 0.0, 0.0]))


def _mirror_adjoint(r, sym):
    out = r.copy()
    np.subtract.at(out, (slice(None), sym), r * _MIRROR)
    return out


def _reg_residuals(pri: _Priors, templates, joints, posedirs, linear: bool):
    """Weighted residuals of λ_Y E_Y, λ_J E_J, λ_P E_P; `linear` drops the constant part
    (the mirror plane's offset), giving the map applied to a step."""
    lam = pri.lam
    plane = 0.0 if linear else pri.plane  # U(x) = M x[sym] + 2·plane·e_x
    sym_t = _mirror_residual(templates, pri.sym, plane)
    sym_j = _mirror_residual(joints, pri.joint_sym, plane)
    near = np.einsum("kn,snc->skc", pri.regressor, templates) - joints
    return (np.sqrt(lam.Y) * sym_t, np.sqrt(lam.Y * lam.U) * sym_j, np.sqrt(lam.J) * near,
            np.sqrt(lam.P) * posedirs)


def _reg_adjoint(pri: _Priors, r_t, r_j, r_near, r_p):
    lam = pri.lam
    d_t = np.sqrt(lam.Y) * _mirror_adjoint(r_t, pri.sym)
    d_t += np.sqrt(lam.J) * np.einsum("kn,skc->snc", pri.regressor, r_near)
    d_j = np.sqrt(lam.Y * lam.U) * _mirror_adjoint(r_j, pri.joint_sym) - np.sqrt(lam.J) * r_near
    return d_t, d_j, np.sqrt(lam.P) * r_p


def energies(data, pri: _Priors, weights, templates, joints, posedirs):
    """The energy terms (unweighted, as the paper writes them) and the total."""
    e_d = float(data.frame_errors(weights, templates, joints, posedirs).sum())
    r_t, r_j, r_near, r_p = _reg_residuals(pri, templates, joints, posedirs, linear=False)
    lam = pri.lam
    e_y = float((r_t ** 2).sum() + (r_j ** 2).sum()) / lam.Y
    e_j = float((r_near ** 2).sum()) / lam.J
    e_p = float((r_p ** 2).sum()) / lam.P
    e_w = float(((weights - pri.weights) ** 2).sum())
    total = e_d + lam.Y * e_y + lam.J * e_j + lam.P * e_p + lam.W * e_w
    return {"E_D": e_d, "E_Y": e_y, "E_J": e_j, "E_P": e_p, "E_W": e_w, "E": total}


def solve_linear(data, pri: _Priors, weights, templates, joints, posedirs, n_subjects,
                 candidates=None, max_iterations: int = 200, tolerance: float = 1e-5):
    """(T̂, Ĵ, 𝒫) minimising E given the poses and 𝒲: conjugate gradients on the normal
    equations, preconditioned as the module docstring says. `data` is a data term
    (`NumpyData`'s protocol): the products with the data's normal matrix run there, the
    vectors and the regularisers here.

    With `candidates` (N×C), also a step in 𝒲 on those joints, Σ_c δw_ic = 0: the
    Gauss-Newton step of the bilinear (𝒲, T̂ + 𝒫f) problem, linearised at `weights`. A
    weight change δw at a vertex moves it by δw (R_k − R_parent) x, first order in the
    pose features exactly as 𝒫 does, so 𝒲 and 𝒫 lie along one shallow valley that
    alternating exact block solves crawl down (measured: W error 0.105 -> 0.097 in 8
    alternations with the true poses); the joint step crosses it. Its 𝒲 may leave the
    simplex: `solve_weights` projects it back exactly.
    Returns (T̂, Ĵ, 𝒫, 𝒲 or None, iterations)."""
    lam = pri.lam
    s, k = n_subjects, weights.shape[1]
    with_w = candidates is not None
    # vertex positions per candidate joint at the linearisation point: the map of a
    # weight step (kept by the data term for the whole solve)
    points = data.candidate_points(candidates, templates, joints, posedirs) if with_w else None
    w_now = np.take_along_axis(weights, candidates, 1) if with_w else None

    def on_simplex(dw):
        return dw - dw.mean(axis=1, keepdims=True)  # keeps Σ_c w_ic = 1

    def regulariser(d, linear):
        out = list(_reg_adjoint(pri, *_reg_residuals(pri, *d[:3], linear=linear)))
        if with_w:
            out.append(lam.W * (d[3] if linear else d[3] - np.take_along_axis(pri.weights, candidates, 1)))
        return out

    def finish(out):
        if with_w:
            out[3] = on_simplex(out[3])
        return out

    def hessian(d):
        out = data.normal_product(weights, d, points)
        for o, a in zip(out, regulariser(d, True)):
            o += a
        return finish(out)

    # gradient at the current point
    here = [templates, joints, posedirs] + ([w_now] if with_w else [])
    grad = data.gradient(weights, templates, joints, posedirs, points)
    for g, a in zip(grad, regulariser(here, False)):
        g += a
    grad = finish(grad)

    # Preconditioner: the exact Hessian when every blend Σ_k w_ik R_k is a rotation.
    feat, subj = data.feat, data.subj
    onehot = np.zeros((s, len(subj)))
    onehot[subj, np.arange(len(subj))] = 1.0
    counts = onehot.sum(1)
    n_p = feat.shape[1]
    h_tp = np.zeros((s + n_p, s + n_p))
    h_tp[:s, :s] = np.diag(counts + 2 * lam.Y)
    h_tp[:s, s:] = onehot @ feat
    h_tp[s:, :s] = h_tp[:s, s:].T
    h_tp[s:, s:] = feat.T @ feat + lam.P * np.eye(n_p)
    inv_tp = np.linalg.inv(h_tp)
    gram = np.kron(weights.T @ weights, np.eye(3))
    h_j = joint_blocks(data.parents, data.rot, subj, gram, s)
    h_j += (lam.J + 2 * lam.Y * lam.U) * np.eye(3 * k)
    inv_j = np.linalg.inv(h_j)
    if with_w:  # and the exact per-vertex C×C block of 𝒲 alone
        h_w = data.weight_moments(points)[0]
        inv_w = np.linalg.inv(h_w + (lam.W + 1e-12) * np.eye(candidates.shape[1]))

    def precondition(r):
        rt, rj, rp = r[:3]
        n = rt.shape[1]
        stacked = np.concatenate([rt.reshape(s, -1).T, rp], axis=1) @ inv_tp  # 3N×(S+P)
        out = [stacked[:, :s].T.reshape(s, n, 3), (inv_j @ rj.reshape(s, -1, 1)).reshape(s, k, 3),
               stacked[:, s:]]
        if with_w:
            out.append(on_simplex(np.einsum("nkl,nl->nk", inv_w, on_simplex(r[3]))))
        return out

    def dot(a, b):
        return sum(float(np.vdot(x, y)) for x, y in zip(a, b))

    x = [np.zeros_like(a) for a in here]
    r = [-g for g in grad]
    z = precondition(r)
    p = [a.copy() for a in z]
    rz = dot(r, z)
    start = rz
    it = 0
    while it < max_iterations and rz > tolerance ** 2 * start and rz > 0:
        hp = hessian(p)
        alpha = rz / dot(p, hp)
        x = [a + alpha * b for a, b in zip(x, p)]
        r = [a - alpha * b for a, b in zip(r, hp)]
        z = precondition(r)
        rz_new = dot(r, z)
        p = [a + rz_new / rz * b for a, b in zip(z, p)]
        rz = rz_new
        it += 1
    stepped = None
    if with_w:
        stepped = np.zeros_like(weights)
        np.put_along_axis(stepped, candidates, w_now + x[3], 1)
    return templates + x[0], joints + x[1], posedirs + x[2], stepped, it


# --- skinning weights -------------------------------------------------------------------

def candidate_joints(prior_weights, influences: int):
    """N×C joints each vertex may be skinned to: its largest prior weights."""
    return np.argsort(-prior_weights, axis=1, kind="stable")[:, :influences]


def solve_weights(data, candidates, prior, lam_w, templates, posedirs, joints):
    """𝒲 minimising E_D + λ_W ‖𝒲 − 𝒲_I‖² per vertex over its candidate joints, w >= 0,
    Σ w = 1: the equality-constrained optimum on every support, the best feasible kept."""
    n, c = candidates.shape
    h, g = data.weight_moments(data.candidate_points(candidates, templates, joints, posedirs))
    w_prior = np.take_along_axis(prior, candidates, 1)
    h += lam_w * np.eye(c)
    g += lam_w * w_prior
    best = np.full(n, np.inf)
    out = np.zeros((n, c))
    for mask in range(1, 1 << c):
        on = np.array([(mask >> i) & 1 for i in range(c)], dtype=bool)
        m = on.sum()
        kkt = np.zeros((n, m + 1, m + 1))
        kkt[:, :m, :m] = h[:, on][:, :, on]
        kkt[:, :m, m] = kkt[:, m, :m] = 1.0
        rhs = np.concatenate([g[:, on], np.ones((n, 1))], axis=1)
        w = np.linalg.solve(kkt, rhs[..., None])[..., :m, 0]
        full = np.zeros((n, c))
        full[:, on] = w
        value = 0.5 * np.einsum("nk,nkl,nl->n", full, h, full) - (g * full).sum(1)
        better = (w.min(axis=1) >= -1e-12) & (value < best)
        best[better] = value[better]
        out[better] = full[better]
    out = np.maximum(out, 0)
    weights = np.zeros_like(prior)
    np.put_along_axis(weights, candidates, out / out.sum(1, keepdims=True), 1)
    return weights


def model_step(data, pri: _Priors, candidates, weights, templates, joints, posedirs, n_subjects,
               max_cg: int = 200):
    """One descent step of E in (T̂, Ĵ, 𝒫, 𝒲) with the poses fixed: the joint
    Gauss-Newton step (`solve_linear` with candidates) and the exact 𝒲 projection after
    it, kept if it lowers E; else the exact block solves one after the other ((T̂, Ĵ, 𝒫)
    given 𝒲, then 𝒲 given them), which never raise it. The data term ends reweighted.
    Returns (𝒲, T̂, Ĵ, 𝒫, energies, CG iterations, whether the joint step was kept)."""
    before = energies(data, pri, weights, templates, joints, posedirs)["E"]
    t, j, p, _, cg = solve_linear(data, pri, weights, templates, joints, posedirs, n_subjects,
                                  candidates=candidates, max_iterations=max_cg)
    w = solve_weights(data, candidates, pri.weights, pri.lam.W, t, p, j)
    data.reweight(w)
    e = energies(data, pri, w, t, j, p)
    if e["E"] <= before:
        return w, t, j, p, e, cg, True
    data.reweight(weights)
    t, j, p, _, cg_block = solve_linear(data, pri, weights, templates, joints, posedirs, n_subjects,
                                        max_iterations=max_cg)
    w = solve_weights(data, candidates, pri.weights, pri.lam.W, t, p, j)
    data.reweight(w)
    return w, t, j, p, energies(data, pri, w, t, j, p), cg + cg_block, False


# --- joint regressor --------------------------------------------------------------------

def nnls(a, b, max_iterations: int | None = None):
    """min ‖a x − b‖, x >= 0 (Lawson-Hanson active set)."""
    m, n = a.shape
    x = np.zeros(n)
    passive = np.zeros(n, dtype=bool)
    w = a.T @ (b - a @ x)
    for _ in range(max_iterations or 3 * n):
        if passive.all() or w[~passive].max() <= 1e-12:
            break
        passive[np.argmax(np.where(passive, -np.inf, w))] = True
        while True:
            z = np.zeros(n)
            z[passive] = np.linalg.lstsq(a[:, passive], b, rcond=None)[0]
            if z[passive].min() > 0:
                break
            neg = passive & (z <= 0)
            alpha = np.min(x[neg] / (x[neg] - z[neg]))
            x = x + alpha * (z - x)
            passive &= x > 1e-12
            x[~passive] = 0
        x = z
        w = a.T @ (b - a @ x)
    return x


def learn_regressor(templates, joints, candidates: int = 64):
    """Sparse non-negative 𝒥 (K×N): per joint, NNLS over the `candidates` vertices of
    the mean template nearest its mean rest joint, reproducing every subject's joint
    from its template, with a sum-to-one row (a regressor that moves with the body)."""
    s, n = templates.shape[:2]
    k = joints.shape[1]
    mean_t, mean_j = templates.mean(0), joints.mean(0)
    reg = np.zeros((k, n))
    for j in range(k):
        near = np.argsort(((mean_t - mean_j[j]) ** 2).sum(1))[:candidates]
        a = np.vstack([templates[:, near].transpose(0, 2, 1).reshape(3 * s, -1),
                       SUM_ROW_WEIGHT * np.ones((1, len(near)))])
        b = np.append(joints[:, j].ravel(), SUM_ROW_WEIGHT)
        w = nnls(a, b)
        reg[j, near] = w / w.sum()
    return reg


# --- shape training ---------------------------------------------------------------------

def pose_normalise(model: BodyModel, vertices, rot, trans):
    """T_j = argmin_T ‖W(T + B_P(θ_j), 𝒥T, θ_j, 𝒲) + trans_j − V_j‖²: exact (the map is
    square and invertible): per vertex T = A⁻¹(y − 𝒲 C z) with the rest joints z = 𝒥T
    from (I + 𝒥A⁻¹𝒲C) z = 𝒥A⁻¹y, 3K unknowns. vertices B×N×3, rot B×K×3×3, trans B×3;
    returns B×N×3."""
    w = model.weights.astype(np.float64)
    reg = model.J_regressor.astype(np.float64)
    posedirs = model.posedirs.astype(np.float64).reshape(-1, model.n_pose_features)
    support = np.flatnonzero(np.abs(reg).sum(0))
    vertices = np.asarray(vertices, np.float64)
    k = model.n_joints
    out = np.empty_like(vertices)
    for sl in _chunk_slices(len(rot), vertices.shape[1], k):
        c = _Chunk(model.parents, w, rot[sl], trans[sl], vertices[sl], np.zeros(len(rot[sl]), np.int64))
        b, n = c.offset.shape[:2]
        inv = np.linalg.inv(c.blend)  # b×N×3×3
        y = c.offset - _apply(c.blend, (c.feat @ posedirs.T).reshape(b, n, 3))
        ay = _apply(inv, y)
        # 𝒥 A⁻¹ (𝒲 ⊗ I): only the regressor's support vertices enter
        ri = np.einsum("kn,bnac,nl->bkalc", reg[:, support], inv[:, support], w[support],
                       optimize=True).reshape(b, 3 * k, 3 * k)
        rhs = np.einsum("kn,bnc->bkc", reg[:, support], ay[:, support]).reshape(b, -1, 1)
        z = np.linalg.solve(np.eye(3 * k) + ri @ c.jac, rhs)
        skin_t = _per_vertex(w, (c.jac @ z).reshape(b, k, 3))
        out[sl] = ay - _apply(inv, skin_t)
    return out


def principal_components(x, n: int, seed: int = 0):
    """(singular values n, right singular vectors n×D) of the centred rows x (R×D):
    a direct SVD when small, else a randomised range finder with power iterations
    (O(R·D·n) a pass), accurate to float64 round-off for the leading components."""
    rank = min(x.shape)
    width = n + 10
    if rank <= 4 * width:
        _, sing, vt = np.linalg.svd(x, full_matrices=False)
        return sing[:n], vt[:n]
    q = np.linalg.qr(x @ np.random.default_rng(seed).normal(size=(x.shape[1], width)))[0]
    for _ in range(6):
        q = np.linalg.qr(x @ np.linalg.qr(x.T @ q)[0])[0]
    _, sing, vt = np.linalg.svd(q.T @ x, full_matrices=False)
    return sing[:n], vt[:n]


def shape_space(rest_meshes, n_betas: int):
    """T̄ (N×3), 𝒮 (N×3×n, unit-variance betas) and the variance each component
    explains (fractions of the total), from pose-normalised meshes B×N×3."""
    b, n = rest_meshes.shape[:2]
    n_betas = min(n_betas, b - 1)
    if n_betas < 1:
        raise ValueError(f"shape training needs at least 2 rest meshes, got {b}")
    mean = rest_meshes.mean(0)
    centred = (rest_meshes - mean).reshape(b, -1)
    sing, vt = principal_components(centred, n_betas)
    std = sing / np.sqrt(b - 1)
    total = float((centred ** 2).sum())
    explained = (sing ** 2 / total) if total > 0 else np.zeros_like(sing)
    return mean, (vt * std[:, None]).T.reshape(n, 3, n_betas), explained


# --- the training loop ------------------------------------------------------------------

def _subject_model(template, joints, posedirs, weights, parents, faces, names) -> BodyModel:
    """A model whose rest mesh is `template` and whose rest joints are exactly `joints`:
    its regressor j (tᵀt)⁻¹ tᵀ maps this template to these joints (fitting reads joints
    only through the regressor applied to the template)."""
    n = len(template)
    reg = joints @ np.linalg.solve(template.T @ template, template.T)
    return BodyModel(v_template=template, shapedirs=np.zeros((n, 3, 1)),
                     posedirs=posedirs.reshape(n, 3, -1), J_regressor=reg, weights=weights,
                     parents=parents, faces=faces, joint_names=names, name="subject")


def _groups(subjects):
    """Sorting order, the sorted subjects' index (0..S−1), their ids, and the start/count
    table the fitter shares shape over."""
    ids, inverse = np.unique(np.asarray(subjects), return_inverse=True)
    order = np.argsort(inverse, kind="stable")
    counts = np.bincount(inverse, minlength=len(ids))
    table = np.stack([np.cumsum(counts) - counts, counts], axis=1)
    return order, inverse[order], ids, table


def _rotations(result, k):
    return rodrigues(result.pose.reshape(len(result.pose), k, 3))


def evaluate(model, vertices, subjects, fit_iterations: int = HELD_OUT_FIT_ITERATIONS) -> dict:
    """Error of `model` on registrations: each subject's frames fitted with one shape
    (`smplgpu.fitting.fit`), then the fitted meshes' distance to `vertices` (mm)."""
    vertices = _check_registrations("held_out vertices", vertices, model.n_verts)
    subjects = _check_subjects("held_out subjects", subjects, len(vertices))
    order, _, _, table = _groups(subjects)
    result = fit(model, vertices[order], sequences=table, iterations=fit_iterations)
    return {"frames": int(len(vertices)), "mean_mm": float(result.error.mean() * 1e3),
            "max_mm": float(result.max_error.max() * 1e3)}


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
    c = _Chunk(model.parents, w, rot, trans, np.zeros_like(shaped), np.arange(b))
    posedirs = model.posedirs.astype(np.float64).reshape(-1, model.n_pose_features)
    return c.forward(w, shaped, joints, posedirs) + trans[:, None]


def _check_registrations(name, vertices, n_verts):
    try:
        arr = np.asarray(vertices, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise TypeError(f"{name} must be a numeric R×{n_verts}×3 array, got {type(vertices).__name__}") from e
    if arr.ndim != 3 or arr.shape[1:] != (n_verts, 3) or len(arr) == 0:
        raise ValueError(f"{name} must be R×{n_verts}×3 with R >= 1 (the model's topology), "
                         f"got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} holds NaN or Inf")
    _check_extent(name, arr)
    return arr


def _check_extent(name, vertices):
    """ValueError unless every coordinate is finite and within MAX_COORDINATE."""
    with np.errstate(invalid="ignore"):
        extent = float(np.abs(vertices).max())
    if not extent <= MAX_COORDINATE:
        raise ValueError(f"{name} reach {extent:.3g}: beyond {MAX_COORDINATE:g} m (or not finite); "
                         "registrations are bodies in metres")


def _check_subjects(name, subjects, n):
    arr = np.asarray(subjects)
    if arr.shape != (n,):
        raise ValueError(f"{name} must give one id per registration ({n}), got shape {arr.shape}")
    return arr


def train(registrations, subjects, init, *, shapes=None, held_out=None, segmentation=None,
          symmetry=None, n_betas: int = 10, iterations: int = 4, influences: int = 4,
          lambdas: Lambdas = Lambdas(), fit_iterations: int = 3, fit_vertices: int | None = None,
          regressor_candidates: int = 64, shape_rounds: int = 2, diffusion_steps: int = 8,
          max_cg: int = 40, scale_lambdas: bool = True, backend: str = "numpy", device: str | None = None,
          progress: bool = False, name: str = "trained") -> TrainResult:
    """Learn a body model from registrations (the SMPL paper's Section 4).

    registrations: R×N×3 multi-pose set, metres, in `init`'s topology
    subjects:      R ids (any sortable values): which subject each registration shows
    init:          BodyModel or anything `load_model` takes: template mesh, kinematic tree,
                   faces, shape space for the first fit, and the starting 𝒲, 𝒫, 𝒥
                   (`initial_model(template)` gives the paper's degraded start)
    shapes:        M×N×3 multi-shape set (one body each) for T̄ and 𝒮; None: the PCA of
                   the pose subjects' templates (n_betas <= S − 1)
    held_out:      (vertices, subjects) reported on for `init` and the learned model
    segmentation:  N part indices for 𝒲_I and 𝒥_I (default: init's dominant joints)
    symmetry:      N vertex symmetry map (default: `symmetry_map(init.v_template)`)
    influences:    candidate joints per vertex for 𝒲 (the largest of 𝒲_I)
    fit_vertices:  fit poses on this many evenly spread vertices (None: all)
    max_cg:        conjugate-gradient iterations per model step; each step starts from
                   the last one's solution, so a few tens suffice (477 vertices, 10 × 40
                   poses, 4 iterations: 40 or 200 give the same held-out error to 1 µm,
                   in a quarter of the time)
    scale_lambdas: weigh the regularisers against the data as the paper's λs do for its
                   1786 × 6890 registration vertices (`Lambdas.scaled`); False: as given
    backend:       where the model step's per-registration work runs: "numpy" (float64,
                   the reference) or "warp" (float64 Warp kernels on `device`: "cuda",
                   "cuda:N" or "cpu"; None: the first CUDA device, else the CPU). The
                   pose fits run on `smplgpu.fit`'s "auto" backend either way
    Returns a TrainResult (model, JSON-ready report, per-subject T̂ and Ĵ).
    """
    started = time.perf_counter()
    init = load_model(init)
    if not isinstance(lambdas, Lambdas):
        raise TypeError(f"lambdas must be a Lambdas, got {type(lambdas).__name__}")
    if not isinstance(backend, str) or backend not in DATA_TERMS:
        raise ValueError(f"backend must be one of {tuple(DATA_TERMS)}, got {backend!r}")
    data_term = DATA_TERMS[backend]()
    device = data_term.check_device(device)
    for arg, value, low in (("iterations", iterations, 1), ("n_betas", n_betas, 1),
                            ("influences", influences, 1), ("fit_iterations", fit_iterations, 0),
                            ("regressor_candidates", regressor_candidates, 1),
                            ("shape_rounds", shape_rounds, 1), ("diffusion_steps", diffusion_steps, 0),
                            ("max_cg", max_cg, 1)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
            raise ValueError(f"{arg} must be an integer >= {low}, got {value!r}")
    if influences > min(init.n_joints, 8):
        raise ValueError(f"influences must be <= {min(init.n_joints, 8)} (2^C supports are solved), "
                         f"got {influences}")
    n, k = init.n_verts, init.n_joints
    verts = _check_registrations("registrations", registrations, n)
    subjects = _check_subjects("subjects", subjects, len(verts))
    if shapes is not None:
        shapes = _check_registrations("shapes", shapes, n)
    # what the end of training needs, checked before its hours of work
    if shapes is None and len(np.unique(subjects)) < 2:
        raise ValueError("shape training from the pose subjects needs at least 2 subjects, got 1; "
                         "pass shapes (--shapes), a multi-shape set of >= 2 meshes")
    if shapes is not None and len(shapes) < 2:
        raise ValueError(f"shapes must hold at least 2 meshes (one body each), got {len(shapes)}")
    if held_out is not None:
        if not (isinstance(held_out, (tuple, list)) and len(held_out) == 2):
            raise TypeError(f"held_out must be a (vertices, subjects) pair, got {type(held_out).__name__}")
        held_verts = _check_registrations("held_out vertices", held_out[0], n)
        held_out = (held_verts, _check_subjects("held_out subjects", held_out[1], len(held_verts)))
    if symmetry is None:
        sym, plane, sym_error = symmetry_map(init.v_template)
        if sym_error > SYMMETRY_TOLERANCE:
            raise ValueError(f"init's template is not symmetric: a mirrored vertex lies "
                             f"{sym_error * 1e3:.1f} mm from the nearest vertex (> "
                             f"{SYMMETRY_TOLERANCE * 1e3:.0f} mm); pass symmetry=")
    else:
        sym = np.asarray(symmetry)
        if sym.shape != (n,) or sym.dtype.kind not in "iu" or sym.min() < 0 or sym.max() >= n:
            raise ValueError(f"symmetry must be {n} vertex indices in 0..{n - 1}, got shape "
                             f"{sym.shape} dtype {sym.dtype}")
        sym = sym.astype(np.int64)
        plane = float((init.v_template[:, 0] + init.v_template[sym, 0]).mean() / 2)
    fit_idx = None
    if fit_vertices is not None:
        if not 1 <= fit_vertices <= n:
            raise ValueError(f"fit_vertices must be in 1..{n} or None, got {fit_vertices!r}")
        fit_idx = np.unique(np.linspace(0, n - 1, fit_vertices).round().astype(np.int64))

    seg = _segmentation(init, segmentation)
    edges = mesh_edges(init.faces, init.v_template)
    prior_w = diffused_weights(seg, edges, k, diffusion_steps, influences)
    prior_j = ring_regressor(seg, edges, init.parents)
    lam = lambdas.scaled(verts.shape[0] * n) if scale_lambdas else lambdas
    pri = _Priors(sym=sym, joint_sym=joint_symmetry(init.joint_names, init.J_template, 0, plane),
                  plane=plane, regressor=prior_j, weights=prior_w, lam=lam)
    candidates = candidate_joints(prior_w, influences)

    order, subj, ids, table = _groups(subjects)
    verts = verts[order]
    n_subj = len(ids)
    # The start: poses and one shape per subject from init's own model.
    first = fit(init, verts, sequences=table, iterations=fit_iterations)
    betas = first.betas[table[:, 0]]
    templates = init.v_template.astype(np.float64) + np.einsum(
        "ncs,bs->bnc", init.shapedirs.astype(np.float64), betas)
    joints = np.einsum("kn,snc->skc", init.J_regressor.astype(np.float64), templates)
    weights = init.weights.astype(np.float64)
    posedirs = init.posedirs.astype(np.float64).reshape(-1, init.n_pose_features)
    rot, trans = _rotations(first, k), first.trans

    data = data_term(init.parents, weights, rot, trans, verts, subj, n_subj, device)
    history = []
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=iterations, desc="train", unit="it")
    for it in range(iterations):
        tick = time.perf_counter()
        if it:
            before = data.frame_errors(weights, templates, joints, posedirs)
            old_rot, old_trans = rot.copy(), trans.copy()
            for s, (start, count) in enumerate(table):
                sl = slice(start, start + count)
                model_s = _subject_model(templates[s], joints[s], posedirs, weights, init.parents,
                                         init.faces, init.joint_names)
                target = verts[sl] if fit_idx is None else verts[sl][:, fit_idx]
                r = fit(model_s, target, betas=np.zeros(1), iterations=fit_iterations,
                        vertex_indices=fit_idx)
                rot[sl], trans[sl] = _rotations(r, k), r.trans
            # A fit that lands in a worse local minimum keeps the frame's previous pose,
            # so the pose step never raises E_D (block descent stays monotone).
            data = data_term(init.parents, weights, rot, trans, verts, subj, n_subj, device)
            after = data.frame_errors(weights, templates, joints, posedirs)
            worse = after > before
            rot[worse], trans[worse] = old_rot[worse], old_trans[worse]
            if worse.any():
                data = data_term(init.parents, weights, rot, trans, verts, subj, n_subj, device)
        t_pose = time.perf_counter() - tick
        weights, templates, joints, posedirs, e, cg, joint = model_step(
            data, pri, candidates, weights, templates, joints, posedirs, n_subj, max_cg)
        row = {"iteration": it + 1, **e, "rms_mm": float(np.sqrt(e["E_D"] / (len(verts) * n)) * 1e3),
               "cg_iterations": cg, "joint_step": joint, "seconds_pose": t_pose,
               "seconds_model": time.perf_counter() - tick - t_pose,
               "seconds": time.perf_counter() - tick}
        history.append(row)
        if bar is not None:
            bar.set_postfix(E_D=f"{e['E_D']:.3g}", E_Y=f"{e['E_Y']:.3g}", E_J=f"{e['E_J']:.3g}",
                            E_P=f"{e['E_P']:.3g}", E_W=f"{e['E_W']:.3g}", rms_mm=f"{row['rms_mm']:.2f}")
            bar.update()
    if bar is not None:
        bar.close()

    regressor = learn_regressor(templates, joints, regressor_candidates)
    reg_error = np.linalg.norm(np.einsum("kn,snc->skc", regressor, templates) - joints, axis=-1)

    posedirs3 = posedirs.reshape(n, 3, -1)
    shape_report = []
    if shapes is None:
        mean, shapedirs, explained = shape_space(templates, n_betas)
        shape_report.append({"source": "pose subjects", "meshes": n_subj,
                             "explained": explained.tolist()})
    else:
        # The paper poses every body with the mean template; a body far from it (the
        # free body's first component alone is 65 mm rms) is then posed wrongly and its
        # pose-normalised mesh carries the error into 𝒮. So round 1 poses with the pose
        # subjects' own shape space (PCA of T̂) and every later round with the one just
        # learned; with a single pose subject, round 1 is the paper's mean template.
        mean, shapedirs = (shape_space(templates, n_betas)[:2] if n_subj > 1
                           else (templates.mean(0), None))
        for rnd in range(shape_rounds):
            model_r = BodyModel(v_template=mean, shapedirs=np.zeros((n, 3, 1)) if shapedirs is None else shapedirs,
                                posedirs=posedirs3, J_regressor=regressor, weights=weights,
                                parents=init.parents, faces=init.faces, joint_names=init.joint_names)
            r = (fit(model_r, shapes, betas=np.zeros(1), iterations=fit_iterations) if shapedirs is None
                 else fit(model_r, shapes, share_betas=False, iterations=fit_iterations))
            rest = pose_normalise(model_r, shapes, _rotations(r, k), r.trans)
            mean, shapedirs, explained = shape_space(rest, n_betas)
            shape_report.append({"round": rnd + 1, "meshes": int(len(shapes)),
                                 "pose_fit_mean_mm": float(r.error.mean() * 1e3),
                                 "explained": explained.tolist()})
    model = BodyModel(v_template=mean, shapedirs=shapedirs, posedirs=posedirs3, J_regressor=regressor,
                      weights=weights, parents=init.parents, faces=init.faces,
                      joint_names=init.joint_names, name=name)

    report = {
        "sizes": {"registrations": int(len(verts)), "subjects": int(n_subj), "vertices": n, "joints": k,
                  "pose_features": int(posedirs.shape[1]), "influences": influences,
                  "shapes": 0 if shapes is None else int(len(shapes)), "betas": int(model.n_betas)},
        "lambdas": asdict(lambdas), "lambdas_used": asdict(lam),
        "symmetry": {"plane_x": plane},
        "start": {"fit_mean_mm": float(first.error.mean() * 1e3)},
        "iterations": history,
        "regressor": {"nonzeros_per_joint": (regressor > 0).sum(1).tolist(),
                      "joint_error_mean_mm": float(reg_error.mean() * 1e3),
                      "joint_error_max_mm": float(reg_error.max() * 1e3)},
        "shape": shape_report,
        "model_step": {"backend": backend, "device": None if device is None else str(device),
                       "device_bytes": int(data.device_bytes)},
    }
    if held_out is not None:
        report["held_out"] = {"initial": evaluate(init, *held_out), "trained": evaluate(model, *held_out)}
    report["seconds"] = time.perf_counter() - started
    return TrainResult(model=model, report=report, templates=templates, joints=joints, subjects=ids)


def write_report(report: dict, path) -> None:
    """The training report as JSON (atomic)."""
    text = json.dumps(report, indent=2).encode()
    atomic_write(os.fspath(path), lambda f: f.write(text))


# --- command line -----------------------------------------------------------------------

def add_train_command(subparsers) -> None:
    """`smplgpu train REGISTRATIONS... -o MODEL.npz --init MODEL ...` on an argparse
    subparsers object (cli.build_parser's)."""
    d = Lambdas()
    p = subparsers.add_parser(
        "train", help="learn a body model from registrations (SMPL paper, Sec. 4)",
        description="Each REGISTRATIONS path is one subject's multi-pose registrations: a "
        "vertex cache (NPY, PC2, MDD, USD) or a folder of OBJ/PLY frames, all in --init's "
        "topology. --shapes caches hold the multi-shape set (every frame a different body). "
        "Writes the model (smplx's .npz layout) and a JSON report.")
    p.add_argument("registrations", nargs="+", metavar="REGISTRATIONS", help="one cache per subject")
    p.add_argument("-o", "--output", required=True, help="model .npz to write")
    p.add_argument("--init", required=True,
                   help="model giving the template, faces, kinematic tree and start (file or 'default')")
    p.add_argument("--degrade", action="store_true",
                   help="start from --init's template with diffused weights, ring regressor, no 𝒫")
    p.add_argument("--shapes", nargs="+", default=None, metavar="CACHE", help="multi-shape set")
    p.add_argument("--held-out", nargs="+", default=None, metavar="CACHE",
                   help="one cache per subject, reported on, never trained on")
    p.add_argument("--segmentation", help=".npy of N part indices (default: --init's dominant joints)")
    p.add_argument("--symmetry", help=".npy of N mirror vertex indices (default: from the template)")
    p.add_argument("--iterations", type=int, default=4)
    p.add_argument("--betas", type=int, default=10, help="shape components")
    p.add_argument("--influences", type=int, default=4, help="joints a vertex may be skinned to")
    p.add_argument("--fit-iterations", type=int, default=3)
    p.add_argument("--fit-vertices", type=int, help="fit poses on this many vertices (default all)")
    for key in ("Y", "U", "J", "P", "W"):
        p.add_argument(f"--lambda-{key.lower()}", type=float, default=getattr(d, key), help=f"λ_{key}")
    p.add_argument("--backend", default="numpy", choices=tuple(DATA_TERMS),
                   help="where the model step runs: numpy (float64 reference) or warp (float64 kernels)")
    p.add_argument("--device", help="with --backend warp: cuda, cuda:N or cpu (default: a GPU if any)")
    p.add_argument("--report", help="JSON report (default: OUTPUT with .report.json)")
    p.add_argument("--pictures", metavar="DIR",
                   help="write DIR/weights.png (dominant joint) and DIR/correctives.png (‖𝒫_i‖)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_train)


def _read_caches(paths, n_verts):
    """Each cache's vertices, NaN, Inf and coordinates beyond MAX_COORDINATE refused by file."""
    from ..formats.readers import read_cache
    caches = []
    for path in paths:
        caches.append(read_cache(path, n_verts).vertices)
        _check_extent(f"{path}: vertices", caches[-1])
    return caches


def _load_indices(option, path):
    """--segmentation / --symmetry: a .npy of indices, its header checked against the
    file's size first (np.load allocates what a header declares, from a 4 kB file too)."""
    if path is None:
        return None
    try:
        npy_file_shape(path)
        return np.load(path, allow_pickle=False)
    except ValueError as e:
        raise ValueError(f"{option} {path}: not a .npy of vertex indices ({e})") from None


def _check_outputs(args, report_path):
    """The files cmd_train writes, checked before training: never one over the other."""
    for option, path in (("--output", args.output), ("--report", report_path)):
        if os.path.isdir(path):
            raise ValueError(f"{option} {path} is a folder; give a file path")
    if os.path.realpath(args.output) == os.path.realpath(report_path):
        raise ValueError(f"--report {report_path} is the model file --output {args.output}; "
                         "the report would replace the model")


def cmd_train(args) -> int:
    report_path = args.report or os.path.splitext(args.output)[0] + ".report.json"
    _check_outputs(args, report_path)
    init = load_model(args.init)
    segmentation = _load_indices("--segmentation", args.segmentation)
    symmetry = _load_indices("--symmetry", args.symmetry)
    if args.degrade:
        # the parts come from the template as given: the diffused weights' dominant
        # joints lose small parts (toes), whose joints then have no ring
        segmentation = _segmentation(init, segmentation)
        init = initial_model(init, segmentation)
    per_subject = _read_caches(args.registrations, init.n_verts)
    verts = np.concatenate(per_subject)
    subjects = np.repeat(np.arange(len(per_subject)), [len(v) for v in per_subject])
    held_out = None
    if args.held_out:
        caches = _read_caches(args.held_out, init.n_verts)
        held_out = (np.concatenate(caches), np.repeat(np.arange(len(caches)), [len(v) for v in caches]))
    shapes = np.concatenate(_read_caches(args.shapes, init.n_verts)) if args.shapes else None
    lambdas = Lambdas(Y=args.lambda_y, U=args.lambda_u, J=args.lambda_j, P=args.lambda_p, W=args.lambda_w)
    result = train(verts, subjects, init, shapes=shapes, held_out=held_out,
                   segmentation=segmentation, symmetry=symmetry,
                   n_betas=args.betas, iterations=args.iterations, influences=args.influences,
                   lambdas=lambdas, fit_iterations=args.fit_iterations, fit_vertices=args.fit_vertices,
                   backend=args.backend, device=args.device, progress=not args.quiet,
                   name=os.path.splitext(os.path.basename(args.output))[0])
    result.model.save_npz(args.output)
    write_report(result.report, report_path)
    if args.pictures:
        from .pictures import save_corrective_picture, save_weights_picture
        os.makedirs(args.pictures, exist_ok=True)
        save_weights_picture([init, result.model], ["start", "learned"],
                             os.path.join(args.pictures, "weights.png"))
        save_corrective_picture([result.model], ["learned"], os.path.join(args.pictures, "correctives.png"))
    last = result.report["iterations"][-1]
    print(f"{result.model}: {len(verts)} registrations of {len(per_subject)} subjects, "
          f"rms {last['rms_mm']:.2f} mm after {len(result.report['iterations'])} iterations")
    if "held_out" in result.report:
        h = result.report["held_out"]
        print(f"held out: {h['trained']['mean_mm']:.2f} mm mean (initial model {h['initial']['mean_mm']:.2f} mm)")
    print(f"wrote {args.output} and {report_path}")
    return 0
