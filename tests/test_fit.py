"""smplgpu.fit against known parameters: meshes posed by the float64 reference from
procedural motion and random shapes, fitted back, compared as meshes."""
import numpy as np
import pytest
from conftest import BACKENDS, FIT_TOLERANCE

import smplgpu
from smplgpu import reference
from smplgpu.core.lbs import world_rotations
from smplgpu.fitting import device_loop, host_loop
from smplgpu.fitting import normal_equations as spec
from smplgpu.fitting.fitter import Fitter, fit
from smplgpu.synth import procedural

MM = 1e-3
# The targets: noise-free mean ≤ 0.1 mm and max ≤ 1 mm; with 5 mm noise, mean
# error to the clean mesh ≤ 1 mm.
CLEAN_MEAN, CLEAN_MAX, NOISY_MEAN = 0.1 * MM, 1 * MM, 1 * MM
# from markers (400 of 6890 vertices) the unobserved vertices carry more error than a fit
# of the whole mesh; the mean bound stays the same
MARKERS_MAX = 2 * MM
# A marker fit converges linearly where a part has few markers: the Gauss-Newton matrix
# leaves out the pose blend shapes' share of the lever arms, which is large against a
# hand's few short ones (with the blend shapes zeroed it converges in 4). 12 iterations
# left 6.2 mm (CI seed 3907323785) and 16 mm (seed 2); 48 leave at most 0.27 mm on those.
MARKERS_ITERATIONS = 48
# every float32 backend and device here: OpenCL's default, Warp's CPU and CUDA devices
FIT_BACKENDS = [pair for pair in BACKENDS if pair[0] != "numpy"]
BACKEND_IDS = [b if d is None else f"{b}-{d}" for b, d in FIT_BACKENDS]


def motion(model, rng, frames_each=5, kinds=procedural.MOTIONS):
    """Sequences of every motion kind, each with its own random β: (pose, betas per
    frame, trans, start/count table, vertices)."""
    poses, betas, trans = [], [], []
    for kind in kinds:
        seq = procedural.generate(kind, seconds=1.0, fps=30, seed=int(rng.integers(1 << 30)))
        # frames spread over the motion's second, not only its start
        pick = np.sort(rng.choice(seq.n_frames, frames_each, replace=False))
        poses.append(seq.pose[pick])
        trans.append(seq.trans[pick])
        betas.append(np.tile(rng.normal(0, 1, model.n_betas), (frames_each, 1)))
    counts = np.array([len(p) for p in poses])
    table = np.stack([np.cumsum(counts) - counts, counts], axis=1)
    pose, betas, trans = np.concatenate(poses), np.concatenate(betas), np.concatenate(trans)
    return pose, betas, trans, table, reference.forward(model, pose, betas, trans).vertices


def mesh_error(model, result, truth):
    """Per-vertex distance of the fitted mesh (posed by the reference) to `truth`."""
    fitted = reference.forward(model, result.pose, result.betas, result.trans).vertices
    return np.linalg.norm(fitted - truth, axis=-1)


def test_recovers_shared_shape(smpl_model, rng):
    pose, betas, trans, table, verts = motion(smpl_model, rng, frames_each=3)
    result = fit(smpl_model, verts, sequences=table, backend="numpy")
    err = mesh_error(smpl_model, result, verts)
    assert err.mean() <= CLEAN_MEAN and err.max() <= CLEAN_MAX, (err.mean(), err.max())
    np.testing.assert_allclose(result.betas, betas, atol=1e-2)
    # one β per sequence, the same in each of its frames
    for start, count in table:
        assert np.all(result.betas[start:start + count] == result.betas[start])
    # the reported error is the fitted mesh's distance to the input
    np.testing.assert_allclose(result.error, err.mean(axis=1), atol=1e-9)
    np.testing.assert_allclose(result.max_error, err.max(axis=1), atol=1e-9)
    assert result.pose.shape == (len(verts), 3 * smpl_model.n_joints)


def test_noise(smpl_model, rng):
    pose, betas, trans, table, verts = motion(smpl_model, rng, frames_each=3,
                                              kinds=("walk", "squat", "wave"))
    noisy = verts + rng.normal(0, 5 * MM, verts.shape)
    result = fit(smpl_model, noisy, sequences=table)
    assert mesh_error(smpl_model, result, verts).mean() <= NOISY_MEAN
    # the fit explains the mesh, not the noise: its residual is about the noise's size
    assert 5 * MM < result.error.mean() < 10 * MM


def test_more_iterations_fit_closer(smpl_model, rng):
    *_, table, verts = motion(smpl_model, rng, frames_each=2, kinds=("run", "jump"))
    errors = [fit(smpl_model, verts, sequences=table, iterations=n).error.mean() for n in (0, 1, 3)]
    assert errors[0] > errors[1] > errors[2]


