"""The Engine's contract: input checking, device arrays in and out, backend choice."""
import os
import subprocess
import sys

import numpy as np
import pytest
from conftest import BACKENDS, TOLERANCE, assert_matches_reference

import smplgpu


@pytest.fixture(scope="module")
def warp_cpu(smpl_model):
    pytest.importorskip("warp")
    return smplgpu.Engine(smpl_model, backend="warp", device="cpu")


@pytest.mark.parametrize("pose_shape", [(2, 71), (2, 24, 3, 4), (0, 72), (72,)])
def test_bad_pose_shape_names_pose(warp_cpu, pose_shape):
    with pytest.raises(ValueError, match="pose"):
        warp_cpu.forward(np.zeros(pose_shape, np.float32))


def test_bad_dtypes_and_values(warp_cpu):
    with pytest.raises(TypeError, match="pose.*floating"):
        warp_cpu.forward(np.zeros((2, 72), np.int32))
    bad = np.zeros((2, 72), np.float32)
    bad[1, 5] = np.nan
    with pytest.raises(ValueError, match="pose holds NaN"):
        warp_cpu.forward(bad)
    with pytest.raises(ValueError, match="trans holds NaN"):
        warp_cpu.forward(np.zeros((2, 72)), trans=np.full((2, 3), np.inf))
    with pytest.raises(ValueError, match="betas has 11 components but the model has 10"):
        warp_cpu.forward(np.zeros((2, 72)), betas=np.zeros((2, 11)))
    with pytest.raises(ValueError, match=r"betas must be \(2, n\)"):
        warp_cpu.forward(np.zeros((2, 72)), betas=np.zeros((3, 10)))
    with pytest.raises(ValueError, match=r"trans must be \(2, 3\)"):
        warp_cpu.forward(np.zeros((2, 72)), trans=np.zeros((2, 2)))
    with pytest.raises(TypeError, match="betas must be an array|betas must have"):
        warp_cpu.forward(np.zeros((2, 72)), betas="tall")


def test_bad_backend_and_device(smpl_model):
    with pytest.raises(ValueError, match="backend must be one of"):
        smplgpu.Engine(smpl_model, backend="metal")
    with pytest.raises(ValueError, match="device 'cuda:7'"):
        smplgpu.Engine(smpl_model, backend="warp", device="cuda:7")
    with pytest.raises(TypeError, match="path_or_name"):
        smplgpu.Engine(42)


def test_warp_arrays_in_warp_arrays_out(warp_cpu, smpl_model):
    wp = pytest.importorskip("warp")
    rng = np.random.default_rng()
    pose = rng.normal(0, 1, (3, 72)).astype(np.float32)
    betas = rng.normal(0, 1, (3, 10)).astype(np.float32)
    out = warp_cpu.forward(wp.array(pose, device="cpu"), wp.array(betas, device="cpu"))
    assert isinstance(out.vertices, wp.array) and out.vertices.shape == (3, 6890, 3)
    ref = smplgpu.reference.forward(smpl_model, pose, betas)
    np.testing.assert_allclose(out.vertices.numpy(), ref.vertices, atol=TOLERANCE["vertices"], rtol=0)
    nan_pose = pose.copy()
    nan_pose[0, 0] = np.nan
    with pytest.raises(ValueError, match="pose holds NaN"):
        warp_cpu.forward(wp.array(nan_pose, device="cpu"))


@pytest.mark.parametrize("name, value", [("pose", np.nan), ("betas", np.inf), ("trans", 2e6), ("betas", -2e4)])
def test_warp_device_inputs_are_checked_in_one_launch_each_named(warp_cpu, name, value):
    # the three inputs share one kernel sized by the largest: the last value of the
    # shorter ones (betas, trans) must be reached too, and only the bad one named
    wp = pytest.importorskip("warp")
    arrays = {"pose": np.zeros((3, 72), np.float32), "betas": np.zeros((3, 10), np.float32),
              "trans": np.zeros((3, 3), np.float32)}
    arrays[name][-1, -1] = value
    with pytest.raises(ValueError, match=f"^{name} holds NaN"):
        warp_cpu.forward(**{k: wp.array(a, device="cpu") for k, a in arrays.items()})
    arrays[name][-1, -1] = 0
    warp_cpu.forward(**{k: wp.array(a, device="cpu") for k, a in arrays.items()})


