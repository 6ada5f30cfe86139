"""Reading body model files: SMPL/SMPL-H/MANO `.pkl` (as published, chumpy inside)
and smplx-layout `.npz`. Loading never executes code from the file."""
from __future__ import annotations

import dataclasses
import math
import os
import pickle
import re
import zipfile
import zlib

import numpy as np

from .families import FAMILIES
from .limits import (
    EXPANSION_FREE_BYTES,
    MAX_COMPONENTS,
    MAX_FACES,
    MAX_JOINTS,
    MAX_MODEL_BYTES,
    MAX_MODEL_EXPANSION,
    MAX_VERTICES,
    npy_header,
)
from .model import COMPONENTS_KEY, BodyModel, integral, smplx_split

REQUIRED_KEYS = ("v_template", "shapedirs", "posedirs", "J_regressor", "weights",
                 "kintree_table", "f")
# Kept on BodyModel.extras: MANO's PCA pose space and mean hand pose.
EXTRA_KEYS = ("hands_components", "hands_mean", "hands_componentsl", "hands_meanl",
              "hands_componentsr", "hands_meanr")
MODEL_KEYS = REQUIRED_KEYS + EXTRA_KEYS + ("joint_names", COMPONENTS_KEY)

_POSE_FEATURES = 9 * (MAX_JOINTS - 1)
# The most values each model array can hold, and how that follows from the limits.
_MAX_VALUES = {
    "v_template": (3 * MAX_VERTICES, "3 × MAX_VERTICES"),
    "shapedirs": (3 * MAX_VERTICES * MAX_COMPONENTS, "3 × MAX_VERTICES × MAX_COMPONENTS"),
    "posedirs": (3 * MAX_VERTICES * _POSE_FEATURES, "3 × MAX_VERTICES × 9(MAX_JOINTS - 1)"),
    "J_regressor": (MAX_JOINTS * MAX_VERTICES, "MAX_JOINTS × MAX_VERTICES"),
    "weights": (MAX_VERTICES * MAX_JOINTS, "MAX_VERTICES × MAX_JOINTS"),
    "kintree_table": (2 * MAX_JOINTS, "2 × MAX_JOINTS"),
    "f": (3 * MAX_FACES, "3 × MAX_FACES"),
    "joint_names": (MAX_JOINTS, "MAX_JOINTS"),
    COMPONENTS_KEY: (2, "2"),
    **{key: (MAX_COMPONENTS * 3 * MAX_JOINTS, "MAX_COMPONENTS × 3 × MAX_JOINTS")
       for key in EXTRA_KEYS if key.startswith("hands_components")},
    **{key: (3 * MAX_JOINTS, "3 × MAX_JOINTS") for key in EXTRA_KEYS if key.startswith("hands_mean")},
}
# Every sparse matrix in a body model file is a joint regressor (K×N).
_MAX_SPARSE_VALUES = _MAX_VALUES["J_regressor"][0]


def check_declared_size(name: str, key: str, shape, n_values: int) -> None:
    """Raise ValueError naming `name`, `key` and the limit if an array of `n_values`
    values (of `shape`) is more than a body model's `key` can hold."""
    limit, how = _MAX_VALUES.get(key, (None, ""))
    if limit is not None and n_values > limit:
        values = ", ".join(f"{n}={globals()[n]}" for n in dict.fromkeys(re.findall(r"MAX_[A-Z]+", how)))
        raise ValueError(f"{name}: array {key!r} declares shape {tuple(shape)}, {n_values} values; "
                         f"a body model's {key} holds at most {limit} ({how}, {values})")


class _Pickled:
    """Stand-in for a pickled object of an allowed class: keeps its state only."""

    def __setstate__(self, state):
        if isinstance(state, tuple) and len(state) == 2:  # (dict, slots) form
            state = {**(state[0] or {}), **(state[1] or {})}
        if not isinstance(state, dict):
            raise pickle.UnpicklingError(f"{type(self).__name__}: unexpected state")
        self.state = state


class ChumpyArray(_Pickled):
    """chumpy.ch.Ch: the array lives in `x`."""

    def to_numpy(self):
        return np.asarray(_to_numpy(self.state["x"]))


