"""BodyModel: the static data of an SMPL-family body model, validated and
prepared for the kernels (float32, precomputed joint regression, sparse skin weights)."""
from __future__ import annotations

import functools
import os
from dataclasses import dataclass, field

import numpy as np

from .atomic import atomic_write
from .families import FAMILIES, default_joint_names, hand_joint_columns

SMPL_PARENTS = (-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 20, 21)

WEIGHT_SUM_TOLERANCE = 1e-3


@dataclass(frozen=True, eq=False)
class BodyModel:
    """An SMPL-family body model (SMPL, SMPL-H, SMPL-X, MANO or the same form).

    Arrays (float32, C-contiguous unless noted; N vertices, K joints, S shape
    components, E expression components, P = 9(K-1) pose blend shapes):
        v_template   N×3        rest mesh
        shapedirs    N×3×S      shape blend shapes (`betas` weigh them)
        exprdirs     N×3×E      expression blend shapes (SMPL-X; E = 0 elsewhere;
                                `expression` weighs them); None means E = 0
        posedirs     N×3×P      pose blend shapes, feature (R_k - I) row-major, k = 1..K-1
        J_regressor  K×N        dense joint regressor (kept for saving)
        weights      N×K        dense skinning weights (kept for saving)
        parents      K int32    parent joint, -1 for the root; parent < child
        faces        F×3 int32
    flat_hand_mean: True (the default), a pose is used as given; False, as smplx's
        flat_hand_mean=False: a given pose is relative to the file's mean hand pose
        (`hands_meanl`/`hands_meanr`, MANO's `hands_mean`, in `extras`), which is
        added to the hand joints' axis-angle before skinning (`pose_mean`).
    Derived at construction:
        J_template   K×3        J_regressor @ v_template
        J_shapedirs  K×3×S      J_regressor @ shapedirs
        J_exprdirs   K×3×E      J_regressor @ exprdirs
        skin_joints  N×T int32  the joints influencing each vertex, T = the most
                                non-zero weights any vertex has (SMPL: 4; dense: K)
        skin_weights N×T        their weights, exactly as in `weights` (0 in padding)
    """

    v_template: np.ndarray
    shapedirs: np.ndarray
    posedirs: np.ndarray
    J_regressor: np.ndarray
    weights: np.ndarray
    parents: np.ndarray
    faces: np.ndarray
    joint_names: tuple = ()
    name: str = "model"
    extras: dict = field(default_factory=dict, repr=False)  # e.g. MANO hands_components
    exprdirs: np.ndarray | None = field(default=None, repr=False)
    flat_hand_mean: bool = True
    J_template: np.ndarray = field(init=False, repr=False)
    J_shapedirs: np.ndarray = field(init=False, repr=False)
    J_exprdirs: np.ndarray = field(init=False, repr=False)
    pose_mean: np.ndarray | None = field(init=False, repr=False)
    skin_joints: np.ndarray = field(init=False, repr=False)
    skin_weights: np.ndarray = field(init=False, repr=False)

    def __post_init__(self):
        f32 = lambda a: np.ascontiguousarray(a, dtype=np.float32)  # noqa: E731
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731
        if self.exprdirs is None:
            set_("exprdirs", np.zeros((np.shape(self.v_template)[0], 3, 0)))
        for key in ("v_template", "shapedirs", "exprdirs", "posedirs", "J_regressor", "weights"):
            set_(key, f32(getattr(self, key)))
        set_("parents", np.ascontiguousarray(self.parents, dtype=np.int32))
        set_("faces", np.ascontiguousarray(integral(self.name, "faces", self.faces), dtype=np.int32))
        validate_arrays(self.name, self.v_template, self.shapedirs, self.posedirs,
                        self.J_regressor, self.weights, self.parents, self.faces, self.exprdirs)
        if not self.joint_names:
            set_("joint_names", default_joint_names(self.n_joints))
        set_("joint_names", tuple(str(n) for n in self.joint_names))
        if len(self.joint_names) != self.n_joints:
            raise ValueError(f"{self.name}: {len(self.joint_names)} joint names for "
                             f"{self.n_joints} joints")
        # J is linear in the shaped mesh: regress template and blend shapes once.
        reg = self.J_regressor.astype(np.float64)
        set_("J_template", f32(reg @ self.v_template))
        set_("J_shapedirs", f32(np.einsum("kn,ncs->kcs", reg, self.shapedirs)))
        set_("J_exprdirs", f32(np.einsum("kn,ncs->kcs", reg, self.exprdirs)))
        set_("pose_mean", None if self.flat_hand_mean else hands_mean_pose(self))
        joints, weights = sparse_weights(self.weights)
        set_("skin_joints", joints)
        set_("skin_weights", weights)

    @property
    def n_verts(self) -> int:
        return self.v_template.shape[0]

    @property
    def n_joints(self) -> int:
        return self.parents.shape[0]

    @property
    def n_betas(self) -> int:
        """Shape components (SMPL-X: without the expression components)."""
        return self.shapedirs.shape[2]

    @property
    def n_expressions(self) -> int:
        """Expression components (SMPL-X); 0 for SMPL, SMPL-H and MANO."""
        return self.exprdirs.shape[2]

    @property
    def n_pose_features(self) -> int:
        return self.posedirs.shape[2]

    @functools.cached_property
    def has_pose_blend(self) -> bool:
        """False when every pose blend shape is zero (the free body): backends skip the
        pose blend then, which is most of the skinning's arithmetic."""
        return bool(np.any(self.posedirs))

    @property
    def n_influences(self) -> int:
        return self.skin_joints.shape[1]

    def kintree_table(self) -> np.ndarray:
        """2×K uint32 table as SMPL stores it (root parent 4294967295)."""
        return np.stack([self.parents.astype(np.int64) % 2**32,
                         np.arange(self.n_joints)]).astype(np.uint32)

    def file_shapedirs(self) -> np.ndarray:
        """`shapedirs` as files hold it: shape then expression columns, in smplx's
        layout for an SMPL-X model (see `smplx_shapedirs`)."""
        if self.n_joints != FAMILIES["smplx"].n_joints:
            return np.concatenate([self.shapedirs, self.exprdirs], axis=2)
        return smplx_shapedirs(self.name, self.shapedirs, self.exprdirs)

    def file_keys(self) -> dict:
        """What a saved model holds besides smplx's arrays: the extras (mean hand poses,
        MANO's PCA space) and COMPONENTS_KEY, the model's own shape and expression
        widths, so that a reload does not read smplx's zero padding as components."""
        return {**self.extras, COMPONENTS_KEY: np.array([self.n_betas, self.n_expressions], np.int64)}

    def save_npz(self, path, compressed: bool = False) -> None:
        """Write the model with smplx's keys (loadable by `load_model` and smplx; an
        SMPL-X model's shape and expression columns in smplx's layout), plus `file_keys`."""
        path = os.fspath(path)
        save = np.savez_compressed if compressed else np.savez
        atomic_write(path, lambda f: save(
            f, v_template=self.v_template, shapedirs=self.file_shapedirs(),
            posedirs=self.posedirs, J_regressor=self.J_regressor, weights=self.weights,
            kintree_table=self.kintree_table().astype(np.int64), f=self.faces,
            joint_names=np.array(self.joint_names), **self.file_keys()))

    def __repr__(self):
        return (f"BodyModel({self.name!r}, n_verts={self.n_verts}, n_joints={self.n_joints},"
                f" n_betas={self.n_betas}, n_expressions={self.n_expressions},"
                f" n_influences={self.n_influences})")


