"""Fitting: vertex positions back to pose, shape and translation (`smplgpu.fit`).

Two stages, both batched over frames (the only Python loops run over joints along the
kinematic tree, or over chunks of frames to bound memory):

1. Closed form (smplfitter-style): each body part's world rotation by weighted Kabsch
   between its rest vertices and the targets, then shape and translation by linear
   least squares given those rotations (the mesh is affine in β and trans once the
   rotations are fixed, so that step is exact). Done twice, so the second Kabsch sees
   the fitted shape and pose blend shapes.
2. Gauss-Newton on all parameters, float64, with the analytic Jacobian of linear blend
   skinning: rotating joint j by δ about its posed position moves vertex i by
   δ × a_ij, a_ij = Σ_{k ∈ desc(j)} w_ik (x_ik − p_j), x_ik the vertex as transform k
   places it. Its normal equations come from one Gram matrix of the a_ij per frame (a
   BLAS product); shape is shared per sequence through a Schur complement, so frames
   are solved independently and a sequence costs one small solve for its β. The pose
   blend shapes' derivative is left out of the Jacobian (a few per cent of it); the
   residual is exact, so the iteration still converges to the exact fit.
"""
from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np

from .loaders import load_model
from .reference import forward_kinematics
from .rotations import axis_angle_from_matrix, rodrigues

# Per-chunk working set of the Gauss-Newton pass (the a_ij array dominates), in bytes.
CHUNK_BYTES = 32 << 20
# Rest meshes computed at once (one pass over the pose blend shapes per block).
REST_BYTES = 256 << 20
# Marquardt damping relative to the diagonal, plus an absolute floor: keeps steps of
# joints that no vertex constrains (a marker subset, a part without vertices) at zero.
DAMPING = 1e-9
DAMPING_FLOOR = 1e-12
# A part needs this many vertices (with weight) for its own Kabsch rotation; fewer and
# it takes its parent's world rotation.
MIN_PART_VERTICES = 3
BACKENDS = ("auto", "numpy")


@dataclass
class FitResult:
    """What `fit` returns (NumPy, float64 unless noted; B frames, K joints, S betas).

    pose         B×3K    axis-angle per joint, radians
    betas        B×S     shape per frame (equal within a sequence when shared)
    trans        B×3     root translation, metres
    error        B       mean distance from fitted to input vertices per frame, metres
    max_error    B       largest such distance per frame
    sequences    C×2     the start/count table the fit shared shape over (int64)
    """

    pose: np.ndarray
    betas: np.ndarray
    trans: np.ndarray
    error: np.ndarray
    max_error: np.ndarray
    sequences: np.ndarray


@dataclass(frozen=True, eq=False)
class _Prepared:
    """Float64 model data for fitting, restricted to the fitted vertices."""

    v_template: np.ndarray   # M×3
    shapedirs: np.ndarray    # M×3×S
    posedirs: np.ndarray     # 3M×P (rows vertex-major, for one matmul per chunk)
    posedirs32: np.ndarray   # the same in float32, for the gradient
    posedirs_gram: np.ndarray  # (K-1)×9×(K-1)×9: Σ_i P_iᵀ P_i
    J_template: np.ndarray   # K×3
    J_shapedirs: np.ndarray  # K×3×S
    parents: np.ndarray      # K
    weights: np.ndarray      # M×K dense skinning weights
    weights32: np.ndarray    # the same in float32
    shapedirs32: np.ndarray  # M×3×S in float32
    skin_joints: np.ndarray  # M×T
    skin_weights: np.ndarray  # M×T, the model's weights unchanged
    scatter: np.ndarray      # M×T×3 flat index of (joint, axis, vertex) in a K×3×M array
    descend_sum: np.ndarray  # M×K float32: s_ij, the weight vertex i puts on joint j's subtree
    parts: np.ndarray        # K×M Kabsch weights: w_ik for vertices that k dominates

    @property
    def n_verts(self):
        return self.v_template.shape[0]

    @property
    def n_joints(self):
        return self.parents.shape[0]


