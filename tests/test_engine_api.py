"""The Engine's contract: input checking, device arrays in and out, backend choice."""
import numpy as np
import pytest
from conftest import TOLERANCE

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
    assert engine._backend.skin_tile == (2, 8, 16)
    np.testing.assert_allclose(engine.forward(pose, betas).vertices, ref.vertices,
                               atol=TOLERANCE["vertices"], rtol=0)
