"""The start of training and the template's structure: the symmetry maps E_Y mirrors
through, the mesh graph, and the paper's degraded start (weights diffused from a
segmentation, the ring-average regressor, no pose blend shapes)."""
from __future__ import annotations

import numpy as np

from ..core.model import BodyModel

# Neighbours per vertex in the graph the segmentation is diffused over when the
# template has no faces (a point set).
GRAPH_NEIGHBOURS = 8
# A symmetric partner farther than this (metres) from a vertex's mirror image means
# the template is not symmetric enough for E_Y.
SYMMETRY_TOLERANCE = 0.02


def symmetry_map(vertices, axis: int = 0):
    """The vertex each vertex mirrors onto across the template's sagittal plane.

    vertices: N×3 rest template; axis: the coordinate the plane is normal to (0: X,
    the body's left in SMPL's frame). The plane sits at the mean of the coordinate.
    Returns (map N int64, plane offset, largest distance from a mirrored vertex to its
    partner in metres). O(N²) distances in row blocks."""
    v = np.asarray(vertices, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vertices must be N×3, got shape {v.shape}")
    plane = float(v[:, axis].mean())
    mirrored = v.copy()
    mirrored[:, axis] = 2 * plane - v[:, axis]
    out = np.empty(len(v), dtype=np.int64)
    dist = np.empty(len(v))
    sq = (v ** 2).sum(1)
    step = max(1, (16 << 20) // (8 * len(v)))
    for s in range(0, len(v), step):
        m = mirrored[s:s + step]
        d2 = (m ** 2).sum(1)[:, None] - 2 * m @ v.T + sq[None]
        out[s:s + step] = np.argmin(d2, axis=1)
        dist[s:s + step] = np.sqrt(np.maximum(d2[np.arange(len(m)), out[s:s + step]], 0))
    return out, plane, float(dist.max())


def joint_symmetry(joint_names, joints, axis: int = 0, plane: float = 0.0):
    """Joint each joint mirrors onto: by name (left_/right_) where every joint has a
    partner that way, else the nearest mirrored rest joint."""
    names = list(joint_names)
    swap = {n: n.replace("left", "\0").replace("right", "left").replace("\0", "right") for n in names}
    if all(swap[n] in names for n in names):
        return np.array([names.index(swap[n]) for n in names], dtype=np.int64)
    j = np.asarray(joints, dtype=np.float64)
    mirrored = j.copy()
    mirrored[:, axis] = 2 * plane - j[:, axis]
    return np.argmin(((mirrored[:, None] - j[None]) ** 2).sum(-1), axis=1)


def mesh_edges(faces, vertices):
    """Undirected edges (E×2, both directions) of the mesh, or of its k-nearest-neighbour
    graph when it has no faces."""
    faces = np.asarray(faces, dtype=np.int64)
    if len(faces):
        e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    else:
        v = np.asarray(vertices, dtype=np.float64)
        d2 = ((v[:, None] - v[None]) ** 2).sum(-1)
        near = np.argsort(d2, axis=1)[:, 1:GRAPH_NEIGHBOURS + 1]
        e = np.stack([np.repeat(np.arange(len(v)), near.shape[1]), near.ravel()], axis=1)
    e = np.concatenate([e, e[:, ::-1]])
    return np.unique(e, axis=0)


def diffused_weights(segmentation, edges, n_joints: int, steps: int = 8, influences: int = 4):
    """𝒲_I: the one-hot segmentation diffused over the mesh graph (`steps` rounds of
    averaging each vertex with its neighbours' mean), kept on each vertex's
    `influences` largest joints and normalised to sum to one (N×K)."""
    n = len(segmentation)
    w = np.zeros((n, n_joints))
    w[np.arange(n), segmentation] = 1.0
    degree = np.bincount(edges[:, 0], minlength=n).astype(np.float64)
    for _ in range(steps):
        mean = np.zeros_like(w)
        np.add.at(mean, edges[:, 0], w[edges[:, 1]])
        w = 0.5 * w + 0.5 * mean / np.maximum(degree, 1)[:, None]
    keep = np.argsort(-w, axis=1, kind="stable")[:, :influences]
    out = np.zeros_like(w)
    np.put_along_axis(out, keep, np.take_along_axis(w, keep, 1), 1)
    return out / out.sum(axis=1, keepdims=True)


def ring_regressor(segmentation, edges, parents):
    """𝒥_I: each joint the average of the ring of vertices where its part meets its
    parent's (the root: where it meets its children's), K×N."""
    parents = np.asarray(parents)
    k, n = len(parents), len(segmentation)
    a, b = segmentation[edges[:, 0]], segmentation[edges[:, 1]]
    reg = np.zeros((k, n))
    for j in range(k):
        partners = np.flatnonzero(parents == j) if parents[j] < 0 else [parents[j]]
        ring = np.unique(edges[(a == j) & np.isin(b, partners), 0])
        ring = np.union1d(ring, np.unique(edges[np.isin(a, partners) & (b == j), 0]))
        if len(ring) == 0:
            raise ValueError(f"segmentation: part {j} never meets its parent's or children's "
                             f"parts, so joint {j} has no ring of vertices")
        reg[j, ring] = 1.0 / len(ring)
    return reg


def initial_model(template: BodyModel, segmentation=None, steps: int = 8,
                  influences: int = 4, name: str = "initial") -> BodyModel:
    """The degraded start of training: `template`'s mesh, shape space and tree with
    weights diffused from the segmentation, the ring-average regressor and no pose
    blend shapes. segmentation: N part indices (default: each vertex's dominant joint)."""
    seg = part_indices(template, segmentation)
    edges = mesh_edges(template.faces, template.v_template)
    return BodyModel(
        v_template=template.v_template, shapedirs=template.shapedirs,
        posedirs=np.zeros_like(template.posedirs),
        J_regressor=ring_regressor(seg, edges, template.parents),
        weights=diffused_weights(seg, edges, template.n_joints, steps, influences),
        parents=template.parents, faces=template.faces, joint_names=template.joint_names, name=name)


def part_indices(model: BodyModel, segmentation=None):
    """N int64 part indices: `segmentation` checked against `model`, or by default each
    vertex's dominant joint."""
    if segmentation is None:
        return np.argmax(model.weights, axis=1)
    seg = np.asarray(segmentation)
    if seg.shape != (model.n_verts,) or seg.dtype.kind not in "iu":
        raise ValueError(f"segmentation must be {model.n_verts} integer part indices, got shape "
                         f"{seg.shape} dtype {seg.dtype}")
    if seg.min() < 0 or seg.max() >= model.n_joints:
        raise ValueError(f"segmentation must index joints 0..{model.n_joints - 1}, got "
                         f"{seg.min()}..{seg.max()}")
    return seg.astype(np.int64)


def template_symmetry(template: BodyModel, symmetry=None):
    """(N vertex symmetry map, x of the sagittal plane): `symmetry` checked, or by default
    `symmetry_map` of the template, refused when the template is not symmetric enough."""
    n = template.n_verts
    if symmetry is None:
        sym, plane, sym_error = symmetry_map(template.v_template)
        if sym_error > SYMMETRY_TOLERANCE:
            raise ValueError(f"init's template is not symmetric: a mirrored vertex lies "
                             f"{sym_error * 1e3:.1f} mm from the nearest vertex (> "
                             f"{SYMMETRY_TOLERANCE * 1e3:.0f} mm); pass symmetry= (--symmetry)")
        return sym, plane
    sym = np.asarray(symmetry)
    if sym.shape != (n,) or sym.dtype.kind not in "iu" or sym.min() < 0 or sym.max() >= n:
        raise ValueError(f"symmetry must be {n} vertex indices in 0..{n - 1}, got shape "
                         f"{sym.shape} dtype {sym.dtype}")
    sym = sym.astype(np.int64)
    if not np.array_equal(sym[sym], np.arange(n)):
        raise ValueError("symmetry must map each vertex to its mirror image and back "
                         "(symmetry[symmetry[i]] == i); it does not")
    v = template.v_template.astype(np.float64)
    plane = float((v[:, 0] + v[sym, 0]).mean() / 2)
    mirrored = v[sym] * [-1.0, 1.0, 1.0] + [2 * plane, 0.0, 0.0]
    error = float(np.linalg.norm(mirrored - v, axis=1).max())
    if error > SYMMETRY_TOLERANCE:  # e.g. the identity map, which trains a model metres off
        raise ValueError(f"symmetry does not mirror init's template: a vertex's mirror lies {error * 1e3:.1f} mm "
                         f"from the vertex the map names (> {SYMMETRY_TOLERANCE * 1e3:.0f} mm)")
    return sym, plane
