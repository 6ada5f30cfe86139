"""Model files: the published SMPL .pkl layout, smplx .npz, refusal of code, corruption."""
import io
import os
import pickle

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import smplgpu
from smplgpu.loaders import RestrictedUnpickler


def assert_same_model(a, b):
    for key in ("v_template", "shapedirs", "posedirs", "J_regressor", "weights", "parents",
                "faces", "J_template", "J_shapedirs", "skin_joints", "skin_weights"):
        np.testing.assert_allclose(getattr(a, key), getattr(b, key), rtol=0, atol=1e-7, err_msg=key)


@pytest.mark.parametrize("version", ["1.0.0", "1.1.0"])
def test_published_pkl_round_trips(smpl_model, tmp_path, version):
    path = tmp_path / f"basicModel_neutral_lbs_10_207_0_v{version}.pkl"
    smplgpu.write_published_pkl(smpl_model, path, version=version)
    # the file really holds chumpy and old-scipy globals, as published
    raw = path.read_bytes()
    assert b"chumpy.ch\nCh\n" in raw and b"scipy.sparse.csc\ncsc_matrix\n" in raw
    assert b"numpy.core.multiarray\n_reconstruct" in raw
    if version == "1.0.0":
        assert b"chumpy.reordering\nSelect\n" in raw
    loaded = smplgpu.load_model(path)
    assert_same_model(loaded, smpl_model)
    assert (loaded.n_verts, loaded.n_joints, loaded.n_betas) == (6890, 24, 10)
    assert loaded.joint_names[0] == "pelvis" and loaded.faces.shape == (13776, 3)


def test_npz_round_trips(smpl_model, tmp_path):
    smpl_model.save_npz(tmp_path / "m.npz")
    assert_same_model(smplgpu.load_model(tmp_path / "m.npz"), smpl_model)
    assert not [f for f in os.listdir(tmp_path) if f.startswith(".tmp")]


def test_smplx_layout_npz_sizes(tmp_path):
    """SMPL-X (10475 vertices, 55 joints, shape + expression) and SMPL-H (52 joints, 16 betas)."""
    for n_verts, n_joints, n_betas in ((10475, 55, 20), (6890, 52, 16), (778, 16, 10)):
        m = smplgpu.synthetic_model(n_verts=n_verts, n_joints=n_joints, n_betas=n_betas, seed=1)
        m.save_npz(tmp_path / "x.npz")
        loaded = smplgpu.load_model(tmp_path / "x.npz")
        assert (loaded.n_verts, loaded.n_joints, loaded.n_betas) == (n_verts, n_joints, n_betas)
        assert loaded.n_pose_features == 9 * (n_joints - 1)


class _RunsCode:
    def __reduce__(self):
        return (os.system, ("touch pwned",))


