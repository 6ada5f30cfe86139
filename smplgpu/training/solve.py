"""The model step of training with the poses fixed: the energies, the linear solve in
(T̂, Ĵ, 𝒫) (and the joint Gauss-Newton step with 𝒲), the weights' per-vertex QP, and
the joint regressor's NNLS (the algorithms are described in `trainer`'s docstring).
Every per-registration product goes through a data term (`data.NumpyData`'s protocol)."""
from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, fields, replace

import numpy as np

from ..core.lbs import world_rotations
from .data import chunk_slices, joint_jacobian

# The data volume the paper's λs were set for (1786 registrations × 6890 vertices).
PAPER_RESIDUALS = 1786 * 6890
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

    def __post_init__(self):
        for f in fields(self):
            check_lambda(f"lambdas.{f.name}", getattr(self, f.name))


def check_lambda(name: str, value) -> None:
    """A λ is a finite number >= 0 (NaN trained a model of zero correctives), else an
    error naming it as `name` (a field, or the command line's option)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be a number, got {type(value).__name__}")
    if not (math.isfinite(value) and value >= 0):
        raise ValueError(f"{name} must be finite and >= 0, got {value!r}")


def joint_blocks(parents, rot, subj, gram, n_subjects):
    """S×3K×3K: Σ over each subject's registrations of Cᵀ gram C (C the joint Jacobian of
    its pose), the preconditioner's Ĵ blocks; O(R·K³), once a solve, on the host."""
    k = len(parents)
    out = np.zeros((n_subjects, 3 * k, 3 * k))
    for sl in chunk_slices(len(rot), 0, k):
        jac = joint_jacobian(parents, world_rotations(parents, rot[sl])).reshape(-1, 3 * k, 3 * k)
        np.add.at(out, subj[sl], np.swapaxes(jac, 1, 2) @ gram @ jac)
    return out


@dataclass
class Priors:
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


def _reg_residuals(pri: Priors, templates, joints, posedirs, linear: bool):
    """Weighted residuals of λ_Y E_Y, λ_J E_J, λ_P E_P; `linear` drops the constant part
    (the mirror plane's offset), giving the map applied to a step."""
    lam = pri.lam
    plane = 0.0 if linear else pri.plane  # U(x) = M x[sym] + 2·plane·e_x
    sym_t = _mirror_residual(templates, pri.sym, plane)
    sym_j = _mirror_residual(joints, pri.joint_sym, plane)
    near = np.einsum("kn,snc->skc", pri.regressor, templates) - joints
    return (np.sqrt(lam.Y) * sym_t, np.sqrt(lam.Y * lam.U) * sym_j, np.sqrt(lam.J) * near,
            np.sqrt(lam.P) * posedirs)


def _reg_adjoint(pri: Priors, r_t, r_j, r_near, r_p):
    lam = pri.lam
    d_t = np.sqrt(lam.Y) * _mirror_adjoint(r_t, pri.sym)
    d_t += np.sqrt(lam.J) * np.einsum("kn,skc->snc", pri.regressor, r_near)
    d_j = np.sqrt(lam.Y * lam.U) * _mirror_adjoint(r_j, pri.joint_sym) - np.sqrt(lam.J) * r_near
    return d_t, d_j, np.sqrt(lam.P) * r_p


def energies(data, pri: Priors, weights, templates, joints, posedirs):
    """The energy terms (unweighted, as the paper writes them) and the total."""
    e_d = float(data.frame_errors(weights, templates, joints, posedirs).sum())
    r_t, r_j, r_near, r_p = _reg_residuals(pri, templates, joints, posedirs, linear=False)
    lam = pri.lam
    if 0 in (lam.Y, lam.J, lam.P):  # a term weighted 0 is still reported: its residuals at weight 1
        unit = replace(pri, lam=Lambdas(Y=1.0, U=lam.U, J=1.0, P=1.0, W=lam.W))
        u_t, u_j, u_near, u_p = _reg_residuals(unit, templates, joints, posedirs, linear=False)
    e_y = (float((r_t ** 2).sum() + (r_j ** 2).sum()) / lam.Y if lam.Y
           else float((u_t ** 2).sum() + (u_j ** 2).sum()))
    e_j = float((r_near ** 2).sum()) / lam.J if lam.J else float((u_near ** 2).sum())
    e_p = float((r_p ** 2).sum()) / lam.P if lam.P else float((u_p ** 2).sum())
    e_w = float(((weights - pri.weights) ** 2).sum())
    total = e_d + lam.Y * e_y + lam.J * e_j + lam.P * e_p + lam.W * e_w
    return {"E_D": e_d, "E_Y": e_y, "E_J": e_j, "E_P": e_p, "E_W": e_w, "E": total}


def solve_linear(data, pri: Priors, weights, templates, joints, posedirs, n_subjects,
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


def model_step(data, pri: Priors, candidates, weights, templates, joints, posedirs, n_subjects,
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


def regressor_candidates_for(n_verts: int, candidates: int | None) -> int:
    """Candidate vertices a joint's regressor row draws on: `candidates`, or by default
    the nearest eighth of the vertices (at least 64, at most all). Real regressors draw
    on far vertices: the free body's on vertices up to 465 mm away, among the nearest
    11 % (its collars' and shoulders' 190–240 mm); the nearest eighth represents it
    exactly from 40 shapes (0.04 mm mean from 8), the nearest 64 miss it by 39 mm."""
    if candidates is None:
        candidates = max(64, n_verts // 8)
    return min(int(candidates), n_verts)


def learn_regressor(templates, joints, candidates: int | None = None):
    """Sparse non-negative 𝒥 (K×N): per joint, NNLS over the `candidates` vertices of
    the mean template nearest its mean rest joint (None: `regressor_candidates_for`),
    reproducing every subject's joint from its template, with a sum-to-one row (a
    regressor that moves with the body). NNLS keeps it sparse: at most 3S + 1 nonzeros
    a row for S subjects."""
    s, n = templates.shape[:2]
    candidates = regressor_candidates_for(n, candidates)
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
