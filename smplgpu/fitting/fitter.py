"""Fitting: vertex positions back to pose, shape and translation (`smplgpu.fit`).

Two stages, both batched over frames (Python loops run over joints along the kinematic
tree, over joint pairs once per call, or over chunks of frames to bound memory):

1. Closed form (smplfitter-style): each body part's world rotation by weighted Kabsch
   between its rest vertices and the targets, then shape and translation by linear
   least squares given those rotations (the mesh is affine in β and trans once the
   rotations are fixed, so that step is exact). Done twice, so the second Kabsch sees
   the fitted shape and pose blend shapes.
2. Gauss-Newton on all parameters with the analytic Jacobian of linear blend skinning:
   rotating joint j by δ about its posed position moves vertex i by δ × a_ij,
   a_ij = Σ_{k ∈ desc(j)} w_ik (G_k x̂_i − p_j), x̂_i = [rest vertex; 1]. No per-vertex
   Jacobian is formed:
   - the gradient needs per-joint moments E_k = Σ_i w_ik ρ_i x̂_iᵀ (ρ the weighted
     residual) plus the pose and shape blend shapes' transposed products (one GEMM);
     it is exact, so the iteration converges to the exact least-squares fit;
   - the Gauss-Newton matrix (it only steers the steps) is assembled from moments of
     joint pairs that share a vertex, Γ_kl = Σ_i ω_i w_ik w_il a_i a_iᵀ with
     a_i = [shape blend shapes_i, template_i, 1]: constants of the model, computed once
     per call; each step contracts them with β (per shape group) and then with the
     frames' transforms, and sums them up the tree. It leaves out the pose blend
     shapes' share of the lever arms (a few per cent of it), adds their own curvature,
     and uses one set of vertex weights for all frames (their mean).
   Shape is shared per sequence through a Schur complement, so frames are solved
   independently and a sequence costs one small solve for its β.

The per-vertex passes (rest meshes, residuals, moments; fit_passes.py) run on a
backend: "numpy" (float64, the specification), "opencl" (kernels/fit.cl, float32, the
blend-shape GEMMs on the host's BLAS) or "warp" (kernels/warp_fit.py, float32, the GEMMs
too). For numpy and opencl the rest is this module's host loop: it assembles the small
per-frame systems (frame_block, coupling_block, shape_block: the specification) and
fit_solve.HostSolver solves them in float64 NumPy. For warp the whole loop is resident
on the Warp device (fit_device.py): parameters, kinematics, gradients, blocks, solve
and update in Warp kernels, float64 but for the per-vertex passes.
"""
from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np

from ..core.loaders import load_model
from ..core.rotations import axis_angle_from_matrix, rodrigues
from ..reference import forward_kinematics
from .passes import PASSES
from .solve import HostSolver

# Working set of one chunk of frames in the per-vertex passes, in bytes: on the host
# (numpy, opencl) and on a Warp device (whose chunk holds a whole batch of 4096 SMPL
# frames, about 0.4 MB each, in one)
CHUNK_BYTES = 128 << 20
DEVICE_CHUNK_BYTES = 2 << 30
# Device bytes of the arrays a Warp fit keeps for every frame at once (parameters,
# kinematics, the solver's per-frame rows): beyond it the frames are fitted in runs of
# whole shape groups, one after the other, each run a fit of its own (groups share
# nothing), so a long corpus or a 300-component model does not exhaust the device.
DEVICE_FIT_BYTES = 16 << 30
# A part needs this many vertices (with weight) for its own Kabsch rotation; fewer and
# it takes its parent's world rotation.
MIN_PART_VERTICES = 3
BACKENDS = ("auto", "numpy", "opencl", "warp")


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
    """Float64 model data for fitting, restricted to the fitted vertices (M of them)."""

    v_template: np.ndarray   # M×3
    shapedirs: np.ndarray    # M×3×S
    blend_dirs: np.ndarray   # (P+S)×3M: pose then shape blend shapes, rows vertex-major
    blend_dirs_t: np.ndarray  # 3M×(P+S), the same transposed (contiguous)
    posedirs_gram: np.ndarray  # (K-1)×9×(K-1)×9: Σ_i P_iᵀ P_i
    J_template: np.ndarray   # K×3
    J_shapedirs: np.ndarray  # K×3×S
    parents: np.ndarray      # K
    below: np.ndarray        # K×K: 1 where joint k (column) is j (row) or below it
    weights: np.ndarray      # M×K dense skinning weights, the model's exactly
    weights_t: np.ndarray    # K×M, the same transposed (contiguous, for BLAS)
    skin_joints: np.ndarray  # M×T
    skin_weights: np.ndarray  # M×T
    parts: np.ndarray        # M×K Kabsch weights: w_ik for vertices that k dominates
    parts_t: np.ndarray      # K×M
    enough: np.ndarray       # K: the part has its own Kabsch rotation
    pairs: np.ndarray        # Pn×2 joint pairs (k <= l) that share a vertex

    @property
    def n_verts(self):
        return self.v_template.shape[0]

    @property
    def n_joints(self):
        return self.parents.shape[0]

    @property
    def n_betas(self):
        return self.shapedirs.shape[2]


