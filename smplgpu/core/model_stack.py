"""ModelStack: several body models of one topology (female, male, neutral of a family)
stacked for one launch, and the per-body model index that picks among them.

Every backend is built from a stack; a single model is a stack of one, whose stacked
arrays hold exactly that model's bytes (so its kernels run as before)."""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .loaders import load_model
from .model import BodyModel


class ModelStack:
    """Models sharing vertex count, faces, joint count, parents and pose width.

    Stacked arrays (M models; S = the largest number of shape components and E of
    expression components, a model with fewer padded with zero components; C = S + E
    coefficients, the kernels' one vector: shape then expression; T = the most
    influences, padded with weight 0):
        v_template   M×N×3      shapedirs    M×N×3×C     posedirs   M×N×3×P
        J_template   M×K×3      J_shapedirs  M×K×3×C
        skin_joints  M×N×T      skin_weights M×N×T
        pose_mean    M×3K, or None when every model's hands are flat (`flat_hand_mean`)
    Shared: n_verts, n_joints, n_betas (S), n_expressions (E), n_coefficients (C),
    n_pose_features, n_influences (T), parents, faces, joint_names (the first model's)."""

    def __init__(self, models, names):
        if not models:
            raise ValueError("an engine needs at least one model, got none")
        self.models, self.names = tuple(models), tuple(names)
        first = self.models[0]
        for name, model in zip(self.names[1:], self.models[1:]):
            differs = topology_difference(first, model)
            if differs:
                raise ValueError(f"models {self.names[0]!r} and {name!r} do not share a topology: "
                                 f"{differs}")
        self.n_verts, self.n_joints = first.n_verts, first.n_joints
        self.n_pose_features = first.n_pose_features
        self.n_betas = max(m.n_betas for m in self.models)
        self.n_expressions = max(m.n_expressions for m in self.models)
        self.n_coefficients = self.n_betas + self.n_expressions
        self.n_influences = max(m.n_influences for m in self.models)
        self.parents, self.faces, self.joint_names = first.parents, first.faces, first.joint_names
        # the pose blend is skipped only when no model of the stack has correctives
        self.has_pose_blend = any(m.has_pose_blend for m in self.models)
        s, e, t = self.n_betas, self.n_expressions, self.n_influences
        stack = lambda get: np.stack([get(m) for m in self.models])  # noqa: E731
        if len(self.models) == 1:  # views of the one model's arrays, no copies
            stack = lambda get: get(first)[None]  # noqa: E731
        # shape then expression columns; without expressions the shape columns alone
        # (a single model's are then its own arrays)
        blend = lambda shape, expr: shape if e == 0 else np.concatenate(  # noqa: E731
            [_pad(shape, 2, s), _pad(expr, 2, e)], axis=2)
        self.v_template = stack(lambda m: m.v_template)
        self.shapedirs = stack(lambda m: _pad(blend(m.shapedirs, m.exprdirs), 2, s + e))
        self.posedirs = stack(lambda m: m.posedirs)
        self.J_template = stack(lambda m: m.J_template)
        self.J_shapedirs = stack(lambda m: _pad(blend(m.J_shapedirs, m.J_exprdirs), 2, s + e))
        flat = np.zeros(3 * self.n_joints, np.float32)
        self.pose_mean = (None if all(m.pose_mean is None for m in self.models) else
                          np.stack([flat if m.pose_mean is None else m.pose_mean for m in self.models]))
        self.skin_joints = stack(lambda m: _pad(m.skin_joints, 1, t))
        self.skin_weights = stack(lambda m: _pad(m.skin_weights, 1, t))

    @classmethod
    def of(cls, models) -> ModelStack:
        """From what `Engine` takes: a model (BodyModel, path or name), a list of them,
        or a dict name -> model."""
        if isinstance(models, dict):
            names, given = [str(n) for n in models], list(models.values())
        elif isinstance(models, (list, tuple)):
            given = list(models)
            names = None
        else:
            given, names = [models], None
        loaded = [load_model(m) for m in given]
        if names is None:
            names = [m.name for m in loaded]
            if len(set(names)) < len(names):  # models are picked by index then, names only label them
                names = [f"{n}[{i}]" for i, n in enumerate(names)]
        return cls(loaded, names)

    def __len__(self):
        return len(self.models)

    def model_coefficients(self, coefficients: np.ndarray, index: int) -> tuple:
        """(betas, expression) of model `index` from B×C stacked coefficients (shape
        columns 0..S-1, expression columns S..C-1), each as wide as that model's."""
        m = self.models[index]
        s = self.n_betas
        return coefficients[:, :m.n_betas], coefficients[:, s:s + m.n_expressions]

    def model_index(self, model, batch: int) -> np.ndarray:
        """`model` (an int or name, or a (batch,) array of them) as a (batch,) int32
        array of indices into the stack; TypeError/ValueError naming `model` otherwise."""
        if model is None:
            if len(self) > 1:
                raise ValueError(f"model must be given for an engine of {len(self)} models "
                                 f"{list(self.names)}: an index or name per body")
            return np.zeros(batch, np.int32)
        idx = _host(model)
        if idx.dtype.kind in "US":
            lookup = {n: i for i, n in enumerate(self.names)}
            unknown = sorted({str(n) for n in idx.ravel().astype(str)} - set(lookup))
            if unknown:
                raise ValueError(f"model names {unknown} are not among the engine's {list(self.names)}")
            idx = np.vectorize(lookup.__getitem__, otypes=[np.int64])(idx.astype(str))
        elif idx.dtype.kind not in "iu":  # bool and float are refused: 1.0 is no index
            raise TypeError(f"model must be integer indices or model names, got dtype {idx.dtype}")
        if idx.ndim == 0:
            idx = np.full(batch, idx)
        if idx.shape != (batch,):
            raise ValueError(f"model must be a scalar or ({batch},), one per body, got shape {idx.shape}")
        bad = (idx < 0) | (idx >= len(self))
        if bad.any():
            raise ValueError(f"model indices must be in [0, {len(self)}), got {idx[bad][0]} "
                             f"(at body {int(np.argmax(bad))})")
        return idx.astype(np.int32)


