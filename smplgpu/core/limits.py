"""Size limits checked before anything is allocated: a small file must not make a job
allocate gigabytes. An array read from a file may declare at most MAX_ARRAY_BYTES, and
at most MAX_EXPANSION times the bytes it takes in the file (plus SLACK_BYTES, so small
arrays of zeros stay fine); a motion sequence holds at most MAX_FRAMES frames, also
after resampling."""
from __future__ import annotations

import math
import os
import tokenize
import zipfile

import numpy as np

MAX_ARRAY_BYTES = 2 << 30  # 2 GiB: AMASS's longest SMPL-X sequences are ~100 MB
MAX_EXPANSION = 100  # deflate of real mocap floats gains < 3x; only runs of zeros gain more
SLACK_BYTES = 1 << 20
MAX_FRAMES = 10_000_000  # about 23 hours at 120 fps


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
            if info.file_size > MAX_EXPANSION * info.compress_size + SLACK_BYTES:
                raise ValueError(f"array {name!r} expands from {info.compress_size} to {info.file_size} "
                                 f"bytes, more than {MAX_EXPANSION}x: refused before decompressing")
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