def test_list_of_sequences_is_the_table(smpl_model, rng):
    *_, table, verts = motion(smpl_model, rng, frames_each=2, kinds=("walk", "idle"))
    by_table = fit(smpl_model, verts, sequences=table, iterations=1)
    by_list = fit(smpl_model, [verts[s:s + c] for s, c in table], iterations=1)
    np.testing.assert_array_equal(by_list.sequences, table)
    np.testing.assert_allclose(by_list.pose, by_table.pose, atol=1e-12)
    np.testing.assert_allclose(by_list.betas, by_table.betas, atol=1e-12)


def test_per_frame_shape(smpl_model, rng):
    """share_betas=False: every frame its own β (here every frame a different body)."""
    pose, _, trans, _, _ = motion(smpl_model, rng, frames_each=2, kinds=("walk", "jump", "wave"))
    betas = rng.normal(0, 1, (len(pose), smpl_model.n_betas))
    verts = reference.forward(smpl_model, pose, betas, trans).vertices
    result = fit(smpl_model, verts, share_betas=False)
    err = mesh_error(smpl_model, result, verts)
    assert err.mean() <= CLEAN_MEAN and err.max() <= CLEAN_MAX
    np.testing.assert_allclose(result.betas, betas, atol=1e-2)
    # shared across the one sequence instead, no single β explains the frames
    shared = fit(smpl_model, verts, iterations=1)
    assert shared.error.mean() > 10 * result.error.mean()


def test_fixed_shape(smpl_model, rng):
    pose, betas, trans, table, verts = motion(smpl_model, rng, frames_each=2,
                                              kinds=("squat", "run", "idle"))
    result = fit(smpl_model, verts, betas=betas)
    np.testing.assert_array_equal(result.betas, betas)
    err = mesh_error(smpl_model, result, verts)
    assert err.mean() <= CLEAN_MEAN and err.max() <= CLEAN_MAX
    # held fixed at a wrong shape, pose and trans absorb what they can and no more
    wrong = fit(smpl_model, verts, betas=np.zeros(smpl_model.n_betas), iterations=1)
    assert np.all(wrong.betas == 0) and wrong.error.mean() > 1 * MM


def test_markers(smpl_model, rng):
    """A subset of vertices (markers) fits the whole mesh."""
    pose, betas, trans, table, verts = motion(smpl_model, rng, frames_each=3,
                                              kinds=("walk", "squat", "wave", "jump"))
    markers = rng.choice(smpl_model.n_verts, 400, replace=False)
    result = fit(smpl_model, verts[:, markers], sequences=table, vertex_indices=markers,
                 iterations=MARKERS_ITERATIONS)
    err = mesh_error(smpl_model, result, verts)
    assert err.mean() <= CLEAN_MEAN and err.max() <= MARKERS_MAX, (err.mean(), err.max())


def test_vertex_weights_ignore_outliers(smpl_model, rng):
    pose, betas, trans, table, verts = motion(smpl_model, rng, frames_each=2, kinds=("walk", "run"))
    bad = rng.choice(smpl_model.n_verts, 200, replace=False)
    corrupted = verts.copy()
    corrupted[:, bad] += rng.normal(0, 0.2, (len(verts), len(bad), 3))
    weights = np.ones(smpl_model.n_verts)
    weights[bad] = 0
    result = fit(smpl_model, corrupted, sequences=table, vertex_weights=weights)
    err = mesh_error(smpl_model, result, verts)
    assert err.mean() <= CLEAN_MEAN and err.max() <= CLEAN_MAX
    unweighted = fit(smpl_model, corrupted, sequences=table, iterations=1)
    assert mesh_error(smpl_model, unweighted, verts).mean() > 1 * MM


def test_free_body(rng):
    model = smplgpu.load_model("default")
    pose, betas, trans, table, verts = motion(model, rng, frames_each=2, kinds=("walk", "squat"))
    result = fit(model, verts, sequences=table)
    err = mesh_error(model, result, verts)
    assert err.mean() <= CLEAN_MEAN and err.max() <= CLEAN_MAX
    np.testing.assert_allclose(result.betas, betas, atol=1e-3)


@pytest.mark.parametrize("backend,device", FIT_BACKENDS, ids=BACKEND_IDS)
def test_backend_matches_numpy(smpl_model, rng, backend, device):
    """Each float32 backend fits what the float64 NumPy path fits, on fresh inputs with
    noise (so the fit does not end at zero residual) and per-frame shapes."""
    pose, _, trans, _, _ = motion(smpl_model, rng, frames_each=2, kinds=("walk", "jump", "wave"))
    betas = rng.normal(0, 1, (len(pose), smpl_model.n_betas))
    verts = reference.forward(smpl_model, pose, betas, trans).vertices
    noisy = verts + rng.normal(0, 2 * MM, verts.shape)
    weights = rng.uniform(0.5, 1.5, smpl_model.n_verts)
    ours = fit(smpl_model, noisy, share_betas=False, vertex_weights=weights, backend=backend, device=device)
    ref = fit(smpl_model, noisy, share_betas=False, vertex_weights=weights, backend="numpy")
    mesh = lambda r: reference.forward(smpl_model, r.pose, r.betas, r.trans).vertices  # noqa: E731
    tol = FIT_TOLERANCE
    np.testing.assert_allclose(mesh(ours), mesh(ref), rtol=0, atol=tol["mesh"])
    np.testing.assert_allclose(ours.error, ref.error, rtol=0, atol=tol["error"])
    np.testing.assert_allclose(ours.max_error, ref.max_error, rtol=0, atol=tol["error"])
    err = mesh_error(smpl_model, ours, noisy)
    np.testing.assert_allclose(ours.error, err.mean(axis=1), rtol=0, atol=tol["error"])