# smplx's SMPL-X shapedirs layouts (body_models.SMPLX): a file of fewer than 400 columns
# holds 10 shape then (up to) 10 expression columns; from 400 on, 300 shape then 100
# expression columns (SMPL-X 2020).
SMPLX_SMALL_LAYOUT = (10, 10)
SMPLX_FULL_LAYOUT = (300, 100)
# A saved model's own (shape, expression) widths: smplx ignores the key; load_model
# takes the first that many columns of each block instead of smplx's padded layout.
COMPONENTS_KEY = "smplgpu_components"


def smplx_split(name: str, columns: int) -> tuple[int, int]:
    """(shape, expression) columns of an SMPL-X file's `columns` shapedirs columns, as
    smplx reads them; ValueError naming `name` for widths whose columns smplx would
    leave unread or read twice (21..399 and beyond 400)."""
    small, full = SMPLX_SMALL_LAYOUT, SMPLX_FULL_LAYOUT
    if columns <= small[0]:
        return columns, 0
    if columns <= sum(small):
        return small[0], columns - small[0]
    if columns == sum(full):
        return full
    raise ValueError(f"{name}: an SMPL-X shapedirs of {columns} columns is neither of smplx's layouts "
                     f"({small[0]} shape + up to {small[1]} expression columns, or {full[0]} + {full[1]}): "
                     "smplx would leave some unread or read some as both shape and expression")


