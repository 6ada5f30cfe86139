"""Model files that declare more than a body model can be fail at once, naming the file,
the array and the limit, before anything is decompressed, densified or allocated."""
import io
import pickle
import struct
import tracemalloc
import zlib

import numpy as np
import pytest

import smplgpu
from smplgpu.core import limits, loaders

MIB = 1 << 20


def _npy_header(shape, dtype):
    out = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        out, {"descr": np.lib.format.dtype_to_descr(np.dtype(dtype)), "fortran_order": False,
              "shape": tuple(shape)})
    return out.getvalue()


def _deflated_zeros(header, n_bytes):
    """A raw deflate stream of `header` then `n_bytes` zeros, built in milliseconds: a
    full flush makes a compressed MiB of zeros independent of what precedes it, so one
    copy of it repeats (about a thousand to one, as in a real zip bomb)."""
    co = zlib.compressobj(9, zlib.DEFLATED, -15)
    parts = [co.compress(header) + co.flush(zlib.Z_FULL_FLUSH)]
    block = co.compress(bytes(MIB)) + co.flush(zlib.Z_FULL_FLUSH)
    parts.append(block * (n_bytes // MIB))
    parts.append(co.compress(bytes(n_bytes % MIB)) + co.flush())
    return b"".join(parts)


def _write_zip(path, members):
    """A zip of deflated members {name: (deflated, size, crc)}, written field by field
    (zipfile cannot take data that is already compressed)."""
    local, central = io.BytesIO(), io.BytesIO()
    for name, (deflated, size, crc) in members.items():
        name = name.encode()
        offset = local.tell()
        local.write(struct.pack("<IHHHHHIIIHH", 0x04034B50, 20, 0, 8, 0, 0, crc, len(deflated), size,
                                len(name), 0) + name + deflated)
        central.write(struct.pack("<IHHHHHHIIIHHHHHII", 0x02014B50, 20, 20, 0, 8, 0, 0, crc,
                                  len(deflated), size, len(name), 0, 0, 0, 0, 0, offset) + name)
    end = struct.pack("<IHHHHIIH", 0x06054B50, 0, 0, len(members), len(members), central.tell(),
                      local.tell(), 0)
    path.write_bytes(local.getvalue() + central.getvalue() + end)


def _member_of_array(array):
    raw = io.BytesIO()
    np.lib.format.write_array(raw, np.asarray(array))
    co = zlib.compressobj(6, zlib.DEFLATED, -15)
    return co.compress(raw.getvalue()) + co.flush(), len(raw.getvalue()), zlib.crc32(raw.getvalue())


def _member_of_zeros(shape, dtype=None):
    """An .npy member of zeros (`dtype` None: raw bytes, no .npy header)."""
    header = b"" if dtype is None else _npy_header(shape, dtype)
    n_bytes = int(np.prod(shape, dtype=np.int64)) * (1 if dtype is None else np.dtype(dtype).itemsize)
    check = 0
    if n_bytes <= 256 * MIB:  # a bomb's is left 0: zipfile checks it after np.load decompressed all
        check, zeros = zlib.crc32(header), bytes(MIB)
        for _ in range(n_bytes // MIB):
            check = zlib.crc32(zeros, check)
        check = zlib.crc32(bytes(n_bytes % MIB), check)
    return _deflated_zeros(header, n_bytes), len(header) + n_bytes, check


def _model_members(model, **replace):
    arrays = dict(v_template=model.v_template, shapedirs=model.shapedirs, posedirs=model.posedirs,
                  J_regressor=model.J_regressor, weights=model.weights,
                  kintree_table=model.kintree_table(), f=model.faces)
    members = {f"{k}.npy": _member_of_array(v) for k, v in arrays.items()}
    members.update({f"{k}.npy": v for k, v in replace.items()})
    return members


def test_zip_bomb_fails_at_once_naming_the_limit(small_model, tmp_path):
    """The issue's case, scaled: 2.4 MB of compressed zeros declaring 2.4 GB of posedirs.
    The old loader allocated and decompressed all of it before failing."""
    path = tmp_path / "bomb.npz"
    shape = (10475, 3, 9 * 54 * 20)  # SMPL-X's vertices, 20 times its pose blend shapes
    _write_zip(path, _model_members(small_model, posedirs=_member_of_zeros(shape, "<f8")))
    assert path.stat().st_size < 3 * MIB
    tracemalloc.start()
    try:
        with pytest.raises(ValueError, match=r"bomb\.npz: its model arrays declare 24\d{8} bytes; "
                                             r"a body model holds at most MAX_MODEL_BYTES=2147483648"):
            smplgpu.load_model(path)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 16 * MIB, f"{peak} bytes allocated before refusing"


@pytest.mark.parametrize("key,shape,dtype,limit", [
    ("v_template", (loaders.MAX_VERTICES + 1, 3), "<f4", r"3 × MAX_VERTICES"),
    ("J_regressor", (loaders.MAX_JOINTS + 1, loaders.MAX_VERTICES), "|u1", r"MAX_JOINTS × MAX_VERTICES"),
    ("weights", (loaders.MAX_VERTICES, loaders.MAX_JOINTS + 1), "|u1", r"MAX_VERTICES × MAX_JOINTS"),
    ("shapedirs", (loaders.MAX_VERTICES, 3, loaders.MAX_COMPONENTS + 1), "|u1",
     r"3 × MAX_VERTICES × MAX_COMPONENTS"),
    ("f", (loaders.MAX_FACES + 1, 3), "<i4", r"3 × MAX_FACES"),
    ("kintree_table", (2, loaders.MAX_JOINTS + 1), "<i8", r"2 × MAX_JOINTS"),
    ("joint_names", (loaders.MAX_JOINTS + 1,), "<U8", r"MAX_JOINTS"),
    ("hands_components", (loaders.MAX_COMPONENTS + 1, 3 * loaders.MAX_JOINTS), "|u1",
     r"MAX_COMPONENTS × 3 × MAX_JOINTS"),
])
def test_declared_shape_over_a_model_limit_is_refused(small_model, tmp_path, key, shape, dtype, limit):
    path = tmp_path / "big.npz"
    _write_zip(path, _model_members(small_model, **{key: _member_of_zeros(shape, dtype)}))
    values = int(np.prod(shape))
    with pytest.raises(ValueError, match=rf"big\.npz: array '{key}' declares shape "
                                         rf"\({', '.join(map(str, shape))},?\), {values} values; "
                                         rf"a body model's {key} holds at most \d+ \({limit},"):
        smplgpu.load_model(path)


def test_member_larger_than_its_header_is_counted_whole(small_model, tmp_path, monkeypatch):
    """A member that is not an .npy is read by np.load as raw bytes: its zip size counts."""
    monkeypatch.setattr(loaders, "MAX_MODEL_BYTES", 4 * MIB)
    members = _model_members(small_model)
    members["f"] = _member_of_zeros((5 * MIB,))  # no .npy suffix, same key
    del members["f.npy"]
    _write_zip(tmp_path / "raw.npz", members)
    with pytest.raises(ValueError, match=r"raw\.npz: its model arrays declare \d+ bytes; .*MAX_MODEL_BYTES"):
        smplgpu.load_model(tmp_path / "raw.npz")


def test_expansion_bound_refuses_mostly_zeros_beyond_the_free_size(tmp_path, monkeypatch):
    """Blend shapes barely compress: past EXPANSION_FREE_BYTES, a file whose arrays expand
    more than MAX_MODEL_EXPANSION times is refused; the same model with its data loads."""
    monkeypatch.setattr(loaders, "EXPANSION_FREE_BYTES", MIB)
    m = smplgpu.synthetic_model(n_verts=2000, seed=2)
    zeros = smplgpu.BodyModel(v_template=np.zeros_like(m.v_template), shapedirs=np.zeros_like(m.shapedirs),
                              posedirs=np.zeros_like(m.posedirs), J_regressor=m.J_regressor,
                              weights=m.weights, parents=m.parents, faces=m.faces)
    zeros.save_npz(tmp_path / "zeros.npz", compressed=True)
    with pytest.raises(ValueError, match=r"zeros\.npz: its model arrays declare \d+ bytes, \d+ times "
                                         r"the \d+-byte file; beyond EXPANSION_FREE_BYTES=1048576 a "
                                         r"body model expands at most MAX_MODEL_EXPANSION=50 times"):
        smplgpu.load_model(tmp_path / "zeros.npz")
    m.save_npz(tmp_path / "data.npz", compressed=True)
    assert smplgpu.load_model(tmp_path / "data.npz").n_verts == 2000


@pytest.mark.parametrize("n_verts,n_joints,n_components,dtype", [
    (10475, 55, 400, "<f8"),  # SMPL-X with 300 shape + 100 expression components, float64
    (6890, 52, 16, "<f8"),    # SMPL-H as AMASS ships it
    (778, 16, 10, "<f4"),     # MANO
])
def test_published_sizes_are_within_the_limits(tmp_path, n_verts, n_joints, n_components, dtype):
    """Zeros of the published shapes (the sizes are what is checked, from the headers)."""
    shapes = {"v_template": (n_verts, 3), "shapedirs": (n_verts, 3, n_components),
              "posedirs": (n_verts, 3, 9 * (n_joints - 1)), "J_regressor": (n_joints, n_verts),
              "weights": (n_verts, n_joints), "kintree_table": (2, n_joints), "f": (2 * n_verts - 4, 3),
              "joint_names": (n_joints,)}
    dtypes = {"kintree_table": "<i8", "f": "<u4", "joint_names": "<U20"}
    _write_zip(tmp_path / "m.npz", {f"{k}.npy": _member_of_zeros(shape, dtypes.get(k, dtype))
                                    for k, shape in shapes.items()})
    loaders.check_npz_sizes(str(tmp_path / "m.npz"))


def test_shipped_free_body_is_within_the_limits():
    """Its pose blend shapes are zeros: it expands 20 times, under the free size."""
    assert smplgpu.load_model("default").n_verts > 0


# --- the same for pickles: what is densified or repeated --------------------------------

def _pickle_with(path, model, monkeypatch, **replace):
    """A model pickle whose J_regressor is a scipy csc_matrix with the given state (written
    through a stand-in class, as scipy would pickle it) and other keys replaced."""
    import sys
    import types
    module = types.ModuleType("scipy.sparse.csc")
    module.csc_matrix = type("csc_matrix", (), {"__module__": "scipy.sparse.csc"})
    monkeypatch.setitem(sys.modules, "scipy.sparse.csc", module)
    regressor = module.csc_matrix()
    dense = model.J_regressor.astype(np.float64)
    cols = [np.nonzero(dense[:, j])[0] for j in range(dense.shape[1])]
    regressor.__dict__.update(
        _shape=dense.shape, maxprint=50, format="csc", indices=np.concatenate(cols).astype(np.int32),
        indptr=np.concatenate([[0], np.cumsum([len(c) for c in cols])]).astype(np.int32))
    regressor.data = dense.T[dense.T != 0]
    regressor.__dict__.update(replace.pop("J_regressor", {}))
    data = {"v_template": model.v_template, "shapedirs": model.shapedirs, "posedirs": model.posedirs,
            "weights": model.weights, "kintree_table": model.kintree_table(), "f": model.faces,
            "J_regressor": regressor, **replace}
    path.write_bytes(pickle.dumps(data, protocol=2))
    return path


def test_pickle_sparse_matrices_load(small_model, tmp_path, monkeypatch):
    loaded = smplgpu.load_model(_pickle_with(tmp_path / "ok.pkl", small_model, monkeypatch))
    np.testing.assert_allclose(loaded.J_regressor, small_model.J_regressor, atol=1e-7)


@pytest.mark.parametrize("state,message", [
    # 100 bytes that would densify to 8 TB
    ({"_shape": (10**6, 10**6), "indptr": np.zeros(10**6 + 1, np.int32)},
     r"sparse matrix of shape \(1000000, 1000000\): 1000000000000 values densely, a body model's "
     r"joint regressor holds at most 25600000 \(MAX_JOINTS=256 × MAX_VERTICES=100000\)"),
    # indptr's steps say how many entries each column has: np.repeat would make 10**12
    ({"indptr": np.array([0] * 60 + [10**12], np.int64), "_shape": (5, 60)},
     r"sparse matrix of shape \(5, 60\): indptr must rise from 0 to \d+ \(the stored entries\), "
     r"got 0 to 1000000000000"),
])
def test_pickle_sparse_matrix_that_would_blow_up_is_refused(small_model, tmp_path, monkeypatch, state,
                                                            message):
    path = _pickle_with(tmp_path / "sparse.pkl", small_model, monkeypatch, J_regressor=state)
    assert path.stat().st_size < 10 * MIB
    with pytest.raises(ValueError, match=r"sparse\.pkl: key 'J_regressor': " + message):
        smplgpu.load_model(path)


def test_pickle_list_naming_one_array_many_times_is_refused(small_model, tmp_path, monkeypatch):
    """pickle's memo names an object again in two bytes: 10,000 references to one 3,000-value
    row is a 60 kB file that np.asarray would turn into 30 million values."""
    row = np.zeros(3000)
    path = _pickle_with(tmp_path / "repeat.pkl", small_model, monkeypatch, v_template=[row] * 10_000)
    assert path.stat().st_size < MIB
    with pytest.raises(ValueError, match=r"repeat\.pkl: array 'v_template' declares shape \(10000,\), "
                                         r"30000000 values; a body model's v_template holds at most "
                                         r"300000 \(3 × MAX_VERTICES"):
        smplgpu.load_model(path)


class _ForgedObjectArray:
    """A pickle that calls numpy.ndarray itself: an object array whose pointers are file bytes."""

    def __reduce__(self):
        return np.ndarray, ((3,), np.dtype("O"), b"\x41" * 24)


class _LazyHugeArray:
    def __reduce__(self):
        return np.ndarray, ((2_000_000, 207),)


@pytest.mark.parametrize("payload", [_ForgedObjectArray(), _LazyHugeArray()])
def test_pickles_cannot_call_the_array_constructor(tmp_path, payload):
    import pickle
    m = smplgpu.synthetic_model(n_verts=50, seed=0)
    data = dict(v_template=payload, shapedirs=m.shapedirs, posedirs=m.posedirs, J_regressor=m.J_regressor,
                weights=m.weights, kintree_table=m.kintree_table(), f=m.faces)
    path = tmp_path / "forged.pkl"
    path.write_bytes(pickle.dumps(data, protocol=2))
    with pytest.raises(ValueError, match="numpy.ndarray may be rebuilt from its pickled state, not called"):
        smplgpu.load_model(path)


def test_pickled_lists_repeating_one_object_are_refused_before_densifying(tmp_path):
    import pickle
    m = smplgpu.synthetic_model(n_verts=50, seed=0)
    row = [0.0] * 1000
    block = [row] * 1000
    data = dict(v_template=m.v_template, shapedirs=[block] * 400, posedirs=m.posedirs,
                J_regressor=m.J_regressor, weights=m.weights, kintree_table=m.kintree_table(), f=m.faces)
    path = tmp_path / "memo.pkl"
    path.write_bytes(pickle.dumps(data, protocol=2))
    assert path.stat().st_size < 300_000  # it declares 400 million values
    with pytest.raises(ValueError, match="shapedirs"):
        smplgpu.load_model(path)


def test_an_npz_member_expanding_past_its_bound_is_refused_before_decompressing(tmp_path):
    """Motion and cache arrays: one member at most MAX_MEMBER_EXPANSION times its
    compressed bytes (plus SLACK_BYTES); 32 MiB of zeros deflate about 1000 times."""
    path = tmp_path / "zeros.npz"
    np.savez_compressed(path, poses=np.zeros((1 << 19, 8)))
    with pytest.raises(ValueError, match=rf"array 'poses' expands from \d+ to \d+ bytes, more than "
                                         rf"{limits.MAX_MEMBER_EXPANSION}x: refused before decompressing"):
        limits.npy_shapes(path)
