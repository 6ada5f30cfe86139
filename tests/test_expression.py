"""SMPL-X's shape and expression components kept apart, as smplx reads them: the split
of a file's shapedirs, `expression=` on every backend against the reference and
against smplx.SMPLX, and betas wider than the shape space refused by name."""
import dataclasses

import numpy as np
import pytest
from conftest import BACKENDS, MODE_VERTEX_TOLERANCE, PEER_TOLERANCE, TOLERANCE, assert_matches_reference

import smplgpu
from smplgpu.core.model import smplx_split
from smplgpu.core.random_model import write_published_pkl

BACKEND_IDS = [b if d is None else f"{b}-{d}" for b, d in BACKENDS]
SMPLX_SIZES = {"n_verts": 10475, "n_joints": 55}


@pytest.fixture(scope="module")
def smplx_size():
    """An SMPL-X-size synthetic model: 10 shape and 10 expression components."""
    return smplgpu.synthetic_model(**SMPLX_SIZES, n_betas=10, n_expressions=10, seed=4)


@pytest.fixture(scope="module")
def small_smplx():
    """SMPL-X's joints on few vertices (fast on every backend): 300 + 100 components."""
    return smplgpu.synthetic_model(n_verts=300, n_joints=55, n_betas=300, n_expressions=100, seed=5)


_engines = {}


def engine_of(model, backend, device):
    """An engine kept for the module (with its model, so that the id is not reused)."""
    key = (id(model), backend, device)
    if key not in _engines:
        _engines[key] = model, smplgpu.Engine(model, backend=backend, device=device)
    return _engines[key][1]


def test_synthetic_smpl_model_unchanged_by_the_expression_option():
    plain = smplgpu.synthetic_model(n_verts=50, n_joints=5, seed=9)
    with_expression = smplgpu.synthetic_model(n_verts=50, n_joints=5, seed=9, n_expressions=3)
    assert plain.n_expressions == 0 and with_expression.n_expressions == 3
    for key in ("v_template", "shapedirs", "posedirs", "J_regressor", "weights", "faces"):
        assert np.array_equal(getattr(plain, key), getattr(with_expression, key)), key


@pytest.mark.parametrize("columns, split", [(10, (10, 0)), (16, (10, 6)), (20, (10, 10)), (400, (300, 100))])
def test_split_is_smplx_s(columns, split):
    assert smplx_split("m", columns) == split


@pytest.mark.parametrize("columns", [21, 300, 401])
def test_layouts_smplx_reads_inconsistently_are_refused(columns):
    with pytest.raises(ValueError, match=f"shapedirs of {columns} columns"):
        smplx_split("m", columns)


@pytest.mark.parametrize("suffix", ["npz", "pkl"])
@pytest.mark.parametrize("sizes, layout", [((10, 10), (10, 10)), ((300, 100), (300, 100)),
                                           ((16, 0), (300, 100)), ((4, 7), (10, 10)), ((6, 0), (6, 0))])
def test_files_keep_the_split(tmp_path, suffix, sizes, layout):
    """Saved in smplx's layout (padded with zero components where needed, so smplx
    reads the split) and loaded back, the shape and expression blend shapes are where
    they were, at the model's own widths (the file records them), not the padded ones."""
    model = smplgpu.synthetic_model(n_verts=40, n_joints=55, n_betas=sizes[0], n_expressions=sizes[1], seed=6)
    path = tmp_path / f"SMPLX_NEUTRAL.{suffix}"
    if suffix == "npz":
        model.save_npz(path)
        with np.load(path) as data:  # what smplx reads: the padded layout
            assert smplx_split("file", data["shapedirs"].shape[2]) == layout
    else:
        write_published_pkl(model, path)
    loaded = smplgpu.load_model(path)
    assert (loaded.n_betas, loaded.n_expressions) == sizes
    np.testing.assert_array_equal(loaded.shapedirs, model.shapedirs)
    np.testing.assert_array_equal(loaded.exprdirs, model.exprdirs)


@pytest.mark.parametrize("backend, device", BACKENDS, ids=BACKEND_IDS)
def test_expression_matches_the_reference(small_smplx, backend, device, rng):
    eng = engine_of(small_smplx, backend, device)
    b = 5
    pose = rng.normal(0, 0.8, (b, 165)).astype(np.float32)
    trans = rng.normal(0, 1, (b, 3)).astype(np.float32)
    cases = [(rng.normal(0, 1, (b, 12)), rng.normal(0, 1, (b, 100))),
             (rng.normal(0, 1, 300), rng.normal(0, 1, 7)),  # both shared
             (None, rng.normal(0, 1, (b, 30))),
             (rng.normal(0, 1, (b, 300)), rng.normal(0, 1, 5))]
    for betas, expression in cases:
        betas = None if betas is None else betas.astype(np.float32)
        expression = expression.astype(np.float32)
        out = eng.forward(pose, betas, trans, expression=expression)
        ref = smplgpu.reference.forward(small_smplx, pose, betas, trans, expression=expression)
        assert_matches_reference(out, ref)
    # the expression does move the mesh: zero expression is another answer
    moved = smplgpu.reference.forward(small_smplx, pose, betas, trans)
    assert np.abs(moved.vertices - ref.vertices).max() > 1e-3