def smplx_shapedirs(name: str, shapedirs: np.ndarray, exprdirs: np.ndarray) -> np.ndarray:
    """Shape and expression blend shapes as one N×3×C array in smplx's layout:
    unchanged without expression and with at most 10 shape components, else zero
    components appended to the nearest layout (10 + 10 or 300 + 100), so that smplx
    and `load_model` read the same split."""
    s, e = shapedirs.shape[2], exprdirs.shape[2]
    if e == 0 and s <= SMPLX_SMALL_LAYOUT[0]:
        return shapedirs
    layout = next((lay for lay in (SMPLX_SMALL_LAYOUT, SMPLX_FULL_LAYOUT) if s <= lay[0] and e <= lay[1]), None)
    if layout is None:
        raise ValueError(f"{name}: {s} shape and {e} expression components fit none of smplx's SMPL-X "
                         f"layouts (at most {SMPLX_FULL_LAYOUT[0]} + {SMPLX_FULL_LAYOUT[1]})")
    pad = lambda a, width: np.pad(a, [(0, 0), (0, 0), (0, width - a.shape[2])])  # noqa: E731
    return np.concatenate([pad(shapedirs, layout[0]), pad(exprdirs, layout[1])], axis=2)


def hands_mean_pose(model: BodyModel) -> np.ndarray:
    """The 3K axis-angle pose smplx adds with flat_hand_mean=False: the file's mean
    hand pose at the hand joints (SMPL-H, SMPL-X: hands_meanl, hands_meanr; MANO:
    hands_mean), zeros elsewhere. ValueError naming `flat_hand_mean` without them."""
    sides = (("hands_meanl", "left"), ("hands_meanr", "right"))
    if model.n_joints == FAMILIES["mano"].n_joints:
        sides = (("hands_mean", "mano"),)
    mean = np.zeros((model.n_joints, 3), np.float32)
    for key, side in sides:
        columns = hand_joint_columns(model.joint_names, side)
        value = model.extras.get(key)
        if value is None or not columns or np.size(value) != 3 * len(columns):
            raise ValueError(f"flat_hand_mean=False needs the mean hand pose {key!r} of "
                             f"{3 * max(len(columns), 1)} values at {model.name}'s hand joints; "
                             f"got {'none' if value is None else f'{np.size(value)} values'}")
        mean[columns] = np.asarray(value, np.float32).reshape(-1, 3)
    return mean.ravel()


def integral(name: str, key: str, values) -> np.ndarray:
    """`values` as an array, ValueError naming `name` and `key` if it holds numbers that
    are not whole (a cast to int would truncate 1.7 to vertex 1 without a word)."""
    array = np.asarray(values)
    if array.dtype.kind in "fc":
        whole = np.isfinite(array) & (array == np.round(array.real))
        if not whole.all():
            raise ValueError(f"{name}: {key} must hold whole vertex indices, got {array[~whole][0].item()!r}")
    return array


# template and blend-shape entries, metres: far beyond any body (tests place one 300 km
# away), and far enough below float32's 3.4e38 that blended (betas up to 1e4), regressed
# and posed sums of them cannot overflow
MAX_MODEL_COORDINATE = 1e9