def topology_difference(a: BodyModel, b: BodyModel) -> str:
    """What keeps two models from one launch ('' when nothing)."""
    checks = (("vertex count", a.n_verts, b.n_verts), ("joint count", a.n_joints, b.n_joints),
              ("pose width", a.n_pose_features, b.n_pose_features))
    for what, x, y in checks:
        if x != y:
            return f"{what} {x} != {y}"
    if not np.array_equal(a.parents, b.parents):
        return "joint parents differ"
    if not np.array_equal(a.faces, b.faces):
        return "faces differ"
    return ""


def topology_groups(named: dict) -> list[list[str]]:
    """The names of `named` (name -> BodyModel) grouped by shared topology, each group
    and the groups in the order of `named`."""
    groups = []
    for name, model in named.items():
        for group in groups:
            if not topology_difference(named[group[0]], model):
                group.append(name)
                break
        else:
            groups.append([name])
    return groups


class BodyTiles(NamedTuple):
    """Bodies grouped by model into tiles of one model each (so a tile reads one blend
    operand): slot s of the padded order holds body slot_body[s] (-1: padding),
    body b sits at slot body_slot[b], and tile t is of model tile_model[t] (-1: empty)."""

    slot_body: np.ndarray  # int32, capacity
    body_slot: np.ndarray  # int32, batch
    tile_model: np.ndarray  # int32, capacity // tile


def body_tiles(model_index: np.ndarray, n_models: int, tile: int, capacity: int | None = None) -> BodyTiles:
    """Bodies sorted by model (stable: in order within a model), each model's group
    padded to whole tiles; `capacity` (a multiple of `tile`, at least
    tile_capacity(batch, n_models, tile)) fixes the length, so buffers and launch
    grids do not depend on how the bodies split among models."""
    counts = np.bincount(model_index, minlength=n_models)
    tiles = -(-counts // tile)
    capacity = int(tiles.sum()) * tile if capacity is None else capacity
    group_start = np.concatenate([[0], np.cumsum(tiles)[:-1]]) * tile
    order = np.argsort(model_index, kind="stable")
    rank = np.arange(len(order)) - np.concatenate([[0], np.cumsum(counts)[:-1]])[model_index[order]]
    slot_body = np.full(capacity, -1, np.int32)
    slots = group_start[model_index[order]] + rank
    slot_body[slots] = order
    body_slot = np.empty(len(order), np.int32)
    body_slot[order] = slots
    tile_model = np.full(capacity // tile, -1, np.int32)
    tile_model[:int(tiles.sum())] = np.repeat(np.arange(n_models), tiles)
    return BodyTiles(slot_body, body_slot, tile_model)


def tile_capacity(batch: int, n_models: int, tile: int) -> int:
    """Slots enough for any split of `batch` bodies among `n_models` models: each
    model's group rounds up to whole tiles, at most n_models - 1 tiles beyond the
    batch's own."""
    return (-(-batch // tile) + n_models - 1) * tile


def _pad(a, axis, width):
    """`a` with zeros appended along `axis` up to `width` (itself when that wide)."""
    if a.shape[axis] == width:
        return a
    return np.pad(a, [(0, width - a.shape[axis]) if i == axis else (0, 0) for i in range(a.ndim)])


def _host(x) -> np.ndarray:
    """A model index from NumPy, lists, scalars, torch or device arrays, on the host."""
    module = type(x).__module__.split(".")[0]
    if module == "torch":
        x = x.detach().cpu().numpy()
    elif module in ("warp", "pyopencl"):
        x = x.numpy() if module == "warp" else x.get()
    return np.asarray(x)
