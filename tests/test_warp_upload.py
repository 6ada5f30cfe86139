"""The staged upload of large arrays onto Warp devices (smplgpu.backends.warp_upload):
every layout and dtype arrives as NumPy's cast of it, in stages much smaller than the
array, on every Warp device here, also from threads uploading at once."""
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from conftest import BACKENDS

wp = pytest.importorskip("warp")
from smplgpu.backends.warp_upload import upload  # noqa: E402

DEVICES = [device for backend, device in BACKENDS if backend == "warp"]


def _sources(rng):
    h = rng.normal(0, 2, (301, 37, 3))
    return {"float64": h, "float32": h.astype(np.float32), "fortran": np.asfortranarray(h),
            "strided": h[::2], "transposed": np.ascontiguousarray(h.transpose(1, 0, 2)).transpose(1, 0, 2)}


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("stage_bytes", [1 << 10, 5000, 1 << 30])  # many stages, a ragged last one, none
def test_every_layout_arrives_as_its_float32_cast(device, stage_bytes, rng):
    for name, src in _sources(rng).items():
        out = upload(src, wp.vec3, wp.get_device(device), stage_bytes=stage_bytes)
        assert out.shape == src.shape[:-1] and out.dtype == wp.vec3, name
        np.testing.assert_array_equal(out.numpy(), src.astype(np.float32), err_msg=name)


@pytest.mark.parametrize("device", DEVICES)
def test_scalars_ints_and_values_beyond_float32(device, rng):
    dev = wp.get_device(device)
    ints = rng.integers(-1000, 1000, (500, 9))
    np.testing.assert_array_equal(upload(ints, int, dev, stage_bytes=256).numpy(), ints.astype(np.int32))
    big = rng.normal(0, 1, (400, 5))
    big[123, 4] = 1e300  # finite in float64: Inf in float32, which the fit's device scan refuses
    out = upload(big, float, dev, stage_bytes=128).numpy()
    assert np.isinf(out[123, 4]) and np.isfinite(np.delete(out.reshape(-1), 123 * 5 + 4)).all()


@pytest.mark.parametrize("device", DEVICES)
def test_uploads_from_several_threads_share_the_stages(device, rng):
    dev = wp.get_device(device)
    arrays = [rng.normal(0, 1, (200 + 17 * i, 50, 3)) for i in range(6)]
    with ThreadPoolExecutor(3) as pool:
        outs = list(pool.map(lambda a: upload(a, wp.vec3, dev, stage_bytes=2048).numpy(), arrays))
    for a, out in zip(arrays, outs):
        np.testing.assert_array_equal(out, a.astype(np.float32))


@pytest.mark.parametrize("device", DEVICES)
def test_shapes_that_do_not_end_in_the_vector_are_refused(device):
    dev = wp.get_device(device)
    for shape in [(4000, 4), (4000, 6), (3,), (4000, 2)]:
        for stage_bytes in (1024, 1 << 30):  # staged and direct alike
            with pytest.raises(ValueError, match="must end in an axis of 3"):
                upload(np.zeros(shape), wp.vec3, dev, stage_bytes=stage_bytes)
    with pytest.raises(TypeError, match="scalar and vector dtypes"):
        upload(np.zeros((100, 3, 3)), wp.mat33, dev, stage_bytes=1024)


@pytest.mark.parametrize("device", DEVICES)
def test_a_failed_copy_leaves_the_stages_to_the_next_upload(device, rng, monkeypatch):
    """Every copying thread has finished with a stage before an error goes on, so no
    late write of a failed upload lands in the next upload's rows."""
    import threading
    import time

    from smplgpu.backends import warp_upload
    monkeypatch.setattr(warp_upload, "COPY_THREADS", 4)
    monkeypatch.setattr(warp_upload, "_pool", None)  # a pool of 4 threads for this test
    real, finished, lock = warp_upload._copy_rows, [], threading.Lock()

    def copy_rows(stage, host, first, a, b):
        if a == 0:
            raise MemoryError("the first thread's rows fail at once")
        time.sleep(0.2)  # the others are still writing when it fails
        real(stage, host, first, a, b)
        with lock:
            finished.append(a)

    monkeypatch.setattr(warp_upload, "_copy_rows", copy_rows)
    host = rng.normal(0, 1, (4000, 8))
    with pytest.raises(MemoryError):
        upload(host, float, wp.get_device(device), stage_bytes=8192)
    assert len(finished) == 3  # the other three threads were done before the error came out
    monkeypatch.setattr(warp_upload, "_copy_rows", real)
    np.testing.assert_array_equal(upload(host, float, wp.get_device(device), stage_bytes=8192).numpy(),
                                  host.astype(np.float32))


@pytest.mark.skipif(not hasattr(__import__("os"), "fork"), reason="no fork here")
@pytest.mark.parametrize("device", [d for d in DEVICES if d == "cpu"])
def test_a_forked_child_uploads_after_its_parent_did(device, rng, tmp_path):
    """The copy threads and locks start afresh in a forked child (the parent's threads
    are not there): a staged upload in the child finishes and is right."""
    import multiprocessing
    dev = wp.get_device(device)
    host = rng.normal(0, 1, (2000, 3))
    upload(host, wp.vec3, dev, stage_bytes=1024)  # the parent's pool and stages exist
    child = multiprocessing.get_context("fork").Process(target=_upload_and_save, args=(host, str(tmp_path / "out.npy")))
    child.start()
    child.join(30)
    if child.is_alive():
        child.kill()
        pytest.fail("the forked child's upload hung")
    assert child.exitcode == 0
    np.testing.assert_array_equal(np.load(tmp_path / "out.npy"), host.astype(np.float32))


def _upload_and_save(host, path):
    np.save(path, upload(host, wp.vec3, wp.get_device("cpu"), stage_bytes=1024).numpy())
