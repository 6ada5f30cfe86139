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

A Fitter(model, context) holds everything derived from the model for fitting (float64
copies, the fitted vertices' Prepared data, the uniform-weight moments, the arrays its
loop keeps on the context's device), as smplfitter's BodyFitter does; `fit` is the
public function that uses one. The per-vertex passes (rest meshes, residuals, moments;
passes.py) run on the context's backend: "numpy" (float64, the specification), "opencl"
(kernels/fit.cl, float32, the blend-shape GEMMs on the host's BLAS) or "warp"
(kernels/warp_fit.py, float32, the GEMMs too); the backend's classes come from the
registry (features "fit_loop", "fit_pass"). For numpy and opencl the rest is the host
loop (host_loop.py): it assembles the small per-frame systems (normal_equations.py: the
specification) and solve.HostSolver solves them in float64 NumPy. For warp the whole
loop is resident on the Warp device (device_loop.py): parameters, kinematics,
gradients, blocks, solve and update in Warp kernels, float64 but for the per-vertex
passes.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from ..backends import device_context
from ..core.loaders import load_model
from .inputs import check_betas, check_indices, check_vertex_weights, check_vertices
from .normal_equations import Moments, Prepared, moments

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


class Fitter:
    """Fits of one model on one Context (a backend on a device), with everything derived
    from the model made once and held here: its float64 copies, the whole mesh's
    Prepared data and moments for uniform vertex weights, and the loop with the arrays
    it keeps on the device. A vertex subset (vertex_indices) is prepared per call.
    Safe to call from several threads: a fit holds its context's lock throughout.

    model:   a BodyModel or anything `load_model` takes (only what fitting reads is
             kept, not the model itself)
    context: a smplgpu.backends.Context, or None for smplgpu.backends.device_context("auto",
             feature="fit_loop") (Warp on CUDA, else OpenCL, else NumPy)
    """

    def __init__(self, model, context=None):
        model = load_model(model)
        self.context = device_context("auto", None, "fit_loop") if context is None else context
        self._loop_class = self.context.feature("fit_loop")
        f64 = lambda a: np.asarray(a, dtype=np.float64)  # noqa: E731
        reg = f64(model.J_regressor)
        self.n_verts, self.n_joints, self.n_betas = model.n_verts, model.n_joints, model.n_betas
        self.parents = model.parents.astype(np.int64)
        self.v_template, self.shapedirs = f64(model.v_template), f64(model.shapedirs)
        self.posedirs = f64(model.posedirs)
        self.J_template = reg @ self.v_template
        self.J_shapedirs = np.einsum("kn,ncs->kcs", reg, self.shapedirs)
        self.skin_joints = model.skin_joints.astype(np.int64)
        self.weights = f64(model.weights)
        self.skin_weights = np.take_along_axis(self.weights, self.skin_joints, axis=1)

    @property
    def backend(self) -> str:
        return self.context.backend

    @cached_property
    def whole_mesh(self) -> Prepared:
        """The Prepared data of every vertex."""
        return self.prepare(None)

    @cached_property
    def unit_moments(self) -> Moments:
        """The whole mesh's moments for vertex weights of 1."""
        return moments(self.whole_mesh, np.ones(self.n_verts))

    @cached_property
    def whole_mesh_loop(self):
        """The loop of the whole mesh, its model arrays on the device (made once)."""
        return self._loop_class(self.whole_mesh, self.context)

    def prepare(self, indices) -> Prepared:
        """Float64 model data for the vertices `indices` (None: all)."""
        take = (lambda a: a) if indices is None else (lambda a: a[indices])  # noqa: E731
        parents = self.parents
        k = len(parents)
        below = np.eye(k, dtype=bool)  # below[j, k]: joint k is j or a descendant of j
        for j in range(k - 1, 0, -1):
            below[parents[j]] |= below[j]
        joints, weights, dense = take(self.skin_joints), take(self.skin_weights), take(self.weights)
        m = len(joints)
        dominant = np.take_along_axis(joints, np.argmax(weights, axis=1)[:, None], 1)[:, 0]
        parts = np.zeros((m, k))
        parts[np.arange(m), dominant] = weights.max(axis=1)
        used = dense != 0
        share = (used.T.astype(np.int64) @ used) > 0
        pairs = np.argwhere(np.triu(share))
        posedirs = take(self.posedirs)
        flat = posedirs.transpose(2, 0, 1).reshape(posedirs.shape[-1], -1)
        gram = flat @ flat.T
        shapedirs = take(self.shapedirs)
        dirs = np.concatenate([flat, shapedirs.transpose(2, 0, 1).reshape(shapedirs.shape[2], -1)])
        return Prepared(
            v_template=take(self.v_template), shapedirs=shapedirs, blend_dirs=dirs,
            blend_dirs_t=np.ascontiguousarray(dirs.T),
            posedirs_gram=gram.reshape(k - 1, 9, k - 1, 9), J_template=self.J_template,
            J_shapedirs=self.J_shapedirs, parents=parents, below=below.astype(np.float64),
            weights=dense, weights_t=np.ascontiguousarray(dense.T), skin_joints=joints,
            skin_weights=weights, parts=parts, parts_t=np.ascontiguousarray(parts.T),
            enough=(parts > 0).sum(axis=0) >= MIN_PART_VERTICES, pairs=pairs)

    def moments(self, prep: Prepared, whole: bool, weights) -> Moments:
        """The pair moments for the frames' mean vertex weights (weights B×M); those of
        the whole mesh with equal weights are unit_moments, scaled."""
        mean = weights[0] if weights.strides[0] == 0 else weights.mean(axis=0)  # one row for all frames
        if not (whole and np.all(mean == mean[0])):
            return moments(prep, mean)
        unit, scale = self.unit_moments, mean[0]
        if scale == 1:  # the same object each call, so the loop's solver constants stay
            return unit
        return Moments(pair=unit.pair * scale, single=unit.single * scale, mass=unit.mass * scale)

    def fit(self, vertices, *, sequences=None, betas=None, share_betas: bool = True,
            iterations: int = 4, vertex_weights=None, vertex_indices=None) -> FitResult:
        """`smplgpu.fit` of this model on this context (its arguments but the model,
        backend and device)."""
        if isinstance(iterations, bool) or not isinstance(iterations, (int, np.integer)) or iterations < 0:
            raise ValueError(f"iterations must be an integer >= 0, got {iterations!r}")
        indices = check_indices(vertex_indices, self.n_verts)
        n_given = self.n_verts if indices is None else len(indices)
        on_device = self._loop_class.checks_targets
        target, table = check_vertices(vertices, sequences, n_given, check_finite=not on_device,
                                       as_float32=self.backend != "numpy")
        n_frames = len(target)
        fixed = check_betas(betas, n_frames, self.n_betas)
        weights = check_vertex_weights(vertex_weights, n_frames, n_given)
        seq = np.empty(n_frames, dtype=np.int64)
        for i, (start, count) in enumerate(table):
            seq[start:start + count] = i
        # Shape groups: sequences when shared, single frames otherwise.
        groups = seq if share_betas else np.arange(n_frames)
        betas0 = np.zeros((n_frames, self.n_betas)) if fixed is None else fixed.copy()
        with self.context.lock:  # what is made once, the uploads and launches: one call at a time
            if indices is None:
                prep, loop = self.whole_mesh, self.whole_mesh_loop
            else:
                prep = self.prepare(indices)
                loop = self._loop_class(prep, self.context)
            mom = self.moments(prep, indices is None, weights)
            pose, fitted, trans, error, max_error = loop.fit(mom, target, weights, betas0, groups, fixed is None,
                                                             iterations)
        return FitResult(pose=pose, betas=fitted, trans=trans, error=error, max_error=max_error,
                         sequences=table)


def fitter_for(model, backend: str = "auto", device: str | None = None) -> Fitter:
    """The Fitter that `fit` uses for `model` on (backend, device): made on first use and
    held by that Context until the model is freed."""
    if not isinstance(backend, str) or backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if device is not None and backend in ("numpy", "auto"):
        raise ValueError(f"device must be None for backend={backend!r}, got {device!r}")
    model = load_model(model)
    ctx = device_context(backend, device, "fit_loop")
    return ctx.model_data(model, "fitter", lambda: Fitter(model, ctx))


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
    The fit reuses one Fitter per model and (backend, device) (fitter_for: made on the
    first call, held by the device's Context while the model lives), so repeated calls
    for one model (a job's sequences) prepare the model and upload it once; hold a
    Fitter(model, context) of your own to control that lifetime.
    Returns a FitResult (NumPy float64; pose B×3K axis-angle, betas B×S, trans B×3,
    per-frame mean and max vertex error in metres, the sequence table).
    """
    return fitter_for(model, backend, device).fit(
        vertices, sequences=sequences, betas=betas, share_betas=share_betas, iterations=iterations,
        vertex_weights=vertex_weights, vertex_indices=vertex_indices)


def resolve_backend(backend: str) -> str:
    """The backend `fit` runs for `backend` ("auto": Warp where a CUDA device is, else
    OpenCL where a device compiles kernels, else NumPy; the registry's one order)."""
    if not isinstance(backend, str) or backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    return backend if backend != "auto" else device_context("auto", None, "fit_loop").backend