class ChumpySelect(_Pickled):
    """chumpy.reordering.Select: `a.ravel()[idxs]` reshaped to `preferred_shape`."""

    def to_numpy(self):
        a = np.asarray(_to_numpy(self.state["a"])).ravel()
        out = a[np.asarray(_to_numpy(self.state["idxs"])).ravel()]
        shape = self.state.get("preferred_shape")
        return out.reshape(shape) if shape is not None else out


class SparseMatrix(_Pickled):
    """scipy.sparse csc/csr matrix, rebuilt densely with NumPy (scipy not needed)."""

    def to_numpy(self):
        s = self.state
        shape = tuple(int(n) for n in s.get("_shape", s.get("shape")))
        if len(shape) != 2 or min(shape) < 0:
            raise ValueError(f"sparse matrix: shape must be two sizes >= 0, got {shape}")
        # the dense copy is what costs memory: a 100-byte file may declare any shape
        if shape[0] * shape[1] > _MAX_SPARSE_VALUES:
            raise ValueError(f"sparse matrix of shape {shape}: {shape[0] * shape[1]} values densely, "
                             f"a body model's joint regressor holds at most {_MAX_SPARSE_VALUES} "
                             f"(MAX_JOINTS={MAX_JOINTS} × MAX_VERTICES={MAX_VERTICES})")
        data, indices, indptr = (np.asarray(_to_numpy(s[k])) for k in ("data", "indices", "indptr"))
        if indptr.shape != (shape[self._major] + 1,) or indices.shape != data.shape:
            raise ValueError(f"sparse matrix of shape {shape}: inconsistent index arrays")
        # np.repeat below expands indptr's steps: they must add up to the stored entries
        if indptr.size and (indptr[0] != 0 or indptr[-1] != data.size or np.any(np.diff(indptr) < 0)):
            raise ValueError(f"sparse matrix of shape {shape}: indptr must rise from 0 to "
                             f"{data.size} (the stored entries), got {indptr[0]} to {indptr[-1]}")
        if indices.size and (indices.min() < 0 or indices.max() >= shape[1 - self._major]):
            raise ValueError(f"sparse matrix of shape {shape}: index out of range")
        dense = np.zeros(shape, dtype=np.float64)
        major = np.repeat(np.arange(shape[self._major]), np.diff(indptr))
        if self._major == 1:
            np.add.at(dense, (indices, major), data)
        else:
            np.add.at(dense, (major, indices), data)
        return dense


class CscMatrix(SparseMatrix):
    _major = 1


class CsrMatrix(SparseMatrix):
    _major = 0


def _reconstructor(cls, base, state):
    """copyreg._reconstructor, restricted to the stand-ins above."""
    if not (isinstance(cls, type) and issubclass(cls, _Pickled)):
        raise pickle.UnpicklingError(f"refusing to reconstruct {cls!r}")
    return cls.__new__(cls)


def _latin1_encode(text, encoding):
    """_codecs.encode as Python 3 pickles bytes at protocol <= 2: str(data, 'latin1'),
    'latin1'. Other codecs (zlib, bz2, base64...) are work no model file asks for."""
    if encoding not in ("latin1", "latin-1") or not isinstance(text, str):
        raise pickle.UnpicklingError(f"_codecs.encode: only latin1 text to bytes, got "
                                     f"{type(text).__name__} with {encoding!r}")
    return text.encode("latin1")


def _empty_bytes(*args):
    """bytes() as Python 3 pickles b'' at protocol <= 2; bytes(n) would allocate n bytes."""
    if args:
        raise pickle.UnpicklingError(f"bytes: only bytes() (an empty byte string), got "
                                     f"{len(args)} arguments")
    return b""


def _frombuffer(buffer, dtype, shape, order):
    """NumPy's array constructor at pickle protocol 5 (Python 3.14's default)."""
    if order not in ("C", "F"):
        raise pickle.UnpicklingError(f"array order must be 'C' or 'F', got {order!r}")
    _check_pickled_array(shape, dtype)
    return np.frombuffer(buffer, dtype=dtype).reshape(shape, order=order)


def _check_pickled_array(shape, dtype) -> None:
    """Arrays a pickle builds: plain numbers only (an object array's "pointers" would be
    bytes of the file) and at most MAX_MODEL_BYTES, before anything is allocated."""
    dtype = np.dtype(dtype)
    if dtype.hasobject:
        raise pickle.UnpicklingError(f"refusing an array of {dtype}: model arrays hold numbers")
    nbytes = math.prod(int(n) for n in np.atleast_1d(shape)) * dtype.itemsize
    if nbytes > MAX_MODEL_BYTES:
        raise pickle.UnpicklingError(f"an array declares {nbytes} bytes; a body model holds at most "
                                     f"MAX_MODEL_BYTES={MAX_MODEL_BYTES}")


