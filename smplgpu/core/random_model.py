"""Synthetic body models with SMPL's exact sizes (random but valid), and a writer of
the published SMPL `.pkl` layout so the pickle loader is tested on that layout."""
from __future__ import annotations

import os
import pickle

import numpy as np

from .model import SMPL_PARENTS, BodyModel, atomic_write

# Approximate SMPL rest joint positions (metres, Y up, +X is the body's left).
_SMPL_REST_JOINTS = np.array([
    [0.00, 0.95, 0.00], [0.06, 0.86, 0.00], [-0.06, 0.86, 0.00], [0.00, 1.06, -0.02],
    [0.10, 0.48, 0.00], [-0.10, 0.48, 0.00], [0.00, 1.20, 0.00], [0.09, 0.07, -0.04],
    [-0.09, 0.07, -0.04], [0.00, 1.26, 0.02], [0.12, 0.01, 0.08], [-0.12, 0.01, 0.08],
    [0.00, 1.47, -0.01], [0.08, 1.37, 0.00], [-0.08, 1.37, 0.00], [0.00, 1.55, 0.04],
    [0.18, 1.40, -0.01], [-0.18, 1.40, -0.01], [0.44, 1.38, -0.03], [-0.44, 1.38, -0.03],
    [0.70, 1.39, -0.01], [-0.70, 1.39, -0.01], [0.78, 1.38, -0.02], [-0.78, 1.38, -0.02],
])


def synthetic_model(n_verts: int = 6890, n_joints: int = 24, n_betas: int = 10, seed: int = 0,
                    n_faces: int | None = None, influences: int = 4,
                    name: str | None = None, *, n_expressions: int = 0) -> BodyModel:
    """A deterministic random model of SMPL's form.

    Defaults are SMPL's exact sizes and parents (6890 vertices, 24 joints, 10 betas, 207
    pose blend shapes, 13776 faces). Vertices lie along the bones of a rest skeleton,
    each skinned convexly to its `influences` nearest joints; the joint regressor is
    sparse (8 vertices a joint, convex); blend shapes are random at centimetre scale.
    `n_expressions`: expression blend shapes, drawn after everything else (a model
    without them is the one it always was). SMPL-X's sizes: n_verts=10475,
    n_joints=55, n_betas=10, n_expressions=10 (saved in smplx's 10 + 10 layout), or
    300 + 100 (SMPL-X 2020's).
    """
    for arg, value, low in (("n_verts", n_verts, 8), ("n_joints", n_joints, 1),
                            ("n_betas", n_betas, 1), ("influences", influences, 1),
                            ("n_expressions", n_expressions, 0)):
        if int(value) != value or value < low:
            raise ValueError(f"{arg} must be an integer >= {low}, got {value!r}")
    rng = np.random.default_rng(seed)
    if n_joints == 24:
        parents = np.array(SMPL_PARENTS)
        joints = _SMPL_REST_JOINTS
    else:
        parents = np.array([-1] + [int(rng.integers(0, k)) for k in range(1, n_joints)])
        joints = np.zeros((n_joints, 3))
        for k in range(1, n_joints):
            joints[k] = joints[parents[k]] + rng.normal(0, 0.15, 3)
    # Vertices scattered around bone segments (the root gets a blob of its own).
    bone = rng.integers(0, n_joints, n_verts)
    t = rng.random(n_verts)[:, None]
    start = joints[np.where(parents[bone] >= 0, parents[bone], bone)]
    verts = start + t * (joints[bone] - start) + rng.normal(0, 0.04, (n_verts, 3))
    # Skin weights: convex over the nearest joints.
    dist = np.linalg.norm(verts[:, None, :] - joints[None], axis=2)
    nearest = np.argsort(dist, axis=1)[:, :min(influences, n_joints)]
    w_near = np.exp(-np.take_along_axis(dist, nearest, 1) / 0.05) + 1e-3
    weights = np.zeros((n_verts, n_joints))
    np.put_along_axis(weights, nearest, w_near / w_near.sum(1, keepdims=True), 1)
    # Sparse regressor: each joint a convex mix of its 8 nearest vertices.
    regressor = np.zeros((n_joints, n_verts))
    near_v = np.argsort(dist, axis=0)[:8].T
    mix = rng.random(near_v.shape) + 0.1
    np.put_along_axis(regressor, near_v, mix / mix.sum(1, keepdims=True), 1)
    n_faces = 2 * n_verts - 4 if n_faces is None else n_faces
    faces = _random_faces(rng, n_verts, n_faces)
    shapedirs = rng.normal(0, 0.01, (n_verts, 3, n_betas))
    posedirs = rng.normal(0, 0.005, (n_verts, 3, 9 * (n_joints - 1)))
    return BodyModel(
        v_template=verts, shapedirs=shapedirs, posedirs=posedirs,
        J_regressor=regressor, weights=weights, parents=parents, faces=faces,
        name=name or f"synthetic(seed={seed})",
        exprdirs=rng.normal(0, 0.01, (n_verts, 3, n_expressions)) if n_expressions else None)