def test_expression_through_submit_and_torch(small_smplx, rng):
    torch = pytest.importorskip("torch")
    eng = engine_of(small_smplx, "numpy", None)
    pose = rng.normal(0, 0.8, (3, 165)).astype(np.float32)
    betas, expression = (rng.normal(0, 1, (3, n)).astype(np.float32) for n in (10, 20))
    ref = smplgpu.reference.forward(small_smplx, pose, betas, expression=expression)
    assert_matches_reference(eng.submit(pose, betas, expression=expression).result(), ref)
    out = eng.forward(torch.from_numpy(pose), torch.from_numpy(betas), expression=torch.from_numpy(expression))
    assert_matches_reference(out, ref)


def test_betas_wider_than_the_shape_space_are_refused(small_smplx, smpl_model, rng):
    """The old concatenated vector is not read on as expression without a word."""
    eng = engine_of(small_smplx, "numpy", None)
    pose = np.zeros((2, 165), np.float32)
    with pytest.raises(ValueError, match="betas has 310 components but the model has 300 shape "
                                         "components and 100 expression components: pass those as expression="):
        eng.forward(pose, rng.normal(0, 1, (2, 310)).astype(np.float32))
    with pytest.raises(ValueError, match="betas has 310 components"):
        smplgpu.reference.forward(small_smplx, pose, rng.normal(0, 1, (2, 310)))
    with pytest.raises(ValueError, match="expression has 101 components but the model has 100"):
        eng.forward(pose, expression=np.zeros(101, np.float32))
    with pytest.raises(ValueError, match=r"expression must be \(2, e\) or \(e,\)"):
        eng.forward(pose, expression=np.zeros((3, 4), np.float32))
    with pytest.raises(TypeError, match="expression must have a floating dtype"):
        eng.forward(pose, expression=np.zeros(4, np.int32))
    with pytest.raises(ValueError, match="expression holds NaN"):
        eng.forward(pose, expression=np.full(4, np.nan, np.float32))
    smpl = engine_of(smpl_model, "numpy", None)
    with pytest.raises(ValueError, match="expression has 2 components but the model has 0"):
        smpl.forward(np.zeros((1, 72), np.float32), expression=np.zeros(2, np.float32))


def test_mixed_models_with_expression(small_smplx, rng):
    """A stack of a 300 + 100 and a 10 + 10 model: each body's components go to its
    model's own columns."""
    other = dataclasses.replace(smplgpu.synthetic_model(n_verts=300, n_joints=55, n_betas=10, n_expressions=10,
                                                        seed=8), faces=small_smplx.faces, parents=small_smplx.parents)
    family = (small_smplx, other)
    eng = smplgpu.Engine(family, backend="numpy")
    b = 6
    idx = rng.integers(0, 2, b)
    pose = rng.normal(0, 0.8, (b, 165)).astype(np.float32)
    betas, expression = rng.normal(0, 1, (b, 40)), rng.normal(0, 1, (b, 60))
    out = eng.forward(pose, betas.astype(np.float32), expression=expression.astype(np.float32), model=idx)
    assert_matches_reference(out, smplgpu.reference.forward_mixed(family, idx, pose, betas, expression=expression))
    for m in range(2):  # the mixed reference is each model's own
        rows = idx == m
        if rows.any():
            one = smplgpu.reference.forward(family[m], pose[rows], betas[rows, :family[m].n_betas],
                                            expression=expression[rows, :family[m].n_expressions])
            np.testing.assert_allclose(out.vertices[rows], one.vertices, atol=TOLERANCE["vertices"], rtol=0)


# --- smplx.SMPLX ---------------------------------------------------------------------

