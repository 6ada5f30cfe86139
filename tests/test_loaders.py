"""Model files: the published SMPL .pkl layout, smplx .npz, refusal of code, corruption."""
import io
import os
import pickle

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import smplgpu
from smplgpu.core.loaders import RestrictedUnpickler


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
    """SMPL-X (10475 vertices, 55 joints, 10 shape + 10 expression components, split as
    smplx splits them), SMPL-H (52 joints, 16 betas) and MANO sizes."""
    for n_verts, n_joints, n_betas, n_expressions in ((10475, 55, 10, 10), (6890, 52, 16, 0), (778, 16, 10, 0)):
        m = smplgpu.synthetic_model(n_verts=n_verts, n_joints=n_joints, n_betas=n_betas,
                                    n_expressions=n_expressions, seed=1)
        m.save_npz(tmp_path / "x.npz")
        loaded = smplgpu.load_model(tmp_path / "x.npz")
        assert (loaded.n_verts, loaded.n_joints, loaded.n_betas, loaded.n_expressions) == \
            (n_verts, n_joints, n_betas, n_expressions)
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
        # finite in float64, not in float32
        ("v_template holds NaN or Inf \\(as float32", dict(v_template=np.full(small_model.v_template.shape, 1e39))),
        # finite in float32, but the regressed joints and the skinning would overflow
        (r"shapedirs holds values beyond ±1e\+09 m \(the largest is 3e\+38\): the kernels' float32 sums",
         dict(shapedirs=np.full(small_model.shapedirs.shape, 3e38))),
        # the regressor too: its joints of a 3e38 weight are Inf, and the posed vertices NaN
        (r"J_regressor holds values beyond ±1e\+09 \(the largest is 3e\+38\): the kernels' float32 sums",
         dict(J_regressor=np.full(small_model.J_regressor.shape, 3e38))),
        ("faces index vertices outside", dict(f=small_model.faces + 100)),
        # float faces were truncated silently: 1.5 became vertex 1
        (r"key 'f' must hold whole vertex indices, got 1.5", dict(f=np.where(
            np.arange(small_model.faces.size).reshape(small_model.faces.shape) == 4, 1.5, small_model.faces))),
        (r"key 'f' must hold whole vertex indices, got nan", dict(f=np.full(small_model.faces.shape, np.nan))),
        ("parents must form a tree with parent < child; joint 2 has parent 3",
         dict(kintree_table=np.array([[2**32 - 1, 0, 3, 1, 1], [0, 1, 2, 3, 4]]))),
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


def test_a_damaged_npy_header_dict_raises_value_error(small_files, tmp_path):
    # an unclosed header dict: NumPy tokenizes it and raised tokenize.TokenError (found
    # by the fuzz test above under NumPy 1.24). A small member is read whole, so its CRC
    # fails first; a large one's header is parsed before its end is read.
    raw = small_files[1]
    headers = [i for i in range(len(raw)) if raw.startswith(b"{'descr'", i)]
    assert len(headers) >= 5
    for start in headers:
        for old, new in ((b"}", b" "), (b"(", b"["), (b"'", b'"')):
            at = raw.index(old, start)
            path = tmp_path / "damaged.npz"
            path.write_bytes(raw[:at] + new + raw[at + 1:])
            try:
                smplgpu.load_model(path)
            except ValueError as e:
                assert "damaged.npz" in str(e)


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


# --- chumpy state as chumpy writes it, and Python 3 pickles of it -----------------------

def _globals_in(raw):
    """The (module, name) globals a pickle stream references, in order."""
    import pickletools
    found, strings = [], []
    for op, arg, _ in pickletools.genops(raw):
        if op.name in ("SHORT_BINUNICODE", "BINUNICODE", "UNICODE", "SHORT_BINSTRING",
                       "BINSTRING", "STRING"):
            strings.append(arg)
        elif op.name == "GLOBAL":
            found.append(tuple(arg.split(" ", 1)))
        elif op.name == "STACK_GLOBAL":
            found.append((strings[-2], strings[-1]))
    return found