@pytest.mark.parametrize("backend,device", FIT_BACKENDS, ids=BACKEND_IDS)
def test_backend_markers_match_numpy(smpl_model, rng, backend, device):
    """A vertex subset (markers: a vertex count that fills no whole tile, parts with a
    few vertices each) fits on each float32 backend as on the NumPy path."""
    pose, betas, trans, table, verts = motion(smpl_model, rng, frames_each=2, kinds=("walk", "squat"))
    markers = np.sort(rng.choice(smpl_model.n_verts, 300, replace=False))
    # converged fits compared (20 iterations): trajectories still moving differ by the
    # float32 rounding they carry. At 6 a hard frame was still at 5 mm; at 10, seed
    # 1351989034 was still at 2.6 mm, its two fits 7.3e-5 m apart; at 14 they were
    # 9e-7 m apart, at 20 1.8e-7 m
    args = dict(sequences=table, vertex_indices=markers, iterations=20)
    ours = fit(smpl_model, verts[:, markers], backend=backend, device=device, **args)
    ref = fit(smpl_model, verts[:, markers], backend="numpy", **args)
    mesh = lambda r: reference.forward(smpl_model, r.pose, r.betas, r.trans).vertices  # noqa: E731
    np.testing.assert_allclose(mesh(ours), mesh(ref), rtol=0, atol=FIT_TOLERANCE["mesh"])
    np.testing.assert_allclose(ours.error, ref.error, rtol=0, atol=FIT_TOLERANCE["error"])


@pytest.mark.parametrize("backend,device", FIT_BACKENDS, ids=BACKEND_IDS)
def test_chunks_fit_what_one_chunk_fits(small_model, rng, backend, device, monkeypatch):
    """Frames split into chunks of one (each chunk's frames found at its offset among
    every frame's targets and weights) fit as they do in one chunk."""
    n = 5
    pose = rng.normal(0, 0.3, (n, 3 * small_model.n_joints))
    verts = reference.forward(small_model, pose, rng.normal(0, 1, (n, small_model.n_betas)),
                              rng.normal(0, 0.5, (n, 3))).vertices
    weights = rng.uniform(0.5, 1.5, (n, small_model.n_verts))
    args = dict(sequences=[[0, 2], [2, 3]], vertex_weights=weights, backend=backend, device=device)
    whole = fit(small_model, verts, **args)
    monkeypatch.setattr(host_loop, "CHUNK_BYTES", 1)
    monkeypatch.setattr(device_loop, "DEVICE_CHUNK_BYTES", 1)
    chunked = fit(small_model, verts, **args)
    # float32 GEMMs round by their operands' shapes, so the two agree to the backends' tolerance
    mesh = lambda r: reference.forward(small_model, r.pose, r.betas, r.trans).vertices  # noqa: E731
    np.testing.assert_allclose(mesh(chunked), mesh(whole), rtol=0, atol=FIT_TOLERANCE["mesh"])
    # a mean distance moves at most as far as the mesh does: 1e-6 failed once at 1.5e-6
    # (these frames are 20-30 mm from converged, where rounding weighs most)
    np.testing.assert_allclose(chunked.error, whole.error, rtol=0, atol=FIT_TOLERANCE["mesh"])


@pytest.mark.parametrize("device", [d for b, d in BACKENDS if b == "warp"])
def test_warp_fit_of_staged_targets_is_the_fit_of_directly_uploaded_ones(small_model, rng, monkeypatch, device):
    """Targets (float64, transposed in memory) and per-frame vertex weights going up
    through the staging buffers in many stages fit bit for bit as when uploaded whole."""
    from smplgpu.backends import warp_upload
    n = 12
    pose = rng.normal(0, 0.3, (n, 3 * small_model.n_joints))
    verts = reference.forward(small_model, pose, np.zeros((n, small_model.n_betas)),
                              rng.normal(0, 0.5, (n, 3))).vertices  # stored transposed (B×3×N)
    weights = rng.uniform(0.5, 2.0, verts.shape[:2])
    args = dict(vertex_weights=weights, iterations=2, backend="warp", device=device)
    whole = fit(small_model, verts, **args)
    row = 3 * 4 * small_model.n_verts  # a frame of float32 targets
    monkeypatch.setattr(warp_upload, "STAGE_BYTES", 2 * row + 4)  # two frames a stage: 6 stages
    staged = fit(small_model, verts, **args)
    for name in ("pose", "betas", "trans", "error", "max_error"):
        np.testing.assert_array_equal(getattr(staged, name), getattr(whole, name), err_msg=name)