_full_cache: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def _prepare(model, indices) -> _Prepared:
    """Float64 copies of what fitting reads (the full-mesh ones cached per model)."""
    full = _full_cache.get(model)
    if full is None:
        f64 = lambda a: np.asarray(a, dtype=np.float64)  # noqa: E731
        reg = f64(model.J_regressor)
        v_template, shapedirs = f64(model.v_template), f64(model.shapedirs)
        # Gather the exact weights at the sparse joints (not a renormalised copy), so
        # the fit's skinning is the reference's.
        joints = model.skin_joints.astype(np.int64)
        weights = np.take_along_axis(f64(model.weights), joints, axis=1)
        full = dict(v_template=v_template, shapedirs=shapedirs,
                    posedirs=f64(model.posedirs), J_template=reg @ v_template,
                    J_shapedirs=np.einsum("kn,ncs->kcs", reg, shapedirs),
                    skin_joints=joints, skin_weights=weights, weights=f64(model.weights))
        _full_cache[model] = full
    take = (lambda a: a) if indices is None else (lambda a: a[indices])  # noqa: E731
    parents = model.parents.astype(np.int64)
    k = len(parents)
    below = np.eye(k, dtype=bool)  # below[j, k]: joint k is j or a descendant of j
    for j in range(k - 1, 0, -1):
        below[parents[j]] |= below[j]
    joints, weights = take(full["skin_joints"]), take(full["skin_weights"])
    m = len(joints)
    scatter = (joints[:, :, None] * 3 + np.arange(3)) * m + np.arange(m)[:, None, None]
    dominant = np.take_along_axis(joints, np.argmax(weights, axis=1)[:, None], 1)[:, 0]
    parts = np.zeros((k, m))
    parts[dominant, np.arange(m)] = weights.max(axis=1)
    posedirs = take(full["posedirs"])
    if indices is None:
        if "posedirs_gram" not in full:
            flat = full["posedirs"].reshape(-1, posedirs.shape[-1])
            full["posedirs_gram"] = flat.T @ flat
        gram = full["posedirs_gram"]
    else:
        flat = posedirs.reshape(-1, posedirs.shape[-1])
        gram = flat.T @ flat
    return _Prepared(
        v_template=take(full["v_template"]), shapedirs=take(full["shapedirs"]),
        posedirs=posedirs.reshape(-1, posedirs.shape[-1]),
        posedirs32=posedirs.reshape(-1, posedirs.shape[-1]).astype(np.float32),
        posedirs_gram=gram.reshape(k - 1, 9, k - 1, 9), J_template=full["J_template"],
        J_shapedirs=full["J_shapedirs"], parents=parents, weights=take(full["weights"]),
        weights32=take(full["weights"]).astype(np.float32),
        shapedirs32=take(full["shapedirs"]).astype(np.float32),
        skin_joints=joints,
        skin_weights=weights, scatter=scatter,
        descend_sum=(below.T[joints] * weights[..., None]).sum(axis=1).astype(np.float32),
        parts=parts)


# --- input checks ---------------------------------------------------------------------

def _as_float_array(name, x, ndim_desc):
    try:
        arr = np.asarray(x)
    except Exception as e:  # ragged lists and objects numpy cannot read
        raise TypeError(f"{name} must be an array ({ndim_desc}), got {type(x).__name__}") from e
    if arr.dtype.kind not in "fiu":
        raise TypeError(f"{name} must hold real numbers ({ndim_desc}), got dtype {arr.dtype}")
    return arr.astype(np.float64)


def _check_finite(name, arr):
    if not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise ValueError(f"{name} holds NaN or Inf (first at index {tuple(int(i) for i in bad)})")


