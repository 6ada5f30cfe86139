"""Exact results or a refusal: dense skinning weights, values beyond float32, shapes that
alternate on one engine, OpenCL contexts freed with their engine."""
import dataclasses
import gc

import numpy as np
import pytest
from conftest import BACKENDS, TOLERANCE, assert_matches_reference, requires_opencl

import smplgpu
from smplgpu.backends import WORKSPACE_LIMIT
from smplgpu.core.rotations import rodrigues

BACKEND_IDS = [b if d is None else f"{b}-{d}" for b, d in BACKENDS]


def with_influences(model, per_vertex, seed=0):
    """`model` with random convex weights over `per_vertex` random joints per vertex."""
    rng = np.random.default_rng(seed)
    n, k = model.n_verts, model.n_joints
    weights = np.zeros((n, k))
    joints = np.argsort(rng.random((n, k)), axis=1)[:, :per_vertex]
    np.put_along_axis(weights, joints, rng.dirichlet(np.ones(per_vertex), n), axis=1)
    return dataclasses.replace(model, weights=weights, name=f"{per_vertex}-influences")


@pytest.fixture(scope="module")
def mid_model():
    # SMPL's joints and blend-shape sizes, fewer vertices: fast engines for every backend
    return smplgpu.synthetic_model(n_verts=500, seed=5)


@pytest.mark.parametrize("backend", BACKENDS, ids=BACKEND_IDS)
@pytest.mark.parametrize("per_vertex", [9, 24], ids=["9-influences", "dense"])
def test_every_influence_is_skinned(mid_model, backend, per_vertex, rng):
    model = with_influences(mid_model, per_vertex)
    assert model.n_influences == per_vertex
    np.testing.assert_array_equal(  # the sparse layout holds the dense weights exactly
        np.take_along_axis(model.weights, model.skin_joints, 1), model.skin_weights)
    engine = smplgpu.Engine(model, backend=backend[0], device=backend[1])
    pose = rng.normal(0, 1.0, (3, 72)).astype(np.float32)
    betas = rng.normal(0, 1, (3, 10)).astype(np.float32)
    trans = rng.normal(0, 1, (3, 3)).astype(np.float32)
    assert_matches_reference(engine.forward(pose, betas, trans),
                             smplgpu.reference.forward(model, pose, betas, trans))


@pytest.mark.parametrize("name", ["pose", "betas", "trans"])
def test_values_beyond_float32_are_refused(engine, name):
    args = {"pose": np.zeros((2, 72)), "betas": np.zeros((2, 10)), "trans": np.zeros((2, 3))}
    args[name][1, 0] = 1e300  # finite in float64, Inf in float32
    with pytest.raises(ValueError, match=f"{name} holds NaN or Inf as float32"):
        engine.forward(**args)
    with pytest.raises(ValueError, match=f"{name} holds NaN or Inf as float32"):
        engine.forward_kinematics(**args)


def test_float64_device_arrays_beyond_float32_are_refused(engine):
    pose = np.zeros((2, 72))
    pose[0, 3] = -1e300
    if engine.backend == "warp":
        import warp as wp
        device_pose = wp.array(pose, dtype=wp.float64, device=engine.native_device)
    elif engine.backend == "opencl":
        import pyopencl.array as cla
        device_pose = cla.to_device(engine.native_device, pose)
    else:
        torch = pytest.importorskip("torch")
        device_pose = torch.from_numpy(pose)
    with pytest.raises(ValueError, match="pose holds NaN or Inf as float32"):
        engine.forward(device_pose)


def _pose_forms(aa, form):
    b = aa.shape[0]
    if form == "axis-angle":
        return aa
    if form == "axis-angle B×K×3":
        return aa.reshape(b, -1, 3)
    return rodrigues(aa.reshape(b, -1, 3)).astype(np.float32)