_full_cache: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def _prepare(model, indices) -> _Prepared:
    """Float64 copies of what fitting reads (the whole mesh's cached per model)."""
    full = _full_cache.get(model)
    if full is None:
        f64 = lambda a: np.asarray(a, dtype=np.float64)  # noqa: E731
        reg = f64(model.J_regressor)
        v_template, shapedirs = f64(model.v_template), f64(model.shapedirs)
        joints = model.skin_joints.astype(np.int64)
        weights = np.take_along_axis(f64(model.weights), joints, axis=1)
        full = dict(v_template=v_template, shapedirs=shapedirs,
                    posedirs=f64(model.posedirs), J_template=reg @ v_template,
                    J_shapedirs=np.einsum("kn,ncs->kcs", reg, shapedirs),
                    skin_joints=joints, skin_weights=weights, weights=f64(model.weights))
        _full_cache[model] = full
    if indices is None and "prepared" in full:
        return full["prepared"]
    take = (lambda a: a) if indices is None else (lambda a: a[indices])  # noqa: E731
    parents = model.parents.astype(np.int64)
    k = len(parents)
    below = np.eye(k, dtype=bool)  # below[j, k]: joint k is j or a descendant of j
    for j in range(k - 1, 0, -1):
        below[parents[j]] |= below[j]
    joints, weights, dense = take(full["skin_joints"]), take(full["skin_weights"]), take(full["weights"])
    m = len(joints)
    dominant = np.take_along_axis(joints, np.argmax(weights, axis=1)[:, None], 1)[:, 0]
    parts = np.zeros((m, k))
    parts[np.arange(m), dominant] = weights.max(axis=1)
    used = dense != 0
    share = (used.T.astype(np.int64) @ used) > 0
    pairs = np.argwhere(np.triu(share))
    posedirs = take(full["posedirs"])
    flat = posedirs.transpose(2, 0, 1).reshape(posedirs.shape[-1], -1)
    if indices is None:
        if "posedirs_gram" not in full:
            full["posedirs_gram"] = flat @ flat.T
        gram = full["posedirs_gram"]
    else:
        gram = flat @ flat.T
    shapedirs = take(full["shapedirs"])
    dirs = np.concatenate([flat, shapedirs.transpose(2, 0, 1).reshape(shapedirs.shape[2], -1)])
    prepared = _Prepared(
        v_template=take(full["v_template"]), shapedirs=shapedirs, blend_dirs=dirs,
        blend_dirs_t=np.ascontiguousarray(dirs.T),
        posedirs_gram=gram.reshape(k - 1, 9, k - 1, 9), J_template=full["J_template"],
        J_shapedirs=full["J_shapedirs"], parents=parents, below=below.astype(np.float64),
        weights=dense, weights_t=np.ascontiguousarray(dense.T), skin_joints=joints,
        skin_weights=weights, parts=parts, parts_t=np.ascontiguousarray(parts.T),
        enough=(parts > 0).sum(axis=0) >= MIN_PART_VERTICES, pairs=pairs)
    if indices is None:  # the whole mesh's, kept with the model's other float64 copies
        full["prepared"] = prepared
    return prepared


@dataclass(frozen=True, eq=False)
class _Moments:
    """Weighted vertex moments of the model (ω the vertex weights, a_i the vertex's
    shape features [S_i (3S, row-major), template_i (3), 1], D = 3S + 4):
    pair   Pn×D×D  Σ_i ω_i w_ik w_il a_i a_iᵀ for each joint pair (k, l)
    single K×D     Σ_i ω_i w_ik a_i
    mass           Σ_i ω_i"""

    pair: np.ndarray
    single: np.ndarray
    mass: float


def _moments(prep: _Prepared, omega) -> _Moments:
    m, s = prep.n_verts, prep.n_betas
    a = np.concatenate([prep.shapedirs.reshape(m, 3 * s), prep.v_template, np.ones((m, 1))], axis=1)
    pair = np.empty((len(prep.pairs), a.shape[1], a.shape[1]))
    for p, (j, k) in enumerate(prep.pairs):
        c = prep.weights[:, j] * prep.weights[:, k] * omega
        rows = np.flatnonzero(c)
        pair[p] = (a[rows] * c[rows, None]).T @ a[rows]
    return _Moments(pair=pair, single=(prep.weights * omega[:, None]).T @ a, mass=float(omega.sum()))


