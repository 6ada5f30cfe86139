"""Several models of one topology in one engine: every backend against engines of one
model each (the same bytes: a body's arithmetic does not depend on its neighbours) and
against the reference; bad model indices and topologies refused by name."""
import dataclasses

import numpy as np
import pytest
from conftest import BACKENDS, assert_matches_reference

import smplgpu
from smplgpu.core.model_stack import body_tiles, tile_capacity

BACKEND_IDS = [b if d is None else f"{b}-{d}" for b, d in BACKENDS]
NAMES = ("female", "male", "neutral")


def same_topology(seed, like, **sizes):
    """A model of `like`'s topology (vertices, joints, faces) with data of its own."""
    return dataclasses.replace(smplgpu.synthetic_model(n_verts=like.n_verts, seed=seed, **sizes),
                               faces=like.faces, name=f"model{seed}")


@pytest.fixture(scope="module")
def family():
    """Three models of one topology: 10, 16 and 10 shape components, 4, 4 and 3
    influences per vertex (so betas and skin weights are padded in the stack)."""
    first = smplgpu.synthetic_model(n_verts=700, seed=20, name="model20")
    return (first, same_topology(21, first, n_betas=16), same_topology(22, first, influences=3))


_engines = {}


def engines(backend, device, family):
    """(the three-model engine, one engine per model), kept for the module."""
    key = (backend, device)
    if key not in _engines:
        mixed = smplgpu.Engine(dict(zip(NAMES, family)), backend=backend, device=device)
        single = [smplgpu.Engine(m, backend=backend, device=device) for m in family]
        _engines[key] = mixed, single
    return _engines[key]


def random_inputs(rng, b, n_betas):
    return (rng.normal(0, 1, (b, 72)).astype(np.float32), rng.normal(0, 1.5, (b, n_betas)).astype(np.float32),
            rng.normal(0, 1, (b, 3)).astype(np.float32))


ORDERS = {
    "unsorted": lambda rng, b: rng.integers(0, 3, b),
    "one-absent": lambda rng, b: rng.choice([0, 2], b),
    "all-one": lambda rng, b: np.full(b, 1),
    "alternating": lambda rng, b: np.arange(b) % 3,
}


@pytest.mark.parametrize("order", ORDERS)
@pytest.mark.parametrize("backend, device", BACKENDS, ids=BACKEND_IDS)
@pytest.mark.parametrize("b", [11, 600], ids=["batch11", "batch600"])
def test_mixed_batch_is_per_model_engines(backend, device, family, order, b, rng):
    """600 bodies: the OpenCL CPU path skins them in several launches of runs."""
    mixed, single = engines(backend, device, family)
    idx = ORDERS[order](rng, b)
    pose, betas, trans = random_inputs(rng, b, 10)
    out = mixed.forward(pose, betas, trans, model=idx)
    for i, engine in enumerate(single):
        rows = idx == i
        if rows.any():
            alone = engine.forward(pose[rows], betas[rows], trans[rows])
            for name in ("vertices", "joints", "transforms"):
                np.testing.assert_array_equal(getattr(out, name)[rows], getattr(alone, name), err_msg=name)
    assert_matches_reference(out, smplgpu.reference.forward_mixed(family, idx, pose, betas, trans))


@pytest.mark.parametrize("backend, device", BACKENDS, ids=BACKEND_IDS)
def test_betas_as_wide_as_the_widest_model(backend, device, family, rng):
    """16 betas: the 10-component models' extra betas blend zero shape components."""
    mixed, single = engines(backend, device, family)
    idx = rng.integers(0, 3, 9)
    pose, betas, trans = random_inputs(rng, 9, 16)
    out = mixed.forward(pose, betas, trans, model=idx)
    for i, engine in enumerate(single):
        rows = idx == i
        if rows.any():
            alone = engine.forward(pose[rows], betas[rows, :engine.model.n_betas], trans[rows])
            np.testing.assert_array_equal(out.vertices[rows], alone.vertices)
    assert_matches_reference(out, smplgpu.reference.forward_mixed(family, idx, pose, betas, trans))
    with pytest.raises(ValueError, match="betas has 17 components but the model has 16"):
        mixed.forward(pose, np.zeros((9, 17), np.float32), model=idx)


@pytest.mark.parametrize("backend, device", BACKENDS, ids=BACKEND_IDS)
def test_names_shared_betas_half_vertices_and_joints_only(backend, device, family, rng):
    mixed, single = engines(backend, device, family)
    pose, betas, _ = random_inputs(rng, 6, 10)
    names = np.array(["male", "female", "male", "neutral", "neutral", "male"])
    idx = np.array([1, 0, 1, 2, 2, 1])
    half = mixed.forward(pose, betas[0], model=names, vertex_dtype="float16")
    by_index = mixed.forward(pose, betas[0], model=idx, vertex_dtype="float16")
    np.testing.assert_array_equal(half.vertices, by_index.vertices)
    assert half.vertices.dtype == np.float16
    alone = single[1].forward(pose, betas[0], vertex_dtype="float16")
    np.testing.assert_array_equal(half.vertices[idx == 1], alone.vertices[idx == 1])
    fk = mixed.forward_kinematics(pose, betas[0], model="male")
    np.testing.assert_array_equal(fk.joints, single[1].forward_kinematics(pose, betas[0]).joints)
    assert fk.vertices is None
    assert list(mixed.models) == list(NAMES)