def _check_vertices(vertices, sequences, n_expected):
    """(B×M×3 float64 array, C×2 start/count table)."""
    if isinstance(vertices, (list, tuple)):
        if sequences is not None:
            raise ValueError("sequences must be None when vertices is a list of sequences "
                             "(the list gives them)")
        if not vertices:
            raise ValueError("vertices is an empty list; expected at least one T×N×3 sequence")
        parts = [_as_float_array(f"vertices[{i}]", v, "T×N×3") for i, v in enumerate(vertices)]
        for i, v in enumerate(parts):
            if v.ndim != 3 or v.shape[1:] != (n_expected, 3) or v.shape[0] == 0:
                raise ValueError(f"vertices[{i}] must be T×{n_expected}×3 with T >= 1, got shape "
                                 f"{v.shape}")
        counts = np.array([len(v) for v in parts])
        table = np.stack([np.cumsum(counts) - counts, counts], axis=1)
        arr = np.concatenate(parts)
        name = "vertices"
    else:
        arr = _as_float_array("vertices", vertices, "B×N×3")
        if arr.ndim != 3 or arr.shape[1:] != (n_expected, 3):
            raise ValueError(f"vertices must be B×{n_expected}×3, got shape {arr.shape}")
        if arr.shape[0] == 0:
            raise ValueError("vertices is empty (0 frames); expected at least one")
        table = _check_sequences(sequences, arr.shape[0])
        name = "vertices"
    _check_finite(name, arr)
    return arr, table


def _check_sequences(sequences, n_frames):
    if sequences is None:
        return np.array([[0, n_frames]], dtype=np.int64)
    table = np.asarray(sequences)
    if table.dtype.kind not in "iu" or table.ndim != 2 or table.shape[1] != 2 or len(table) == 0:
        raise ValueError(f"sequences must be a non-empty C×2 integer table of (start, count), "
                         f"got shape {table.shape} dtype {table.dtype}")
    table = table.astype(np.int64)
    start, count = table[:, 0], table[:, 1]
    if np.any(count < 1) or np.any(start < 0) or np.any(start + count > n_frames):
        bad = int(np.flatnonzero((count < 1) | (start < 0) | (start + count > n_frames))[0])
        raise ValueError(f"sequences[{bad}] = {tuple(int(v) for v in table[bad])} is not a (start, count >= 1) "
                         f"range within the {n_frames} frames")
    cover = np.zeros(n_frames + 1, dtype=np.int64)
    np.add.at(cover, start, 1)
    np.add.at(cover, start + count, -1)
    cover = np.cumsum(cover)[:-1]
    if np.any(cover != 1):
        frame = int(np.flatnonzero(cover != 1)[0])
        raise ValueError(f"sequences must cover every frame exactly once; frame {frame} is in "
                         f"{int(cover[frame])} of them")
    return table


def _check_indices(vertex_indices, n_verts):
    if vertex_indices is None:
        return None
    idx = np.asarray(vertex_indices)
    if idx.dtype.kind not in "iu" or idx.ndim != 1 or len(idx) == 0:
        raise ValueError(f"vertex_indices must be a non-empty 1-D integer array, got shape "
                         f"{idx.shape} dtype {idx.dtype}")
    if idx.min() < 0 or idx.max() >= n_verts:
        raise ValueError(f"vertex_indices must lie in 0..{n_verts - 1}, got {idx.min()}..{idx.max()}")
    if len(np.unique(idx)) != len(idx):
        raise ValueError("vertex_indices must not repeat a vertex")
    return idx.astype(np.int64)


def _check_betas(betas, n_frames, n_betas):
    if betas is None:
        return None
    arr = _as_float_array("betas", betas, "n or B×n")
    if arr.ndim == 1:
        arr = np.broadcast_to(arr, (n_frames, arr.shape[0]))
    if arr.ndim != 2 or arr.shape[0] != n_frames or not 1 <= arr.shape[1] <= n_betas:
        raise ValueError(f"betas must be n or {n_frames}×n with 1 <= n <= {n_betas}, got shape "
                         f"{np.shape(betas)}")
    _check_finite("betas", arr)
    full = np.zeros((n_frames, n_betas))
    full[:, :arr.shape[1]] = arr
    return full


def _check_vertex_weights(vertex_weights, n_frames, n_verts):
    if vertex_weights is None:
        return np.ones((n_frames, n_verts))
    arr = _as_float_array("vertex_weights", vertex_weights, "N or B×N")
    if arr.shape not in ((n_verts,), (n_frames, n_verts)):
        raise ValueError(f"vertex_weights must be {n_verts} or {n_frames}×{n_verts}, got shape "
                         f"{arr.shape}")
    _check_finite("vertex_weights", arr)
    if arr.min() < 0:
        raise ValueError(f"vertex_weights must be non-negative, got min {arr.min():g}")
    arr = np.broadcast_to(arr, (n_frames, n_verts))
    if np.any(arr.sum(axis=1) == 0):
        raise ValueError(f"vertex_weights are all zero in frame {int(np.flatnonzero(arr.sum(1) == 0)[0])}")
    return arr