def write_smplx_file(model, folder, rng, hands_mean=False):
    """`model` as smplx's SMPLX_NEUTRAL.npz: our keys (save_npz) plus the hand PCA
    and landmark arrays smplx's constructor reads."""
    path = folder / "SMPLX_NEUTRAL.npz"
    model.save_npz(path)
    with np.load(path) as data:
        arrays = dict(data)
    means = rng.normal(0, 0.3, (2, 45)) if hands_mean else np.zeros((2, 45))
    arrays.update(hands_componentsl=np.eye(45), hands_componentsr=np.eye(45),
                  hands_meanl=means[0], hands_meanr=means[1],
                  lmk_faces_idx=np.arange(51), lmk_bary_coords=np.full((51, 3), 1 / 3))
    np.savez(path, **arrays)
    return path


def smplx_forward(layer, pose, betas, expression):
    torch = pytest.importorskip("torch")
    t = lambda a: torch.from_numpy(np.ascontiguousarray(a, np.float32))  # noqa: E731
    with torch.no_grad():
        return layer(global_orient=t(pose[:, :3]), body_pose=t(pose[:, 3:66]), jaw_pose=t(pose[:, 66:69]),
                     leye_pose=t(pose[:, 69:72]), reye_pose=t(pose[:, 72:75]),
                     left_hand_pose=t(pose[:, 75:120]), right_hand_pose=t(pose[:, 120:165]),
                     betas=t(betas), expression=t(expression))


@pytest.mark.parametrize("backend, device", BACKENDS, ids=BACKEND_IDS)
def test_engine_matches_smplx_with_betas_and_expression(smplx_size, tmp_path_factory, backend, device, rng):
    pytest.importorskip("torch")
    smplx = pytest.importorskip("smplx")
    folder = tmp_path_factory.mktemp("smplx")
    path = write_smplx_file(smplx_size, folder, rng)
    model = smplgpu.load_model(path)
    assert (model.n_betas, model.n_expressions) == (10, 10)
    b = 3
    layer = smplx.SMPLX(str(folder), use_pca=False, num_betas=10, num_expression_coeffs=10, batch_size=b)
    pose = rng.normal(0, 0.5, (b, 165)).astype(np.float32)
    betas, expression = (rng.normal(0, 1, (b, 10)).astype(np.float32) for _ in range(2))
    ref = smplx_forward(layer, pose, betas, expression)
    out = engine_of(model, backend, device).forward(pose, betas, expression=expression)
    np.testing.assert_allclose(out.vertices, ref.vertices.numpy(), atol=PEER_TOLERANCE["vertices"], rtol=0)
    np.testing.assert_allclose(out.joints, ref.joints[:, :55].numpy(), atol=PEER_TOLERANCE["joints"], rtol=0)


@pytest.mark.parametrize("flat", [False, True])
def test_hands_mean_as_smplx_flat_hand_mean(smplx_size, tmp_path_factory, flat, rng):
    """load_model(flat_hand_mean=False): the hand pose is relative to the file's mean
    hand pose, as smplx's flat_hand_mean=False; True (the default) as smplx's True."""
    pytest.importorskip("torch")
    smplx = pytest.importorskip("smplx")
    folder = tmp_path_factory.mktemp("smplx_hands")
    path = write_smplx_file(smplx_size, folder, rng, hands_mean=True)
    model = smplgpu.load_model(path, flat_hand_mean=flat)
    b = 2
    layer = smplx.SMPLX(str(folder), use_pca=False, flat_hand_mean=flat, batch_size=b)
    pose = rng.normal(0, 0.5, (b, 165)).astype(np.float32)
    betas, expression = (rng.normal(0, 1, (b, 10)).astype(np.float32) for _ in range(2))
    ref = smplx_forward(layer, pose, betas, expression)
    out = engine_of(model, "numpy", None).forward(pose, betas, expression=expression)
    np.testing.assert_allclose(out.vertices, ref.vertices.numpy(), atol=PEER_TOLERANCE["vertices"], rtol=0)
    spec = smplgpu.reference.forward(model, pose, betas, expression=expression)
    np.testing.assert_allclose(spec.vertices, ref.vertices.numpy(), atol=PEER_TOLERANCE["vertices"], rtol=0)


@pytest.mark.parametrize("backend, device", BACKENDS, ids=BACKEND_IDS)
def test_hands_mean_on_every_backend(small_smplx, backend, device, rng):
    means = rng.normal(0, 0.3, (2, 45)).astype(np.float32)
    model = dataclasses.replace(small_smplx, extras={"hands_meanl": means[0], "hands_meanr": means[1]},
                                flat_hand_mean=False)
    eng = engine_of(model, backend, device)
    pose = rng.normal(0, 0.5, (4, 165)).astype(np.float32)
    out = eng.forward(pose)
    assert_matches_reference(out, smplgpu.reference.forward(model, pose))
    # the mean sits at the hand joints: relative pose minus mean is the flat model's pose
    flat = np.concatenate([np.zeros(75), means[0], means[1]])
    assert_matches_reference(out, smplgpu.reference.forward(small_smplx, pose + flat))
    assert_matches_reference(eng.forward(pose.reshape(4, 55, 3)), smplgpu.reference.forward(model, pose))
    with pytest.raises(ValueError, match="axis-angle for a model with flat_hand_mean=False"):
        eng.forward(np.tile(np.eye(3, dtype=np.float32), (1, 55, 1, 1)))


