"""synth's sampling on every backend against its float64 specification: the generator's
words bit for bit, then bodies, cameras, 2D joints, projected meshes and their boxes."""
import numpy as np
import pytest
from conftest import BACKENDS, SYNTH_TOLERANCE

import smplgpu
from smplgpu import counter_rng
from smplgpu import synth_sampling as spec
from smplgpu.synth import procedural_bank
from smplgpu.synth_device import sampler, split_cameras

DEVICE_BACKENDS = [p for p in BACKENDS if p[0] != "numpy"]
IMAGE = (640, 480)
_engines = {}


def _engine(backend, device):
    """The free body's engine per backend, kept for the session (builds once)."""
    if (backend, device) not in _engines:
        _engines[backend, device] = smplgpu.Engine("default", backend=backend, device=device)
    return _engines[backend, device]


def _seed_and_index(rng):
    """A fresh seed anywhere in [0, 2**63) and sample indices beyond 2**32 too."""
    seed = int(rng.integers(0, 2**63 - 1, dtype=np.int64, endpoint=True))
    first = int(rng.integers(0, 2**40))
    return seed, first, np.sort(rng.choice(400, 48, replace=False)).astype(np.int32)


def test_uniforms_exact_in_float32(rng):
    seed, first, rows = _seed_and_index(rng)
    u = counter_rng.uniform(seed, first + rows.astype(np.int64), np.arange(64)[:, None])
    assert (u.astype(np.float32) == u).all() and (0 <= u).all() and (u < 1).all()
    # a bijection of the index for one seed and draw: no two samples share a word
    assert len(np.unique(counter_rng.bits(seed, first + np.arange(100_000), 7))) == 100_000


@pytest.mark.parametrize("backend,device", DEVICE_BACKENDS)
def test_generator_words_bit_identical(backend, device, rng):
    seed, first, rows = _seed_and_index(rng)
    index = np.concatenate([first + rows.astype(np.int64), [0, 2**32 - 1, 2**32, 2**63 - 1]])
    got = sampler(_engine(backend, device), seed, IMAGE).hash_draws(index, counter_rng.FILES - 3, 9)
    want = counter_rng.bits(seed, index[:, None], counter_rng.FILES - 3 + np.arange(9)[None])
    np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("backend,device", BACKENDS, ids=lambda p: str(p))
def test_sampling_matches_specification(backend, device, rng):
    seed, first, rows = _seed_and_index(rng)
    index = first + rows.astype(np.int64)
    eng = _engine(backend, device)
    smp = sampler(eng, seed, IMAGE)
    bank_pose, bank_trans = procedural_bank(int(rng.integers(0, 100)), seconds=1.0, per_kind=2)
    smp.set_bank(bank_pose, bank_trans[:, 1])
    pose, betas, trans = smp.sample(first, rows, eng.model.n_betas)
    want = dict(zip(("pose", "betas", "trans"), spec.sample_bodies(seed, index, bank_pose, bank_trans[:, 1],
                                                                  eng.model.n_betas)))
    for name, got in (("pose", pose), ("betas", betas), ("trans", trans)):
        np.testing.assert_allclose(smp.to_numpy(got), want[name], atol=SYNTH_TOLERANCE[name], rtol=0, err_msg=name)

    res = eng.forward(pose, betas, trans, check_inputs=False, out=smp.outputs(len(rows), True))
    joints = smp.to_numpy(res.joints).astype(np.float64)
    cameras, joints2d, boxes = smp.cameras(first, rows, res.joints)
    vertices2d = smp.project_vertices(res.vertices, cameras, boxes, np.float32)
    focal, center, cam_R, cam_t = spec.sample_cameras(seed, index, joints, IMAGE)
    got = split_cameras(smp.to_numpy(cameras))
    for name, value in (("cam_focal", focal), ("cam_center", center), ("cam_R", cam_R), ("cam_t", cam_t)):
        np.testing.assert_allclose(got[name], value, atol=SYNTH_TOLERANCE[name], rtol=0, err_msg=name)
    px = SYNTH_TOLERANCE["pixels"]
    np.testing.assert_allclose(smp.to_numpy(joints2d), spec.project(joints, focal, center, cam_R, cam_t), atol=px)
    uv = spec.project(smp.to_numpy(res.vertices).astype(np.float64), focal, center, cam_R, cam_t)
    np.testing.assert_allclose(smp.to_numpy(vertices2d), uv, atol=px)
    np.testing.assert_allclose(smp.boxes_to_numpy(boxes), spec.bbox(uv), atol=px)


@pytest.mark.parametrize("backend,device", [p for p in DEVICE_BACKENDS if p[0] == "opencl"])
def test_mesh_boxes_without_meshes_match_specification(backend, device, rng):
    """The free body's boxes from its transforms alone (kernels/synth.cl mesh_boxes)."""
    seed, first, rows = _seed_and_index(rng)
    eng = _engine(backend, device)
    smp = sampler(eng, seed, IMAGE)
    bank_pose, bank_trans = procedural_bank(int(rng.integers(0, 100)), seconds=1.0, per_kind=2)
    smp.set_bank(bank_pose, bank_trans[:, 1])
    pose, betas, trans = smp.sample(first, rows, eng.model.n_betas)
    res = eng.forward_kinematics(pose, betas, trans, check_inputs=False, out=smp.outputs(len(rows), False))
    cameras, _, boxes = smp.cameras(first, rows, res.joints)
    assert smp.mesh_boxes(betas, res.transforms, trans, cameras, boxes) is not None
    focal, center, cam_R, cam_t = (np.asarray(a, np.float64) for a in split_cameras(smp.to_numpy(cameras)).values())
    ref = smplgpu.reference.forward(eng.model, smp.to_numpy(pose), smp.to_numpy(betas), smp.to_numpy(trans))
    want = spec.bbox(spec.project(ref.vertices, focal, center, cam_R, cam_t))
    np.testing.assert_allclose(smp.boxes_to_numpy(boxes), want, atol=SYNTH_TOLERANCE["pixels"])