# --- the model and its Jacobian --------------------------------------------------------

def _skew_sum(e):
    """Σ_cd ε_ecd E[..., c, d, ...] for E of shape (..., 3, 3, ...) on axes -2-r, -1-r:
    the cross-product part shared by the rotation rows of the normal equations."""
    return np.stack([e[..., 1, 2, :] - e[..., 2, 1, :], e[..., 2, 0, :] - e[..., 0, 2, :],
                     e[..., 0, 1, :] - e[..., 1, 0, :]], axis=-2)


class _Posed:
    """One chunk of frames posed in float64, with what the Jacobian needs."""

    def __init__(self, prep: _Prepared, rest, rot, betas, trans):
        b = rot.shape[0]
        joints = prep.J_template + (prep.J_shapedirs @ betas.T).transpose(2, 0, 1)
        self.world_rot, self.world_pos, transforms = forward_kinematics(prep.parents, rot, joints)
        # Blended transforms per vertex through one product with the dense weights
        # (columns: every frame's 3×4 entries), as the reference skins.
        flat = transforms.transpose(1, 0, 2, 3).reshape(prep.n_joints, -1)
        self.blend = (prep.weights @ flat).reshape(-1, b, 3, 4).transpose(1, 0, 2, 3)  # b×M×3×4
        rb = self.blend
        self.vertices = (rb[..., 0] * rest[..., 0, None] + rb[..., 1] * rest[..., 1, None]
                         + rb[..., 2] * rest[..., 2, None] + rb[..., 3] + trans[:, None])
        self.rest, self.transforms, self.rot, self.prep, self.batch = rest, transforms, rot, prep, b

    def lever_arms(self):
        """a_ij laid out b×K×3×M: vertex i moves by δ × a_ij when joint j turns by δ.
        Built sparse: each vertex's weighted positions go to its own joints, then are
        summed up the tree (a joint collects its subtree), then the pivot is removed."""
        prep, b = self.prep, self.batch
        m, k = prep.n_verts, prep.n_joints
        # float32: the Jacobian only steers the steps (the residual stays float64), and
        # this array is the fit's main memory traffic.
        a = np.zeros((b, k, 3, m), dtype=np.float32)
        tk = self.transforms.astype(np.float32)[:, prep.skin_joints]  # b×M×T×3×4
        rest = self.rest.astype(np.float32)[:, :, None]
        x = (tk[..., 0] * rest[..., 0, None] + tk[..., 1] * rest[..., 1, None]
             + tk[..., 2] * rest[..., 2, None] + tk[..., 3])
        a.reshape(b, -1)[:, prep.scatter] = prep.skin_weights[None, :, :, None] * x
        pivot = self.world_pos.astype(np.float32)[..., None] * prep.descend_sum.T[None, :, None, :]
        for j in range(k - 1, 0, -1):  # children before parents: a joint collects its subtree
            a[:, prep.parents[j]] += a[:, j]
            a[:, j] -= pivot[:, j]
        a[:, 0] -= pivot[:, 0]
        return a

    def turn_features(self):
        """F_j (b×(K-1)×9×3): d vec(R_j) / dδ_j, the pose features' turn derivative."""
        rot = self.rot[:, 1:]
        gen = np.zeros((3, 3, 3))  # [e_a]×
        gen[0, 2, 1], gen[0, 1, 2], gen[1, 0, 2], gen[1, 2, 0], gen[2, 1, 0], gen[2, 0, 1] = 1, -1, 1, -1, 1, -1
        by_axis = np.stack([(rot @ g).reshape(rot.shape[:2] + (9,)) for g in gen], axis=-1)
        return by_axis @ np.swapaxes(self.world_rot[:, 1:], -1, -2)

    def pose_blend_curvature(self):
        """FᵀGF (b×(K-1)×3×(K-1)×3), G the pose blend shapes' Gram: their part of the
        Gauss-Newton matrix when the blended rotations are near orthogonal (its cross
        terms with the lever arms are left out). Without it the exact gradient above
        would take steps the matrix does not expect."""
        f = self.turn_features()
        return np.einsum("bjfe,jflg,blgh->bjelh", f, self.prep.posedirs_gram, f, optimize=True)

    def pose_blend_gradient(self, resid):
        """Σ_i (d pose-blend_i / dδ_j)ᵀ resid_i for joints j >= 1 (b×(K-1)×3): the part
        of the gradient the lever arms leave out. Kept exact (not the Gram) so the fit
        stops where the true gradient vanishes: the exact least-squares fit.
        Turning joint j by δ changes its local rotation by R_j [R_world_jᵀ δ]×."""
        prep, b = self.prep, self.batch
        rb = self.blend[..., :3]
        local = (rb[..., 0, :] * resid[..., 0, None] + rb[..., 1, :] * resid[..., 1, None]
                 + rb[..., 2, :] * resid[..., 2, None])  # B_iᵀ r_i
        q = (local.reshape(b, -1).astype(np.float32) @ prep.posedirs32).reshape(b, -1, 3, 3)
        z = np.swapaxes(self.rot[:, 1:], -1, -2) @ q
        u = np.stack([z[..., 2, 1] - z[..., 1, 2], z[..., 0, 2] - z[..., 2, 0],
                      z[..., 1, 0] - z[..., 0, 1]], axis=-1)
        return (self.world_rot[:, 1:] @ u[..., None])[..., 0]

    def shape_jacobian(self):
        """C_i (b×M×3×S, float32): d vertex_i / d β."""
        prep = self.prep
        # Joint positions' β-derivative, down the tree: dP_k = dP_p + R_p (JS_k - JS_p).
        b, k = self.world_rot.shape[:2]
        js = prep.J_shapedirs
        dpos = np.empty((b, k) + js.shape[1:])
        for j in range(k):
            p = prep.parents[j]
            dpos[:, j] = js[j] if p < 0 else dpos[:, p] + self.world_rot[:, p] @ (js[j] - js[p])
        per_joint = dpos - self.world_rot @ js  # b×K×3×S
        skinned = (prep.weights32 @ per_joint.transpose(1, 0, 2, 3).reshape(k, -1).astype(np.float32))
        skinned = skinned.reshape(-1, b, 3, js.shape[2]).transpose(1, 0, 2, 3)
        # float32 like the lever arms: it steers steps and never enters the residual
        rb, sd = self.blend.astype(np.float32)[..., None], prep.shapedirs32[None, :, None]
        return (rb[..., 0, :] * sd[..., 0, :] + rb[..., 1, :] * sd[..., 1, :]
                + rb[..., 2, :] * sd[..., 2, :] + skinned)