def test_flat_hand_mean_needs_a_mean(small_smplx, smpl_model):
    with pytest.raises(ValueError, match="flat_hand_mean=False needs the mean hand pose 'hands_meanl'"):
        dataclasses.replace(small_smplx, flat_hand_mean=False)
    with pytest.raises(ValueError, match="flat_hand_mean=False needs"):
        smplgpu.load_model(smpl_model, flat_hand_mean=False)
    with pytest.raises(TypeError, match="flat_hand_mean must be True, False or None"):
        smplgpu.load_model(smpl_model, flat_hand_mean="no")
    assert smplgpu.load_model(smpl_model) is smpl_model


@pytest.mark.parametrize("backend, device", [p for p in BACKENDS if p[0] != "numpy"],
                         ids=[i for i, p in zip(BACKEND_IDS, BACKENDS) if p[0] != "numpy"])
def test_expression_as_device_arrays(small_smplx, backend, device, rng):
    """Device arrays are joined on the device, views of a wider array (what a sampler
    hands on) included."""
    eng = engine_of(small_smplx, backend, device)
    b = 4
    pose = rng.normal(0, 0.8, (b, 165)).astype(np.float32)
    drawn = rng.normal(0, 1, (b, 320)).astype(np.float32)  # 300 shape, then 20 expression columns
    if backend == "warp":
        import warp as wp
        up = lambda a: wp.array(a, dtype=wp.float32, device=eng.native_device)  # noqa: E731
        host = lambda a: a.numpy()  # noqa: E731
    else:
        import pyopencl.array as cla
        up = lambda a: cla.to_device(eng.native_device, a)  # noqa: E731
        host = lambda a: a.get()  # noqa: E731
    on_device = up(drawn)
    for betas, expression, want in ((on_device[:, :12], on_device[:, 300:], (drawn[:, :12], drawn[:, 300:])),
                                     (up(drawn[0, :7].copy()), up(drawn[0, 300:305].copy()),
                                      (drawn[0, :7], drawn[0, 300:305]))):
        out = eng.forward(up(pose), betas, expression=expression)
        ref = smplgpu.reference.forward(small_smplx, pose, want[0], expression=want[1])
        np.testing.assert_allclose(host(out.vertices).reshape(b, -1, 3), ref.vertices,
                                   atol=TOLERANCE["vertices"], rtol=0)
    with pytest.raises(TypeError, match="both be shared"):
        eng.forward(up(pose), up(drawn[0, :7].copy()), expression=on_device[:, 300:])


# --- synth ---------------------------------------------------------------------------

@pytest.fixture(scope="module")
def smplx_file(small_smplx, tmp_path_factory):
    path = tmp_path_factory.mktemp("synth_model") / "SMPLX_NEUTRAL.npz"
    small_smplx.save_npz(path)
    return path


def synth_shards(out, model, backend="numpy", device=None, **kw):
    from smplgpu.jobs.synth import SynthSettings, run_synth
    summary = run_synth(SynthSettings(outdir=str(out), count=6, shard_size=6, seed=3, model=str(model),
                                      backend=backend, device=device, outputs=("joints", "vertices"),
                                      dtype="float32", progress=False, **kw))
    assert not summary.failures
    return next(iter(smplgpu.dataset.open(out)))


@pytest.mark.parametrize("backend, device", BACKENDS, ids=BACKEND_IDS)
def test_synth_draws_shape_and_expression_apart(smplx_file, tmp_path, backend, device):
    """Default: all 300 shape and 10 expression components; --betas 4 --expressions 3
    draws the same first components; vertices are the model's for what is stored."""
    model = smplgpu.load_model(smplx_file)
    full = synth_shards(tmp_path / "full", smplx_file, backend, device)
    assert full["betas"].shape == (6, 300) and full["expression"].shape == (6, 10)
    few = synth_shards(tmp_path / "few", smplx_file, backend, device, betas=4, expressions=3)
    assert few["betas"].shape == (6, 4) and few["expression"].shape == (6, 3)
    np.testing.assert_array_equal(few["betas"], full["betas"][:, :4])
    np.testing.assert_array_equal(few["expression"], full["expression"][:, :3])
    for shard in (full, few):
        ref = smplgpu.reference.forward(model, shard["pose"], shard["betas"], shard["trans"],
                                        expression=shard["expression"])
        np.testing.assert_allclose(shard["vertices"], ref.vertices, atol=TOLERANCE["vertices"], rtol=0)


