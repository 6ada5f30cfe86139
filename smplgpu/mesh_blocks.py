"""The mesh laid out for a kernel that skins and projects it only to find each body's
box (kernels/synth.cl: mesh_boxes): blocks of BLOCK neighbouring vertices, each with
the few joints that weight any of them and dense weights over those, so that a block
is skinned as vectors of BLOCK lanes (shape blend and blend of transforms alike)
instead of vertex by vertex through per-vertex joint indices. A block short of BLOCK
vertices repeats its first one: a repeated vertex changes no minimum or maximum."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

BLOCK = 16  # vertices a block: one float16 vector


@dataclass
class MeshBlocks:
    template: np.ndarray  # blocks×3×BLOCK float32: x, y, z of its vertices
    shapes: np.ndarray  # blocks×S×3×BLOCK float32: shape blend shapes
    weights: np.ndarray  # blocks×J×BLOCK float32: weight of each of its joints, 0 padded
    joints: np.ndarray  # blocks×J int32: its joints (0 padded, with zero weights)
    count: np.ndarray  # blocks int32: how many of its J joints are real


def _split(points, ids, size):
    """ids cut into groups of at most `size` along the widest axis, near halves at
    multiples of `size`, so that all groups but one are full."""
    if len(ids) <= size:
        return [ids]
    p = points[ids]
    ranked = ids[np.argsort(p[:, int(np.argmax(p.max(axis=0) - p.min(axis=0)))], kind="stable")]
    cut = size * -(-len(ids) // (2 * size))
    return _split(points, ranked[:cut], size) + _split(points, ranked[cut:], size)


def mesh_blocks(model) -> MeshBlocks:
    """Blocks of vertices with one dominant joint, halved in space down to BLOCK."""
    rest = model.v_template
    dominant = model.weights.argmax(axis=1)
    groups = [g for k in range(model.n_joints) for g in _split(rest, np.nonzero(dominant == k)[0], BLOCK)
              if len(g)]
    ids = np.array([np.resize(g, BLOCK) for g in groups])  # short blocks repeat their vertices
    used = [np.nonzero(model.weights[g].any(axis=0))[0] for g in groups]
    width = max(len(u) for u in used)
    joints = np.zeros((len(groups), width), np.int32)
    weights = np.zeros((len(groups), width, BLOCK), np.float32)
    for b, u in enumerate(used):
        joints[b, :len(u)] = u
        weights[b, :len(u)] = model.weights[ids[b]][:, u].T
    return MeshBlocks(template=np.ascontiguousarray(rest[ids].transpose(0, 2, 1)),
                      shapes=np.ascontiguousarray(model.shapedirs[ids].transpose(0, 3, 2, 1)),
                      weights=weights, joints=joints, count=np.array([len(u) for u in used], np.int32))