def test_mixed_array_libraries_are_refused(warp_cpu):
    wp = pytest.importorskip("warp")
    with pytest.raises(TypeError, match="one array library"):
        warp_cpu.forward(wp.zeros((1, 72), dtype=float, device="cpu"), np.zeros((1, 10)))


def test_auto_backend_runs(smpl_model):
    eng = smplgpu.Engine(smpl_model)
    assert eng.backend in ("warp", "opencl", "numpy")
    out = eng.forward(np.zeros((1, 72)))
    assert out.vertices.shape == (1, 6890, 3)


def test_warp_tile_setting_is_checked(monkeypatch, small_model):
    pytest.importorskip("warp")
    monkeypatch.setenv("SMPLGPU_WARP_TILE", "64,32")
    with pytest.raises(ValueError, match="SMPLGPU_WARP_TILE"):
        smplgpu.Engine(small_model, backend="warp", device="cpu")


def test_warp_tile_setting_changes_the_tiles_not_the_result(monkeypatch, small_model, rng):
    pytest.importorskip("warp")
    pose = rng.normal(0, 0.7, (5, 3 * small_model.n_joints)).astype(np.float32)
    betas = rng.normal(0, 1, (5, small_model.n_betas)).astype(np.float32)
    ref = smplgpu.reference.forward(small_model, pose, betas)
    monkeypatch.setenv("SMPLGPU_WARP_TILE", "2,8,16,32")
    engine = smplgpu.Engine(small_model, backend="warp", device="cpu")
    assert engine.tile == (2, 8, 16, 32)
    np.testing.assert_allclose(engine.forward(pose, betas).vertices, ref.vertices,
                               atol=TOLERANCE["vertices"], rtol=0)


def _host(a):
    return a.numpy() if hasattr(a, "numpy") else a.get() if hasattr(a, "get") else np.asarray(a)


def test_forward_kinematics_matches_reference(engine, smpl_model, rng):
    pose = rng.normal(0, 1.5, (4, 72)).astype(np.float32)
    betas = rng.normal(0, 1, (4, 10)).astype(np.float32)
    trans = rng.normal(0, 1, (4, 3)).astype(np.float32)
    ref = smplgpu.reference.forward(smpl_model, pose, betas, trans)
    out = engine.forward_kinematics(pose, betas, trans)
    assert out.vertices is None and out.transforms.shape == (4, 24, 3, 4)
    for key in ("joints", "transforms"):
        np.testing.assert_allclose(getattr(out, key), getattr(ref, key), atol=TOLERANCE[key],
                                   rtol=0, err_msg=key)
    # the skinning transforms are rigid, and the rest pose maps to the identity
    rot = out.transforms[..., :3]
    np.testing.assert_allclose(rot @ rot.swapaxes(-1, -2), np.broadcast_to(np.eye(3), rot.shape),
                               atol=TOLERANCE["transforms"], rtol=0)
    rest = engine.forward_kinematics(np.zeros((1, 72)), betas[:1]).transforms[0]
    np.testing.assert_allclose(rest, np.broadcast_to(np.eye(3, 4), rest.shape),
                               atol=TOLERANCE["transforms"], rtol=0)


@pytest.fixture(scope="module")
def opencl_engine(smpl_model):
    pytest.importorskip("pyopencl")
    try:
        return smplgpu.Engine(smpl_model, backend="opencl")
    except RuntimeError as e:  # no OpenCL platform here
        pytest.skip(str(e))


