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
weights' moments) sits behind one small protocol (`data.NumpyData`): float64 NumPy, or
float64 Warp kernels on a GPU (`backend="warp"`, `data_warp.WarpData`), whose sums
over registrations run in a fixed order; the conjugate gradients' vectors, the
regularisers and the preconditioner stay on the host, O(S·N + N·P) an iteration.

Then the joint regressor 𝒥: per joint, non-negative least squares over the nearest
eighth of the mean template's vertices, reproducing every subject's Ĵ from its T̂ with a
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

Training never silently makes the model worse: after each alternation the model it
would write then (its regressor, and the PCA of T̂ as the shape space) is scored on
held-out registrations (`held_out`, or a slice of the registrations kept out,
`hold_out_mask`); an alternation, or the shape step, that raises that error is
rejected (its state dropped; training stops there, as the next alternation would
start from the same model again) and named in the report, and the best model scored is the one returned.
When no step improved on the initial model, the report's "failure" names the step
(`smplgpu train` exits 1 then).

The modules: `init` (the degraded start and the template's symmetry), `data` (the data
term), `solve` (the model step and the regressor), `shape` (pose normalisation and the
shape space), and this one, the alternation that drives them.
"""
from __future__ import annotations

import json
import logging
import os
import sys
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from ..backends.registry import feature_class
from ..core.atomic import atomic_write
from ..core.limits import check_extent
from ..core.loaders import load_model
from ..core.model import BodyModel
from ..core.rotations import rodrigues
from ..fitting.fitter import fit
from .init import diffused_weights, joint_symmetry, mesh_edges, part_indices, ring_regressor, template_symmetry
from .shape import pose_normalise, shape_space
from .solve import Lambdas, Priors, candidate_joints, learn_regressor, model_step, regressor_candidates_for

# Gauss-Newton iterations of the fits that score held-out registrations: the true model
# itself scores 1.03 mm mean after 3, 0.54 after 5, 0.18 after 10 (477 vertices).
HELD_OUT_FIT_ITERATIONS = 10
# Without a held-out set, every this-many-th registration of a subject is kept out to
# score the steps (12.5 %: enough frames to score, most of them left to train on).
HOLD_OUT_EVERY = 8
# A step is rejected when it raises the held-out mean error by more than this (mm): the
# scoring fits are deterministic, so anything above their float64 rounding is real.
HELD_OUT_TOLERANCE_MM = 1e-3
# A learned regressor that misses the subjects' own joints by more than this (mm, worst
# joint) cannot represent them: a warning (the free body's regressor, restricted to the
# 64 nearest vertices, misses them by up to 39 mm; to the nearest eighth, by 0.00).
REGRESSOR_WARNING_MM = 5.0

log = logging.getLogger(__name__)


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


def hold_out_mask(subjects, every: int = HOLD_OUT_EVERY) -> np.ndarray:
    """Which registrations train keeps out to score its steps when no held-out set is
    given (R booleans): of each subject's registrations, in the order given, every
    `every`-th from the `every`-th on: spread over each subject's session rather than
    its end (sequential captures put one motion at the end), and never a subject's
    first, so every subject still trains. Where that keeps out none (no subject has
    `every` registrations), the last registration of each subject that has two or more.
    every=0: none."""
    subjects = np.asarray(subjects)
    if every == 0:
        return np.zeros(len(subjects), bool)
    rank = np.empty(len(subjects), np.int64)  # each registration's place within its subject
    count = {}
    for i, s in enumerate(subjects.tolist()):
        rank[i] = count.get(s, 0)
        count[s] = rank[i] + 1
    mask = (rank + 1) % every == 0
    if not mask.any():
        last = np.array([count[s] for s in subjects.tolist()]) - 1
        mask = (rank == last) & (last > 0)
    return mask


def pose_subjects_model(templates, joints, posedirs, weights, init: BodyModel, n_betas: int,
                        candidates: int, name: str) -> BodyModel:
    """The model pose training holds: 𝒫 and 𝒲, the regressor learned from (T̂, Ĵ), and
    as shape space the PCA of the subjects' templates T̂ (one subject: its template,
    no shape space); what train returns without a multi-shape set."""
    n = init.n_verts
    regressor = learn_regressor(templates, joints, candidates)
    if len(templates) > 1:
        mean, shapedirs, _ = shape_space(templates, n_betas)
    else:
        mean, shapedirs = templates[0], np.zeros((n, 3, 1))
    return BodyModel(v_template=mean, shapedirs=shapedirs, posedirs=posedirs.reshape(n, 3, -1),
                     J_regressor=regressor, weights=weights, parents=init.parents, faces=init.faces,
                     joint_names=init.joint_names, name=name)


class _Progress:
    """The alternations' progress on stderr: a bar on a terminal; elsewhere (a log file,
    a pipe, CI) one plain line per alternation, no carriage returns."""

    def __init__(self, total: int, enabled: bool):
        self.total, self.bar, self.lines = total, None, False
        if enabled and sys.stderr.isatty():
            from tqdm import tqdm
            self.bar = tqdm(total=total, desc="train", unit="it")
        else:
            self.lines = enabled

    def update(self, row: dict) -> None:
        held = (f", held out {row['held_out_mm']:.2f} mm{'' if row['accepted'] else ' (rejected)'}"
                if "held_out_mm" in row else "")
        if self.bar is not None:
            self.bar.set_postfix(E=f"{row['E']:.4g}", rms_mm=f"{row['rms_mm']:.2f}",
                                 **({"held_out_mm": f"{row['held_out_mm']:.2f}"} if held else {}))
            self.bar.update()
        elif self.lines:
            print(f"train: iteration {row['iteration']}/{self.total}: E {row['E']:.4g} (E_D {row['E_D']:.4g}), "
                  f"rms {row['rms_mm']:.2f} mm{held}, {row['seconds']:.1f} s", file=sys.stderr, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def evaluate(model, vertices, subjects, fit_iterations: int = HELD_OUT_FIT_ITERATIONS) -> dict:
    """Error of `model` on registrations: each subject's frames fitted with one shape
    (`smplgpu.fitting.fit`), then the fitted meshes' distance to `vertices` (mm)."""
    vertices = check_registrations("held_out vertices", vertices, model.n_verts)
    subjects = check_subjects("held_out subjects", subjects, len(vertices))
    order, _, _, table = _groups(subjects)
    result = fit(model, vertices[order], sequences=table, iterations=fit_iterations)
    return {"frames": int(len(vertices)), "mean_mm": float(result.error.mean() * 1e3),
            "max_mm": float(result.max_error.max() * 1e3)}