def _shaped(x, betas):
    """x (G×...×D) applied to the shaped rest vertex [T + S β; 1] of each of G shapes
    (betas G×S): (G×...×4), out[..., c] = Σ_s x[..., cS+s] β_s + x[..., 3S+c]."""
    s = betas.shape[1]
    head = x[..., :3 * s].reshape(x.shape[:-1] + (3, s))
    lin = np.einsum("g...cs,gs->g...c", head, betas) + x[..., 3 * s:3 * s + 3]
    return np.concatenate([lin, x[..., 3 * s + 3:]], axis=-1)


@dataclass(frozen=True, eq=False)
class _ShapeMoments:
    """_Moments contracted with the shaped rest vertices of G shapes:
    Z      G×Pn×4×4     Σ ω w_k w_l x̂ x̂ᵀ (x̂ = [T + Sβ; 1])
    Y      G×Pn×4×3×S   Σ ω w_k w_l x̂ ⊗ S_i
    single G×K×4        Σ ω w_k x̂"""

    Z: np.ndarray
    Y: np.ndarray
    single: np.ndarray


def _shape_moments(mom: _Moments, betas) -> _ShapeMoments:
    g, s = betas.shape
    left = _shaped(np.broadcast_to(mom.pair, (g,) + mom.pair.shape), betas)  # G×Pn×D×4
    z = _shaped(np.swapaxes(left, -1, -2), betas)
    y = left[:, :, :3 * s].reshape(g, -1, 3, s, 4).transpose(0, 1, 4, 2, 3)
    return _ShapeMoments(Z=z, Y=y, single=_shaped(np.broadcast_to(mom.single, (g,) + mom.single.shape), betas))
# --- input checks ---------------------------------------------------------------------

def _as_float_array(name, x, ndim_desc, keep_float32=False):
    """x as float64 (or float32 kept as it is, with keep_float32)."""
    try:
        arr = np.asarray(x)
    except Exception as e:  # ragged lists and objects numpy cannot read
        raise TypeError(f"{name} must be an array ({ndim_desc}), got {type(x).__name__}") from e
    if arr.dtype.kind not in "fiu":
        raise TypeError(f"{name} must hold real numbers ({ndim_desc}), got dtype {arr.dtype}")
    return arr if keep_float32 and arr.dtype == np.float32 else arr.astype(np.float64)


def _check_finite(name, arr, as_float32=False):
    """NaN and Inf refused by name; with as_float32, as the float32 copy that the float32
    backends fit (a finite value beyond float32's range is Inf there)."""
    if as_float32 and arr.dtype != np.float32:
        with np.errstate(over="ignore"):
            arr = arr.astype(np.float32)
    if not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise ValueError(f"{name} holds NaN or Inf (first at index {tuple(int(i) for i in bad)})")


def _check_vertices(vertices, sequences, n_expected, check_finite=True, as_float32=False):
    """(B×M×3 float64 array, or float32 as given, C×2 start/count table); the scan for
    NaN and Inf left to the caller unless check_finite (a pass over every frame, which
    the Warp loop runs on its device after the upload)."""
    if isinstance(vertices, (list, tuple)):
        if sequences is not None:
            raise ValueError("sequences must be None when vertices is a list of sequences "
                             "(the list gives them)")
        if not vertices:
            raise ValueError("vertices is an empty list; expected at least one T×N×3 sequence")
        parts = [_as_float_array(f"vertices[{i}]", v, "T×N×3", True) for i, v in enumerate(vertices)]
        for i, v in enumerate(parts):
            if v.ndim != 3 or v.shape[1:] != (n_expected, 3) or v.shape[0] == 0:
                raise ValueError(f"vertices[{i}] must be T×{n_expected}×3 with T >= 1, got shape "
                                 f"{v.shape}")
        counts = np.array([len(v) for v in parts])
        table = np.stack([np.cumsum(counts) - counts, counts], axis=1)
        arr = np.concatenate(parts)
        name = "vertices"
    else:
        arr = _as_float_array("vertices", vertices, "B×N×3", True)
        if arr.ndim != 3 or arr.shape[1:] != (n_expected, 3):
            raise ValueError(f"vertices must be B×{n_expected}×3, got shape {arr.shape}")
        if arr.shape[0] == 0:
            raise ValueError("vertices is empty (0 frames); expected at least one")
        table = _check_sequences(sequences, arr.shape[0])
        name = "vertices"
    if check_finite:
        _check_finite(name, arr, as_float32)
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
    """B×N float64; weights equal in every frame as a broadcast view (row stride 0)."""
    if vertex_weights is None:
        return np.broadcast_to(np.ones(n_verts), (n_frames, n_verts))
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