def test_opencl_arrays_in_opencl_arrays_out(opencl_engine, smpl_model, rng):
    import pyopencl.array as cla
    queue = opencl_engine.native_device
    pose = rng.normal(0, 1, (3, 72)).astype(np.float32)
    betas = rng.normal(0, 1, (3, 10)).astype(np.float32)
    trans = rng.normal(0, 1, (3, 3)).astype(np.float32)
    ref = smplgpu.reference.forward(smpl_model, pose, betas, trans)
    args = [cla.to_device(queue, a) for a in (pose, betas, trans)]
    first = opencl_engine.forward(*args)
    second = opencl_engine.forward(*args)
    for out in (first, second):
        assert isinstance(out.vertices, cla.Array) and out.vertices.shape == (3, 6890, 3)
        assert out.vertices.context == queue.context
        for key, tol in TOLERANCE.items():
            np.testing.assert_allclose(getattr(out, key).get(), getattr(ref, key), atol=tol, rtol=0)
    assert first.vertices.data.int_ptr != second.vertices.data.int_ptr  # no aliasing
    fk = opencl_engine.forward_kinematics(*args)
    assert fk.vertices is None and isinstance(fk.joints, cla.Array)
    nan_pose = pose.copy()
    nan_pose[2, 7] = np.nan
    with pytest.raises(ValueError, match="pose holds NaN"):
        opencl_engine.forward(cla.to_device(queue, nan_pose))
    import pyopencl as cl
    # the context stays referenced while its queue is used (Intel's runtime refuses a
    # queue whose context was released)
    other_context = cl.Context([queue.device])
    other = cl.CommandQueue(other_context)
    with pytest.raises(ValueError, match="pose belongs to another OpenCL context"):
        opencl_engine.forward(cla.to_device(other, pose))


class DLPackOnly:
    """An array of a library smplgpu does not know (JAX, CuPy, ...): shape, dtype and
    the DLPack protocol, nothing else."""

    def __init__(self, array):
        self._array, self.shape, self.dtype = array, array.shape, array.dtype

    def __dlpack__(self, **kwargs):
        return self._array.__dlpack__(**kwargs)

    def __dlpack_device__(self):
        return self._array.__dlpack_device__()


def test_dlpack_input(engine, smpl_model, rng):
    if engine.device.startswith("cuda"):
        pytest.skip("the DLPack stand-in holds host memory")
    pose = rng.normal(0, 1, (2, 72)).astype(np.float32)
    betas = rng.normal(0, 1, (2, 10)).astype(np.float32)
    args = (DLPackOnly(pose), DLPackOnly(betas))
    if engine.backend == "opencl":
        with pytest.raises(TypeError, match="pose: the opencl backend takes NumPy or pyopencl"):
            engine.forward(*args)
        return
    out = engine.forward(*args)
    ref = smplgpu.reference.forward(smpl_model, pose, betas)
    for key, tol in TOLERANCE.items():
        np.testing.assert_allclose(_host(getattr(out, key)).reshape(getattr(ref, key).shape),
                                   getattr(ref, key), atol=tol, rtol=0, err_msg=key)
    nan_pose = pose.copy()
    nan_pose[1, 1] = np.inf
    with pytest.raises(ValueError, match="pose holds NaN"):
        engine.forward(DLPackOnly(nan_pose))


def test_numpy_backend_reads_torch_tensors_that_need_grad_or_are_bfloat16():
    torch = pytest.importorskip("torch")
    model = smplgpu.synthetic_model(n_verts=60, seed=0)
    pose = np.random.default_rng(0).normal(0, 0.4, (2, 72)).astype(np.float32)
    eng = smplgpu.Engine(model, backend="numpy")
    ref = smplgpu.reference.forward(model, pose).vertices
    with torch.no_grad():  # with grad mode on, an input that requires grad is refused
        out = eng.forward(torch.tensor(pose, requires_grad=True)).vertices
    np.testing.assert_allclose(out.numpy(), ref, atol=TOLERANCE["vertices"], rtol=0)
    assert eng.forward(torch.tensor(pose, dtype=torch.bfloat16)).vertices.shape == (2, 60, 3)


def test_opencl_views_that_are_not_whole_buffers_are_refused_by_name():
    cla = pytest.importorskip("pyopencl.array")
    model = smplgpu.synthetic_model(n_verts=60, seed=0)
    try:
        eng = smplgpu.Engine(model, backend="opencl")
    except RuntimeError:
        pytest.skip("no OpenCL platform")
    whole = cla.to_device(eng.native_device, np.zeros((4, 72), np.float32))
    with pytest.raises(ValueError, match="pose must be a C-contiguous pyopencl array at offset 0"):
        eng.forward(whole[2:])  # a view at an offset (the kernels read the buffer from its start)
    assert eng.forward(whole).vertices.shape == (4, 60, 3)