def _random_faces(rng, n_verts, n_faces):
    """Triangles of three distinct vertices each."""
    first = rng.integers(0, n_verts, n_faces)
    step = rng.integers(1, n_verts // 2, (n_faces, 2))
    return np.stack([first, (first + step[:, 0]) % n_verts,
                     (first + step[:, 0] + step[:, 1]) % n_verts], axis=1)


# --- the published .pkl layout -------------------------------------------------------

class _Global:
    """An object pickled as an instance of `module.name` with `state` (no import needed)."""

    def __init__(self, module, name, state):
        self.module, self.name, self.state = module, name, state


class _Py2Pickler(pickle._Pickler):
    """Writes what Python 2's cPickle wrote at protocol 2: `str` (keys, names, array
    data) as STRING opcodes, sets as `__builtin__.set(list)`, numpy under `numpy.core`,
    and classes of modules that need not be installed."""

    dispatch = pickle._Pickler.dispatch.copy()

    def save_py2_str(self, obj):
        data = obj
        if isinstance(obj, str):
            try:  # Python 2's str was bytes; its unicode (non-latin1 text) stays unicode
                data = obj.encode("latin1")
            except UnicodeEncodeError:
                return self.save_str(obj)
        n = len(data)
        if n < 256:
            self.write(pickle.SHORT_BINSTRING + bytes([n]) + data)
        else:
            self.write(pickle.BINSTRING + n.to_bytes(4, "little") + data)
        self.memoize(obj)

    dispatch[bytes] = dispatch[str] = save_py2_str

    def save_global(self, obj, name=None):
        module = getattr(obj, "__module__", None) or ""
        if module.startswith("numpy._core."):  # NumPy 2's home of NumPy 1's numpy.core
            self.write(pickle.GLOBAL + f"numpy.core.{module[len('numpy._core.'):]}\n"
                       f"{name or obj.__qualname__}\n".encode())
            self.memoize(obj)
        else:
            super().save_global(obj, name)

    def reducer_override(self, obj):
        if isinstance(obj, _Global):
            return _new_instance, (obj.module, obj.name), obj.state
        return NotImplemented

    def save_reduce(self, func, args, state=None, *rest, obj=None, **kw):
        if func is _new_instance:  # NEWOBJ on a named class, then BUILD with the state
            module, name = args
            self.write(pickle.GLOBAL + f"{module}\n{name}\n".encode())
            self.save(())
            self.write(pickle.NEWOBJ)
            if obj is not None:
                self.memoize(obj)
            self.save(state)
            self.write(pickle.BUILD)
        else:
            super().save_reduce(func, args, state, *rest, obj=obj, **kw)


def _new_instance(module, name):  # marker only; never called
    raise RuntimeError("marker")


def _chumpy_state(**terms):
    """The pickled state of an evaluated chumpy object, as chumpy 0.70 writes it:
    Ch.__getstate__ is the __dict__ less the weak `_parents` and `_cache`, so what
    Ch.__new__ set stays (`_dirty_vars`, a set, emptied by evaluation, which also sets
    `_status`), then the terms (`x` of a Ch; `a`, `idxs`, `preferred_shape` of a Select)."""
    return {"_dirty_vars": set(), "_itr": None, "_make_dense": False, "_make_sparse": False,
            "_depends_on_deps": {}, "_status": "new", **terms}


def _ch(array):
    return _Global("chumpy.ch", "Ch", _chumpy_state(x=np.asarray(array, dtype=np.float64)))


def _csc(dense):
    dense = np.asarray(dense, dtype=np.float64)
    cols = [np.nonzero(dense[:, j])[0] for j in range(dense.shape[1])]
    indptr = np.concatenate([[0], np.cumsum([len(c) for c in cols])]).astype(np.int32)
    indices = np.concatenate(cols).astype(np.int32) if cols else np.zeros(0, np.int32)
    data = dense[indices, np.repeat(np.arange(dense.shape[1]), np.diff(indptr))]
    return _Global("scipy.sparse.csc", "csc_matrix",
                   {"_shape": dense.shape, "maxprint": 50, "indices": indices,
                    "indptr": indptr, "data": data, "format": "csc"})


def write_published_pkl(model: BodyModel, path, version: str = "1.0.0", extra=None) -> None:
    """Write `model` as SMPL's published pickle: v1.0.0 (shapedirs a chumpy Select,
    v_template/weights chumpy Ch) or v1.1.0 (shapedirs a Ch, the rest plain arrays);
    both with a scipy csc J_regressor, uint32 kintree_table and the extra keys. chumpy
    objects carry chumpy's own pickled state (`_dirty_vars`, a set, among it), so the
    file names `__builtin__.set` as the published ones do, and chumpy itself reads it.
    `extra`: more keys to store, e.g. MANO's hands_components and hands_mean."""
    if version not in ("1.0.0", "1.1.0"):
        raise ValueError(f"version must be '1.0.0' or '1.1.0', got {version!r}")
    f64 = lambda a: np.asarray(a, dtype=np.float64)  # noqa: E731
    shapedirs = f64(model.file_shapedirs())
    if version == "1.0.0":
        flat = _ch(shapedirs.ravel())
        shapedirs_obj = _Global("chumpy.reordering", "Select", _chumpy_state(
            a=flat, idxs=np.arange(shapedirs.size), preferred_shape=shapedirs.shape))
        v_template, weights = _ch(f64(model.v_template)), _ch(f64(model.weights))
    else:
        shapedirs_obj = _ch(shapedirs)
        v_template, weights = f64(model.v_template), f64(model.weights)
    data = {
        "J_regressor_prior": _csc(model.J_regressor), "f": model.faces.astype(np.uint32),
        "J_regressor": _csc(model.J_regressor), "kintree_table": model.kintree_table(),
        "J": f64(model.J_template), "weights_prior": f64(model.weights),
        "weights": weights, "vert_sym_idxs": np.arange(model.n_verts),
        "posedirs": f64(model.posedirs), "pose_training_info": {"rot_type": "rodrigues"},
        "bs_style": "lbs", "v_template": v_template, "shapedirs": shapedirs_obj,
        "bs_type": "lrotmin",
        **model.file_keys(), **(extra or {}),
    }
    atomic_write(os.fspath(path), lambda f: _Py2Pickler(f, protocol=2).dump(data))