class _PickledArray(np.ndarray):
    """What a pickle's `numpy.ndarray` names: a class NumPy's reconstructor may rebuild
    (checked in __setstate__), never a constructor the file may call with its own
    arguments (ndarray(shape, dtype('O'), buffer=...) forges object pointers)."""

    def __new__(cls, *args, **kwargs):
        raise pickle.UnpicklingError("numpy.ndarray may be rebuilt from its pickled state, not called")

    def __setstate__(self, state):
        if not (isinstance(state, tuple) and len(state) in (4, 5)):
            raise pickle.UnpicklingError("numpy array: unexpected pickled state")
        _check_pickled_array(state[-4], state[-3])
        super().__setstate__(state)


# NumPy's own reconstructors, reached through its public pickling (NumPy 2 moved the
# private module that holds them; files name either home).
_numpy_reconstruct = np.empty(0).__reduce__()[0]
_numpy_scalar = np.float64(0).__reduce__()[0]


def _reconstruct(subtype, shape, dtype):
    if subtype is not _PickledArray:
        raise pickle.UnpicklingError(f"refusing to rebuild {subtype!r} as an array")
    _check_pickled_array(shape, dtype)
    return _numpy_reconstruct(subtype, shape, dtype)


def _scalar(dtype, *data):
    _check_pickled_array((), dtype)
    return _numpy_scalar(dtype, *data)


_ALLOWED = {
    ("numpy", "ndarray"): _PickledArray,
    ("numpy", "dtype"): np.dtype,
    ("copy_reg", "_reconstructor"): _reconstructor,
    ("copyreg", "_reconstructor"): _reconstructor,
    ("_codecs", "encode"): _latin1_encode,
    ("chumpy.ch", "Ch"): ChumpyArray,
    ("chumpy.reordering", "Select"): ChumpySelect,
}
for _module in ("numpy.core", "numpy._core"):
    _ALLOWED[(f"{_module}.multiarray", "_reconstruct")] = _reconstruct
    _ALLOWED[(f"{_module}.multiarray", "scalar")] = _scalar
    _ALLOWED[(f"{_module}.numeric", "_frombuffer")] = _frombuffer
# Python 2 names builtins `__builtin__`, Python 3 `builtins` (protocol <= 2 writes the
# former unless fix_imports=False). Only constructors of plain values, which run nothing
# of the file's. Needed: set, since chumpy's Ch pickles `_dirty_vars = set()`, so every
# published SMPL, SMPL-H and MANO file names it. Harmless, for state that holds them:
# frozenset, slice and complex (the pickle docs' safe builtins, less range, which no
# model needs). Never getattr, eval, exec, __import__ or any other function.
for _module in ("__builtin__", "builtins"):
    for _type in (object, set, frozenset, slice, complex):
        _ALLOWED[(_module, _type.__name__)] = _type
    _ALLOWED[(_module, "bytes")] = _empty_bytes
for _module in ("scipy.sparse.csc", "scipy.sparse._csc", "scipy.sparse.compressed"):
    _ALLOWED[(_module, "csc_matrix")] = CscMatrix
for _module in ("scipy.sparse.csr", "scipy.sparse._csr"):
    _ALLOWED[(_module, "csr_matrix")] = CsrMatrix


class RestrictedUnpickler(pickle.Unpickler):
    """Allows only the globals an SMPL-family pickle needs; refuses every other one."""

    def find_class(self, module, name):
        try:
            return _ALLOWED[(module, name)]
        except KeyError:
            raise ValueError(f"refusing to load global {module}.{name}: body model pickles "
                             "only need numpy, scipy.sparse and chumpy arrays") from None


def _to_numpy(value):
    if isinstance(value, (list, tuple)) and _nested_values(value, {}) * 8 > MAX_MODEL_BYTES:
        raise ValueError(f"a list holds more values than a body model's MAX_MODEL_BYTES={MAX_MODEL_BYTES}")
    value = value.to_numpy() if isinstance(value, _Pickled) else value
    return np.asarray(value) if isinstance(value, np.ndarray) else value  # the plain class