@pytest.mark.parametrize("device", [d for b, d in BACKENDS if b == "warp"])
def test_warp_fit_in_runs_of_whole_groups_fits_what_one_run_fits(small_model, rng, monkeypatch, device):
    """Beyond DEVICE_FIT_BYTES a Warp fit runs whole shape groups one run after the other:
    each sequence's shape and every frame come out as from one run over every frame."""
    counts = [2, 3, 1, 2]
    n = sum(counts)
    pose = rng.normal(0, 0.3, (n, 3 * small_model.n_joints))
    betas = np.repeat(rng.normal(0, 1, (len(counts), small_model.n_betas)), counts, axis=0)
    verts = reference.forward(small_model, pose, betas, rng.normal(0, 0.5, (n, 3))).vertices
    table = np.stack([np.cumsum(counts) - counts, counts], 1)
    args = dict(sequences=table, backend="warp", device=device)
    whole = fit(small_model, verts, **args)
    from smplgpu.fitting.solve import WarpSolver
    frame = WarpSolver.frame_bytes(Fitter(small_model, smplgpu.backends.device_context("numpy")).whole_mesh)
    monkeypatch.setattr(device_loop, "DEVICE_FIT_BYTES", 3 * frame)  # runs of frames [0, 2), [2, 5), [5, 8)
    assert device_loop.group_runs(np.repeat(np.arange(4), counts), 3) == [slice(0, 2), slice(2, 5), slice(5, 8)]
    runs = fit(small_model, verts, **args)
    mesh = lambda r: reference.forward(small_model, r.pose, r.betas, r.trans).vertices  # noqa: E731
    np.testing.assert_allclose(mesh(runs), mesh(whole), rtol=0, atol=FIT_TOLERANCE["mesh"])
    np.testing.assert_allclose(runs.betas, whole.betas, rtol=0, atol=1e-4)
    np.testing.assert_allclose(runs.error, whole.error, rtol=0, atol=FIT_TOLERANCE["error"])


def test_group_runs_keep_groups_whole():
    groups = np.repeat(np.arange(5), [4, 1, 1, 6, 2])
    runs = device_loop.group_runs(groups, 5)
    assert runs == [slice(0, 5), slice(5, 6), slice(6, 12), slice(12, 14)]  # the 6-frame group alone
    assert device_loop.group_runs(groups, 100) == [slice(0, 14)]
    assert device_loop.group_runs(np.arange(3), 1) == [slice(0, 1), slice(1, 2), slice(2, 3)]


@pytest.mark.parametrize("backend,device", FIT_BACKENDS, ids=BACKEND_IDS)
def test_rerun_is_identical(small_model, rng, backend, device):
    """The float32 backends sum in a fixed order (no atomics): a rerun gives the same bits,
    which the fit job's identical reruns rely on."""
    pose = rng.normal(0, 0.3, (3, 3 * small_model.n_joints))
    verts = reference.forward(small_model, pose).vertices + rng.normal(0, 1e-3, (3, small_model.n_verts, 3))
    first, second = (fit(small_model, verts, backend=backend, device=device) for _ in range(2))
    for key in ("pose", "betas", "trans", "error", "max_error"):
        np.testing.assert_array_equal(getattr(first, key), getattr(second, key), err_msg=key)


def test_auto_fits_with_warp_on_cuda_only():
    """The one "auto" order, less Warp's CPU for the fit (NumPy's loop is faster there)."""
    from smplgpu.backends import auto_candidates
    from smplgpu.fitting import resolve_backend
    assert auto_candidates("fit_loop") == [("warp", "cuda"), ("opencl", None), ("numpy", None)]
    assert auto_candidates("engine") == [("warp", "cuda"), ("opencl", None), ("warp", "cpu"), ("numpy", None)]
    cuda = any(b == "warp" and d.startswith("cuda") for b, d in BACKENDS if d)
    assert resolve_backend("auto") == ("warp" if cuda else "opencl" if ("opencl", None) in BACKENDS else "numpy")
    assert resolve_backend("warp") == "warp"


def test_fit_reuses_one_fitter_per_model_and_context(small_model):
    """fit() makes a model's Fitter once per context: the model is prepared once."""
    from smplgpu.fitting import fitter_for
    first = fitter_for(small_model, "numpy")
    assert fitter_for(small_model, "numpy") is first
    assert first.whole_mesh is first.whole_mesh
    other = smplgpu.synthetic_model(n_verts=60, n_joints=5, n_betas=4, seed=3)
    assert fitter_for(other, "numpy") is not first


def test_single_frame_rest_pose(small_model):
    verts = reference.forward(small_model, np.zeros((1, 3 * small_model.n_joints))).vertices
    result = fit(small_model, verts, backend="numpy")
    assert result.error[0] < 1e-9
    np.testing.assert_allclose(result.pose, 0, atol=1e-6)


