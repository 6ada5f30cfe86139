"""The float64 specification of the fit's normal equations (NumPy; the Warp solver's
kernels, kernels/warp_solve.py and warp_fit_params.py, compute the same and cite these
names). See smplgpu.fitting.fitter for the method.

    Prepared                   fitting's model data for the M fitted vertices
    Moments, moments           the model's weighted vertex moments per joint pair
    ShapeMoments, shape_moments  those contracted with G shapes' rest vertices
    Kinematics                 a chunk's posed joints and their shape derivative
    blend_features             [R_k - I | β], the blend shapes' coefficients
    frame_block, coupling_block, shape_block, normal_equations   the Gauss-Newton blocks
    vee, skew, subtree_sum     the small algebra they share
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core.lbs import forward_kinematics, pose_feature


@dataclass(frozen=True, eq=False)
class Prepared:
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


@dataclass(frozen=True, eq=False)
class Moments:
    """Weighted vertex moments of the model (ω the vertex weights, a_i the vertex's
    shape features [S_i (3S, row-major), template_i (3), 1], D = 3S + 4):
    pair   Pn×D×D  Σ_i ω_i w_ik w_il a_i a_iᵀ for each joint pair (k, l)
    single K×D     Σ_i ω_i w_ik a_i
    mass           Σ_i ω_i"""

    pair: np.ndarray
    single: np.ndarray
    mass: float


def moments(prep: Prepared, omega) -> Moments:
    m, s = prep.n_verts, prep.n_betas
    a = np.concatenate([prep.shapedirs.reshape(m, 3 * s), prep.v_template, np.ones((m, 1))], axis=1)
    pair = np.empty((len(prep.pairs), a.shape[1], a.shape[1]))
    for p, (j, k) in enumerate(prep.pairs):
        c = prep.weights[:, j] * prep.weights[:, k] * omega
        rows = np.flatnonzero(c)
        pair[p] = (a[rows] * c[rows, None]).T @ a[rows]
    return Moments(pair=pair, single=(prep.weights * omega[:, None]).T @ a, mass=float(omega.sum()))


def shaped(x, betas):
    """x (G×...×D) applied to the shaped rest vertex [T + S β; 1] of each of G shapes
    (betas G×S): (G×...×4), out[..., c] = Σ_s x[..., cS+s] β_s + x[..., 3S+c]."""
    s = betas.shape[1]
    head = x[..., :3 * s].reshape(x.shape[:-1] + (3, s))
    lin = np.einsum("g...cs,gs->g...c", head, betas) + x[..., 3 * s:3 * s + 3]
    return np.concatenate([lin, x[..., 3 * s + 3:]], axis=-1)


@dataclass(frozen=True, eq=False)
class ShapeMoments:
    """Moments contracted with the shaped rest vertices of G shapes:
    Z      G×Pn×4×4     Σ ω w_k w_l x̂ x̂ᵀ (x̂ = [T + Sβ; 1])
    Y      G×Pn×4×3×S   Σ ω w_k w_l x̂ ⊗ S_i
    single G×K×4        Σ ω w_k x̂"""

    Z: np.ndarray
    Y: np.ndarray
    single: np.ndarray


def shape_moments(mom: Moments, betas) -> ShapeMoments:
    g, s = betas.shape
    left = shaped(np.broadcast_to(mom.pair, (g,) + mom.pair.shape), betas)  # G×Pn×D×4
    z = shaped(np.swapaxes(left, -1, -2), betas)
    y = left[:, :, :3 * s].reshape(g, -1, 3, s, 4).transpose(0, 1, 4, 2, 3)
    return ShapeMoments(Z=z, Y=y, single=shaped(np.broadcast_to(mom.single, (g,) + mom.single.shape), betas))



# --- kinematics and the normal equations -----------------------------------------------

def vee(m):
    """(..., 3, 3) -> (..., 3): twice the axial vector of m's antisymmetric part; for
    m = a bᵀ it is b × a."""
    return np.stack([m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0],
                     m[..., 1, 0] - m[..., 0, 1]], axis=-1)


def skew(v):
    """(..., 3) -> (..., 3, 3): [v]×."""
    z = np.zeros_like(v[..., 0])
    return np.stack([z, -v[..., 2], v[..., 1], v[..., 2], z, -v[..., 0],
                     -v[..., 1], v[..., 0], z], axis=-1).reshape(v.shape + (3,))


def blend_features(rot, betas):
    """The blend shapes' coefficients per frame, [R_k - I for k >= 1 | β] (b×(P+S))."""
    return np.concatenate([pose_feature(rot), betas], axis=1)