def _nested_values(value, memo) -> int:
    """How many values np.asarray(value) would hold. A pickled list may name one object
    a million times (a memo reference is two bytes), so each object is counted once."""
    if isinstance(value, np.ndarray):
        return value.size
    if not isinstance(value, (list, tuple)):
        return 1
    if id(value) not in memo:
        memo[id(value)] = sum(_nested_values(item, memo) for item in value)
    return memo[id(value)]


def read_pickle(path: str) -> dict:
    """Unpickle an SMPL-family .pkl (Python 2, latin1) into a dict of NumPy arrays."""
    with open(path, "rb") as f:
        try:
            data = RestrictedUnpickler(f, encoding="latin1").load()
        except ValueError as e:
            raise ValueError(f"{path}: {e}") from None
        except Exception as e:  # truncated or corrupt streams raise many types
            raise ValueError(f"{path}: not a readable pickle ({type(e).__name__}: {e})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a pickled dict of model arrays, got "
                         f"{type(data).__name__}")
    out = {}
    for key, value in data.items():
        try:
            if key in MODEL_KEYS and isinstance(value, (list, tuple)):
                check_declared_size(path, key, (len(value),), _nested_values(value, {}))
            out[key] = _to_numpy(value)
            if key in MODEL_KEYS and isinstance(out[key], np.ndarray):
                check_declared_size(path, key, out[key].shape, out[key].size)
        except ValueError as e:
            raise ValueError(str(e) if str(e).startswith(path) else f"{path}: key {key!r}: {e}") from None
        except Exception as e:
            raise ValueError(f"{path}: key {key!r} cannot be read ({e})") from None
    return out


# What zipfile and zlib raise on a damaged archive, besides ValueError.
_ZIP_ERRORS = (OSError, zipfile.BadZipFile, EOFError, KeyError, zlib.error, NotImplementedError,
               RuntimeError)


def check_npz_sizes(path: str, keys=MODEL_KEYS) -> None:
    """Check the sizes that the model arrays of an .npz declare, from the zip directory
    and each .npy header (a few hundred bytes decompressed), before np.load allocates
    and decompresses them: each against a body model's limits (MAX_VERTICES,
    MAX_JOINTS, MAX_COMPONENTS, MAX_FACES), all together against MAX_MODEL_BYTES and,
    beyond EXPANSION_FREE_BYTES, against MAX_MODEL_EXPANSION times the file's size."""
    total = 0
    with zipfile.ZipFile(path) as archive:
        for info in archive.infolist():
            key = info.filename[:-4] if info.filename.endswith(".npy") else info.filename
            if key not in keys:
                continue  # np.load decompresses a member only when it is read
            declared = info.file_size
            with archive.open(info) as member:
                is_npy = member.read(6) == b"\x93NUMPY"  # else np.load reads the member as raw bytes
            if is_npy:
                with archive.open(info) as member:
                    shape, _, dtype, _ = npy_header(member)
                n_values = math.prod(shape)
                check_declared_size(path, key, shape, n_values)
                declared = max(declared, n_values * dtype.itemsize)
            total += declared
    size = os.path.getsize(path)
    if total > MAX_MODEL_BYTES:
        raise ValueError(f"{path}: its model arrays declare {total} bytes; a body model holds "
                         f"at most MAX_MODEL_BYTES={MAX_MODEL_BYTES}")
    if total > max(EXPANSION_FREE_BYTES, MAX_MODEL_EXPANSION * size):
        raise ValueError(f"{path}: its model arrays declare {total} bytes, {total / size:.0f} times "
                         f"the {size}-byte file; beyond EXPANSION_FREE_BYTES={EXPANSION_FREE_BYTES} "
                         f"a body model expands at most MAX_MODEL_EXPANSION={MAX_MODEL_EXPANSION} times "
                         "(blend shapes barely compress)")


def read_npz(path: str) -> dict:
    """Read the model keys of a smplx-layout .npz, with allow_pickle=False, after
    `check_npz_sizes`."""
    try:
        check_npz_sizes(path)
    except ValueError as e:
        raise ValueError(str(e) if str(e).startswith(path) else f"{path}: not a readable .npz ({e})") from None
    except _ZIP_ERRORS as e:
        raise ValueError(f"{path}: not a readable .npz ({type(e).__name__}: {e})") from None
    try:
        with np.load(path, allow_pickle=False) as npz:
            return {key: npz[key] for key in npz.files if key in MODEL_KEYS}
    except ValueError as e:
        raise ValueError(f"{path}: {e} (object arrays are refused: re-save the model "
                         "with plain arrays, e.g. BodyModel.save_npz)") from None
    except _ZIP_ERRORS as e:
        raise ValueError(f"{path}: not a readable .npz ({type(e).__name__}: {e})") from None


