"""The checks of `smplgpu.fit`'s arguments: each names the argument, what it must be
and what it got."""
from __future__ import annotations

import numpy as np


def as_float_array(name, x, ndim_desc, keep_float32=False):
    """x as float64 (or float32 kept as it is, with keep_float32)."""
    try:
        arr = np.asarray(x)
    except Exception as e:  # ragged lists and objects numpy cannot read
        raise TypeError(f"{name} must be an array ({ndim_desc}), got {type(x).__name__}") from e
    if arr.dtype.kind not in "fiu":
        raise TypeError(f"{name} must hold real numbers ({ndim_desc}), got dtype {arr.dtype}")
    return arr if keep_float32 and arr.dtype == np.float32 else arr.astype(np.float64)


def refuse_nonfinite(name, arr, as_float32=False):
    """NaN and Inf refused by name; with as_float32, as the float32 copy that the float32
    backends fit (a finite value beyond float32's range is Inf there)."""
    if as_float32 and arr.dtype != np.float32:
        with np.errstate(over="ignore"):
            arr = arr.astype(np.float32)
    if not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise ValueError(f"{name} holds NaN or Inf (first at index {tuple(int(i) for i in bad)})")


def check_vertices(vertices, sequences, n_expected, check_finite=True, as_float32=False):
    """(B×M×3 float64 array, or float32 as given, C×2 start/count table); the scan for
    NaN and Inf left to the caller unless check_finite (a pass over every frame, which
    the Warp loop runs on its device after the upload)."""
    if isinstance(vertices, (list, tuple)):
        if sequences is not None:
            raise ValueError("sequences must be None when vertices is a list of sequences "
                             "(the list gives them)")
        if not vertices:
            raise ValueError("vertices is an empty list; expected at least one T×N×3 sequence")
        parts = [as_float_array(f"vertices[{i}]", v, "T×N×3", True) for i, v in enumerate(vertices)]
        for i, v in enumerate(parts):
            if v.ndim != 3 or v.shape[1:] != (n_expected, 3) or v.shape[0] == 0:
                raise ValueError(f"vertices[{i}] must be T×{n_expected}×3 with T >= 1, got shape "
                                 f"{v.shape}")
        counts = np.array([len(v) for v in parts])
        table = np.stack([np.cumsum(counts) - counts, counts], axis=1)
        arr = np.concatenate(parts)
        name = "vertices"
    else:
        arr = as_float_array("vertices", vertices, "B×N×3", True)
        if arr.ndim != 3 or arr.shape[1:] != (n_expected, 3):
            raise ValueError(f"vertices must be B×{n_expected}×3, got shape {arr.shape}")
        if arr.shape[0] == 0:
            raise ValueError("vertices is empty (0 frames); expected at least one")
        table = check_sequences(sequences, arr.shape[0])
        name = "vertices"
    if check_finite:
        refuse_nonfinite(name, arr, as_float32)
    return arr, table


def check_sequences(sequences, n_frames):
    if sequences is None:
        return np.array([[0, n_frames]], dtype=np.int64)
    table = np.asarray(sequences)
    if table.dtype.kind not in "iu" or table.ndim != 2 or table.shape[1] != 2 or len(table) == 0:
        raise ValueError(f"sequences must be a non-empty C×2 integer table of (start, count), "
                         f"got shape {table.shape} dtype {table.dtype}")
    table = table.astype(np.int64)
    start, count = table[:, 0], table[:, 1]
    if np.any(count < 1) or np.any(start < 0) or np.any(start + count > n_frames):
        bad = int(np.flatnonzero((count < 1) | (start < 0) | (start + count > n_frames))[0])
        raise ValueError(f"sequences[{bad}] = {tuple(int(v) for v in table[bad])} is not a (start, count >= 1) "
                         f"range within the {n_frames} frames")
    cover = np.zeros(n_frames + 1, dtype=np.int64)
    np.add.at(cover, start, 1)
    np.add.at(cover, start + count, -1)
    cover = np.cumsum(cover)[:-1]
    if np.any(cover != 1):
        frame = int(np.flatnonzero(cover != 1)[0])
        raise ValueError(f"sequences must cover every frame exactly once; frame {frame} is in "
                         f"{int(cover[frame])} of them")
    return table


def check_indices(vertex_indices, n_verts):
    if vertex_indices is None:
        return None
    idx = np.asarray(vertex_indices)
    if idx.dtype.kind not in "iu" or idx.ndim != 1 or len(idx) == 0:
        raise ValueError(f"vertex_indices must be a non-empty 1-D integer array, got shape "
                         f"{idx.shape} dtype {idx.dtype}")
    if idx.min() < 0 or idx.max() >= n_verts:
        raise ValueError(f"vertex_indices must lie in 0..{n_verts - 1}, got {idx.min()}..{idx.max()}")
    if len(np.unique(idx)) != len(idx):
        raise ValueError("vertex_indices must not repeat a vertex")
    return idx.astype(np.int64)


def check_betas(betas, n_frames, n_betas):
    if betas is None:
        return None
    arr = as_float_array("betas", betas, "n or B×n")
    if arr.ndim == 1:
        arr = np.broadcast_to(arr, (n_frames, arr.shape[0]))
    if arr.ndim != 2 or arr.shape[0] != n_frames or not 1 <= arr.shape[1] <= n_betas:
        raise ValueError(f"betas must be n or {n_frames}×n with 1 <= n <= {n_betas}, got shape "
                         f"{np.shape(betas)}")
    refuse_nonfinite("betas", arr)
    full = np.zeros((n_frames, n_betas))
    full[:, :arr.shape[1]] = arr
    return full


def check_vertex_weights(vertex_weights, n_frames, n_verts):
    """B×N float64; weights equal in every frame as a broadcast view (row stride 0)."""
    if vertex_weights is None:
        return np.broadcast_to(np.ones(n_verts), (n_frames, n_verts))
    arr = as_float_array("vertex_weights", vertex_weights, "N or B×N")
    if arr.shape not in ((n_verts,), (n_frames, n_verts)):
        raise ValueError(f"vertex_weights must be {n_verts} or {n_frames}×{n_verts}, got shape "
                         f"{arr.shape}")
    refuse_nonfinite("vertex_weights", arr)
    if arr.min() < 0:
        raise ValueError(f"vertex_weights must be non-negative, got min {arr.min():g}")
    arr = np.broadcast_to(arr, (n_frames, n_verts))
    if np.any(arr.sum(axis=1) == 0):
        raise ValueError(f"vertex_weights are all zero in frame {int(np.flatnonzero(arr.sum(1) == 0)[0])}")
    return arr