def _normal_equations(posed: _Posed, target, sqrt_w, with_pose: bool, with_shape: bool):
    """Gauss-Newton blocks for one chunk, frame unknowns [δ_0..δ_{K-1}, trans] (or trans
    only) and shape unknowns β: H_ff (b×F×F), H_fs (b×F×S), H_ss (b×S×S), g_f, g_s.
    With J_ij = -[a_ij]× the rotation rows need only the Gram Q = Σ_i a_i a_iᵀ:
    H_jl = tr(Q_jl) I - Q_jlᵀ, and the rotation-shape and gradient rows likewise come
    from Σ_i a_i C_iᵀ and Σ_i a_i r_iᵀ through the cross product."""
    resid = (posed.vertices - target) * sqrt_w[..., None]  # b×M×3
    b, m = resid.shape[:2]
    sw32 = sqrt_w.astype(np.float32)
    if with_pose:
        a = posed.lever_arms() * sw32[:, None, None, :]  # b×K×3×M
        k = a.shape[1]
        flat = a.reshape(b, 3 * k, m)
        q = (flat @ flat.transpose(0, 2, 1)).reshape(b, k, 3, k, 3)
        trace = np.einsum("bjclc->bjl", q)
        h_pp = trace[:, :, None, :, None] * np.eye(3)[None, None, :, None, :] - q.transpose(0, 1, 4, 3, 2)
        a_sum = (flat @ sqrt_w[..., None]).reshape(b, k, 3)
        zero = np.zeros_like(a_sum[..., 0])
        skew = np.stack([zero, -a_sum[..., 2], a_sum[..., 1], a_sum[..., 2], zero,
                         -a_sum[..., 0], -a_sum[..., 1], a_sum[..., 0], zero], -1).reshape(b, 3 * k, 3)
        g_p = _skew_sum((flat @ resid).reshape(b, k, 3, 3, 1))[..., 0]
        g_p[:, 1:] += posed.pose_blend_gradient(resid * sqrt_w[..., None])
        h_pp[:, 1:, :, 1:] += posed.pose_blend_curvature()
    h_tt = (sqrt_w ** 2).sum(axis=1)[:, None, None] * np.eye(3)
    g_t = np.einsum("bm,bmc->bc", sqrt_w, resid)
    if with_pose:
        h_ff = np.zeros((b, 3 * k + 3, 3 * k + 3))
        h_ff[:, :3 * k, :3 * k] = h_pp.reshape(b, 3 * k, 3 * k)
        h_ff[:, :3 * k, 3 * k:] = skew
        h_ff[:, 3 * k:, :3 * k] = skew.transpose(0, 2, 1)
        h_ff[:, 3 * k:, 3 * k:] = h_tt
        g_f = np.concatenate([g_p.reshape(b, 3 * k), g_t], axis=1)
    else:
        h_ff, g_f = h_tt, g_t
    if not with_shape:
        return h_ff, None, None, g_f, None
    c = posed.shape_jacobian() * sw32[:, :, None, None]  # b×M×3×S
    s = c.shape[-1]
    c_flat = c.reshape(b, m * 3, s)
    h_ss = c_flat.transpose(0, 2, 1) @ c_flat
    h_ts = np.einsum("bm,bmcs->bcs", sqrt_w, c)
    g_s = (c_flat.transpose(0, 2, 1) @ resid.reshape(b, m * 3, 1))[..., 0]
    if with_pose:
        e = (flat @ c.reshape(b, m, 3 * s)).reshape(b, k, 3, 3, s)
        h_fs = np.concatenate([_skew_sum(e).reshape(b, 3 * k, s), h_ts], axis=1)
    else:
        h_fs = h_ts
    return h_ff, h_fs, h_ss, g_f, g_s