@pytest.mark.parametrize("kwargs,match", [
    (dict(vertices=np.zeros((2, 59, 3))), r"vertices must be B×60×3, got shape \(2, 59, 3\)"),
    (dict(vertices=np.zeros((0, 60, 3))), "vertices is empty"),
    (dict(vertices=[]), "vertices is an empty list"),
    (dict(vertices=[np.zeros((2, 60, 3)), np.zeros((1, 61, 3))]), r"vertices\[1\] must be T×60×3"),
    (dict(vertices=np.full((2, 60, 3), np.nan)), "vertices holds NaN or Inf"),
    (dict(sequences=[[0, 1], [0, 2]]), "sequences must cover every frame exactly once; frame 0"),
    (dict(sequences=[[0, 1]]), "frame 1 is in 0"),
    (dict(sequences=[[1, 5]]), r"sequences\[0\] = \(1, 5\)"),
    (dict(sequences=np.zeros((1, 3), int)), "sequences must be a non-empty C×2 integer table"),
    (dict(betas=np.zeros(5)), r"betas must be n or 2×n with 1 <= n <= 4, got shape \(5,\)"),
    (dict(betas=np.full(4, np.inf)), "betas holds NaN or Inf"),
    (dict(vertex_weights=-np.ones(60)), "vertex_weights must be non-negative"),
    (dict(vertex_weights=np.ones(59)), "vertex_weights must be 60 or 2×60, got shape"),
    (dict(vertex_weights=np.zeros(60)), "vertex_weights are all zero in frame 0"),
    (dict(vertex_indices=[0, 60]), r"vertex_indices must lie in 0..59"),
    (dict(vertex_indices=[3, 3]), "vertex_indices must not repeat a vertex"),
    (dict(iterations=-1), "iterations must be an integer >= 0, got -1"),
    (dict(backend="cuda"), "backend must be one of"),
    (dict(device="cuda:0"), "device must be None for backend='auto'"),
    (dict(device="cuda:0", backend="numpy"), "device must be None for backend='numpy'"),
])
def test_bad_inputs_refused_by_name(small_model, kwargs, match):
    args = dict(vertices=np.zeros((2, small_model.n_verts, 3)))
    args.update(kwargs)
    if "vertex_indices" in kwargs:
        args["vertices"] = np.zeros((2, len(kwargs["vertex_indices"]), 3))
    with pytest.raises(ValueError, match=match):
        fit(small_model, **args)


@pytest.mark.parametrize("backend,device", FIT_BACKENDS, ids=BACKEND_IDS)
@pytest.mark.parametrize("kwargs,match", [
    (dict(vertices=np.zeros((2, 59, 3))), r"vertices must be B×60×3, got shape \(2, 59, 3\)"),
    (dict(vertices=np.zeros((0, 60, 3))), "vertices is empty"),
    (dict(vertices=np.full((2, 60, 3), np.nan)), "vertices holds NaN or Inf"),
])
def test_bad_inputs_refused_on_every_backend(small_model, backend, device, kwargs, match):
    with pytest.raises(ValueError, match=match):
        fit(small_model, backend=backend, device=device, **kwargs)


@pytest.mark.parametrize("backend,device", FIT_BACKENDS, ids=BACKEND_IDS)
def test_targets_beyond_float32_refused(small_model, backend, device):
    """Finite float64 targets that the float32 backends' copy turns into Inf are refused
    by name, not fitted into NaN parameters."""
    verts = np.zeros((2, small_model.n_verts, 3))
    verts[1, 7, 2] = 1e39
    with pytest.raises(ValueError, match=r"vertices holds NaN or Inf \(first at index \(1, 7, 2\)\)"):
        fit(small_model, verts, backend=backend, device=device)


@pytest.mark.skipif(not any(b == "warp" for b, _ in FIT_BACKENDS), reason="no Warp")
def test_unknown_warp_device_refused(small_model):
    with pytest.raises(ValueError, match="device 'cuda:99' is not available to Warp"):
        fit(small_model, np.zeros((1, small_model.n_verts, 3)), backend="warp", device="cuda:99")


def test_wrong_types_refused(small_model):
    with pytest.raises(TypeError, match="vertices must hold real numbers"):
        fit(small_model, np.full((1, small_model.n_verts, 3), "x"))
    with pytest.raises(ValueError, match="sequences must be None when vertices is a list"):
        fit(small_model, [np.zeros((1, small_model.n_verts, 3))], sequences=[[0, 1]])