def test_published_pkl_holds_chumpy_state_with_its_set(small_model, tmp_path):
    """chumpy's Ch pickles its __dict__ (less the weak caches): `_dirty_vars` is a set, so
    every published SMPL/SMPL-H/MANO file references Python 2's __builtin__.set."""
    path = tmp_path / "m.pkl"
    smplgpu.write_published_pkl(small_model, path, version="1.0.0")
    raw = path.read_bytes()
    assert ("__builtin__", "set") in _globals_in(raw)

    with open(path, "rb") as f:  # the stand-ins keep the state exactly as the file holds it
        data = RestrictedUnpickler(f, encoding="latin1").load()
    # chumpy 0.70's Ch.__getstate__ of an evaluated object: its __dict__ less the weak caches
    chumpy = {"_dirty_vars": set(), "_itr": None, "_make_dense": False, "_make_sparse": False,
              "_depends_on_deps": {}, "_status": "new"}
    for key in ("v_template", "weights"):
        state = data[key].state
        assert {k: state[k] for k in chumpy} == chumpy and set(state) == {*chumpy, "x"}
        assert isinstance(state["_dirty_vars"], set)
    select = data["shapedirs"].state
    assert set(select) == {*chumpy, "a", "idxs", "preferred_shape"}
    assert tuple(select["preferred_shape"]) == small_model.shapedirs.shape
    assert b"U\x0b_dirty_vars" in raw  # a Python 2 str, as cPickle wrote dict keys
    assert isinstance(data["bs_style"], str)  # Python 2 str, read back with latin1
    assert_same_model(smplgpu.load_model(path), small_model)


def test_py2_set_opcodes_load():
    """The bytes Python 2's cPickle writes for `{'_dirty_vars': set([])}` and a frozenset."""
    raw = (b"\x80\x02}q\x00(U\x0b_dirty_varsq\x01c__builtin__\nset\nq\x02]q\x03\x85q\x04Rq\x05"
           b"U\x01fq\x06c__builtin__\nfrozenset\nq\x07]q\x08U\x01xq\ta\x85q\nRq\x0bu.")
    data = RestrictedUnpickler(io.BytesIO(raw), encoding="latin1").load()
    assert data == {"_dirty_vars": set(), "f": frozenset({"x"})}


@pytest.mark.parametrize("value", [set(), {1, 2}, frozenset({"a"}), slice(1, 9, 2), complex(1, -2),
                                   b"", b"\x00\xffbytes"])
@pytest.mark.parametrize("protocol,fix_imports", [(0, True), (2, True), (2, False), (4, True), (5, True)])
def test_plain_values_chumpy_state_may_hold_load(value, protocol, fix_imports):
    raw = pickle.dumps({"v": value}, protocol=protocol, fix_imports=fix_imports)
    assert RestrictedUnpickler(io.BytesIO(raw), encoding="latin1").load() == {"v": value}


@pytest.mark.parametrize("raw,refused", [
    (b"c__builtin__\ngetattr\n(c__builtin__\nobject\nS'__subclasses__'\ntR.", "__builtin__.getattr"),
    (b"cbuiltins\nexec\n(S'1'\ntR.", "builtins.exec"),
    (b"c_codecs\ndecode\n(S'x'\nS'zlib'\ntR.", "_codecs.decode"),
    (b"cbuiltins\nrange\n(I9\ntR.", "builtins.range"),
])
def test_code_and_other_builtins_stay_refused(raw, refused):
    with pytest.raises(ValueError, match=f"refusing to load global {refused}"):
        RestrictedUnpickler(io.BytesIO(raw)).load()


@pytest.mark.parametrize("raw,message", [
    # _codecs.encode is how Python 3 writes bytes at protocol <= 2, always with latin1: any
    # other codec (zlib, bz2, base64...) is work a model file never asks for.
    (b"c_codecs\nencode\n(Vx\nVzlib\ntR.", "_codecs.encode: only latin1"),
    (b"c_codecs\nencode\n(Vx\nVrot13\ntR.", "_codecs.encode: only latin1"),
    # bytes() is how Python 3 writes b'' at protocol <= 2; bytes(n) would allocate n bytes.
    (b"c__builtin__\nbytes\n(I1000000000000\ntR.", "bytes: only bytes()"),
])
def test_codec_and_bytes_calls_are_only_what_pickle_writes(raw, message):
    with pytest.raises(pickle.UnpicklingError, match=message):
        RestrictedUnpickler(io.BytesIO(raw)).load()