def test_forms_batches_and_betas_alternate_on_one_engine(engine, smpl_model, rng):
    """Each call shape gets buffers of its own shape and type, and only a few are kept."""
    calls = [  # (batch, pose form, betas: width or "shared", trans, skin)
        (3, "axis-angle", 10, True, True), (3, "matrices", 10, True, True),
        (3, "axis-angle B×K×3", 4, False, True), (3, "matrices", None, False, False),
        (5, "axis-angle", "shared", True, True), (1, "matrices", 2, True, True),
        (3, "axis-angle", None, False, True), (5, "matrices", 10, False, False),
        (3, "axis-angle", 10, True, True), (2, "axis-angle", 7, True, True),
    ]
    for batch, form, width, with_trans, skin in calls:
        aa = rng.normal(0, 1, (batch, 72)).astype(np.float32)
        betas = None
        if width == "shared":
            betas = rng.normal(0, 1, 10).astype(np.float32)
        elif width is not None:
            betas = rng.normal(0, 1, (batch, width)).astype(np.float32)
        trans = rng.normal(0, 1, (batch, 3)).astype(np.float32) if with_trans else None
        run = engine.forward if skin else engine.forward_kinematics
        out = run(_pose_forms(aa, form), betas, trans)
        full = None if betas is None else np.zeros((batch, 10), np.float32)
        if full is not None:
            full[:, :betas.shape[-1]] = betas
        ref = smplgpu.reference.forward(smpl_model, aa, full, trans)
        if not skin:
            assert out.vertices is None
            ref = dataclasses.replace(ref, vertices=None)
        assert_matches_reference(out, ref)
        assert len(engine.workspaces) <= WORKSPACE_LIMIT


def test_workspaces_are_bounded(engine):
    if engine.backend == "numpy":
        pytest.skip("the numpy backend keeps no buffers")
    for batch in range(1, 3 * WORKSPACE_LIMIT):
        engine.forward(np.zeros((batch, 72), np.float32))
    held = engine.workspaces
    assert len(held) == WORKSPACE_LIMIT
    assert [key.batch for key in held] == list(range(2 * WORKSPACE_LIMIT, 3 * WORKSPACE_LIMIT))


def test_an_opencl_engine_releases_what_it_made_on_its_context(small_model):
    """The context is the process's (one per device, shared); an engine's kernels,
    workspaces and outputs go with the engine. The program and the model's arrays are
    the context's, made by the first engine of the model and kept for the next."""
    requires_opencl()
    import pyopencl as cl
    pose = np.zeros((2, 3 * small_model.n_joints), np.float32)
    smplgpu.Engine(small_model, backend="opencl").forward(pose)
    gc.collect()
    context = smplgpu.backends.device_context("opencl").cl_context
    before = context.get_info(cl.context_info.REFERENCE_COUNT)
    engine = smplgpu.Engine(small_model, backend="opencl")
    engine.forward(pose)
    assert engine.native_device.context == context
    del engine
    gc.collect()
    assert context.get_info(cl.context_info.REFERENCE_COUNT) == before


@pytest.mark.parametrize("backend, device", BACKENDS)
@pytest.mark.parametrize("betas_shape", [(3, 0), (0,)])
def test_betas_with_no_components_are_zeros(backend, device, betas_shape):
    model = smplgpu.synthetic_model(n_verts=60, seed=3)
    pose = np.random.default_rng(0).normal(0, 0.5, (3, 72)).astype(np.float32)
    out = smplgpu.Engine(model, backend=backend, device=device).forward(pose, np.zeros(betas_shape, np.float32))
    ref = smplgpu.reference.forward(model, pose)
    np.testing.assert_allclose(out.vertices, ref.vertices, atol=TOLERANCE["vertices"], rtol=0)


@pytest.mark.parametrize("backend, device", BACKENDS)
@pytest.mark.parametrize("name, value", [("betas", 1e38), ("pose", 1e19), ("pose", 1e30), ("trans", 1e30)])
def test_finite_values_beyond_what_float32_computes_are_refused(backend, device, name, value):
    """Finite in float32, yet sin(1e19 rad) or a blend of 1e38 betas is not a body: refused."""
    model = smplgpu.synthetic_model(n_verts=60, seed=3)
    args = {"pose": np.zeros((2, 72), np.float32), "betas": np.zeros((2, 10), np.float32),
            "trans": np.zeros((2, 3), np.float32)}
    args[name][:] = value
    eng = smplgpu.Engine(model, backend=backend, device=device)
    with pytest.raises(ValueError, match=f"{name} holds NaN or Inf as float32, or values beyond"):
        eng.forward(**args)
    if backend == "warp":  # device arrays are checked on the device
        import warp as wp
        with pytest.raises(ValueError, match=f"{name} holds"):
            eng.forward(**{k: wp.array(v, device=device) for k, v in args.items()})