def _damped(h):
    diag = np.einsum("...ii->...i", h)
    return h + (DAMPING * diag + DAMPING_FLOOR)[..., None] * np.eye(h.shape[-1])


# --- the fit ---------------------------------------------------------------------------

class _State:
    """Parameters being fitted: local rotations per frame, β per sequence, trans per frame."""

    def __init__(self, n_frames, n_joints, betas, seq_of_frame):
        self.rot = np.tile(np.eye(3), (n_frames, n_joints, 1, 1))
        self.trans = np.zeros((n_frames, 3))
        self.betas = betas  # B×S
        self.seq = seq_of_frame


def _plan(n_frames, per_frame_bytes, rest_bytes):
    """[(outer block, [its chunks])]: chunks bound the Jacobian's working set; a block
    shares one rest-mesh product, so the pose blend shapes are read once per block."""
    size = max(1, int(CHUNK_BYTES // max(per_frame_bytes, 1)))
    outer = max(size, int(REST_BYTES // max(rest_bytes, 1)) // size * size)
    return [(slice(o, min(o + outer, n_frames)),
             [slice(i, min(i + size, o + outer, n_frames)) for i in range(o, min(o + outer, n_frames), size)])
            for o in range(0, n_frames, outer)]


def _frames(prep, state, plan):
    """(chunk, its rest meshes with the current shape and pose blend shapes)."""
    for outer, chunks in plan:
        rest = _rest_mesh(prep, state.rot[outer], state.betas[outer])
        for sl in chunks:
            yield sl, rest[sl.start - outer.start:sl.stop - outer.start]


def _kabsch(prep: _Prepared, state: _State, target, weights, plan):
    """World rotation of every part from its vertices (rest → target), turned into local
    rotations; parts with too few vertices keep their parent's world rotation."""
    parent = prep.parents
    for sl, posed in _frames(prep, state, plan):
        b = sl.stop - sl.start
        omega = prep.parts[None] * weights[sl, None, :]  # b×K×M
        mass = omega.sum(axis=2)
        cy = (omega @ target[sl]) / np.maximum(mass, 1e-300)[..., None]
        cp = (omega @ posed) / np.maximum(mass, 1e-300)[..., None]
        outer = (target[sl][:, :, :, None] * posed[:, :, None, :]).reshape(b, -1, 9)
        cov = (omega @ outer).reshape(b, -1, 3, 3) - mass[..., None, None] * cy[..., :, None] * cp[..., None, :]
        u, _, vt = np.linalg.svd(cov)
        d = np.sign(np.linalg.det(u @ vt))
        world = u @ (np.concatenate([np.ones_like(d)[..., None].repeat(2, -1), d[..., None]], -1)[..., None] * vt)
        enough = (prep.parts > 0).sum(axis=1) >= MIN_PART_VERTICES
        for j in range(prep.n_joints):
            if not enough[j]:
                world[:, j] = world[:, parent[j]] if parent[j] >= 0 else np.eye(3)
        local = world.copy()
        local[:, 1:] = np.swapaxes(world[:, parent[1:]], -1, -2) @ world[:, 1:]
        state.rot[sl] = local


def _rest_mesh(prep, rot, betas):
    """Shaped rest mesh with the pose blend shapes of `rot` (b×M×3)."""
    b = len(rot)
    shaped = prep.v_template + (betas @ prep.shapedirs.reshape(-1, betas.shape[1]).T).reshape(b, -1, 3)
    feature = (rot[:, 1:] - np.eye(3)).reshape(b, -1)
    return shaped + (feature @ prep.posedirs.T).reshape(b, -1, 3)


def _gauss_newton_step(prep, state, target, sqrt_w, plan, n_seq, with_pose, with_shape):
    """One step on every frame; shape shared per sequence through the Schur complement."""
    n_frames = len(state.trans)
    f = 3 * prep.n_joints + 3 if with_pose else 3
    solved_g = np.empty((n_frames, f))
    s = state.betas.shape[1]
    if with_shape:
        solved_s = np.empty((n_frames, f, s))
        reduced_h = np.zeros((n_seq, s, s))
        reduced_g = np.zeros((n_seq, s))
    for sl, rest in _frames(prep, state, plan):
        posed = _Posed(prep, rest, state.rot[sl], state.betas[sl], state.trans[sl])
        h_ff, h_fs, h_ss, g_f, g_s = _normal_equations(posed, target[sl], sqrt_w[sl],
                                                       with_pose, with_shape)
        if not with_shape:
            solved_g[sl] = np.linalg.solve(_damped(h_ff), g_f[..., None])[..., 0]
            continue
        x = np.linalg.solve(_damped(h_ff), np.concatenate([g_f[..., None], h_fs], axis=2))
        solved_g[sl], solved_s[sl] = x[..., 0], x[..., 1:]
        h_sf = h_fs.transpose(0, 2, 1)
        np.add.at(reduced_h, state.seq[sl], h_ss - h_sf @ x[..., 1:])
        np.add.at(reduced_g, state.seq[sl], g_s - (h_sf @ x[..., :1])[..., 0])
    if with_shape:
        d_beta = -np.linalg.solve(_damped(reduced_h), reduced_g[..., None])[..., 0]
        step = -(solved_g + (solved_s @ d_beta[state.seq][..., None])[..., 0])
        state.betas = state.betas + d_beta[state.seq]
    else:
        step = -solved_g
    state.trans = state.trans + step[:, -3:]
    if with_pose:
        _rotate(state, prep, step[:, :-3].reshape(n_frames, -1, 3))


def _rotate(state, prep, delta):
    """Apply world-frame turns δ_j at each joint: R_j ← R_j exp(R_world_jᵀ δ_j)."""
    world_rot = _world_rotations(prep.parents, state.rot)
    local_delta = (np.swapaxes(world_rot, -1, -2) @ delta[..., None])[..., 0]
    state.rot = state.rot @ rodrigues(local_delta)


def _world_rotations(parents, rot):
    world = rot.copy()
    for j in range(1, len(parents)):
        world[:, j] = world[:, parents[j]] @ rot[:, j]
    return world


def fit(model, vertices, *, sequences=None, betas=None, share_betas: bool = True,
        iterations: int = 3, vertex_weights=None, vertex_indices=None,
        backend: str = "auto", device: str | None = None) -> FitResult:
    """Pose, shape and translation whose mesh best matches `vertices` (least squares).

    model:          a BodyModel or anything `load_model` takes
    vertices:       B×N×3 positions in the model's topology, metres; or B×M×3 for the
                    M vertices named by `vertex_indices` (markers, a subset); or a list
                    of T_i×N×3 (or T_i×M×3) sequences, concatenated in order
    sequences:      C×2 table of (start, count) over the B frames, covering each frame
                    once: frames of a sequence share one β. None: all frames are one
                    sequence (or, for a list, one per list item)
    betas:          n or B×n, n <= model.n_betas: held fixed (missing components 0) and
                    only pose and trans are fitted. None: β is fitted
    share_betas:    False fits a β per frame (sequences then only group the output)
    iterations:     Gauss-Newton iterations after the closed-form start (0: closed form only)
    vertex_weights: N (or M) or B×N per-vertex weights >= 0 on the squared error
    vertex_indices: M distinct model vertex indices that `vertices` gives, or None
    backend:        "numpy" (float64, CPU) or "auto" (the same, until a device path lands)
    device:         must be None for "numpy"
    Returns a FitResult (NumPy float64; pose B×3K axis-angle, betas B×S, trans B×3,
    per-frame mean and max vertex error in metres, the sequence table).
    """
    model = load_model(model)
    if not isinstance(backend, str) or backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if device is not None:
        raise ValueError(f"device must be None for the NumPy fitter, got {device!r}")
    if isinstance(iterations, bool) or not isinstance(iterations, (int, np.integer)) or iterations < 0:
        raise ValueError(f"iterations must be an integer >= 0, got {iterations!r}")
    indices = _check_indices(vertex_indices, model.n_verts)
    n_given = model.n_verts if indices is None else len(indices)
    target, table = _check_vertices(vertices, sequences, n_given)
    n_frames = len(target)
    fixed = _check_betas(betas, n_frames, model.n_betas)
    weights = _check_vertex_weights(vertex_weights, n_frames, n_given)
    seq = np.empty(n_frames, dtype=np.int64)
    for i, (start, count) in enumerate(table):
        seq[start:start + count] = i
    # Shape groups: sequences when shared, single frames otherwise.
    groups, n_groups = (seq, len(table)) if share_betas else (np.arange(n_frames), n_frames)

    prep = _prepare(model, indices)
    state = _State(n_frames, prep.n_joints,
                   np.zeros((n_frames, model.n_betas)) if fixed is None else fixed.copy(), groups)
    sqrt_w = np.sqrt(weights)
    per_frame = prep.n_verts * (prep.n_joints * 3 * 3 + 40) * 8
    plan = _plan(n_frames, per_frame, prep.n_verts * 3 * 8)
    fit_shape = fixed is None
    for _ in range(2):
        _kabsch(prep, state, target, weights, plan)
        _gauss_newton_step(prep, state, target, sqrt_w, plan, n_groups, False, fit_shape)
    for _ in range(iterations):
        _gauss_newton_step(prep, state, target, sqrt_w, plan, n_groups, True, fit_shape)

    error = np.empty(n_frames)
    max_error = np.empty(n_frames)
    for sl, rest in _frames(prep, state, plan):
        posed = _Posed(prep, rest, state.rot[sl], state.betas[sl], state.trans[sl])
        dist = np.linalg.norm(posed.vertices - target[sl], axis=-1)
        error[sl], max_error[sl] = dist.mean(axis=1), dist.max(axis=1)
    pose = axis_angle_from_matrix(state.rot).reshape(n_frames, -1)
    return FitResult(pose=pose, betas=state.betas, trans=state.trans, error=error,
                     max_error=max_error, sequences=table)