@pytest.mark.parametrize("shared_betas", [False, True])
def test_a_batch_beyond_device_memory_runs_in_parts(engine, smpl_model, rng, monkeypatch, shared_betas):
    """NumPy batches larger than the device's free memory holds go through in parts,
    with the same result as one call (the part size is forced small here)."""
    b = 7
    pose = rng.normal(0, 0.5, (b, 72)).astype(np.float32)
    betas = rng.normal(0, 1, smpl_model.n_betas if shared_betas else (b, smpl_model.n_betas)).astype(np.float32)
    trans = rng.normal(0, 1, (b, 3)).astype(np.float32)
    whole = engine.forward(pose, betas, trans)
    monkeypatch.setattr(engine._backend, "max_batch", lambda inputs, skin, dtype: 3, raising=False)
    batches, forward = [], engine._backend.forward
    monkeypatch.setattr(engine._backend, "forward", lambda inputs, **kw: batches.append(inputs.batch)
                        or forward(inputs, **kw))
    parts = engine.forward(pose, betas, trans)
    assert batches == [3, 3, 3]  # the last part padded: one workspace serves them all
    joints_only = engine.forward_kinematics(pose, betas, trans)
    for name in ("vertices", "joints", "transforms"):
        np.testing.assert_array_equal(getattr(parts, name), getattr(whole, name))
    np.testing.assert_array_equal(joints_only.joints, whole.joints)
    assert joints_only.vertices is None


def test_warp_free_body_without_betas(warp_cpu_default, rng):
    """The free body has no pose correctives; without betas the GEMM has no column left
    but its zero padding (it used to have none, and building it failed)."""
    engine, body = warp_cpu_default
    pose = rng.normal(0, 0.5, (3, 72)).astype(np.float32)
    for betas in (None, np.zeros((3, 0), np.float32)):
        got = engine.forward(pose, betas)
        np.testing.assert_allclose(got.vertices, smplgpu.reference.forward(body, pose).vertices,
                                   atol=TOLERANCE["vertices"], rtol=0)
        assert engine.forward_kinematics(pose, betas).vertices is None


@pytest.fixture(scope="module")
def warp_cpu_default():
    pytest.importorskip("warp")
    body = smplgpu.load_model("default")
    return smplgpu.Engine(body, backend="warp", device="cpu"), body


def test_warp_converted_inputs_are_kept_alive(warp_cpu, smpl_model, rng):
    """float64 or strided device inputs go through a converted copy, which the kernels must
    read while it is alive (a cached view that did not own it read freed memory)."""
    import warp as wp
    pose = rng.normal(0, 0.5, (4, 72))
    betas = rng.normal(0, 1, (4, smpl_model.n_betas))
    trans = rng.normal(0, 1, (4, 3))
    expected = smplgpu.reference.forward(smpl_model, pose, betas, trans).vertices
    for _ in range(3):  # reuse of freed memory shows on a later call
        args = [wp.array(a, dtype=wp.float64, device="cpu") for a in (pose, betas, trans)]
        got = warp_cpu.forward(*args).vertices.numpy()
        np.testing.assert_allclose(got, expected, atol=TOLERANCE["vertices"], rtol=0)


def test_strided_torch_out_is_refused(warp_cpu, smpl_model):
    torch = pytest.importorskip("torch")
    b, n, k = 2, smpl_model.n_verts, smpl_model.n_joints
    out = smplgpu.ForwardOutput(torch.zeros(n, b, 3).permute(1, 0, 2), torch.zeros(b, k, 3),
                                torch.zeros(b, k, 3, 4))
    with pytest.raises(ValueError, match="out.vertices must be contiguous"):
        warp_cpu.forward(torch.zeros(b, 72), out=out)