# --- kinematics and the normal equations -----------------------------------------------

def _vee(m):
    """(..., 3, 3) -> (..., 3): twice the axial vector of m's antisymmetric part; for
    m = a bᵀ it is b × a."""
    return np.stack([m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0],
                     m[..., 1, 0] - m[..., 0, 1]], axis=-1)


def _skew(v):
    """(..., 3) -> (..., 3, 3): [v]×."""
    z = np.zeros_like(v[..., 0])
    return np.stack([z, -v[..., 2], v[..., 1], v[..., 2], z, -v[..., 0],
                     -v[..., 1], v[..., 0], z], axis=-1).reshape(v.shape + (3,))


def _features(rot, betas):
    """The blend shapes' coefficients per frame, [R_k - I for k >= 1 | β] (b×(P+S))."""
    b = len(rot)
    return np.concatenate([(rot[:, 1:] - np.eye(3)).reshape(b, -1), betas], axis=1)


class _Kinematics:
    """Posed joints of a chunk of frames and their shape derivative."""

    def __init__(self, prep: _Prepared, rot, betas):
        joints = prep.J_template + (prep.J_shapedirs @ betas.T).transpose(2, 0, 1)
        self.world_rot, self.world_pos, self.transforms = forward_kinematics(prep.parents, rot, joints)
        # d t_k / d β of the skinning transforms [R_k | t_k], t_k = p_k - R_k j_k, with
        # the joints' derivative down the tree: dp_k = dp_p + R_p (JS_k - JS_p)
        js = prep.J_shapedirs
        dpos = np.empty(rot.shape[:2] + js.shape[1:])
        for j in range(prep.n_joints):
            p = prep.parents[j]
            dpos[:, j] = js[j] if p < 0 else dpos[:, p] + self.world_rot[:, p] @ (js[j] - js[p])
        self.shape_d = dpos - self.world_rot @ js  # b×K×3×S
        self.rot = rot


def _below(prep, x):
    """Σ over each joint's subtree along axis 1 of x (b×K×...)."""
    return (prep.below @ x.reshape(x.shape[:2] + (-1,))).reshape(x.shape)


def _pose_blend_gradient(kin, q):
    """Σ_i (d pose-blend_i / dδ_j)ᵀ ρ_i for joints j >= 1 (b×(K-1)×3) from
    q = Σ_i P_iᵀ B_iᵀ ρ_i (b×P): the part of the gradient the lever arms leave out.
    Turning joint j by δ changes its local rotation by R_j [R_world_jᵀ δ]×."""
    q = q.reshape(len(q), -1, 3, 3)
    u = _vee(np.swapaxes(kin.rot[:, 1:], -1, -2) @ q)
    return (kin.world_rot[:, 1:] @ u[..., None])[..., 0]


def _pose_blend_curvature(prep, kin):
    """FᵀGF (b×(K-1)×3×(K-1)×3), F_j = d vec(R_j) / dδ_j and G the pose blend shapes'
    Gram: their part of the Gauss-Newton matrix when the blended rotations are near
    orthogonal (its cross terms with the lever arms are left out)."""
    rot = kin.rot[:, 1:]
    gen = np.zeros((3, 3, 3))  # [e_a]×
    gen[0, 2, 1], gen[0, 1, 2], gen[1, 0, 2], gen[1, 2, 0], gen[2, 1, 0], gen[2, 0, 1] = 1, -1, 1, -1, 1, -1
    by_axis = np.stack([(rot @ g).reshape(rot.shape[:2] + (9,)) for g in gen], axis=-1)
    f = by_axis @ np.swapaxes(kin.world_rot[:, 1:], -1, -2)  # b×(K-1)×9×3
    b, n = f.shape[:2]
    # G F column block by column block, then F_jᵀ on each row block (F is block diagonal)
    gf = np.matmul(prep.posedirs_gram.reshape(9 * n, n, 9).transpose(1, 0, 2)[None], f)  # b×l×9n×3
    gf = gf.reshape(b, n, n, 9, 3).transpose(0, 2, 3, 1, 4).reshape(b, n, 9, 3 * n)
    return (np.swapaxes(f, -1, -2) @ gf).reshape(b, n, 3, n, 3)


