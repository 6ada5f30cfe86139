"""The mesh laid out for a kernel that skins and projects it only to find each body's
box (kernels/synth.cl: mesh_boxes): blocks of BLOCK neighbouring vertices, each with
the few joints that weight any of them and dense weights over those, so that a block
is skinned as vectors of BLOCK lanes (shape blend and blend of transforms alone)
instead of vertex by vertex through per-vertex joint indices. A block short of BLOCK
vertices repeats its vertices from the first: a repeated vertex changes no minimum or
maximum.

Blocks come in groups of at most GROUP with one dominant joint (the joint most of
their vertices follow), so that a bound of every block of a group is found as vectors
of GROUP lanes: each block has a representative vertex `rep` (one of its own) and a
radius that holds every vertex of the block around it for any betas,
    |x_v(β) − x_rep(β)| ≤ ρ + Σ_s |β_s| μ_s,   ρ = max_v |t_v − t_rep|,
                                                μ_s = max_v |S_v,s − S_rep,s|.
A vertex's weights are ≥ 0 and sum to 1 and the skinning rotations are rotations, so
with Q_j = G_j x_rep(β) for the group's joints j and d the dominant one, the posed
vertex is Q_d + Σ_j w_vj (Q_j − Q_d) grown by that radius, w_vj within the block's
range of weights of joint j. The kernel skins only the blocks whose bound is not
inside the box found so far. A block whose weights are not such (negative, or not
summing to 1) gets an infinite radius: always skinned."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

BLOCK = 16  # vertices a block: one float16 vector
GROUP = 16  # blocks a group: one float16 vector


@dataclass
class MeshBlocks:
    vertices: np.ndarray  # blocks×BLOCK int64: its vertices (a short block repeats them)
    template: np.ndarray  # blocks×3×BLOCK float32: x, y, z of its vertices
    shapes: np.ndarray  # blocks×S×3×BLOCK float32: shape blend shapes
    weights: np.ndarray  # blocks×J×BLOCK float32: weight of each of its joints, 0 padded
    joints: np.ndarray  # blocks×J int32: its joints (0 padded, with zero weights)
    count: np.ndarray  # blocks int32: how many of its J joints are real
    # groups of blocks: g holds blocks group_first[g] ... + group_blocks[g] - 1, lane l
    # of its vectors block group_first[g] + l (lanes past group_blocks[g] repeat its last)
    group_first: np.ndarray  # groups int32
    group_blocks: np.ndarray  # groups int32
    group_joints: np.ndarray  # groups×JG int32: the union of its blocks' joints, ascending (0 padded)
    group_count: np.ndarray  # groups int32: how many of its JG joints are real
    group_dominant: np.ndarray  # groups int32: where its dominant joint is in group_joints
    rep: np.ndarray  # groups×3×GROUP float32: each block's representative vertex
    rep_shapes: np.ndarray  # groups×S×3×GROUP float32: its shape blend shapes
    rep_weights: np.ndarray  # groups×JG×GROUP float32: its weights over the group's joints
    weight_range: np.ndarray  # groups×JG×2×GROUP float32: least and most weight of each joint
    #                           in the block (0 for the dominant joint)
    radius: np.ndarray  # groups×(1+S)×GROUP float32: ρ, then μ_s (rounded up; inf: no bound)


def _split(points, ids, size):
    """ids cut into groups of at most `size` along the widest axis, near halves at
    multiples of `size`, so that all groups but one are full."""
    if len(ids) <= size:
        return [ids]
    p = points[ids]
    ranked = ids[np.argsort(p[:, int(np.argmax(p.max(axis=0) - p.min(axis=0)))], kind="stable")]
    cut = size * -(-len(ids) // (2 * size))
    return _split(points, ranked[:cut], size) + _split(points, ranked[cut:], size)


def _up(x):
    """float64 to the float32 at or above it."""
    x32 = np.asarray(x, np.float64).astype(np.float32)
    return np.where(x32 < x, np.nextafter(x32, np.float32(np.inf)), x32)


def _dominant_blocks(model):
    """[(joint, [vertex ids of a block, ...]), ...]: the vertices whose largest weight is
    the joint's, halved in space down to blocks of at most BLOCK, in runs of at most
    GROUP blocks; every vertex is in one block."""
    rest = np.asarray(model.v_template, np.float64)
    dominant = np.asarray(model.weights).argmax(axis=1)
    packed = []
    for k in range(model.n_joints):
        cut = _split(rest, np.nonzero(dominant == k)[0], BLOCK) if (dominant == k).any() else []
        packed += [(k, cut[i:i + GROUP]) for i in range(0, len(cut), GROUP)]
    return packed


def skinning_blocks(model):
    """The vertices in blocks of at most BLOCK that share few joints (for kernels that
    skin a block as vectors of BLOCK lanes): (ids, size), ids blocks×BLOCK int32 (a
    short block repeats its vertices) and size the real vertices of each block."""
    cut = [g for _, blocks in _dominant_blocks(model) for g in blocks]
    ids = np.array([np.resize(g, BLOCK) for g in cut], np.int32)
    return ids, np.array([len(g) for g in cut], np.int32)


def block_influences(weights, ids):
    """The skinning weights of stacked models (M×N×K, dense) per block of `ids`
    (blocks×BLOCK vertex ids): every joint some vertex of the block uses, with its weight
    at each of the block's lanes (zero at the others). Returns (start, joint, weight):
    block i's pairs are start[i]:start[i+1] of joint (int) and weight (pairs×BLOCK,
    float64); the blocks of model 0 come first, then model 1's, and so on."""
    blocks = weights[:, ids].reshape(-1, BLOCK, weights.shape[2]).transpose(0, 2, 1)  # block × joint × lane
    used = np.any(blocks != 0, axis=2)
    start = np.concatenate([[0], np.cumsum(used.sum(1))])
    block_id, joint = np.nonzero(used)
    return start, joint, blocks[block_id, joint]


