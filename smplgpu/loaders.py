"""Reading body model files: SMPL/SMPL-H/MANO `.pkl` (as published, chumpy inside)
and smplx-layout `.npz`. Loading never executes code from the file."""
from __future__ import annotations

import os
import pickle
import zipfile

import numpy as np

from .model import BodyModel

REQUIRED_KEYS = ("v_template", "shapedirs", "posedirs", "J_regressor", "weights",
                 "kintree_table", "f")
# Kept on BodyModel.extras: MANO's PCA pose space and mean hand pose.
EXTRA_KEYS = ("hands_components", "hands_mean", "hands_componentsl", "hands_meanl",
              "hands_componentsr", "hands_meanr")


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
        out = a[np.asarray(self.state["idxs"]).ravel()]
        shape = self.state.get("preferred_shape")
        return out.reshape(shape) if shape is not None else out


class SparseMatrix(_Pickled):
    """scipy.sparse csc/csr matrix, rebuilt densely with NumPy (scipy not needed)."""

    def to_numpy(self):
        s = self.state
        shape = tuple(s.get("_shape", s.get("shape")))
        data, indices, indptr = (np.asarray(s[k]) for k in ("data", "indices", "indptr"))
        if indptr.shape != (shape[self._major] + 1,) or indices.shape != data.shape:
            raise ValueError(f"sparse matrix of shape {shape}: inconsistent index arrays")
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


_ALLOWED = {
    ("numpy.core.multiarray", "_reconstruct"): np._core.multiarray._reconstruct,
    ("numpy._core.multiarray", "_reconstruct"): np._core.multiarray._reconstruct,
    ("numpy.core.multiarray", "scalar"): np._core.multiarray.scalar,
    ("numpy._core.multiarray", "scalar"): np._core.multiarray.scalar,
    ("numpy", "ndarray"): np.ndarray,
    ("numpy", "dtype"): np.dtype,
    ("copy_reg", "_reconstructor"): _reconstructor,
    ("copyreg", "_reconstructor"): _reconstructor,
    ("__builtin__", "object"): object,
    ("builtins", "object"): object,
    ("chumpy.ch", "Ch"): ChumpyArray,
    ("chumpy.reordering", "Select"): ChumpySelect,
}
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
    return value.to_numpy() if isinstance(value, _Pickled) else value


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
            out[key] = _to_numpy(value)
        except Exception as e:
            raise ValueError(f"{path}: key {key!r} cannot be read ({e})") from None
    return out


def read_npz(path: str) -> dict:
    """Read the model keys of a smplx-layout .npz, with allow_pickle=False."""
    try:
        with np.load(path, allow_pickle=False) as npz:
            return {key: npz[key] for key in npz.files
                    if key in REQUIRED_KEYS + EXTRA_KEYS or key == "joint_names"}
    except ValueError as e:
        raise ValueError(f"{path}: {e} (object arrays are refused: re-save the model "
                         "with plain arrays, e.g. BodyModel.save_npz)") from None
    except (OSError, zipfile.BadZipFile, EOFError, KeyError) as e:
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


def model_from_arrays(data: dict, name: str) -> BodyModel:
    """Build and validate a BodyModel from a dict with SMPL's keys."""
    missing = [k for k in REQUIRED_KEYS if k not in data]
    if missing:
        raise ValueError(f"{name}: missing model keys {missing}; found {sorted(data)}")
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
    names = tuple(str(n) for n in data["joint_names"]) if "joint_names" in data else ()
    return BodyModel(
        v_template=arrays["v_template"], shapedirs=shapedirs, posedirs=posedirs,
        J_regressor=arrays["J_regressor"], weights=arrays["weights"],
        parents=parents_from_kintree(arrays["kintree_table"], name), faces=arrays["f"],
        joint_names=names, name=name,
        extras={k: np.asarray(data[k], dtype=np.float32) for k in EXTRA_KEYS if k in data})


def load_model(path_or_name) -> BodyModel:
    """Load a body model.

    `path_or_name`: an SMPL/SMPL-H/MANO `.pkl` as published (chumpy objects need not be
    installed), a smplx-layout `.npz` (SMPL, SMPL-H as in AMASS, SMPL-X, MANO),
    "default" (the free body shipped with the package, CC0, SMPL's 24 joints),
    "synthetic" (`synthetic_model(seed=0)`), or a BodyModel (returned as is). Raises ValueError naming the file and the problem.
    """
    if isinstance(path_or_name, BodyModel):
        return path_or_name
    if path_or_name == "default":
        import importlib.resources
        with importlib.resources.as_file(importlib.resources.files("smplgpu") / "data/free_body.npz") as p:
            model = model_from_arrays(read_npz(str(p)), "default")
        return model
    if path_or_name == "synthetic":
        from .synthetic import synthetic_model
        return synthetic_model(seed=0)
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
    return model_from_arrays(data, os.path.basename(path))


__all__ = ["load_model", "read_pickle", "read_npz", "model_from_arrays", "RestrictedUnpickler"]
