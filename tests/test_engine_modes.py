"""Precision modes, float16 vertices from the kernel, check_inputs=False, out= and the
replay of repeated calls, on every backend against the reference."""
import dataclasses

import numpy as np
import pytest
from conftest import BACKENDS, MODE_VERTEX_TOLERANCE, TOLERANCE, assert_matches_reference, requires_opencl

import smplgpu

BACKEND_IDS = [b if d is None else f"{b}-{d}" for b, d in BACKENDS]


@pytest.fixture(scope="module")
def mid_model():
    return smplgpu.synthetic_model(n_verts=700, seed=7)


def inputs(rng, b):
    return (rng.normal(0, 1.0, (b, 72)).astype(np.float32),
            rng.normal(0, 1.5, (b, 10)).astype(np.float32),
            rng.normal(0, 1, (b, 3)).astype(np.float32))


@pytest.mark.parametrize("precision", ["fp32", "tf32", "fp16", "bf16"])
@pytest.mark.parametrize("backend", BACKENDS, ids=BACKEND_IDS)
def test_precision_modes_match_reference(mid_model, backend, precision, rng):
    engine = smplgpu.Engine(mid_model, backend=backend[0], device=backend[1], precision=precision)
    assert engine.precision == precision
    args = inputs(rng, 5)
    out = engine.forward(*args)
    ref = smplgpu.reference.forward(mid_model, *args)
    np.testing.assert_allclose(out.vertices, ref.vertices, atol=MODE_VERTEX_TOLERANCE[precision], rtol=0)
    # forward kinematics is fp32 in every mode
    for key in ("joints", "transforms"):
        np.testing.assert_allclose(getattr(out, key), getattr(ref, key), atol=TOLERANCE[key], rtol=0)
    half = engine.forward(*args, vertex_dtype="float16").vertices
    assert half.dtype == np.float16
    np.testing.assert_array_equal(half, out.vertices.astype(np.float16))


WARP_BACKENDS = [b for b in BACKENDS if b[0] == "warp"]


@pytest.mark.parametrize("precision", ["fp32", "fp16"])
@pytest.mark.parametrize("backend", WARP_BACKENDS, ids=[d for _, d in WARP_BACKENDS])
def test_small_batches_skin_bit_for_bit_as_in_a_full_tile(mid_model, backend, precision, rng):
    # fp32 batches of up to SMALL_BATCH_ROWS bodies run the GEMM in shorter tiles; a
    # body's vertices must not depend on that (same K chunks, same order of the sums),
    # nor in the tensor-core modes, which keep the full tile (on CUDA its MMAs differ)
    from smplgpu.kernels import warp_lbs
    engine = smplgpu.Engine(mid_model, backend=backend[0], device=backend[1], precision=precision)
    args = inputs(rng, warp_lbs.SMALL_BATCH_ROWS + 3)
    full = engine.forward(*args).vertices
    for b in (1, warp_lbs.SMALL_BATCH_ROWS):
        small = engine.forward(*(a[:b] for a in args)).vertices
        np.testing.assert_array_equal(small, full[:b])


def test_unknown_precision_is_refused(small_model):
    with pytest.raises(ValueError, match=r"precision must be one of \('fp32', 'tf32', 'fp16', 'bf16'\), got 'fp8'"):
        smplgpu.Engine(small_model, backend="numpy", precision="fp8")


def test_float16_vertices_from_forward(engine, rng):
    args = inputs(rng, 3)
    full = engine.forward(*args).vertices
    half = engine.forward(*args, vertex_dtype="float16")
    assert half.vertices.dtype == np.float16 and half.joints.dtype == np.float32
    np.testing.assert_array_equal(half.vertices, full.astype(np.float16))
    assert any(key.vertex_dtype == "float16" for key in engine.workspaces) or engine.backend == "numpy"
    with pytest.raises(ValueError, match=r"vertex_dtype must be one of \('float32', 'float16'\)"):
        engine.forward(*args, vertex_dtype="int8")