def test_device_arrays_in_and_out(family, rng):
    """Device inputs (Warp, PyOpenCL) with a host model index give the NumPy path's values."""
    pose, betas, trans = random_inputs(rng, 7, 10)
    idx = rng.integers(0, 3, 7)
    for backend, device in BACKENDS:
        mixed, _ = engines(backend, device, family)
        want = mixed.forward(pose, betas, trans, model=idx).vertices
        if backend == "warp":
            import warp as wp
            arrays = [wp.array(a, device=mixed.native_device) for a in (pose, betas, trans)]
            got = mixed.forward(*arrays, model=idx).vertices.numpy()
        elif backend == "opencl":
            import pyopencl.array as cla
            arrays = [cla.to_device(mixed.native_device, a) for a in (pose, betas, trans)]
            got = mixed.forward(*arrays, model=idx).vertices.get()
        else:
            continue
        np.testing.assert_array_equal(got, want)


def test_a_single_model_engine_takes_index_zero(family, rng):
    engine = engines("numpy", None, family)[1][0]
    pose = rng.normal(0, 1, (2, 72)).astype(np.float32)
    np.testing.assert_array_equal(engine.forward(pose, model=0).vertices, engine.forward(pose).vertices)
    with pytest.raises(ValueError, match=r"model indices must be in \[0, 1\), got 1"):
        engine.forward(pose, model=1)


@pytest.mark.parametrize("model, error, match", [
    (None, ValueError, "model must be given for an engine of 3 models"),
    (3, ValueError, r"model indices must be in \[0, 3\), got 3"),
    ([0, 1, -1, 2], ValueError, r"model indices must be in \[0, 3\), got -1 \(at body 2\)"),
    ([0, 1, 2], ValueError, r"model must be a scalar or \(4,\), one per body, got shape \(3,\)"),
    ([[0, 1], [2, 0]], ValueError, r"model must be a scalar or \(4,\)"),
    ([0.0, 1.0, 2.0, 0.0], TypeError, "model must be integer indices or model names, got dtype float64"),
    (np.array([True, False, True, True]), TypeError, "got dtype bool"),
    (["female", "other", "male", "male"], ValueError, r"model names \['other'\] are not among"),
])
def test_bad_model_indices_are_refused_by_name(family, model, error, match):
    mixed, _ = engines("numpy", None, family)
    with pytest.raises(error, match=match):
        mixed.forward(np.zeros((4, 72), np.float32), model=model)


def test_models_of_another_topology_are_refused_by_name(family):
    first = family[0]
    other_faces = smplgpu.synthetic_model(n_verts=first.n_verts, seed=5)
    other_joints = smplgpu.synthetic_model(n_verts=first.n_verts, n_joints=23, seed=5)
    other_joints = dataclasses.replace(other_joints, faces=first.faces)
    bigger = smplgpu.synthetic_model(n_verts=first.n_verts + 1, seed=5)
    parents = np.array(first.parents)
    parents[23] = 0
    other_tree = dataclasses.replace(first, parents=parents)
    for other, what in ((other_faces, "faces differ"), (other_joints, "joint count 24 != 23"),
                        (bigger, f"vertex count {first.n_verts} != {first.n_verts + 1}"),
                        (other_tree, "joint parents differ")):
        with pytest.raises(ValueError, match=f"models 'a' and 'b' do not share a topology: {what}"):
            smplgpu.Engine({"a": first, "b": other}, backend="numpy")
    with pytest.raises(ValueError, match="at least one model"):
        smplgpu.Engine([], backend="numpy")


def test_body_tiles_group_by_model_in_order():
    idx = np.array([2, 0, 2, 2, 0, 2, 2], np.int32)
    tiles = body_tiles(idx, 3, 4, capacity=tile_capacity(7, 3, 4))
    assert tiles.slot_body.tolist() == [1, 4, -1, -1, 0, 2, 3, 5, 6, -1, -1, -1, -1, -1, -1, -1]
    assert tiles.tile_model.tolist() == [0, 2, 2, -1]
    assert (tiles.slot_body[tiles.body_slot] == np.arange(7)).all()


def test_opencl_runs_never_cross_models():
    pytest.importorskip("pyopencl")
    from smplgpu.backends.opencl_backend import BODY_TILE, item_runs
    tiles = body_tiles(np.array([0] * 9 + [2] * 3, np.int32), 3, BODY_TILE)  # tiles 0 0 0 2
    assert item_runs(tiles.tile_model, 2 * BODY_TILE).tolist() == [0, 8, 12, 16]
    assert item_runs(tiles.tile_model, 64).tolist() == [0, 12, 16]


@pytest.mark.parametrize("backend, device", BACKENDS, ids=BACKEND_IDS)
def test_a_mixed_batch_beyond_device_memory_runs_in_parts(backend, device, family, rng, monkeypatch):
    """Parts of a batch keep each body's model (the index is cut with the bodies)."""
    mixed, single = engines(backend, device, family)
    pose, betas, trans = random_inputs(rng, 7, 16)
    index = rng.integers(0, 3, 7)
    whole = mixed.forward(pose, betas, trans, model=index)
    monkeypatch.setattr(mixed._backend, "max_batch", lambda inputs, skin, dtype: 3, raising=False)
    parts = mixed.forward(pose, betas, trans, model=index)
    np.testing.assert_array_equal(parts.vertices, whole.vertices)
    np.testing.assert_array_equal(parts.joints, whole.joints)