def check_registrations(name, vertices, n_verts):
    """`vertices` as an R×n_verts×3 float64 array (R >= 1), finite and within
    MAX_COORDINATE, else an error naming it as `name`."""
    try:
        arr = np.asarray(vertices, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise TypeError(f"{name} must be a numeric R×{n_verts}×3 array, got {type(vertices).__name__}") from e
    if arr.ndim != 3 or arr.shape[1:] != (n_verts, 3) or len(arr) == 0:
        raise ValueError(f"{name} must be R×{n_verts}×3 with R >= 1 (the model's topology), "
                         f"got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} holds NaN or Inf")
    check_extent(name, arr)
    return arr


def check_subjects(name, subjects, n):
    """`subjects` as an array of one id per registration (n), else an error naming it."""
    arr = np.asarray(subjects)
    if arr.shape != (n,):
        raise ValueError(f"{name} must give one id per registration ({n}), got shape {arr.shape}")
    return arr


def train(registrations, subjects, init, *, shapes=None, held_out=None, segmentation=None,
          symmetry=None, n_betas: int = 10, iterations: int = 4, influences: int = 4,
          lambdas: Lambdas = Lambdas(), fit_iterations: int = 3, fit_vertices: int | None = None,
          regressor_candidates: int | None = None, shape_rounds: int = 2, diffusion_steps: int = 8,
          max_cg: int = 40, scale_lambdas: bool = True, backend: str = "numpy", device: str | None = None,
          progress: bool = False, name: str = "trained", hold_out_every: int = HOLD_OUT_EVERY) -> TrainResult:
    """Learn a body model from registrations (the SMPL paper's Section 4).

    registrations: R×N×3 multi-pose set, metres, in `init`'s topology
    subjects:      R ids (any sortable values): which subject each registration shows
    init:          BodyModel or anything `load_model` takes: template mesh, kinematic tree,
                   faces, shape space for the first fit, and the starting 𝒲, 𝒫, 𝒥
                   (`initial_model(template)` gives the paper's degraded start)
    shapes:        M×N×3 multi-shape set (one body each) for T̄ and 𝒮; None: the PCA of
                   the pose subjects' templates (n_betas <= S − 1)
    held_out:      (vertices, subjects) reported on for `init` and the learned model, and
                   scoring every step (a step that raises their error is rejected); None:
                   `hold_out_mask(subjects, hold_out_every)` of the registrations are kept
                   out for that (hold_out_every=0: none, and no step can be rejected)
    segmentation:  N part indices for 𝒲_I and 𝒥_I (default: init's dominant joints)
    symmetry:      N vertex symmetry map (default: `symmetry_map(init.v_template)`)
    influences:    candidate joints per vertex for 𝒲 (the largest of 𝒲_I)
    fit_vertices:  fit poses on this many evenly spread vertices (None: all)
    regressor_candidates: vertices a joint's regressor row may draw on, the nearest to
                   the joint (None: the nearest eighth, `regressor_candidates_for`)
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
    progress:      each alternation on stderr (`_Progress`: a bar on a terminal, else a line)
    Returns a TrainResult: the best model scored (the initial model when no step improved
    on it: then report["failure"] names the step), the JSON-ready report, per-subject
    T̂ and Ĵ of the best state.
    """
    started = time.perf_counter()
    init = load_model(init)
    if not isinstance(lambdas, Lambdas):
        raise TypeError(f"lambdas must be a Lambdas, got {type(lambdas).__name__}")
    data_term = feature_class(backend, "training")
    device = data_term.check_device(device)
    for arg, value, low in (("iterations", iterations, 1), ("n_betas", n_betas, 1),
                            ("influences", influences, 1), ("fit_iterations", fit_iterations, 0),
                            ("shape_rounds", shape_rounds, 1), ("diffusion_steps", diffusion_steps, 0),
                            ("max_cg", max_cg, 1), ("hold_out_every", hold_out_every, 0),
                            *((("regressor_candidates", regressor_candidates, 1),)
                              if regressor_candidates is not None else ())):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
            raise ValueError(f"{arg} must be an integer >= {low}, got {value!r}")
    if influences > min(init.n_joints, 8):
        raise ValueError(f"influences must be <= {min(init.n_joints, 8)} (2^C supports are solved), "
                         f"got {influences}")
    n, k = init.n_verts, init.n_joints
    verts = check_registrations("registrations", registrations, n)
    subjects = check_subjects("subjects", subjects, len(verts))
    if shapes is not None:
        shapes = check_registrations("shapes", shapes, n)
    # what the end of training needs, checked before its hours of work
    if shapes is None and len(np.unique(subjects)) < 2:
        raise ValueError("shape training from the pose subjects needs at least 2 subjects, got 1; "
                         "pass shapes (--shapes), a multi-shape set of >= 2 meshes")
    if shapes is not None and len(shapes) < 2:
        raise ValueError(f"shapes must hold at least 2 meshes (one body each), got {len(shapes)}")
    if held_out is not None:
        if not (isinstance(held_out, (tuple, list)) and len(held_out) == 2):
            raise TypeError(f"held_out must be a (vertices, subjects) pair, got {type(held_out).__name__}")
        held_verts = check_registrations("held_out vertices", held_out[0], n)
        held_out = (held_verts, check_subjects("held_out subjects", held_out[1], len(held_verts)))
        validation, validation_source = held_out, "held_out"
    else:
        kept_out = hold_out_mask(subjects, hold_out_every)
        validation = (verts[kept_out], subjects[kept_out]) if kept_out.any() else None
        validation_source = f"1 in {hold_out_every} registrations of each subject (hold_out_mask)"
        verts, subjects = verts[~kept_out], subjects[~kept_out]
    sym, plane = template_symmetry(init, symmetry)
    fit_idx = None
    if fit_vertices is not None:
        if not 1 <= fit_vertices <= n:
            raise ValueError(f"fit_vertices must be in 1..{n} or None, got {fit_vertices!r}")
        fit_idx = np.unique(np.linspace(0, n - 1, fit_vertices).round().astype(np.int64))

    seg = part_indices(init, segmentation)
    edges = mesh_edges(init.faces, init.v_template)
    prior_w = diffused_weights(seg, edges, k, diffusion_steps, influences)
    prior_j = ring_regressor(seg, edges, init.parents)
    lam = lambdas.scaled(verts.shape[0] * n) if scale_lambdas else lambdas
    pri = Priors(sym=sym, joint_sym=joint_symmetry(init.joint_names, init.J_template, 0, plane),
                  plane=plane, regressor=prior_j, weights=prior_w, lam=lam)
    candidates = candidate_joints(prior_w, influences)
    n_candidates = regressor_candidates_for(n, regressor_candidates)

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
    history, rejected = [], []
    # the best model scored so far: (the step that made it, the model, its score)
    initial_score = evaluate(init, *validation) if validation is not None else None
    best = ("initial model", init, initial_score)
    state = (weights, templates, joints, posedirs)
    bar = _Progress(iterations, progress)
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
        if validation is not None:
            step = f"iteration {it + 1}"
            model_it = pose_subjects_model(templates, joints, posedirs, weights, init, n_betas,
                                           n_candidates, name)
            score = evaluate(model_it, *validation)
            row.update(held_out_mm=score["mean_mm"], held_out_max_mm=score["max_mm"],
                       accepted=_no_worse(score, best[2]))
            if not row["accepted"]:
                rejected.append(_rejection(step, score, best))
                weights, templates, joints, posedirs = state
                bar.update(row)
                break  # the next alternation would start again from the same model and repeat this one
            best, state = (step, model_it, score), (weights, templates, joints, posedirs)
        bar.update(row)
    bar.close()

    regressor = learn_regressor(templates, joints, n_candidates)
    reg_error = np.linalg.norm(np.einsum("kn,snc->skc", regressor, templates) - joints, axis=-1)
    warnings = []
    worst = int(np.argmax(reg_error.max(0)))
    if reg_error.max() * 1e3 > REGRESSOR_WARNING_MM:
        warnings.append(f"the learned joint regressor cannot represent the subjects' joints: "
                        f"{init.joint_names[worst]} is {reg_error[:, worst].max() * 1e3:.1f} mm off "
                        f"(worst subject; {n_candidates} candidate vertices a joint, regressor_candidates)")

    failed = best[0] == "initial model" and bool(rejected)
    if failed:  # nothing learned to build on: the initial model is the one written
        shape_report = []
    else:
        mean, shapedirs, shape_report = _shape_training(templates, shapes, n_betas, shape_rounds, fit_iterations,
                                                        posedirs, weights, regressor, init)
        model = BodyModel(v_template=mean, shapedirs=shapedirs, posedirs=posedirs.reshape(n, 3, -1),
                          J_regressor=regressor, weights=weights, parents=init.parents, faces=init.faces,
                          joint_names=init.joint_names, name=name)
        if validation is None:
            best = ("final model", model, None)
        elif shapes is None:  # the model is the best step's own, already scored
            best = (best[0], model, best[2])
        else:
            # a slice of the registrations shows only the pose subjects, whom the PCA of
            # their own T̂ spans exactly: there the shape space, meant for every body, need
            # only be no worse than the initial model's
            base = best if held_out is not None else ("initial model", init, initial_score)
            score = evaluate(model, *validation)
            if _no_worse(score, base[2]):
                best = ("shape step", model, score)
            else:
                rejected.append(_rejection("shape step", score, base))
    if validation is None:
        warnings.append("no held-out registrations (too few to keep any out): no step could be checked")
    written, model, written_score = best
    for r in rejected:
        warnings.append(f"{r['step']} rejected: it raised the held-out error from {r['best_mm']:.2f} mm "
                        f"({r['best']}) to {r['held_out_mm']:.2f} mm")

    report = {
        "sizes": {"registrations": int(len(verts)), "subjects": int(n_subj), "vertices": n, "joints": k,
                  "pose_features": int(posedirs.shape[1]), "influences": influences,
                  "shapes": 0 if shapes is None else int(len(shapes)), "betas": int(model.n_betas)},
        "lambdas": asdict(lambdas), "lambdas_used": asdict(lam),
        "symmetry": {"plane_x": plane},
        "start": {"fit_mean_mm": float(first.error.mean() * 1e3)},
        "iterations": history,
        "regressor": {"candidates": n_candidates, "nonzeros_per_joint": (regressor > 0).sum(1).tolist(),
                      "joint_error_mean_mm": float(reg_error.mean() * 1e3),
                      "joint_error_max_mm": float(reg_error.max() * 1e3),
                      "joint_error_max_mm_per_joint": (reg_error.max(0) * 1e3).tolist()},
        "shape": shape_report,
        "model_step": {"backend": backend, "device": None if device is None else str(device),
                       "device_bytes": int(data.device_bytes)},
    }
    report["validation"] = {"source": None if validation is None else validation_source,
                            "frames": 0 if validation is None else int(len(validation[0])),
                            "initial": initial_score, "written": written, "written_score": written_score,
                            "rejected": rejected}
    if held_out is not None:
        report["held_out"] = {"initial": initial_score, "trained": written_score}
    if failed:
        report["failure"] = (f"training did not improve on the initial model: {rejected[0]['step']} raised the "
                             f"held-out error from {rejected[0]['best_mm']:.2f} to "
                             f"{rejected[0]['held_out_mm']:.2f} mm; the initial model is the one written")
    report["warnings"] = warnings
    for line in warnings:
        log.warning(line)
    report["seconds"] = time.perf_counter() - started
    return TrainResult(model=model, report=report, templates=templates, joints=joints, subjects=ids)


def _shape_training(templates, shapes, n_betas, rounds, fit_iterations, posedirs, weights, regressor,
                    init: BodyModel):
    """T̄, 𝒮 and the shape report: the PCA of the pose subjects' templates T̂ without a
    multi-shape set `shapes`, else of `shapes` pose-normalised with the pose model."""
    n, k, n_subj = init.n_verts, init.n_joints, len(templates)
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
        for rnd in range(rounds):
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
    return mean, shapedirs, shape_report


def _no_worse(score, best_score) -> bool:
    return score["mean_mm"] <= best_score["mean_mm"] + HELD_OUT_TOLERANCE_MM


def _rejection(step, score, best) -> dict:
    return {"step": step, "held_out_mm": score["mean_mm"], "best": best[0], "best_mm": best[2]["mean_mm"]}


def write_report(report: dict, path) -> None:
    """The training report as strict JSON (atomic): a NaN or infinite value, which
    JSON cannot hold, is a ValueError and nothing is written."""
    try:
        text = json.dumps(report, indent=2, allow_nan=False).encode()
    except ValueError as e:
        raise ValueError(f"report {path}: {e} (a NaN or infinite value); not written") from None
    atomic_write(os.fspath(path), lambda f: f.write(text))