def test_check_inputs_false_skips_the_finiteness_check(engine):
    pose = np.zeros((2, 72), np.float32)
    pose[1, 4] = np.nan
    with pytest.raises(ValueError, match="pose holds NaN"):
        engine.forward(pose)
    out = engine.forward(pose, check_inputs=False)  # the caller vouched: no check, no error
    assert np.isnan(out.vertices[1]).any()
    assert np.isfinite(out.vertices[0]).all()


def test_out_numpy_arrays_are_filled_and_returned(engine, smpl_model, rng):
    args = inputs(rng, 2)
    out = smplgpu.ForwardOutput(vertices=np.empty((2, 6890, 3), np.float32),
                                joints=np.empty((2, 24, 3), np.float32),
                                transforms=np.empty((2, 24, 3, 4), np.float32))
    for _ in range(2):  # the second call may replay a captured graph
        args = inputs(rng, 2)
        assert engine.forward(*args, out=out) is out
        assert_matches_reference(out, smplgpu.reference.forward(smpl_model, *args))
    fk = dataclasses.replace(out, vertices=None)
    assert engine.forward_kinematics(*args, out=fk) is fk
    bad = dataclasses.replace(out, vertices=np.empty((2, 6890, 3), np.float16))
    with pytest.raises(ValueError, match=r"out.vertices must be \(2, 6890, 3\) float32, got \(2, 6890, 3\) float16"):
        engine.forward(*args, out=bad)
    with pytest.raises(ValueError, match=r"out.joints must be \(2, 24, 3\) float32"):
        engine.forward(*args, out=dataclasses.replace(out, joints=np.empty((3, 24, 3), np.float32)))


def test_repeated_device_calls_follow_their_inputs(smpl_model, rng):
    """Same input and output arrays call after call (what a replayed graph reads and
    writes): every result follows the inputs' current contents."""
    wp = pytest.importorskip("warp")
    engine = smplgpu.Engine(smpl_model, backend="warp", device="cpu")
    dev = engine.native_device
    pose, betas, trans = (wp.zeros(shape, dtype=float, device=dev) for shape in ((4, 72), (4, 10), (4, 3)))
    out = smplgpu.ForwardOutput(*(wp.empty(shape, dtype=dtype, device=dev) for shape, dtype in (
        ((4, 6890, 3), wp.float16), ((4, 24, 3), float), ((4, 24, 3, 4), float))))
    for _ in range(4):
        args = inputs(rng, 4)
        for device_array, host in zip((pose, betas, trans), args):
            device_array.assign(host)
        assert engine.forward(pose, betas, trans, vertex_dtype="float16", out=out) is out
        ref = smplgpu.reference.forward(smpl_model, *args)
        np.testing.assert_allclose(out.vertices.numpy(), ref.vertices, atol=2e-3, rtol=0)  # float16
        np.testing.assert_allclose(out.joints.numpy(), ref.joints, atol=TOLERANCE["joints"], rtol=0)
    fresh = engine.forward(pose, betas, trans)  # without out: new arrays, never the caller's
    assert fresh.vertices.ptr != out.vertices.ptr


def test_opencl_out_arrays(smpl_model, rng):
    requires_opencl()
    import pyopencl.array as cla
    engine = smplgpu.Engine(smpl_model, backend="opencl")
    q = engine.native_device
    args = inputs(rng, 3)
    out = smplgpu.ForwardOutput(cla.empty(q, (3, 6890, 3), np.float16), cla.empty(q, (3, 24, 3), np.float32),
                                cla.empty(q, (3, 24, 3, 4), np.float32))
    got = engine.forward(*(cla.to_device(q, a) for a in args), vertex_dtype="float16", out=out)
    assert got is out
    ref = smplgpu.reference.forward(smpl_model, *args)
    np.testing.assert_allclose(out.vertices.get(), ref.vertices, atol=2e-3, rtol=0)
    np.testing.assert_allclose(out.transforms.get(), ref.transforms, atol=TOLERANCE["transforms"], rtol=0)