def validate_arrays(name, v_template, shapedirs, posedirs, J_regressor, weights, parents,
                    faces, exprdirs=None) -> None:
    """Raise ValueError naming `name` and the problem unless the arrays form a model."""
    def fail(msg):
        raise ValueError(f"{name}: {msg}")

    if v_template.ndim != 2 or v_template.shape[1] != 3 or v_template.shape[0] == 0:
        fail(f"v_template must be N×3, got shape {v_template.shape}")
    n = v_template.shape[0]
    k = parents.shape[0] if parents.ndim == 1 else -1
    if k < 1:
        fail(f"parents must be a non-empty 1-D array, got shape {parents.shape}")
    exprdirs = np.zeros((n, 3, 0)) if exprdirs is None else exprdirs
    expected = {"shapedirs": (n, 3, None), "exprdirs": (n, 3, None), "posedirs": (n, 3, 9 * (k - 1)),
                "J_regressor": (k, n), "weights": (n, k)}
    for key, arr in (("shapedirs", shapedirs), ("exprdirs", exprdirs), ("posedirs", posedirs),
                     ("J_regressor", J_regressor), ("weights", weights)):
        shape = expected[key]
        if arr.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, arr.shape)):
            want = "×".join("S" if s is None else str(s) for s in shape)
            fail(f"{key} must be {want} (N={n}, K={k}), got shape {arr.shape}")
    if faces.ndim != 2 or faces.shape[1] != 3:
        fail(f"faces must be F×3, got shape {faces.shape}")
    if faces.size and (faces.min() < 0 or faces.max() >= n):
        fail(f"faces index vertices outside 0..{n - 1}")
    if parents[0] != -1:
        fail(f"the root joint's parent must be -1, got {parents[0]}")
    child = np.arange(1, k)
    if np.any(parents[1:] < 0) or np.any(parents[1:] >= child):
        bad = int(child[(parents[1:] < 0) | (parents[1:] >= child)][0])
        fail(f"parents must form a tree with parent < child; joint {bad} has parent {parents[bad]}")
    for key, arr in (("v_template", v_template), ("shapedirs", shapedirs), ("exprdirs", exprdirs),
                     ("posedirs", posedirs), ("J_regressor", J_regressor), ("weights", weights)):
        if not np.all(np.isfinite(arr)):
            fail(f"{key} holds NaN or Inf (as float32, which the kernels compute in)")
    for key, arr, unit in (("v_template", v_template, " m"), ("shapedirs", shapedirs, " m"),
                           ("exprdirs", exprdirs, " m"), ("posedirs", posedirs, " m"),
                           ("J_regressor", J_regressor, "")):
        # finite in float32 is not enough: blended, regressed and posed, values near its
        # limit overflow to Inf in the kernels' sums (the regressor's weights multiply
        # the template's metres)
        if arr.size and np.abs(arr).max() > MAX_MODEL_COORDINATE:
            fail(f"{key} holds values beyond ±{MAX_MODEL_COORDINATE:g}{unit} (the largest is "
                 f"{np.abs(arr).max():g}): the kernels' float32 sums of them would overflow")
    if weights.min() < -1e-6:
        fail(f"weights must be non-negative, min is {weights.min():g}")
    sums = weights.sum(axis=1)
    worst = int(np.argmax(np.abs(sums - 1)))
    if abs(sums[worst] - 1) > WEIGHT_SUM_TOLERANCE:
        fail(f"weights of each vertex must sum to 1; vertex {worst} sums to {sums[worst]:g}")


def sparse_weights(weights: np.ndarray):
    """Skinning weights per vertex as (joint indices, weights), N×T each, T the most
    non-zero weights any vertex has: every non-zero weight is kept unchanged, so
    skinning with them is exact (never a truncation); a vertex with fewer is padded
    with joints it does not depend on, at weight 0. Largest weight first."""
    t = max(1, int((weights != 0).sum(axis=1).max()))
    order = np.argsort(-np.abs(weights), axis=1, kind="stable")[:, :t]
    return (np.ascontiguousarray(order, dtype=np.int32),
            np.ascontiguousarray(np.take_along_axis(weights, order, axis=1), dtype=np.float32))