@pytest.mark.parametrize("make", ["read-only", "strided", "fortran"])
def test_numpy_out_that_cannot_take_the_outputs_is_refused(engine, smpl_model, make):
    """A NumPy `out` of the right shape and dtype that is read-only, a strided view or
    Fortran-ordered is refused by name (a C-order copy would scramble a Fortran array)."""
    b, n, k = 2, smpl_model.n_verts, smpl_model.n_joints
    vertices = {"read-only": lambda: np.zeros((b, n, 3), np.float32),
                "strided": lambda: np.zeros((b, n, 6), np.float32)[..., ::2],
                "fortran": lambda: np.zeros((b, n, 3), np.float32, order="F")}[make]()
    vertices.flags.writeable = make != "read-only"
    out = smplgpu.ForwardOutput(vertices, np.zeros((b, k, 3), np.float32), np.zeros((b, k, 3, 4), np.float32))
    with pytest.raises(ValueError, match="out.vertices must be a writeable C-contiguous"):
        engine.forward(np.zeros((b, 72), np.float32), out=out)


def test_opencl_outputs_dropped_before_they_are_read_leave_memory_alone(opencl_engine, smpl_model, rng):
    """On a CPU device the kernels write new NumPy outputs in place: outputs dropped
    before anything waited for them (an error on the way) must not be written after
    their memory is freed and handed out again."""
    import gc
    backend = opencl_engine._backend
    b = 64
    pose = rng.normal(0, 0.5, (b, 72)).astype(np.float32)
    for _ in range(10):
        backend.forward(opencl_engine._inputs(pose, None, None, None, True))  # dropped at once
        gc.collect()
        fresh = np.zeros((b, smpl_model.n_verts, 3), np.float32)  # likely the memory just freed
        backend.queue.finish()
        assert not fresh.any()
    assert_matches_reference(opencl_engine.forward(pose), smplgpu.reference.forward(smpl_model, pose))


OPENCL_BEYOND_ONE_BUFFER = """
import sys
import numpy as np, pyopencl as cl, pyopencl.array, smplgpu
from smplgpu.backends.opencl_device import find_device
device = sys.argv[1]
dev = find_device(device)
model = smplgpu.synthetic_model()
bytes_per_body = model.n_verts * 12
b = dev.max_mem_alloc_size // bytes_per_body + 50  # one vertices buffer cannot hold them
pose = np.random.default_rng(0).normal(0, 0.3, (b, 72)).astype(np.float32)
out = smplgpu.Engine(model, backend="opencl", device=device).forward(pose)
rows = [0, b // 2, b - 1]
ref = smplgpu.reference.forward(model, pose[rows])
print(b, out.vertices.shape[0], float(np.abs(out.vertices[rows] - ref.vertices).max()))
engine = smplgpu.Engine(model, backend="opencl", device=device)
try:  # device arrays cannot be split for the caller: refused by name
    engine.forward(cl.array.to_device(engine.native_device, pose))
except ValueError as e:
    assert str(e).startswith("pose: a batch of"), e
else:
    raise AssertionError("no error for device arrays beyond the largest buffer")
"""