def _warp_cpu_solver(model, rng, n_frames, groups, slots, with_shape=True):
    """A WarpSolver on Warp's CPU for `model` (random vertex weights) and, for random
    parameters of n_frames, their kinematics built on the device: (solver, prep, mom,
    host kinematics, device kinematics, betas on the device)."""
    import types

    import warp as wp
    from smplgpu.kernels import warp_fit_params as kern
    from smplgpu.kernels.warp_lbs import mat34

    from smplgpu.core.rotations import rodrigues
    from smplgpu.fitting import solve as fit_solve
    prep = Fitter(model, smplgpu.backends.device_context("numpy")).whole_mesh
    mom = spec.moments(prep, rng.uniform(0.5, 1.5, model.n_verts))
    k, s = model.n_joints, model.n_betas
    rot = rodrigues(rng.normal(0, 0.5, (n_frames, k, 3)))
    betas = rng.normal(0, 1, (n_frames, s))
    betas = betas[slots[1][slots[0]]]  # equal within a shape slot: its frame's
    cpu = wp.get_device("cpu")
    constants = fit_solve.WarpSolver.constants(cpu, prep, mom, spec.shape_pairs(prep, mom))
    solver = fit_solve.WarpSolver(types.SimpleNamespace(wp=wp, device=cpu), prep, mom, constants,
                                  groups, slots, with_shape, n_frames)
    f64 = lambda a: wp.array(np.ascontiguousarray(a, np.float64), dtype=wp.float64, device=cpu)  # noqa: E731
    z = lambda *shape, dtype=wp.float64: wp.zeros(shape, dtype=dtype, device=cpu)  # noqa: E731
    parents = wp.array(prep.parents.astype(np.int32), dtype=int, device=cpu)
    dev = device_loop.DeviceKinematics(z(n_frames, k, 12), z(n_frames, k, 3), z(n_frames, k, 9),
                                      f64(rot.reshape(n_frames, k, 9)), z(n_frames, k, 3, s), solver.slot_of,
                                      z(n_frames, k, dtype=mat34), z(n_frames, dtype=wp.vec3))
    betas_dev, js = f64(betas), f64(prep.J_shapedirs)
    wp.launch(kern.kinematics, dim=n_frames, device=cpu, inputs=[
        dev.rot, betas_dev, z(n_frames, 3), parents, f64(prep.J_template), js, z(n_frames, k, 3),
        dev.world_rot, dev.world_pos, dev.transforms, dev.transforms32, dev.trans32])
    wp.launch(kern.shape_derivative, dim=(n_frames, s), device=cpu, inputs=[dev.world_rot, parents, js, dev.shape_d])
    return solver, prep, mom, spec.Kinematics(prep, rot, betas), dev, betas_dev


def _dominating_frame_blocks(prep, mom, shapes, kin, groups, h_ff):
    """h_ff + c·H_fs H_fsᵀ per frame, c large enough that each group's Schur complement
    Σ (H_ss - H_sf H_ff⁻¹ H_fs) stays positive definite (H_sf H_ff⁻¹ H_fs ≤ I/c): random
    frame blocks beside real coupling blocks may make a system no fit produces, which a
    Cholesky solve cannot take (the NumPy one can)."""
    h_fs = spec.coupling_block(prep, mom, shapes, kin, True)
    h_ss = spec.shape_block(prep, mom, kin)
    c = max(2 * np.sum(groups == g) / np.linalg.eigvalsh(h_ss[groups == g].sum(axis=0)).min()
            for g in np.unique(groups))
    return h_ff + c * h_fs @ np.swapaxes(h_fs, 1, 2), h_fs, h_ss


@pytest.mark.skipif(not any(b == "warp" for b, _ in FIT_BACKENDS), reason="no Warp")
@pytest.mark.parametrize("with_pose", [True, False])
def test_warp_blocks_match_host(smpl_model, rng, with_pose):
    """The kinematics, shape moments, gradients and blocks H_ff (with pose), H_fs and
    H_ss built on the Warp device are fitting's host ones (two shapes among three
    frames)."""
    from smplgpu.fitting.passes import Residual, WarpResidual
    n, k, s = 3, smpl_model.n_joints, smpl_model.n_betas
    slots = (np.array([0, 1, 0]), np.array([0, 1]))
    solver, prep, mom, kin, dev, betas = _warp_cpu_solver(smpl_model, rng, n, np.zeros(n, dtype=np.int64), slots)
    close = lambda ours, host: np.testing.assert_allclose(  # noqa: E731
        ours, host, rtol=0, atol=1e-13 * np.abs(host).max())
    close(dev.transforms.numpy(), kin.transforms.reshape(n, k, 12))
    close(dev.world_pos.numpy(), kin.world_pos)
    close(dev.shape_d.numpy(), kin.shape_d)
    solver.start(with_pose, betas)
    sm = spec.shape_moments(mom, betas.numpy()[slots[1]])
    close(solver.Z.numpy(), sm.Z.reshape(2, -1, 16))
    close(solver.Y.numpy(), sm.Y.reshape(2, len(prep.pairs), 12, s))
    close(solver.single.numpy(), sm.single)
    frame_sm = spec.ShapeMoments(Z=sm.Z[slots[0]], Y=sm.Y[slots[0]], single=sm.single[slots[0]])
    if with_pose:
        close(solver.frame_block(dev).numpy(), spec.frame_block(prep, mom, frame_sm, kin))
    # the gradients from a per-vertex pass's (random) results
    n_pose = 9 * (k - 1)
    moments, sums = rng.normal(0, 1, (n, k, 16)).astype(np.float32), rng.normal(0, 1, (n, 5)).astype(np.float32)
    grad = rng.normal(0, 1, (n, n_pose + s)).astype(np.float32)
    wp = solver.wp
    res = WarpResidual(*(wp.array(a, dtype=float, device=solver.device) for a in (moments, sums, grad)), n_pose)
    solver.add(0, dev, res)
    ev = Residual(E=moments[..., :12].reshape(n, k, 3, 4).astype(np.float64), sum_rho=sums[:, :3].astype(np.float64),
                  q=grad[:, :n_pose].astype(np.float64), shape_grad=grad[:, n_pose:].astype(np.float64),
                  dist_sum=None, dist_max=None)
    *_, g_f, g_s = spec.normal_equations(prep, mom, frame_sm, kin, ev, with_pose, True)
    rhs = solver.arrays["rhs"].numpy()
    close(rhs[..., 0], g_f)
    close(rhs[..., 1:], spec.coupling_block(prep, mom, frame_sm, kin, with_pose))
    close(solver.g_s.numpy(), g_s)
    ours = solver.h_ss.numpy()
    close(0.5 * (ours + np.swapaxes(ours, 1, 2)), spec.shape_block(prep, mom, kin))


