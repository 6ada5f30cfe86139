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