def test_opencl_batch_beyond_the_largest_buffer_runs_in_parts(opencl_engine):
    """A batch whose vertices exceed the device's largest buffer (PoCL limited to 1 GB,
    so 256 MB a buffer: about 3300 SMPL bodies) runs in parts instead of failing to
    make the buffer."""
    pocl_cpu = ("Portable Computing Language" in opencl_engine._backend._dev.platform.name
                and opencl_engine.device_info["type"] == "cpu")
    if not pocl_cpu:
        pytest.skip("the memory limit is set through POCL_MEMORY_LIMIT, on PoCL's CPU device")
    env = dict(os.environ, POCL_MEMORY_LIMIT="1")
    run = subprocess.run([sys.executable, "-c", OPENCL_BEYOND_ONE_BUFFER, opencl_engine.device], env=env,
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    b, got, err = run.stdout.split()
    assert int(got) == int(b) and float(err) <= TOLERANCE["vertices"]


CUDA_DEVICES = [d for b, d in BACKENDS if b == "warp" and d.startswith("cuda")]


@pytest.mark.parametrize("device", CUDA_DEVICES or [
    pytest.param("cuda:0", marks=pytest.mark.skip("no CUDA device"))])
def test_the_cuda_pool_keeps_freed_memory_unless_the_caller_set_it(device):
    import warp as wp

    from smplgpu.backends import warp_device as warp_devices
    before = wp.get_mempool_release_threshold(device)
    try:
        for user_value, expected in ((0, None), (12345, 12345)):
            wp.set_mempool_release_threshold(device, user_value)
            warp_devices._pools_set.discard(device)  # noqa: SLF001 (the once-per-device memo, reset)
            warp_devices.warp_device(device)
            kept = wp.get_mempool_release_threshold(device)
            if expected is None:  # CUDA's default: the library's share of the memory
                assert kept > 0
            else:
                assert kept == expected
    finally:
        wp.set_mempool_release_threshold(device, before)


def _torch_inputs(torch, rng, batch=3):
    """pose (float64, as torch users often hold it), betas and trans as torch CPU tensors,
    and the same values as NumPy float32."""
    host = (rng.normal(0, 0.7, (batch, 72)), rng.normal(0, 1, (batch, 10)), rng.normal(0, 0.5, (batch, 3)))
    host = tuple(a.astype(np.float32) for a in host)
    return (torch.from_numpy(host[0].astype(np.float64)), torch.from_numpy(host[1]),
            torch.from_numpy(host[2])), host


def test_torch_cpu_tensors_in_torch_tensors_out(engine, smpl_model, rng):
    """Every backend that reads host memory takes torch CPU tensors (OpenCL too, which
    "auto" picks where no CUDA device is) and gives torch tensors back, or writes `out`."""
    torch = pytest.importorskip("torch")
    if engine.device.startswith("cuda"):
        pytest.skip("torch tensors on a CUDA engine are CUDA tensors")
    tensors, host = _torch_inputs(torch, rng)
    ref = smplgpu.reference.forward(smpl_model, *host)
    out = engine.forward(*tensors)
    assert all(isinstance(a, torch.Tensor) and a.device.type == "cpu"
               for a in (out.vertices, out.joints, out.transforms))
    assert_matches_reference(smplgpu.ForwardOutput(*(a.numpy() for a in (out.vertices, out.joints,
                                                                          out.transforms))), ref)
    b, n, k = len(host[0]), smpl_model.n_verts, smpl_model.n_joints
    into = smplgpu.ForwardOutput(torch.zeros(b, n, 3), torch.zeros(b, k, 3), torch.zeros(b, k, 3, 4))
    assert engine.forward(*tensors, out=into) is into
    assert_matches_reference(smplgpu.ForwardOutput(into.vertices.numpy(), into.joints.numpy(),
                                                   into.transforms.numpy()), ref)
    fk = engine.forward_kinematics(*tensors)
    assert fk.vertices is None
    np.testing.assert_allclose(fk.joints.numpy(), ref.joints, atol=TOLERANCE["joints"], rtol=0)


def test_opencl_refuses_torch_tensors_off_the_cpu_by_name(opencl_engine):
    torch = pytest.importorskip("torch")
    devices = ["meta"] + (["cuda"] if torch.cuda.is_available() else [])  # "meta": a device that is not the CPU
    for device in devices:
        with pytest.raises(TypeError, match=rf"pose is a torch tensor on {device}.*CPU only: pass pose.cpu\(\), "
                                            "or use backend='warp'"):
            opencl_engine.forward(torch.zeros(2, 72, device=device), check_inputs=False)


@pytest.mark.parametrize("name", ["pose", "betas", "trans"])
def test_inputs_that_require_grad_are_refused_while_grad_mode_is_on(engine, smpl_model, rng, name):
    """The forward is not differentiable: a tensor that requires grad would come back
    detached without a word; refused by name, with how to call it instead."""
    torch = pytest.importorskip("torch")
    tensors, host = _torch_inputs(torch, rng)
    args = dict(zip(("pose", "betas", "trans"), tensors))
    args[name] = args[name].clone().requires_grad_()
    with pytest.raises(TypeError, match=rf"{name} requires grad, but the forward is not differentiable.*"
                                        rf"torch.no_grad\(\) or torch.inference_mode\(\), or pass {name}.detach\(\)"):
        engine.forward(**args)
    if engine.device.startswith("cuda"):
        return  # CPU tensors: refused above, before the backend; run only where they are native
    ref = smplgpu.reference.forward(smpl_model, *host)
    for mode in (torch.no_grad, torch.inference_mode):
        with mode():
            out = engine.forward(**args)
        np.testing.assert_allclose(out.vertices.numpy(), ref.vertices, atol=TOLERANCE["vertices"], rtol=0)