def test_synth_refuses_components_the_model_lacks(smplx_file, smpl_model, tmp_path):
    from smplgpu.jobs.errors import JobError
    with pytest.raises(JobError, match="--betas 301: model .* has 300 shape components"):
        synth_shards(tmp_path / "a", smplx_file, betas=301)
    smpl_path = tmp_path / "SMPL_NEUTRAL.npz"
    smpl_model.save_npz(smpl_path)
    with pytest.raises(JobError, match="--expressions 2: model .* has 0 expression components"):
        synth_shards(tmp_path / "b", smpl_path, expressions=2)
    assert "expression" not in synth_shards(tmp_path / "c", smpl_path)  # none drawn by default


@pytest.mark.parametrize("joints, means, columns", [
    (52, ("hands_meanl", "hands_meanr"), slice(66, 156)),  # SMPL-H: joints 22..51
    (16, ("hands_mean",), slice(3, 48)),  # MANO: the fingers after the wrist
])
def test_hands_mean_sits_at_the_hand_joints(joints, means, columns, rng):
    extras = {key: rng.normal(0, 0.3, 45).astype(np.float32) for key in means}
    model = smplgpu.synthetic_model(n_verts=60, n_joints=joints, seed=7)
    relative = dataclasses.replace(model, extras=extras, flat_hand_mean=False)
    want = np.zeros(3 * joints, np.float32)
    want[columns] = np.concatenate([extras[key] for key in means])
    np.testing.assert_array_equal(relative.pose_mean, want)
    pose = rng.normal(0, 0.5, (2, 3 * joints))
    assert_matches_reference(smplgpu.Engine(relative, backend="numpy").forward(pose.astype(np.float32)),
                             smplgpu.reference.forward(model, pose + want))


@pytest.mark.parametrize("ext", ["npz", "pkl"])
@pytest.mark.parametrize("kwargs", [
    dict(n_verts=10475, n_joints=55, n_betas=16),  # SMPL-X, 16 shape: smplx's layout pads it to 300 + 100
    dict(n_verts=10475, n_joints=55, n_betas=5, n_expressions=3),  # padded to 10 + 10
    dict(n_verts=60, n_joints=24, n_betas=4, n_expressions=5),  # expression on an SMPL-size topology
    dict(n_verts=60, n_joints=52, n_betas=16),  # SMPL-H with its mean hand poses
])
def test_a_saved_model_reloads_as_it_was(tmp_path, rng, ext, kwargs):
    """Its widths (not smplx's padding), its expression and its extras (mean hand poses)
    come back, so flat_hand_mean=False works on the reloaded model too."""
    model = smplgpu.synthetic_model(seed=int(rng.integers(1 << 30)), **kwargs)
    if model.n_joints == 52:
        model = dataclasses.replace(model, extras={key: rng.normal(0, 0.3, 45).astype(np.float32)
                                                   for key in ("hands_meanl", "hands_meanr")})
    path = tmp_path / f"m.{ext}"
    model.save_npz(path) if ext == "npz" else write_published_pkl(model, path)
    loaded = smplgpu.load_model(path, flat_hand_mean=False if model.extras else None)
    assert (loaded.n_betas, loaded.n_expressions) == (model.n_betas, model.n_expressions)
    np.testing.assert_array_equal(loaded.shapedirs, model.shapedirs)
    np.testing.assert_array_equal(loaded.exprdirs, model.exprdirs)
    assert sorted(loaded.extras) == sorted(model.extras)
    for key, value in model.extras.items():
        np.testing.assert_array_equal(loaded.extras[key], value)


def test_a_bfloat16_expression_is_taken_as_bfloat16_pose_is(small_smplx, rng):
    torch = pytest.importorskip("torch")
    engine = smplgpu.Engine(small_smplx, backend="numpy")
    pose = torch.zeros(2, 3 * small_smplx.n_joints, dtype=torch.bfloat16)
    expression = torch.tensor(rng.normal(0, 1, small_smplx.n_expressions), dtype=torch.bfloat16)
    out = engine.forward(pose, expression=expression).vertices
    want = smplgpu.reference.forward(small_smplx, np.zeros((2, 3 * small_smplx.n_joints)),
                                     expression=expression.float().numpy()).vertices
    np.testing.assert_allclose(out.float().numpy(), want, atol=MODE_VERTEX_TOLERANCE["bf16"], rtol=0)
