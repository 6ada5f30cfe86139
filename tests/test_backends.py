"""Every backend against the float64 reference on fresh random inputs."""
import numpy as np
import pytest
from conftest import BACKENDS, TOLERANCE, assert_matches_reference

import smplgpu
from smplgpu.core.rotations import rodrigues


def random_inputs(rng, b, scale=1.0, n_betas=10):
    pose = rng.normal(0, scale, (b, 72)).astype(np.float32)
    betas = rng.normal(0, 1.5, (b, n_betas)).astype(np.float32)
    trans = rng.normal(0, 1, (b, 3)).astype(np.float32)
    return pose, betas, trans


@pytest.mark.parametrize("scale", [2.0, 1e-4, 1e-7], ids=["large", "small", "near-zero"])
def test_axis_angle_matches_reference(engine, smpl_model, rng, scale):
    pose, betas, trans = random_inputs(rng, 5, scale)
    out = engine.forward(pose, betas, trans)
    assert out.vertices.shape == (5, 6890, 3) and out.vertices.dtype == np.float32
    assert out.joints.shape == (5, 24, 3) and out.transforms.shape == (5, 24, 3, 4)
    assert_matches_reference(out, smplgpu.reference.forward(smpl_model, pose, betas, trans))


def test_angles_of_pi_and_beyond(engine, smpl_model, rng):
    axis = rng.normal(size=(3, 24, 3))
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    pose = (axis * np.array([np.pi, 2 * np.pi - 1e-3, 5.0])[:, None, None]).reshape(3, 72)
    pose = pose.astype(np.float32)
    assert_matches_reference(engine.forward(pose), smplgpu.reference.forward(smpl_model, pose))


def test_rotation_matrix_input(engine, smpl_model, rng):
    pose, betas, trans = random_inputs(rng, 4)
    rot = rodrigues(pose.reshape(4, 24, 3)).astype(np.float32)
    out = engine.forward(rot, betas, trans)
    assert_matches_reference(out, smplgpu.reference.forward(smpl_model, pose, betas, trans))


def test_shared_and_partial_betas(engine, smpl_model, rng):
    pose, _, trans = random_inputs(rng, 3)
    shared = rng.normal(0, 1, 10).astype(np.float32)
    assert_matches_reference(engine.forward(pose, shared, trans),
                             smplgpu.reference.forward(smpl_model, pose, np.tile(shared, (3, 1)), trans))
    partial = rng.normal(0, 1, (3, 4)).astype(np.float32)
    padded = np.concatenate([partial, np.zeros((3, 6), np.float32)], axis=1)
    assert_matches_reference(engine.forward(pose, partial, trans),
                             smplgpu.reference.forward(smpl_model, pose, padded, trans))


def test_missing_betas_and_trans_are_zeros(engine, smpl_model, rng):
    pose, _, _ = random_inputs(rng, 2)
    out = engine.forward(pose)
    ref = smplgpu.reference.forward(smpl_model, pose, np.zeros((2, 10)), np.zeros((2, 3)))
    assert_matches_reference(out, ref)


def test_zero_pose_gives_template_plus_shape_blend(engine, smpl_model, rng):
    betas = rng.normal(0, 1, (2, 10))
    trans = rng.normal(0, 1, (2, 3))
    out = engine.forward(np.zeros((2, 72)), betas, trans)
    expected = (smpl_model.v_template + np.einsum("vcs,bs->bvc", smpl_model.shapedirs, betas)
                + trans[:, None])
    np.testing.assert_allclose(out.vertices, expected, atol=TOLERANCE["vertices"], rtol=0)


def test_root_rotation_moves_the_body_rigidly(engine, smpl_model, rng):
    betas = rng.normal(0, 1, (1, 10))
    root = rng.normal(0, 1.5, 3)
    pose = np.zeros((1, 72))
    pose[0, :3] = root
    rest = engine.forward(np.zeros((1, 72)), betas).vertices[0].astype(np.float64)
    moved = engine.forward(pose, betas).vertices[0]
    pelvis = smplgpu.reference.forward(smpl_model, np.zeros((1, 72)), betas).joints[0, 0]
    expected = (rest - pelvis) @ rodrigues(root).T + pelvis
    np.testing.assert_allclose(moved, expected, atol=TOLERANCE["vertices"], rtol=0)


def test_float64_and_list_inputs(engine, smpl_model, rng):
    pose, betas, trans = random_inputs(rng, 2)
    out = engine.forward(pose.astype(np.float64).tolist(), betas.astype(np.float64), trans)
    assert out.vertices.dtype == np.float32
    assert_matches_reference(out, smplgpu.reference.forward(smpl_model, pose, betas, trans))


