"""Vertex-cache readers: the formats `formats.writers` produces (NPY float32/float16,
PC2, MDD, USD, folders of per-frame OBJ or PLY) back into T×N×3 float32 and a frame
rate (None where the format stores none: NPY, PC2, OBJ/PLY folders), and the up axis a
file declares (USD's `upAxis`; the other formats declare none).

Binary headers are checked against the file's size before anything is allocated, so a
truncated or lying file is a ValueError naming it, never a huge allocation or a short
read.
"""
from __future__ import annotations

import errno
import io
import math
import os
import stat

import numpy as np

from ..core.limits import MAX_FRAME_FILE_BYTES, npy_header
from .mdd import read_mdd
from .pc2 import read_pc2
from .stream import VertexCache, check_counts, check_size, fail
from .writers import pxr_reason

USD_EXTENSIONS = (".usd", ".usda", ".usdc")
MESH_EXTENSIONS = (".obj", ".ply")


def read_npy(path) -> VertexCache:
    """T×N×3 .npy of float32 or float16 (little- or big-endian); fps None."""
    with open(path, "rb") as f:
        try:
            shape, fortran, dtype, offset = npy_header(f)
        except ValueError as e:
            fail(path, f"not a readable .npy file ({e})")
    if dtype.kind != "f" or dtype.itemsize not in (2, 4):
        fail(path, f"vertices must be float32 or float16, the file holds {dtype}")
    if len(shape) != 3 or shape[2] != 3 or fortran:
        fail(path, f"expected a C-ordered T×N×3 array, the header says shape {shape}"
                    f"{' (Fortran order)' if fortran else ''}")
    check_counts(path, shape[0], shape[1])
    check_size(path, offset + math.prod(shape) * dtype.itemsize,  # np.prod wraps past 2^63
                f"a {shape} {dtype} array")
    data = np.fromfile(path, dtype=dtype, offset=offset).reshape(shape)
    return VertexCache(data.astype(np.float32), None, os.fspath(path))


def _open_usd(path, load=True):
    """The stage of the USD file at `path` (usd-core); `load=False` opens it without
    loading payloads, for its metadata alone."""
    try:
        from pxr import Usd
    except ImportError as e:
        raise ImportError("reading USD needs usd-core: pip install 'smplgpu[io]'") from e
    try:
        stage = Usd.Stage.Open(os.fspath(path), Usd.Stage.LoadAll if load else Usd.Stage.LoadNone)
    except RuntimeError as e:  # Tf.ErrorException: a malformed file fails alone, not the job
        fail(path, "USD could not open the file (" + pxr_reason(e) + ")")
    if stage is None:
        fail(path, "USD could not open the file")
    return stage


def read_usd(path) -> VertexCache:
    """The first UsdGeom.Mesh (the default prim's, if it has one) with time-sampled
    points, in the stage's world space and in metres: the mesh's and its ancestors'
    transforms applied (an exporter's axis conversion is often a turn of a root Xform,
    not of the points) and metersPerUnit; fps is the stage's time codes per second."""
    stage = _open_usd(path)  # first: it names the extra to install when pxr is missing
    from pxr import Usd, UsdGeom
    root = stage.GetDefaultPrim() or stage.GetPseudoRoot()
    mesh = next((p for p in Usd.PrimRange(root) if p.IsA(UsdGeom.Mesh)), None)
    if mesh is None:
        fail(path, "no UsdGeom.Mesh in the stage")
    points = UsdGeom.Mesh(mesh).GetPointsAttr()
    times = points.GetTimeSamples() or [Usd.TimeCode.Default()]
    frames = [points.Get(t) for t in times]
    if any(f is None for f in frames):
        fail(path, f"{mesh.GetPath()} has no points")
    counts = {len(f) for f in frames}
    if len(counts) != 1 or 0 in counts:
        fail(path, f"{mesh.GetPath()}: every frame needs the same, non-zero vertex count, "
                    f"got counts {sorted(counts)}")
    to_world = UsdGeom.Xformable(mesh)
    metres = float(UsdGeom.GetStageMetersPerUnit(stage))
    data = np.stack([_world_metres(np.asarray(f, dtype=np.float32), to_world.ComputeLocalToWorldTransform(t),
                                   metres) for f, t in zip(frames, times)])
    return VertexCache(data, float(stage.GetTimeCodesPerSecond()), os.fspath(path))


def _world_metres(points, local_to_world, metres_per_unit: float):
    """`points` (float32) through a Gf 4×4 (row vectors: p @ M) and scaled to metres;
    unchanged, bit for bit, when both are the identity (the files `cache` writes)."""
    m = np.array(local_to_world, dtype=np.float64)
    if np.array_equal(m, np.eye(4)) and metres_per_unit == 1.0:
        return points
    return ((points.astype(np.float64) @ m[:3, :3] + m[3, :3]) * metres_per_unit).astype(np.float32)