def mesh_blocks(model) -> MeshBlocks:
    """Blocks of vertices with one dominant joint, halved in space down to BLOCK, in
    groups of GROUP blocks of one dominant joint."""
    rest = np.asarray(model.v_template, np.float64)
    shapedirs = np.asarray(model.shapedirs, np.float64)
    w = np.asarray(model.weights, np.float64)
    packed = _dominant_blocks(model)
    cut = [g for _, blocks in packed for g in blocks]
    ids = np.array([np.resize(g, BLOCK) for g in cut])  # short blocks repeat their vertices
    start, joint, weight = block_influences(w[None], ids)
    count = np.diff(start)
    slot = np.arange(len(joint)) - np.repeat(start[:-1], count)  # each pair's place in its block
    block = np.repeat(np.arange(len(ids)), count)
    joints = np.zeros((len(ids), count.max()), np.int32)
    weights = np.zeros((len(ids), count.max(), BLOCK), np.float32)
    joints[block, slot], weights[block, slot] = joint, weight

    # per block: its most central vertex, the radius around it, its range of weights
    points = rest[ids]
    apart = np.linalg.norm(points[:, :, None] - points[:, None], axis=3)
    centre = np.argmin(apart.max(axis=2), axis=1)
    rep = ids[np.arange(len(ids)), centre]
    ws = w[ids]
    convex = (ws >= 0).all(axis=(1, 2)) & (np.abs(ws.sum(axis=2) - 1).max(axis=1) <= 1e-6)
    rho = np.where(convex, apart[np.arange(len(ids)), centre].max(axis=1), np.inf)
    mu = np.linalg.norm(shapedirs[ids] - shapedirs[rep][:, None], axis=2).max(axis=1)  # blocks×S

    unions = [np.nonzero(w[np.concatenate(blocks)].any(axis=0))[0] for _, blocks in packed]
    n_groups, group_width = len(packed), max(len(u) for u in unions)
    first = np.cumsum([0] + [len(blocks) for _, blocks in packed])[:-1].astype(np.int32)
    n_blocks = np.array([len(b) for _, b in packed], np.int32)
    lane = first[:, None] + np.minimum(np.arange(GROUP), n_blocks[:, None] - 1)  # groups×GROUP: blocks
    group_joints = np.zeros((n_groups, group_width), np.int32)
    for g, u in enumerate(unions):
        group_joints[g, :len(u)] = u
    real = np.arange(group_width) < np.array([len(u) for u in unions])[:, None]  # groups×JG
    reference = np.array([np.searchsorted(u, k) for (k, _), u in zip(packed, unions)], np.int32)

    def of_groups(per_block):  # blocks×K -> groups×JG×GROUP over each group's joints
        return np.where(real[:, :, None], per_block[lane[:, None, :], group_joints[:, :, None]], 0)

    weight_range = np.stack([of_groups(model.weights[ids].min(axis=1)), of_groups(model.weights[ids].max(axis=1))],
                            axis=2).astype(np.float32)
    weight_range[np.arange(n_groups), reference] = 0  # the dominant joint is the reference
    rep_weights = of_groups(model.weights[rep]).astype(np.float32)
    rep = rep[lane]
    return MeshBlocks(vertices=ids, template=np.ascontiguousarray(model.v_template[ids].transpose(0, 2, 1)),
                      shapes=np.ascontiguousarray(model.shapedirs[ids].transpose(0, 3, 2, 1)),
                      weights=weights, joints=joints, count=count.astype(np.int32),
                      group_first=first, group_blocks=n_blocks, group_joints=group_joints,
                      group_count=real.sum(axis=1).astype(np.int32), group_dominant=reference,
                      rep=np.ascontiguousarray(model.v_template[rep].transpose(0, 2, 1)),
                      rep_shapes=np.ascontiguousarray(model.shapedirs[rep].transpose(0, 3, 2, 1)),
                      rep_weights=rep_weights, weight_range=weight_range,
                      radius=_up(np.concatenate([rho[:, None], mu], axis=1)[lane].transpose(0, 2, 1)))