class Kinematics:
    """Posed joints of a chunk of frames and their shape derivative."""

    def __init__(self, prep: Prepared, rot, betas):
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


def subtree_sum(prep, x):
    """Σ over each joint's subtree along axis 1 of x (b×K×...)."""
    return (prep.below @ x.reshape(x.shape[:2] + (-1,))).reshape(x.shape)


def pose_blend_gradient(kin, q):
    """Σ_i (d pose-blend_i / dδ_j)ᵀ ρ_i for joints j >= 1 (b×(K-1)×3) from
    q = Σ_i P_iᵀ B_iᵀ ρ_i (b×P): the part of the gradient the lever arms leave out.
    Turning joint j by δ changes its local rotation by R_j [R_world_jᵀ δ]×."""
    q = q.reshape(len(q), -1, 3, 3)
    u = vee(np.swapaxes(kin.rot[:, 1:], -1, -2) @ q)
    return (kin.world_rot[:, 1:] @ u[..., None])[..., 0]


def pose_blend_curvature(prep, kin):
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


def shape_pairs(prep: Prepared, mom: Moments):
    """What the shape block reads of the pair moments, per joint pair p = (k, l):
    phi Pn×3×S×3×S Σ ω w_k w_l S_i ⊗ S_i, psi Pn×3×S Σ ω w_k w_l S_i, zeta Pn
    Σ ω w_k w_l, and the pair's count in the symmetric sum (1 for k = l, else 2)."""
    s = prep.n_betas
    ns = 3 * s
    return (mom.pair[:, :ns, :ns].reshape(-1, 3, s, 3, s), mom.pair[:, ns + 3, :ns].reshape(-1, 3, s),
            mom.pair[:, ns + 3, ns + 3], np.where(prep.pairs[:, 0] != prep.pairs[:, 1], 2.0, 1.0))


def shape_block(prep: Prepared, mom: Moments, kin: Kinematics):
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


def frame_block(prep: Prepared, mom: Moments, sm: ShapeMoments, kin: Kinematics):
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
    h_pp[:, 1:, :, 1:] += pose_blend_curvature(prep, kin)
    # rotation-translation: [Σ_i ω a_ij]×
    a_sum = subtree_sum(prep, (G @ single[..., None])[..., 0]) - p * subtree_sum(prep, single[..., 3])[..., None]
    h_ff = np.zeros((b, 3 * k + 3, 3 * k + 3))
    h_ff[:, :3 * k, :3 * k] = h_pp.reshape(b, 3 * k, 3 * k)
    h_ff[:, :3 * k, 3 * k:] = skew(a_sum).reshape(b, 3 * k, 3)
    h_ff[:, 3 * k:, :3 * k] = np.swapaxes(h_ff[:, :3 * k, 3 * k:], 1, 2)
    h_ff[:, 3 * k:, 3 * k:] = mass
    return h_ff


def coupling_block(prep: Prepared, mom: Moments, sm: ShapeMoments, kin: Kinematics, with_pose: bool):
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
    e = (subtree_sum(prep, (G @ per_joint.reshape(b, k, 4, 3 * s)).reshape(b, k, 3, 3, s))
         - p[..., :, None, None] * subtree_sum(prep, per_joint[:, :, 3])[:, :, None])
    h_rs = -vee(np.moveaxis(e, -1, -3))  # b×K×S×3
    h_fs = np.concatenate([np.swapaxes(h_rs, -1, -2).reshape(b, 3 * k, s), h_ts], axis=1)
    return h_fs


def normal_equations(prep: Prepared, mom: Moments, sm: ShapeMoments, kin: Kinematics, ev,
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
        lever = subtree_sum(prep, G @ np.swapaxes(ev.E, -1, -2)) - p[..., :, None] * subtree_sum(prep, n)[..., None, :]
        g_p = -vee(lever)
        g_p[:, 1:] += pose_blend_gradient(kin, ev.q)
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