@pytest.mark.skipif(not any(b == "warp" for b, _ in FIT_BACKENDS), reason="no Warp")
def test_warp_solver_step_kinds_share_the_products(small_model, rng):
    """The B×(1+S)×(1+S) products do not depend on the step's kind, so both kinds write
    one array (WarpSolver.frame_bytes counts one): at S = 300 it is 0.7 MB a frame."""
    n = 4
    solver, *_, betas = _warp_cpu_solver(small_model, rng, n, np.arange(n), (np.arange(n), np.arange(n)))
    solver.start(False, betas)
    without_pose = solver.arrays["products"]
    solver.start(True, betas)
    assert solver.arrays["products"] is without_pose


@pytest.mark.skipif(not any(b == "warp" for b, _ in FIT_BACKENDS), reason="no Warp")
@pytest.mark.parametrize("with_shape", [True, False])
def test_warp_solver_matches_host(small_model, rng, with_shape):
    """The Warp solver's elimination (the Schur complement over shape groups, chunk by
    chunk, then the back-substitution) gives the host solver's step and dβ on random SPD
    frame blocks."""
    from smplgpu.fitting import solve as fit_solve
    n, k, s = 5, small_model.n_joints, small_model.n_betas
    f = 3 * k + 3
    groups = np.array([0, 0, 1, 1, 2])
    slots = (np.zeros(n, dtype=np.int64), np.array([0]))  # one shape for every frame
    warp_solver, prep, mom, kin, dev, betas = _warp_cpu_solver(small_model, rng, n, groups, slots, with_shape)
    a = rng.normal(0, 1, (n, f, f))
    h_ff = a @ np.swapaxes(a, 1, 2) + f * np.eye(f)
    g_f, g_s = rng.normal(0, 1, (n, f)), rng.normal(0, 1, (n, s))
    h_fs = h_ss = None
    if with_shape:  # a whole system that is positive definite, as a fit's is
        shapes = spec.shape_moments(mom, betas.numpy()[:1])
        h_ff, h_fs, h_ss = _dominating_frame_blocks(prep, mom, spec.ShapeMoments(
            Z=shapes.Z[slots[0]], Y=shapes.Y[slots[0]], single=shapes.single[slots[0]]), kin, groups, h_ff)
    host = fit_solve.HostSolver(groups, s)
    host.start(f, with_shape)
    warp_solver.start(True, betas)
    wp = warp_solver.wp
    up = lambda x: wp.array(np.ascontiguousarray(x), dtype=wp.float64, device=warp_solver.device)  # noqa: E731
    for sl in (slice(0, 3), slice(3, 5)):
        part = lambda x: None if x is None else x[sl]  # noqa: E731
        host.add(sl, h_ff[sl], part(h_fs), part(h_ss), g_f[sl], g_s[sl] if with_shape else None)
        rhs = g_f[sl, :, None] if not with_shape else np.concatenate([g_f[sl, :, None], h_fs[sl]], axis=2)
        if with_shape:
            warp_solver.h_ss[sl].assign(h_ss[sl])
            warp_solver.g_s[sl].assign(g_s[sl])
        warp_solver.eliminate_frames(sl.start, up(h_ff[sl]), up(rhs))
    step_host, beta_host = host.solve()
    warp_solver.solve()
    step_warp = warp_solver.step.numpy()
    np.testing.assert_allclose(step_warp, step_host, rtol=0, atol=1e-10 * np.abs(step_host).max())
    if with_shape:
        beta_warp = -warp_solver.beta_rows.numpy()
        np.testing.assert_allclose(beta_warp, beta_host, rtol=0, atol=1e-10 * np.abs(beta_host).max())
    else:
        assert beta_host is None