def shape_pairs(prep: _Prepared, mom: _Moments):
    """What the shape block reads of the pair moments, per joint pair p = (k, l):
    phi Pn×3×S×3×S Σ ω w_k w_l S_i ⊗ S_i, psi Pn×3×S Σ ω w_k w_l S_i, zeta Pn
    Σ ω w_k w_l, and the pair's count in the symmetric sum (1 for k = l, else 2)."""
    s = prep.n_betas
    ns = 3 * s
    return (mom.pair[:, :ns, :ns].reshape(-1, 3, s, 3, s), mom.pair[:, ns + 3, :ns].reshape(-1, 3, s),
            mom.pair[:, ns + 3, ns + 3], np.where(prep.pairs[:, 0] != prep.pairs[:, 1], 2.0, 1.0))


def shape_block(prep: _Prepared, mom: _Moments, kin: _Kinematics):
    """H_ss (b×S×S) = Σ_i ω C_iᵀ C_i with C_i = Σ_k w_ik (R_k S_i + D_k), through the
    joint pairs (the Warp solver builds it on its device: kernels/warp_solve.py). The
    sum over pairs is two GEMMs a frame: each pair's term is vec(R_kᵀR_l)·φ plus
    [R_k ψ; D_k]ᵀ [D_l; R_l ψ + ζ D_l], stacked over the pairs."""
    R, D = kin.world_rot, kin.shape_d
    b, s = len(R), D.shape[-1]
    phi, psi, zeta, count = shape_pairs(prep, mom)
    pk, pl = prep.pairs[:, 0], prep.pairs[:, 1]
    npair = len(pk)
    rk, rl, dk, dl = R[:, pk], R[:, pl], D[:, pk], D[:, pl]
    turn = (np.swapaxes(rk, -1, -2) @ rl).reshape(b, npair * 9)
    phi_c = (count[:, None, None] * phi.transpose(0, 1, 3, 2, 4).reshape(npair, 9, s * s)).reshape(npair * 9, s * s)
    def turned_psi(r):  # R ψ_p for each frame, as one product a pair (b×Pn×3×S)
        return np.matmul(r.transpose(1, 0, 2, 3).reshape(npair, 3 * b, 3), psi).reshape(
            npair, b, 3, s).transpose(1, 0, 2, 3)
    left = count[:, None, None] * np.concatenate([turned_psi(rk), dk], axis=2)  # b×Pn×6×S
    right = np.concatenate([dl, turned_psi(rl) + zeta[:, None, None] * dl], axis=2)
    h_ss = (turn @ phi_c).reshape(b, s, s) + np.swapaxes(left.reshape(b, 6 * npair, s), 1, 2) @ right.reshape(
        b, 6 * npair, s)
    return 0.5 * (h_ss + np.swapaxes(h_ss, 1, 2))


def frame_block(prep: _Prepared, mom: _Moments, sm: _ShapeMoments, kin: _Kinematics):
    """H_ff (b×F×F, F = 3K + 3) of the pose step: with J_ij = -[a_ij]× the rotation rows
    need Q_jl = Σ_i ω a_ij a_ilᵀ, H_jl = tr(Q_jl) I - Q_jlᵀ; a_ij = Σ_{k∈desc(j)} w_ik
    (G_k x̂_i - p_j), so Q is the pair moments carried through the transforms and summed
    over both subtrees (the Warp solver builds it on its device: kernels/warp_solve.py)."""
    G, p = kin.transforms, kin.world_pos
    b, k = G.shape[:2]
    pk, pl = prep.pairs[:, 0], prep.pairs[:, 1]
    off = pk != pl
    mass = mom.mass * np.eye(3)
    single = sm.single  # b×K×4
    # rotation block from the pair moments through both joints' transforms
    gk, gl, Z = G[:, pk], G[:, pl], sm.Z
    zc = Z[..., 3]  # b×Pn×4
    t2 = gk @ Z @ np.swapaxes(gl, -1, -2)
    tl, tr = (gk @ zc[..., None])[..., 0], (gl @ zc[..., None])[..., 0]
    zeta = Z[..., 3, 3, None]
    x = np.zeros((b, k, k, 16))
    x[:, pk, pl] = np.concatenate([t2.reshape(b, -1, 9), tl, tr, zeta], axis=-1)
    x[:, pl[off], pk[off]] = np.concatenate([np.swapaxes(t2[:, off], -1, -2).reshape(b, -1, 9),
                                             tr[:, off], tl[:, off], zeta[:, off]], axis=-1)
    for j in range(k - 1, 0, -1):  # children before parents: both subtrees summed
        x[:, prep.parents[j]] += x[:, j]
    for j in range(k - 1, 0, -1):
        x[:, :, prep.parents[j]] += x[:, :, j]
    pj, pm = p[:, :, None, :, None], p[:, None, :, None, :]
    q = (x[..., :9].reshape(b, k, k, 3, 3) - x[..., 9:12, None] * pm - pj * x[..., None, 12:15]
         + x[..., 15, None, None] * pj * pm)
    trace = np.einsum("bjlcc->bjl", q)
    h_pp = trace[:, :, None, :, None] * np.eye(3)[:, None, :] - q.transpose(0, 1, 4, 2, 3)
    h_pp[:, 1:, :, 1:] += _pose_blend_curvature(prep, kin)
    # rotation-translation: [Σ_i ω a_ij]×
    a_sum = _below(prep, (G @ single[..., None])[..., 0]) - p * _below(prep, single[..., 3])[..., None]
    h_ff = np.zeros((b, 3 * k + 3, 3 * k + 3))
    h_ff[:, :3 * k, :3 * k] = h_pp.reshape(b, 3 * k, 3 * k)
    h_ff[:, :3 * k, 3 * k:] = _skew(a_sum).reshape(b, 3 * k, 3)
    h_ff[:, 3 * k:, :3 * k] = np.swapaxes(h_ff[:, :3 * k, 3 * k:], 1, 2)
    h_ff[:, 3 * k:, 3 * k:] = mass
    return h_ff


