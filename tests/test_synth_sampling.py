"""synth's sampling on every backend against its float64 specification: the generator's
words bit for bit, then bodies, cameras, 2D joints, projected meshes and their boxes."""
import numpy as np
import pytest
from conftest import BACKENDS, SYNTH_TOLERANCE, requires_opencl

import smplgpu
from smplgpu.backends.mesh_blocks import mesh_blocks
from smplgpu.jobs.synth import procedural_bank
from smplgpu.synth import counter_rng
from smplgpu.synth import sampling as spec
from smplgpu.synth.device import sampler, split_cameras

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


def test_mesh_block_bounds_hold(rng):
    """mesh_blocks' layout in float64: the blocks cover the mesh once, and every posed
    vertex lies in its block's bound (mesh_blocks' docstring), for shapes and poses well
    beyond what synth samples."""
    model = smplgpu.load_model("default")
    b = mesh_blocks(model)
    covered = np.zeros(model.n_verts, int)
    for ids in b.vertices:
        covered[np.unique(ids)] += 1
    assert (covered == 1).all()
    n = 16
    betas = 3 * rng.standard_normal((n, model.n_betas))
    pose = rng.normal(0, 0.8, (n, 3 * model.n_joints))
    trans = rng.normal(0, 1, (n, 3))
    ref = smplgpu.reference.forward(model, pose, betas, trans)
    size = np.abs(betas)
    for g in range(len(b.group_first)):
        joints = b.group_joints[g, :b.group_count[g]]
        blocks = b.group_first[g] + np.arange(b.group_blocks[g])
        rep = b.rep[g][None] + np.einsum("scl,ns->ncl", b.rep_shapes[g], betas)  # n×3×lanes
        assert all(np.isin(b.rep[g][:, lane], b.template[blk]).all()
                   for lane, blk in enumerate(blocks))  # a vertex of its own block
        assert all(set(b.joints[blk, :b.count[blk]]) <= set(joints) for blk in blocks)
        G = ref.transforms[:, joints]  # n×J×3×4
        Q = np.einsum("njab,nbl->njal", G[..., :3], rep) + (G[..., 3] + trans[:, None])[..., None]
        d = Q[:, b.group_dominant[g]]
        e = Q - d[:, None]
        least, most = b.weight_range[g, :len(joints), 0], b.weight_range[g, :len(joints), 1]
        lo = d + np.minimum(least[None, :, None] * e, most[None, :, None] * e).sum(axis=1)
        hi = d + np.maximum(least[None, :, None] * e, most[None, :, None] * e).sum(axis=1)
        r = b.radius[g, 0] + np.einsum("sl,ns->nl", b.radius[g, 1:], size)  # n×lanes
        for lane, blk in enumerate(blocks):
            posed = ref.vertices[:, b.vertices[blk]]  # n×BLOCK×3
            low, high = (lo[..., lane] - r[:, lane:lane + 1])[:, None], (hi[..., lane] + r[:, lane:lane + 1])[:, None]
            assert ((posed >= low - 1e-9) & (posed <= high + 1e-9)).all(), (g, lane)


@pytest.mark.parametrize("backend,device", [p for p in DEVICE_BACKENDS if p[0] == "opencl"])
@pytest.mark.parametrize("close", [False, True], ids=["sampled-cameras", "close-cameras"])
def test_mesh_boxes_without_meshes_match_specification(backend, device, rng, close):
    """The free body's boxes from its transforms alone (kernels/synth.cl mesh_boxes, which
    skips blocks whose bound lies inside the box): 400 bodies, with synth's cameras and
    with cameras moved to 1.5 m from the body (strong perspective)."""
    seed, first, _ = _seed_and_index(rng)
    rows = np.arange(400, dtype=np.int32)
    eng = _engine(backend, device)
    smp = sampler(eng, seed, IMAGE)
    bank_pose, bank_trans = procedural_bank(int(rng.integers(0, 100)), seconds=1.0, per_kind=2)
    smp.set_bank(bank_pose, bank_trans[:, 1])
    pose, betas, trans = smp.sample(first, rows, eng.model.n_betas)
    res = eng.forward_kinematics(pose, betas, trans, check_inputs=False, out=smp.outputs(len(rows), False))
    cameras, _, boxes = smp.cameras(first, rows, res.joints)
    if close:  # the eye 1.5 m from the middle of the joints, looking at it
        host = smp.to_numpy(cameras)
        joints = smp.to_numpy(res.joints)
        mid = 0.5 * (joints.min(axis=1) + joints.max(axis=1))
        R = host[:, 3:12].reshape(-1, 3, 3)
        host[:, 12:15] = -np.einsum("nij,nj->ni", R, mid - 1.5 * R[:, 2])
        cameras.set(host)
    assert smp.mesh_boxes(betas, res.transforms, trans, cameras, boxes) is not None
    focal, center, cam_R, cam_t = (np.asarray(a, np.float64) for a in split_cameras(smp.to_numpy(cameras)).values())
    ref = smplgpu.reference.forward(eng.model, smp.to_numpy(pose), smp.to_numpy(betas), smp.to_numpy(trans))
    want = spec.bbox(spec.project(ref.vertices, focal, center, cam_R, cam_t))
    np.testing.assert_allclose(smp.boxes_to_numpy(boxes), want, atol=SYNTH_TOLERANCE["pixels"])


@pytest.mark.parametrize("shift", [0.0, 3e5], ids=["template-at-origin", "template-300km-away"])
def test_mesh_boxes_skip_only_what_skinning_every_block_agrees_with(shift):
    """The skip is exact in float32 too: boxes equal those of skinning every block (the
    radii made infinite), also for a template far from the model's origin, where the
    vertices round coarser than the camera-space bound (0.9-3.8 px off before the slack
    grew with the representative's distance from the origin)."""
    import dataclasses

    requires_opencl()
    import pyopencl.array as cla
    base = smplgpu.load_model("default")
    model = dataclasses.replace(base, v_template=base.v_template + shift)
    eng = smplgpu.Engine(model, backend="opencl")
    smp = sampler(eng, 7, IMAGE)
    bank_pose, bank_trans = procedural_bank(3, seconds=1.0, per_kind=2)
    smp.set_bank(bank_pose, bank_trans[:, 1])
    rows = np.arange(400, dtype=np.int32)
    pose, betas, trans = smp.sample(0, rows, model.n_betas)
    res = eng.forward_kinematics(pose, betas, trans, check_inputs=False, out=smp.outputs(len(rows), False))
    boxes = []
    for _ in range(2):
        cameras, _, box = smp.cameras(0, rows, res.joints)
        smp.mesh_boxes(betas, res.transforms, trans, cameras, box)
        boxes.append(smp.boxes_to_numpy(box))
        radius = smp._blocks[-1]  # mesh_blocks' radii: infinite ones skip no block
        smp._blocks[-1] = cla.to_device(smp.queue, np.full(radius.shape, np.inf, radius.dtype))
    np.testing.assert_array_equal(boxes[0], boxes[1])