def _install_chumpy_stand_ins(monkeypatch):
    """Stand-in `chumpy.ch.Ch` / `chumpy.reordering.Select` modules, so that the standard
    pickler writes the globals and state a Python 3 chumpy would (chumpy is not needed)."""
    import sys
    import types
    import weakref

    class Ch:
        def __init__(self, **terms):
            # what chumpy's Ch.__new__ sets before the terms; `r` evaluated clears the set
            self.__dict__.update(_dirty_vars=set(), _itr=None, _parents=weakref.WeakKeyDictionary(),
                                 _cache={"r": None, "drs": weakref.WeakKeyDictionary()},
                                 _make_dense=False, _make_sparse=False, _depends_on_deps={},
                                 _status="new", **terms)

        def __getstate__(self):  # chumpy drops its weak caches from the pickled __dict__
            state = dict(self.__dict__)
            del state["_parents"], state["_cache"]
            return state

    class Select(Ch):
        pass

    for module, cls in (("chumpy.ch", Ch), ("chumpy.reordering", Select)):
        cls.__module__, cls.__qualname__ = module, cls.__name__
        monkeypatch.setitem(sys.modules, module, types.ModuleType(module))
        setattr(sys.modules[module], cls.__name__, cls)
    monkeypatch.setitem(sys.modules, "chumpy", types.ModuleType("chumpy"))
    return Ch, Select


@pytest.mark.parametrize("protocol,fix_imports", [(2, True), (2, False), (4, True), (5, True)])
@pytest.mark.parametrize("version", ["1.0.0", "1.1.0"])
def test_python3_pickles_of_published_models_load(small_model, tmp_path, monkeypatch, protocol,
                                                   fix_imports, version):
    """A published model loaded in Python 3 (chumpy, scipy, NumPy 2) and saved again with
    pickle.dump: at protocol 2, bytes are `_codecs.encode(str, 'latin1')` calls."""
    import scipy.sparse
    Ch, Select = _install_chumpy_stand_ins(monkeypatch)
    m = small_model
    shapedirs = (Select(a=Ch(x=m.shapedirs.astype(np.float64).ravel()), idxs=np.arange(m.shapedirs.size),
                        preferred_shape=m.shapedirs.shape) if version == "1.0.0" else Ch(x=m.shapedirs))
    data = {"v_template": Ch(x=m.v_template.astype(np.float64)), "shapedirs": shapedirs,
            "posedirs": m.posedirs.astype(np.float64), "weights": Ch(x=m.weights.astype(np.float64)),
            "J_regressor": scipy.sparse.csc_matrix(m.J_regressor.astype(np.float64)),
            "kintree_table": m.kintree_table(), "f": m.faces.astype(np.uint32), "bs_style": "lbs",
            "J": np.float64(1.5) * np.ones((m.n_joints, 3)), "scale": np.float64(2.0)}
    path = tmp_path / "py3.pkl"
    path.write_bytes(pickle.dumps(data, protocol=protocol, fix_imports=fix_imports))
    found = _globals_in(path.read_bytes())
    if protocol == 2:
        assert ("_codecs", "encode") in found
        assert (("__builtin__", "set") if fix_imports else ("builtins", "set")) in found
    assert_same_model(smplgpu.load_model(path), m)


def test_joint_names_stored_as_bytes_are_names(tmp_path):
    m = smplgpu.synthetic_model(n_verts=40, seed=2)
    m.save_npz(tmp_path / "m.npz")
    with np.load(tmp_path / "m.npz") as d:
        arrays = {k: d[k] for k in d.files}
    arrays["joint_names"] = np.array([n.encode() for n in m.joint_names])
    np.savez(tmp_path / "b.npz", **arrays)
    assert smplgpu.load_model(tmp_path / "b.npz").joint_names == m.joint_names


def test_float_faces_load_when_whole_and_are_refused_when_not(small_model):
    """Faces stored as floats of whole numbers (some exporters write them) are the same
    mesh; a fractional face is an error naming the model, never truncated."""
    fields = dict(v_template=small_model.v_template, shapedirs=small_model.shapedirs,
                  posedirs=small_model.posedirs, J_regressor=small_model.J_regressor,
                  weights=small_model.weights, parents=small_model.parents, name="floaty")
    whole = smplgpu.BodyModel(**fields, faces=small_model.faces.astype(np.float64))
    np.testing.assert_array_equal(whole.faces, small_model.faces)
    with pytest.raises(ValueError, match=r"floaty: faces must hold whole vertex indices, got \d+\.25"):
        smplgpu.BodyModel(**fields, faces=small_model.faces + 0.25)