@pytest.mark.skipif(not any(b == "warp" for b, _ in FIT_BACKENDS), reason="no Warp")
def test_warp_parameter_kernels_match_host(small_model, rng):
    """The device loop's parameter kernels are fitting's host steps: the Kabsch rotation
    of random part moments, the update R_j ← R_j exp(W_jᵀ δ_j) with trans and the
    group's dβ, and the axis-angle read-back (near 0 and π too)."""
    import warp as wp
    from smplgpu.kernels import warp_fit_params as kern

    from smplgpu.core.rotations import axis_angle_from_matrix, rodrigues
    cpu = wp.get_device("cpu")
    f64 = lambda a: wp.array(np.ascontiguousarray(a, np.float64), dtype=wp.float64, device=cpu)  # noqa: E731
    n, k, s = 4, small_model.n_joints, small_model.n_betas
    prep = Fitter(small_model, smplgpu.backends.device_context("numpy")).whole_mesh
    close = lambda ours, host: np.testing.assert_allclose(ours, host, rtol=0, atol=1e-12)  # noqa: E731
    # Kabsch: random moments [Σ ω y x̂ᵀ | Σ ω x̂] of positive mass (Σ ω), some of
    # whose closest orthogonal matrices are reflections
    moments = rng.normal(0, 1, (n, k, 16)).astype(np.float32)
    moments[..., 15] = rng.uniform(0.5, 2, (n, k))
    world = wp.zeros((n, k, 9), dtype=wp.float64, device=cpu)
    wp.launch(kern.kabsch_parts, dim=(n, k), inputs=[wp.array(moments, dtype=float, device=cpu), world], device=cpu)
    m = moments.astype(np.float64)
    cov = m[..., :12].reshape(n, k, 3, 4)
    cov = cov[..., :3] - cov[..., 3, None] * (m[..., None, 12:15] / m[..., 15, None, None])
    u, _, vt = np.linalg.svd(cov)
    d = np.sign(np.linalg.det(u @ vt))
    expect = u @ (np.stack([np.ones_like(d), np.ones_like(d), d], -1)[..., None] * vt)
    np.testing.assert_allclose(world.numpy().reshape(n, k, 3, 3), expect, rtol=0, atol=1e-9)
    # the update against host_loop.rotate
    aa = rng.normal(0, 1, (n, k, 3))
    aa[0, 0], aa[1, 0], aa[2, 0] = 0, [np.pi, 0, 0], [1e-13, 0, 0]
    rot = rodrigues(aa)
    step = rng.normal(0, 0.1, (n, 3 * k + 3))
    beta_solution, group = rng.normal(0, 1, (2, s)), np.array([0, 0, 1, 1])
    betas, trans = rng.normal(0, 1, (n, s)), rng.normal(0, 1, (n, 3))
    world_rot = world_rotations(prep.parents, rot)
    rot_d, betas_d, trans_d = f64(rot.reshape(n, k, 9)), f64(betas), f64(trans)
    wp.launch(kern.update, dim=(n, k), device=cpu, inputs=[
        f64(step), f64(beta_solution), wp.array(group.astype(np.int32), dtype=int, device=cpu),
        f64(world_rot.reshape(n, k, 9)), 1, 1, rot_d, betas_d, trans_d])
    state = host_loop.State(n, k, betas, group)
    state.rot = rot
    host_loop.rotate(state, prep, step[:, :-3].reshape(n, k, 3))
    close(rot_d.numpy().reshape(n, k, 3, 3), state.rot)
    close(trans_d.numpy(), trans + step[:, -3:])
    close(betas_d.numpy(), betas - beta_solution[group])
    # axis-angle read-back
    pose = wp.zeros((n, 3 * k), dtype=wp.float64, device=cpu)
    wp.launch(kern.axis_angle, dim=(n, k), inputs=[f64(rot.reshape(n, k, 9)), pose], device=cpu)
    close(pose.numpy(), axis_angle_from_matrix(rot).reshape(n, -1))


@pytest.mark.parametrize("backend,device", [("numpy", None), *FIT_BACKENDS], ids=["numpy", *BACKEND_IDS])
def test_a_fitter_of_ones_own_fits_as_fit_does(small_model, rng, backend, device):
    """Fitter(model, context) is what fit() uses: the same bits, and its model data made
    once (the whole mesh's data and loop are attributes, kept across calls)."""
    pose = rng.normal(0, 0.3, (3, 3 * small_model.n_joints))
    verts = reference.forward(small_model, pose).vertices
    fitter = Fitter(small_model, smplgpu.backends.device_context(backend, device, "fit_loop"))
    ours = fitter.fit(verts, iterations=1)
    loop = fitter.whole_mesh_loop
    again = fitter.fit(verts, iterations=1)
    assert fitter.whole_mesh_loop is loop
    theirs = fit(small_model, verts, iterations=1, backend=backend, device=device)
    for key in ("pose", "betas", "trans", "error", "max_error"):
        np.testing.assert_array_equal(getattr(ours, key), getattr(theirs, key), err_msg=key)
        np.testing.assert_array_equal(getattr(again, key), getattr(theirs, key), err_msg=key)


def test_fits_fitter_goes_with_its_model():
    """The Fitter that fit() keeps for a model is held by the context only while the
    model lives (it keeps no reference to the model)."""
    import gc
    import weakref

    from smplgpu.fitting import fitter_for
    model = smplgpu.synthetic_model(n_verts=40, n_joints=4, n_betas=3, seed=7)
    held = weakref.ref(fitter_for(model, "numpy"))
    assert held() is not None
    del model
    gc.collect()
    assert held() is None