def coupling_block(prep: _Prepared, mom: _Moments, sm: _ShapeMoments, kin: _Kinematics, with_pose: bool):
    """H_fs (b×F×S): the frame unknowns against β, Σ_i ω J_iᵀ C_i with the shape Jacobian
    C_i = Σ_k w_ik (R_k S_i + D_k): the rotation rows through the pairs and the tree (with
    pose), then the translation rows (the Warp solver builds it on its device)."""
    G, R, p, D = kin.transforms, kin.world_rot, kin.world_pos, kin.shape_d
    b, k = G.shape[:2]
    s = D.shape[-1]
    h_ts = (np.einsum("bkcd,kds->bcs", R, mom.single[:, :3 * s].reshape(k, 3, s))
            + np.einsum("bk,bkcs->bcs", sm.single[..., 3], D))
    if not with_pose:
        return h_ts
    # rotation-shape: Σ_i ω a_ij ⊗ C_i through the pairs, then the tree
    pk, pl = prep.pairs[:, 0], prep.pairs[:, 1]
    off = pk != pl
    rk, rl, dk, dl = R[:, pk], R[:, pl], D[:, pk], D[:, pl]
    zc = sm.Z[..., 3]
    row_k = rl[:, :, None] @ sm.Y + zc[..., None, None] * dl[:, :, None]
    row_l = rk[:, off, None] @ sm.Y[:, off] + zc[:, off, :, None, None] * dk[:, off, None]
    inc_k = np.zeros((k, len(pk)))
    inc_k[pk, np.arange(len(pk))] = 1
    inc_l = np.zeros((k, int(off.sum())))
    inc_l[pl[off], np.arange(int(off.sum()))] = 1
    per_joint = (inc_k @ row_k.reshape(b, len(pk), -1)
                 + inc_l @ row_l.reshape(b, int(off.sum()), -1)).reshape(b, k, 4, 3, s)
    e = (_below(prep, (G @ per_joint.reshape(b, k, 4, 3 * s)).reshape(b, k, 3, 3, s))
         - p[..., :, None, None] * _below(prep, per_joint[:, :, 3])[:, :, None])
    h_rs = -_vee(np.moveaxis(e, -1, -3))  # b×K×S×3
    h_fs = np.concatenate([np.swapaxes(h_rs, -1, -2).reshape(b, 3 * k, s), h_ts], axis=1)
    return h_fs


def _normal_equations(prep: _Prepared, mom: _Moments, sm: _ShapeMoments, kin: _Kinematics, ev,
                      with_pose: bool, with_shape: bool):
    """Gauss-Newton blocks for one chunk, frame unknowns [δ_0..δ_{K-1}, trans] (or trans
    only) and shape unknowns β: H_ff (b×F×F), H_fs (b×F×S), H_ss (b×S×S), g_f, g_s
    (the Warp solver builds the same on its device: kernels/warp_solve.py).
    `sm` holds each frame's shape moments (indexed per frame), `ev` the per-vertex pass."""
    G, p, D = kin.transforms, kin.world_pos, kin.shape_d
    b, k = G.shape[:2]
    n = ev.E[..., 3]  # Σ_i w_ik ρ_i
    g_t = ev.sum_rho
    mass = mom.mass * np.eye(3)
    if with_pose:
        # gradient: Σ_i a_ij × ρ_i from the joints' moments, summed up the tree
        lever = _below(prep, G @ np.swapaxes(ev.E, -1, -2)) - p[..., :, None] * _below(prep, n)[..., None, :]
        g_p = -_vee(lever)
        g_p[:, 1:] += _pose_blend_gradient(kin, ev.q)
        h_ff = frame_block(prep, mom, sm, kin)
        g_f = np.concatenate([g_p.reshape(b, 3 * k), g_t], axis=1)
    else:
        h_ff, g_f = np.broadcast_to(mass, (b, 3, 3)), g_t
    if not with_shape:
        return h_ff, None, None, g_f, None
    # shape Jacobian C_i = Σ_k w_ik (R_k S_i + D_k)
    g_s = ev.shape_grad + np.einsum("bkcs,bkc->bs", D, n)
    h_fs = coupling_block(prep, mom, sm, kin, with_pose)
    h_ss = shape_block(prep, mom, kin)
    return h_ff, h_fs, h_ss, g_f, g_s