def parents_from_kintree(kintree, name: str) -> np.ndarray:
    """SMPL's 2×K kintree_table (row 0 parent ids, row 1 joint ids; root parent stored
    as 4294967295 or -1) as a parent index per joint column."""
    kt = np.asarray(kintree)
    if kt.ndim != 2 or kt.shape[0] != 2 or kt.shape[1] == 0:
        raise ValueError(f"{name}: kintree_table must be 2×K, got shape {kt.shape}")
    kt = kt.astype(np.int64)
    column = {int(j): i for i, j in enumerate(kt[1])}
    if len(column) != kt.shape[1]:
        raise ValueError(f"{name}: kintree_table repeats a joint id")
    parents = np.empty(kt.shape[1], dtype=np.int32)
    for i, p in enumerate(kt[0]):
        if p < 0 or p >= 2**31:
            parents[i] = -1
        elif int(p) in column:
            parents[i] = column[int(p)]
        else:
            raise ValueError(f"{name}: kintree_table joint {int(kt[1, i])} has unknown "
                             f"parent {int(p)}")
    return parents


def split_components(name: str, shapedirs, smplx_layout: bool, widths):
    """(shape, expression) blend shapes of a file's shapedirs: an SMPL-X file's blocks as
    smplx splits them (`smplx_split`), others all shape; `widths` (COMPONENTS_KEY, a
    saved model's own widths) takes that many columns of each block, so smplx's zero
    padding is not read back as components."""
    if shapedirs.ndim != 3:  # malformed: BodyModel's checks name it
        return shapedirs, None
    columns = shapedirs.shape[2]
    shape_block, expression_block = smplx_split(name, columns) if smplx_layout else (columns, 0)
    if widths is None:
        return shapedirs[:, :, :shape_block], shapedirs[:, :, shape_block:shape_block + expression_block]
    widths = np.asarray(widths)
    if widths.shape != (2,) or not np.issubdtype(widths.dtype, np.integer) or widths.min() < 0:
        raise ValueError(f"{name}: {COMPONENTS_KEY} must be two non-negative integers (shape, expression "
                         f"components), got {widths.tolist()!r}")
    n_shape, n_expression = (int(w) for w in widths)
    if not smplx_layout:  # shape then expression, unpadded
        shape_block, expression_block = n_shape, columns - n_shape
    if n_shape > shape_block or n_expression > expression_block:
        raise ValueError(f"{name}: {COMPONENTS_KEY} says {n_shape} shape and {n_expression} expression "
                         f"components, its shapedirs of {columns} columns hold {shape_block} and "
                         f"{expression_block}")
    return shapedirs[:, :, :n_shape], shapedirs[:, :, shape_block:shape_block + n_expression]


def model_from_arrays(data: dict, name: str, *, flat_hand_mean: bool = True) -> BodyModel:
    """Build and validate a BodyModel from a dict with SMPL's keys. An SMPL-X model's
    shapedirs split into shape and expression components as smplx splits them
    (`smplx_split`)."""
    missing = [k for k in REQUIRED_KEYS if k not in data]
    if missing:
        raise ValueError(f"{name}: missing model keys {missing}; found {sorted(data)}")
    integral(name, "key 'f'", data["f"])  # faces of 1.7 are refused, not truncated to 1
    arrays = {}
    for key in REQUIRED_KEYS:
        try:
            arrays[key] = np.asarray(data[key], dtype=np.int64 if key in ("f", "kintree_table")
                                     else np.float64)
        except (TypeError, ValueError) as e:
            raise ValueError(f"{name}: key {key!r} is not numeric ({e})") from None
    shapedirs = arrays["shapedirs"]
    if shapedirs.ndim == 2:  # single-component files store N×3
        shapedirs = shapedirs[:, :, None]
    posedirs = arrays["posedirs"]
    if posedirs.ndim == 2 and posedirs.shape[1] == 3 * arrays["v_template"].shape[0]:
        # smplx's in-memory layout P×3N
        posedirs = posedirs.T.reshape(arrays["v_template"].shape[0], 3, -1)
    names = tuple(n.decode("utf-8", "replace") if isinstance(n, bytes) else str(n)
                  for n in data["joint_names"]) if "joint_names" in data else ()
    parents = parents_from_kintree(arrays["kintree_table"], name)
    shapedirs, exprdirs = split_components(name, shapedirs, len(parents) == FAMILIES["smplx"].n_joints,
                                           data.get(COMPONENTS_KEY))
    return BodyModel(
        v_template=arrays["v_template"], shapedirs=shapedirs, posedirs=posedirs,
        J_regressor=arrays["J_regressor"], weights=arrays["weights"],
        parents=parents, faces=arrays["f"], joint_names=names, name=name,
        extras={k: np.asarray(data[k], dtype=np.float32) for k in EXTRA_KEYS if k in data},
        exprdirs=exprdirs, flat_hand_mean=flat_hand_mean)