def test_pickle_that_runs_code_is_refused(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    path = tmp_path / "evil.pkl"
    path.write_bytes(pickle.dumps({"v_template": _RunsCode()}, protocol=2))
    with pytest.raises(ValueError, match=r"evil.pkl.*refusing to load global (posix|os)\.system"):
        smplgpu.load_model(path)
    assert not (tmp_path / "pwned").exists()


def test_pickle_with_disallowed_builtin_is_refused():
    data = b"cbuiltins\neval\n(S'1+1'\ntR."
    with pytest.raises(ValueError, match="builtins.eval"):
        RestrictedUnpickler(io.BytesIO(data)).load()


def test_npz_with_object_arrays_is_refused(tmp_path, small_model):
    path = tmp_path / "obj.npz"
    arrays = {k: getattr(small_model, k) for k in ("v_template", "shapedirs", "posedirs", "weights")}
    np.savez(path, J_regressor=np.array([None], dtype=object), kintree_table=small_model.kintree_table(),
             f=small_model.faces, **arrays)
    with pytest.raises(ValueError, match="obj.npz.*pickle"):
        smplgpu.load_model(path)


def test_bad_models_name_the_problem(tmp_path, small_model):
    def save(**change):
        arrays = dict(v_template=small_model.v_template, shapedirs=small_model.shapedirs,
                      posedirs=small_model.posedirs, J_regressor=small_model.J_regressor,
                      weights=small_model.weights, kintree_table=small_model.kintree_table(),
                      f=small_model.faces)
        arrays.update(change)
        arrays = {k: v for k, v in arrays.items() if v is not None}
        np.savez(tmp_path / "bad.npz", **arrays)
        return tmp_path / "bad.npz"

    w = small_model.weights.copy()
    w[3] *= 2
    cases = [
        ("weights of each vertex must sum to 1; vertex 3", dict(weights=w)),
        ("weights must be non-negative", dict(weights=small_model.weights - 0.5)),
        ("posedirs must be 60×3×36", dict(posedirs=small_model.posedirs[:, :, :9])),
        (r"missing model keys \['f'\]", dict(f=None)),
        ("v_template holds NaN", dict(v_template=np.full_like(small_model.v_template, np.nan))),
        ("faces index vertices outside", dict(f=small_model.faces + 100)),
        ("parents must form a tree with parent < child; joint 2 has parent 3", dict(kintree_table=np.array([[2**32 - 1, 0, 3, 1, 1], [0, 1, 2, 3, 4]]))),
    ]
    for message, change in cases:
        with pytest.raises(ValueError, match="bad.npz: " + message):
            smplgpu.load_model(save(**change))
    (tmp_path / "x.bin").write_bytes(b"hello")
    with pytest.raises(ValueError, match="x.bin: unknown model format"):
        smplgpu.load_model(tmp_path / "x.bin")
    with pytest.raises(ValueError, match="no model file"):
        smplgpu.load_model(tmp_path / "missing.pkl")


@pytest.fixture(scope="module")
def small_files(tmp_path_factory):
    model = smplgpu.synthetic_model(n_verts=40, n_joints=4, n_betas=3, seed=5)
    d = tmp_path_factory.mktemp("small")
    smplgpu.write_published_pkl(model, d / "m.pkl")
    model.save_npz(d / "m.npz")
    return (d / "m.pkl").read_bytes(), (d / "m.npz").read_bytes()


def _load_bytes(tmp_path, name, data):
    path = tmp_path / name
    path.write_bytes(data)
    try:
        smplgpu.load_model(path)  # a corruption that keeps a valid model may load
    except ValueError as e:
        assert name in str(e)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_fuzzed_files_load_or_raise_value_error(small_files, tmp_path, data):
    kind = data.draw(st.sampled_from([0, 1]))
    raw = bytearray(small_files[kind])
    name = ("fuzz.pkl", "fuzz.npz")[kind]
    if data.draw(st.booleans()):
        raw = raw[: data.draw(st.integers(0, len(raw) - 1))]
    else:
        for _ in range(data.draw(st.integers(1, 8))):
            raw[data.draw(st.integers(0, len(raw) - 1))] = data.draw(st.integers(0, 255))
    _load_bytes(tmp_path, name, bytes(raw))


def test_truncated_files_raise_value_error(small_files, tmp_path):
    for kind, name in ((0, "t.pkl"), (1, "t.npz")):
        raw = small_files[kind]
        for cut in (1, 10, len(raw) // 2, len(raw) - 1):
            with pytest.raises(ValueError, match=name):
                path = tmp_path / name
                path.write_bytes(raw[:cut])
                smplgpu.load_model(path)


def test_mano_and_smplh_pkl(tmp_path):
    mano = smplgpu.synthetic_model(n_verts=778, n_joints=16, n_betas=10, seed=2)
    rng = np.random.default_rng(0)
    extra = {"hands_components": rng.normal(size=(45, 45)), "hands_mean": rng.normal(size=45)}
    smplgpu.write_published_pkl(mano, tmp_path / "MANO_RIGHT.pkl", version="1.1.0", extra=extra)
    loaded = smplgpu.load_model(tmp_path / "MANO_RIGHT.pkl")
    assert (loaded.n_verts, loaded.n_joints) == (778, 16) and loaded.joint_names[0] == "wrist"
    np.testing.assert_allclose(loaded.extras["hands_mean"], extra["hands_mean"], rtol=1e-6)
    smplh = smplgpu.synthetic_model(n_joints=52, n_betas=16, seed=4)
    smplgpu.write_published_pkl(smplh, tmp_path / "SMPLH_male.pkl")
    loaded = smplgpu.load_model(tmp_path / "SMPLH_male.pkl")
    assert (loaded.n_joints, loaded.n_betas) == (52, 16) and loaded.joint_names[22] == "left_index1"
