"""Size limits checked before anything is allocated: a small file must not make a job
allocate gigabytes (the one home of every such bound). An array read from a file may
declare at most MAX_ARRAY_BYTES, and an .npz member at most MAX_MEMBER_EXPANSION times
the bytes it takes in the file (plus SLACK_BYTES, so small arrays of zeros stay fine); a
motion sequence holds at most MAX_FRAMES frames, also after resampling. A body model
file is held to the MAX_VERTICES ... MAX_MODEL_EXPANSION bounds below."""
from __future__ import annotations

import math
import os
import tokenize
import zipfile

import numpy as np

MAX_ARRAY_BYTES = 2 << 30  # 2 GiB: AMASS's longest SMPL-X sequences are ~100 MB
MAX_MEMBER_EXPANSION = 100  # deflate of real mocap floats gains < 3x; only runs of zeros gain more
SLACK_BYTES = 1 << 20
MAX_FRAMES = 10_000_000  # about 23 hours at 120 fps
MAX_FRAME_FILE_BYTES = 256 << 20  # one OBJ/PLY frame: a 100,000-vertex ASCII mesh with faces is ~15 MB
# Vertex caches and registrations are bodies in metres: at 1e30 a fit's squares overflow
# (training ended in "SVD did not converge") and float32 fits lose every digit.
MAX_COORDINATE = 1e5

# What a body model can be, checked against the sizes a file declares before anything is
# decompressed or densified, so that a bogus file fails in milliseconds instead of
# taking the machine's memory. Each is several times the largest published model.
MAX_VERTICES = 100_000      # SMPL-X 10,475; SMPL and SMPL-H 6,890; MANO 778
MAX_JOINTS = 256            # SMPL-X 55; SUPR 75; SMPL-H 52; SMPL 24
MAX_COMPONENTS = 1_024      # shape (+ expression) components; SMPL-X ships 300 + 100
MAX_FACES = 4 * MAX_VERTICES  # a closed triangle mesh has about two faces a vertex
MAX_MODEL_BYTES = 2 << 30   # all model arrays of one file; SMPL-X in float64 is 0.25 GB
# Blend shapes barely compress; a model's zeros (an unused pose space, sparse weights)
# do, so a small model may expand freely and a large one, all arrays of the file
# together, at most MAX_MODEL_EXPANSION times the file (stricter than one member's
# MAX_MEMBER_EXPANSION: a model is mostly blend shapes, a motion member may be zeros).
MAX_MODEL_EXPANSION = 50
EXPANSION_FREE_BYTES = 256 << 20


def npy_header(f):
    """(shape, fortran order, dtype, data offset) of an open .npy stream, from its header
    alone (the one reader of .npy headers in the package); ValueError if it is not one."""
    major, _ = np.lib.format.read_magic(f)
    read = {1: np.lib.format.read_array_header_1_0, 2: np.lib.format.read_array_header_2_0}.get(major)
    if read is None:
        raise ValueError(f"unsupported .npy format version {major}")
    try:
        shape, fortran, dtype = read(f)
    except (SyntaxError, tokenize.TokenError, TypeError, RecursionError) as e:
        # a damaged header dict: NumPy 1.24 tokenizes version-1 headers, and an
        # unclosed bracket there raises TokenError, not ValueError
        raise ValueError(f"damaged .npy header ({type(e).__name__})") from None
    return shape, fortran, dtype, f.tell()


def _declared_bytes(what, shape, dtype):
    nbytes = math.prod(shape) * dtype.itemsize  # exact: np.prod wraps past 2^63
    if nbytes > MAX_ARRAY_BYTES:
        raise ValueError(f"{what} declares {shape} {dtype} ({nbytes / 2**30:.1f} GiB), over the "
                         f"limit of {MAX_ARRAY_BYTES / 2**30:.0f} GiB per array")
    return nbytes


def npy_file_shape(path) -> tuple:
    """The shape of the .npy file at `path`, from its header; ValueError if the declared
    size breaks the limits, differs from the data the file holds (a file that lies about
    its size) or the array holds Python objects."""
    with open(path, "rb") as f:
        shape, _, dtype, head = npy_header(f)
    if dtype.hasobject:
        raise ValueError("holds Python objects, which are never loaded")
    nbytes, held = math.prod(shape) * dtype.itemsize, os.path.getsize(path) - head
    if nbytes != held:  # a lie is told as one before any limit
        raise ValueError(f"its header declares {shape} {dtype} ({nbytes} bytes) but the file holds "
                         f"{held} bytes of data")
    _declared_bytes("the array", shape, dtype)
    return shape


def npy_shapes(path) -> dict:
    """{name: shape} of the arrays in a .npy or .npz file, from headers alone; ValueError
    if an array's declared size breaks the limits or is larger than the data the file
    holds for it (a file that lies about its size)."""
    path = os.fspath(path)
    shapes = {}
    if path.lower().endswith(".npy"):
        return {"": npy_file_shape(path)}
    with zipfile.ZipFile(path) as z:
        for info in z.infolist():
            if not info.filename.endswith(".npy"):
                continue
            name = info.filename[:-4]
            if info.file_size > MAX_MEMBER_EXPANSION * info.compress_size + SLACK_BYTES:
                raise ValueError(f"array {name!r} expands from {info.compress_size} to {info.file_size} "
                                 f"bytes, more than {MAX_MEMBER_EXPANSION}x: refused before decompressing")
            with z.open(info) as f:
                shape, _, dtype, head = npy_header(f)
            nbytes = _declared_bytes(f"array {name!r}", shape, dtype)
            if nbytes > info.file_size - head:
                raise ValueError(f"array {name!r} declares {shape} {dtype} ({nbytes} bytes) but the "
                                 f"file holds {info.file_size - head} bytes for it")
            shapes[name] = shape
    return shapes


def check_frames(what: str, frames: int) -> None:
    if frames > MAX_FRAMES:
        raise ValueError(f"{what} would have {frames} frames, over the limit of {MAX_FRAMES}")


def check_extent(name: str, values) -> None:
    """ValueError naming `name` unless every coordinate of `values` is finite and within
    MAX_COORDINATE (vertex caches and registrations are bodies in metres); empty passes."""
    with np.errstate(invalid="ignore"):
        extent = float(np.abs(values).max()) if np.size(values) else 0.0
    if not extent <= MAX_COORDINATE:  # NaN compares false too
        raise ValueError(f"{name} reach {extent:.3g}: beyond {MAX_COORDINATE:g} m (or not finite); "
                         "a body in metres lies well inside")