def load_model(path_or_name, *, flat_hand_mean: bool | None = None) -> BodyModel:
    """Load a body model.

    `path_or_name`: an SMPL/SMPL-H/MANO `.pkl` as published (chumpy objects need not be
    installed), a smplx-layout `.npz` (SMPL, SMPL-H as in AMASS, SMPL-X, MANO),
    "default" (the free body shipped with the package, CC0, SMPL's 24 joints),
    "synthetic" (`synthetic_model(seed=0)`), or a BodyModel (returned as is).
    An SMPL-X file's shapedirs split into `n_betas` shape and `n_expressions`
    expression components as smplx reads them (10 + 10 below 400 columns, 300 + 100
    from SMPL-X 2020's 400 on).
    `flat_hand_mean`: True uses hand poses as given, which is smplx's
    `flat_hand_mean=True`; False makes them relative to the file's mean hand pose
    (hands_meanl/hands_meanr, MANO's hands_mean), as smplx's default
    `flat_hand_mean=False` does: the mean is added to the hand joints' axis-angle.
    None (the default): True for a file or name, a BodyModel's own setting.
    Raises ValueError naming the file and the problem; a file that declares more than a
    body model can hold (see MAX_VERTICES and the other limits) fails before it is read.
    """
    if flat_hand_mean is not None and not isinstance(flat_hand_mean, bool):
        raise TypeError(f"flat_hand_mean must be True, False or None, got {flat_hand_mean!r}")
    if isinstance(path_or_name, BodyModel):
        if flat_hand_mean in (None, path_or_name.flat_hand_mean):
            return path_or_name
        return dataclasses.replace(path_or_name, flat_hand_mean=flat_hand_mean)
    flat_hand_mean = True if flat_hand_mean is None else flat_hand_mean
    if path_or_name == "default":
        import importlib.resources
        with importlib.resources.as_file(importlib.resources.files("smplgpu") / "data/free_body.npz") as p:
            model = model_from_arrays(read_npz(str(p)), "default", flat_hand_mean=flat_hand_mean)
        return model
    if path_or_name == "synthetic":
        from .random_model import synthetic_model
        return load_model(synthetic_model(seed=0), flat_hand_mean=flat_hand_mean)
    if not isinstance(path_or_name, (str, os.PathLike)):
        raise TypeError(f"path_or_name must be a path or a model name, got "
                        f"{type(path_or_name).__name__}")
    path = os.fspath(path_or_name)
    if not os.path.isfile(path):
        raise ValueError(f"path_or_name: no model file at {path!r}")
    with open(path, "rb") as f:
        head = f.read(4)
    if head.startswith(b"PK"):
        data = read_npz(path)
    elif head[:1] in (b"\x80", b"("):  # pickle protocol 2+ or protocol 0
        data = read_pickle(path)
    else:
        raise ValueError(f"{path}: unknown model format (expected an SMPL .pkl or a "
                         f"smplx-layout .npz), starts with {head!r}")
    return model_from_arrays(data, os.path.basename(path), flat_hand_mean=flat_hand_mean)


__all__ = ["load_model", "read_pickle", "read_npz", "check_npz_sizes", "model_from_arrays",
           "RestrictedUnpickler", "MAX_VERTICES", "MAX_JOINTS", "MAX_COMPONENTS", "MAX_FACES",
           "MAX_MODEL_BYTES", "MAX_MODEL_EXPANSION", "EXPANSION_FREE_BYTES"]