def test_repeated_calls_with_changing_batch(engine, smpl_model, rng):
    first = None
    for b in (3, 1, 7, 3):
        pose, betas, trans = random_inputs(rng, b)
        out = engine.forward(pose, betas, trans)
        if first is None:
            first = (out.vertices, pose, betas, trans)
        assert_matches_reference(out, smplgpu.reference.forward(smpl_model, pose, betas, trans))
    # results handed out earlier are not overwritten by later calls
    np.testing.assert_allclose(first[0], smplgpu.reference.forward(smpl_model, *first[1:]).vertices,
                               atol=TOLERANCE["vertices"], rtol=0)


def test_torch_in_torch_out(engine, smpl_model, rng):
    torch = pytest.importorskip("torch")
    if engine.backend == "opencl":
        pytest.skip("the OpenCL backend takes NumPy and PyOpenCL arrays")
    pose, betas, trans = random_inputs(rng, 2)
    device = "cuda" if engine.device.startswith("cuda") else "cpu"
    out = engine.forward(*(torch.from_numpy(a).to(device) for a in (pose, betas, trans)))
    assert isinstance(out.vertices, torch.Tensor) and out.vertices.shape == (2, 6890, 3)
    ref = smplgpu.reference.forward(smpl_model, pose, betas, trans)
    np.testing.assert_allclose(out.vertices.cpu().numpy(), ref.vertices,
                               atol=TOLERANCE["vertices"], rtol=0)


def test_submitted_batches_match_reference(engine, smpl_model, rng):
    """submit/result (on CUDA: pinned buffers, copy and compute streams, two slots)."""
    batches = [random_inputs(rng, b) for b in (5, 3, 7, 2)]
    pending = [engine.submit(*args) for args in batches[:3]]  # the third reuses a slot
    pending.append(engine.submit(batches[3][0]))  # no betas, no trans
    results = [p.result() for p in pending]
    for (pose, betas, trans), out in zip(batches[:3], results[:3]):
        assert isinstance(out.vertices, np.ndarray)
        assert_matches_reference(out, smplgpu.reference.forward(smpl_model, pose, betas, trans))
    assert_matches_reference(results[3], smplgpu.reference.forward(smpl_model, batches[3][0]))
    with pytest.raises(ValueError, match="pose"):
        engine.submit(np.zeros((2, 5)))


def test_submitted_float16_vertices_are_the_rounded_float32_ones(engine, rng):
    """float16 (converted on the device on CUDA) is float32 rounded to nearest even."""
    pose, betas, trans = random_inputs(rng, 6)
    full = engine.submit(pose, betas, trans).result().vertices
    half = [engine.submit(pose, betas, trans, vertex_dtype="float16") for _ in range(3)]
    for pending in half:  # three batches through two slots
        out = pending.result()
        assert out.vertices.dtype == np.float16 and out.vertices.shape == full.shape
        np.testing.assert_array_equal(out.vertices, full.astype(np.float16))
    with pytest.raises(ValueError, match="vertex_dtype"):
        engine.submit(pose, vertex_dtype="float64")


@pytest.mark.parametrize("backend", BACKENDS, ids=lambda p: p[0] if p[1] is None else f"{p[0]}-{p[1]}")
def test_any_skinning_weights_and_vertex_order(backend, rng):
    """Kernels that skin blocks of neighbouring vertices as vectors (OpenCL) regroup the
    vertices: weights dense over every joint or on one joint alone, a vertex count that is
    no multiple of 16 and a shuffled vertex order all skin as the reference does, in
    float32 and float16."""
    base = smplgpu.synthetic_model(n_verts=203, n_joints=7, n_betas=3, seed=int(rng.integers(1 << 30)))
    weights = rng.random((203, 7)) * (rng.random((203, 7)) < 0.6)
    weights[:5] = rng.random((5, 7)) + 0.01  # dense
    weights[5:9] = np.eye(7)[rng.integers(0, 7, 4)]  # one joint
    weights[weights.sum(1) == 0, 0] = 1
    weights /= weights.sum(1, keepdims=True)
    order = rng.permutation(203)
    model = smplgpu.BodyModel(v_template=base.v_template[order], shapedirs=base.shapedirs[order],
                              posedirs=base.posedirs[order], J_regressor=base.J_regressor[:, order],
                              weights=weights, parents=base.parents, faces=base.faces)
    engine = smplgpu.Engine(model, backend=backend[0], device=backend[1])
    pose, betas, trans = random_inputs(rng, 9, n_betas=3)
    pose = pose[:, :21]
    ref = smplgpu.reference.forward(model, pose, betas, trans)
    full = engine.forward(pose, betas, trans)
    assert_matches_reference(full, ref)
    half = engine.forward(pose, betas, trans, vertex_dtype="float16").vertices
    np.testing.assert_array_equal(np.asarray(half), np.asarray(full.vertices).astype(np.float16))