def read_mesh_folder(path) -> VertexCache:
    """A folder of per-frame .obj or .ply files (one kind), in name order; fps None."""
    import trimesh
    names = sorted(n for n in os.listdir(path) if n.lower().endswith(MESH_EXTENSIONS)
                   and not n.startswith("."))
    kinds = {os.path.splitext(n)[1].lower() for n in names}
    if not names:
        fail(path, f"no {' or '.join(MESH_EXTENSIONS)} frames in the folder")
    if len(kinds) > 1:
        fail(path, f"the folder mixes {sorted(kinds)} frames; expected one kind")
    frames = []
    # OBJ loading otherwise drops vertices no face uses and reorders by face use
    options = {"maintain_order": True} if kinds == {".obj"} else {}
    for name in names:
        frame = os.path.join(path, name)
        st = os.stat(frame)  # a FIFO would hang the read, /dev/zero fill the memory
        if not stat.S_ISREG(st.st_mode) or st.st_size > MAX_FRAME_FILE_BYTES:
            fail(path, f"{name} is not a regular frame file of at most {MAX_FRAME_FILE_BYTES >> 20} MiB")
        try:
            # from the bytes, nameless: trimesh encodes a file's name as UTF-8 (in its
            # scene graph's hash), so a non-UTF-8 name failed a good frame
            with open(frame, "rb") as f:
                data = io.BytesIO(f.read(MAX_FRAME_FILE_BYTES + 1))
            mesh = trimesh.load(data, file_type=os.path.splitext(name)[1][1:].lower(), process=False,
                                force="mesh", **options)
            frames.append(np.asarray(mesh.vertices, dtype=np.float32))
        except Exception as e:  # noqa: BLE001 - trimesh raises IndexError, KeyError, ... on bad files
            fail(path, f"{name} is not a readable mesh ({type(e).__name__}: {e})")
        if len(frames[-1]) == 0:
            fail(path, f"{name} has no vertices")
        if len(frames[-1]) != len(frames[0]):
            fail(path, f"{name} has {len(frames[-1])} vertices, {names[0]} has {len(frames[0])}")
    return VertexCache(np.stack(frames), None, os.fspath(path))


def declared_up_axis(path) -> tuple[str, bool] | None:
    """(up axis "y" or "z", whether the file authors it) of the cache at `path`: a USD
    stage's `upAxis`, USD's fallback Y where the file authors none (what every USD
    reader then assumes); None for the formats that cannot declare one (NPY, PC2, MDD,
    OBJ/PLY)."""
    path = os.fspath(path)
    if os.path.isdir(path) or os.path.splitext(path)[1].lower() not in USD_EXTENSIONS:
        return None
    stage = _open_usd(path, load=False)
    from pxr import UsdGeom
    axis = str(UsdGeom.GetStageUpAxis(stage))
    if axis not in ("Y", "Z"):  # pxr returns whatever token the file authors; USD's are "Y" and "Z"
        fail(path, f"upAxis must be Y or Z, the stage declares {axis!r}")
    return axis.lower(), stage.HasAuthoredMetadata("upAxis")


READERS = {".npy": read_npy, ".pc2": read_pc2, ".mdd": read_mdd,
           **{ext: read_usd for ext in USD_EXTENSIONS}}


def read_cache(path, n_verts: int | None = None) -> VertexCache:
    """Read a vertex cache by its extension, or a folder of OBJ/PLY frames, into a
    VertexCache: `vertices` T×N×3 float32, `fps` the frame rate the file stores (MDD,
    USD; None for NPY, PC2, OBJ/PLY folders and a one-frame MDD), `path` as given.
    n_verts: when given, a cache of another vertex count is a ValueError."""
    path = os.fspath(path)
    if os.path.isdir(path):
        cache = read_mesh_folder(path)
    else:
        ext = os.path.splitext(path)[1].lower()
        if ext not in READERS:
            raise ValueError(f"{path}: unknown vertex-cache extension {ext!r}; expected one of "
                             f"{sorted(READERS)} or a folder of {'/'.join(MESH_EXTENSIONS)} frames")
        try:
            mode = os.stat(path).st_mode
        except FileNotFoundError:
            raise FileNotFoundError(errno.ENOENT, "no such vertex-cache file", path) from None
        if not stat.S_ISREG(mode):
            fail(path, "not a regular file")
        cache = READERS[ext](path)
    if n_verts is not None and cache.vertices.shape[1] != n_verts:
        fail(path, f"{cache.vertices.shape[1]} vertices per frame, the model has {n_verts}")
    return cache
