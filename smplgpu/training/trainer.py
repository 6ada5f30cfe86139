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

The modules: `init` (the degraded start and the template's symmetry), `data` (the data
term), `solve` (the model step and the regressor), `shape` (pose normalisation and the
shape space), and this one, the alternation that drives them.
"""
from __future__ import annotations

import json
import os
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
from .solve import Lambdas, Priors, candidate_joints, learn_regressor, model_step

# Gauss-Newton iterations of the fits that score held-out registrations: the true model
# itself scores 1.03 mm mean after 3, 0.54 after 5, 0.18 after 10 (477 vertices).
HELD_OUT_FIT_ITERATIONS = 10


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
    data_term = feature_class(backend, "training")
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
    """The training report as strict JSON (atomic): a NaN or infinite value, which
    JSON cannot hold, is a ValueError and nothing is written."""
    try:
        text = json.dumps(report, indent=2, allow_nan=False).encode()
    except ValueError as e:
        raise ValueError(f"report {path}: {e} (a NaN or infinite value); not written") from None
    atomic_write(os.fspath(path), lambda f: f.write(text))