# --- the fit ---------------------------------------------------------------------------

class _State:
    """Parameters being fitted: local rotations per frame, β per shape group, trans per frame."""

    def __init__(self, n_frames, n_joints, betas, groups):
        self.rot = np.tile(np.eye(3), (n_frames, n_joints, 1, 1))
        self.trans = np.zeros((n_frames, 3))
        self.betas = betas  # B×S
        self.groups = groups


def _chunks(n_frames, per_frame_bytes):
    size = max(1, int(CHUNK_BYTES // max(per_frame_bytes, 1)))
    return [slice(i, min(i + size, n_frames)) for i in range(0, n_frames, size)]


def _kabsch(prep: _Prepared, vertex_pass, state: _State, chunks):
    """World rotation of every part from its vertices (rest → target), turned into local
    rotations; parts with too few vertices keep their parent's world rotation."""
    parent = prep.parents
    for sl in chunks:
        c, f = vertex_pass.part_moments(sl, _features(state.rot[sl], state.betas[sl]))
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


def _step(prep, mom, vertex_pass, solver, state, chunks, with_pose, with_shape):
    """One Gauss-Newton step on every frame; shape shared per group through the Schur
    complement (fit_solve.py)."""
    n_frames = len(state.trans)
    shapes, of_frame = np.unique(state.betas, axis=0, return_inverse=True)
    sm = _shape_moments(mom, shapes)
    of_frame = of_frame.reshape(-1)
    solver.start(3 * prep.n_joints + 3 if with_pose else 3, with_shape)
    for sl in chunks:
        kin = _Kinematics(prep, state.rot[sl], state.betas[sl])
        ev = vertex_pass.residual(sl, _features(state.rot[sl], state.betas[sl]), kin.transforms,
                                  state.trans[sl], with_pose)
        pick = of_frame[sl]
        frame_sm = _ShapeMoments(Z=sm.Z[pick], Y=sm.Y[pick], single=sm.single[pick])
        solver.add(sl, *_normal_equations(prep, mom, frame_sm, kin, ev, with_pose, with_shape))
    step, d_beta = solver.solve()
    if with_shape:
        state.betas = state.betas + d_beta[state.groups]
    state.trans = state.trans + step[:, -3:]
    if with_pose:
        _rotate(state, prep, step[:, :-3].reshape(n_frames, -1, 3))


def _errors(prep, vertex_pass, state, chunks):
    n_frames = len(state.trans)
    error, max_error = np.empty(n_frames), np.empty(n_frames)
    for sl in chunks:
        kin = _Kinematics(prep, state.rot[sl], state.betas[sl])
        ev = vertex_pass.residual(sl, _features(state.rot[sl], state.betas[sl]), kin.transforms,
                                  state.trans[sl], False)
        error[sl], max_error[sl] = ev.dist_sum / prep.n_verts, ev.dist_max
    return error, max_error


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
        iterations: int = 4, vertex_weights=None, vertex_indices=None,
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
    backend:        where the per-vertex passes run: "numpy" (float64, the reference),
                    "opencl" (float32, any OpenCL device; PoCL on the CPU), "warp"
                    (float32, CUDA or Warp's CPU) or "auto" (Warp where a CUDA device
                    is, else OpenCL where a platform is, else NumPy)
    device:         OpenCL "opencl:P:D"; Warp "cuda", "cuda:N" or "cpu"; or None for
                    the backend's default (must be None for "numpy" and "auto")
    Returns a FitResult (NumPy float64; pose B×3K axis-angle, betas B×S, trans B×3,
    per-frame mean and max vertex error in metres, the sequence table).
    """
    model = load_model(model)
    if not isinstance(backend, str) or backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if device is not None and backend in ("numpy", "auto"):
        raise ValueError(f"device must be None for backend={backend!r}, got {device!r}")
    if isinstance(iterations, bool) or not isinstance(iterations, (int, np.integer)) or iterations < 0:
        raise ValueError(f"iterations must be an integer >= 0, got {iterations!r}")
    indices = _check_indices(vertex_indices, model.n_verts)
    n_given = model.n_verts if indices is None else len(indices)
    name = resolve_backend(backend)
    target, table = _check_vertices(vertices, sequences, n_given, check_finite=name != "warp",
                                    as_float32=name != "numpy")
    n_frames = len(target)
    fixed = _check_betas(betas, n_frames, model.n_betas)
    weights = _check_vertex_weights(vertex_weights, n_frames, n_given)
    seq = np.empty(n_frames, dtype=np.int64)
    for i, (start, count) in enumerate(table):
        seq[start:start + count] = i
    # Shape groups: sequences when shared, single frames otherwise.
    groups = seq if share_betas else np.arange(n_frames)

    prep = _prepare(model, indices)
    mom = _cached_moments(model, prep, indices, weights)
    betas0 = np.zeros((n_frames, model.n_betas)) if fixed is None else fixed.copy()
    pose, fitted, trans, error, max_error = LOOPS[name](name, prep, mom, target, weights, betas0, groups,
                                                       fixed is None, iterations, device)
    return FitResult(pose=pose, betas=fitted, trans=trans, error=error, max_error=max_error,
                     sequences=table)


def _host_loop(name, prep, mom, target, weights, betas, groups, fit_shape, iterations, device):
    """The fit with the per-vertex passes on backend `name` and everything else in
    float64 NumPy: (pose B×3K axis-angle, betas, trans, error, max_error)."""
    target = target.astype(np.float64, copy=False)
    vertex_pass = PASSES[name](prep, target, weights, device)
    state = _State(len(target), prep.n_joints, betas, groups)
    chunks = _chunks(len(target), vertex_pass.frame_bytes)
    solver = HostSolver(groups, prep.n_betas)
    for _ in range(2):
        _kabsch(prep, vertex_pass, state, chunks)
        _step(prep, mom, vertex_pass, solver, state, chunks, False, fit_shape)
    for _ in range(iterations):
        _step(prep, mom, vertex_pass, solver, state, chunks, True, fit_shape)
    error, max_error = _errors(prep, vertex_pass, state, chunks)
    pose = axis_angle_from_matrix(state.rot).reshape(len(target), -1)
    return pose, state.betas, state.trans, error, max_error


def _device_loop(name, prep, mom, target, weights, betas, groups, fit_shape, iterations, device):
    """The same fit resident on a Warp device (fit_device.py), the targets' scan for NaN
    and Inf there too; in runs of whole shape groups when every frame at once would
    hold more than DEVICE_FIT_BYTES."""
    from .device_loop import DeviceFit
    from .solve import WarpSolver
    pairs, parts = shape_pairs(prep, mom), []
    for run in group_runs(groups, DEVICE_FIT_BYTES // WarpSolver.frame_bytes(prep)):
        _, local = np.unique(groups[run], return_inverse=True)  # the run's groups from 0
        fitter = DeviceFit(prep, mom, pairs, target[run], weights[run], betas[run], local.reshape(-1),
                           fit_shape, device, DEVICE_CHUNK_BYTES)
        if not fitter.vertex_pass.targets_finite():
            _check_finite("vertices", target, as_float32=True)  # raises, naming the first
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


# backend name: the loop that fits on it
LOOPS = {"numpy": _host_loop, "opencl": _host_loop, "warp": _device_loop}


_moment_cache: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def _cached_moments(model, prep, indices, weights) -> _Moments:
    """The pair moments for the frames' mean vertex weights; those of the whole mesh with
    equal weights are kept per model."""
    mean = weights[0] if weights.strides[0] == 0 else weights.mean(axis=0)  # one row for all frames
    uniform = indices is None and np.all(mean == mean[0])
    if uniform and model in _moment_cache:
        unit = _moment_cache[model]
    else:
        unit = _moments(prep, np.ones_like(mean) if uniform else mean)
        if not uniform:
            return unit
        _moment_cache[model] = unit
    scale = mean[0]
    if scale == 1:  # the same object each call, so what is kept per moments stays (fit_solve)
        return unit
    return _Moments(pair=unit.pair * scale, single=unit.single * scale, mass=unit.mass * scale)


def resolve_backend(backend: str) -> str:
    """The backend `fit` runs for `backend` ("auto": Warp where a CUDA device is, else
    OpenCL where a device compiles kernels, else NumPy)."""
    if backend != "auto":
        return backend
    from ..backends import auto_choice
    if auto_choice()[0][0] == "warp":  # the engine's test for a CUDA device
        return "warp"
    try:
        from ..backends.opencl_backend import find_device
        find_device(None)
        return "opencl"
    except Exception:  # no pyopencl, no ICD loader, no platform, or none that compiles
        pass
    return "numpy"
