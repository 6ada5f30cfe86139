"""MDD, LightWave's point cache: the one spelling of its header, with its writer, reader
and frame counter. Big-endian: frame count and vertex count, the frame times (float32
seconds), then float32 xyz frames."""
from __future__ import annotations

import os
import struct

import numpy as np

from .stream import StreamWriter, VertexCache, check_counts, check_size, fail, raw_frames, read_head

HEADER = struct.Struct(">ii")
FIELDS = ("n_frames", "n_verts")  # HEADER's, in order; the frame times follow it


def header(n_frames: int, n_verts: int, fps: float) -> bytes:
    """The header and frame times of an MDD of `n_frames` frames at `fps`."""
    times = (np.arange(n_frames) / fps).astype(">f4")  # big-endian seconds
    return HEADER.pack(n_frames, n_verts) + times.tobytes()


class MDDWriter(StreamWriter):
    """Big-endian float32 xyz frames after the header and frame times."""

    def header(self):
        return header(self.n_frames, self.n_verts, self.fps)

    def encode(self, frames):
        return raw_frames(frames, ">f4")


def read_mdd(path) -> VertexCache:
    """Vertices T×N×3 float32 and fps from the frame times (None for one frame)."""
    with open(path, "rb") as f:
        head = f.read(HEADER.size)
        if len(head) < HEADER.size:
            fail(path, f"an MDD header is {HEADER.size} bytes, the file has {len(head)}")
        n_frames, n_verts = HEADER.unpack(head)
        check_counts(path, n_frames, n_verts)
        check_size(path, HEADER.size + 4 * n_frames + 12 * n_frames * n_verts,
                   f"{n_frames} frames of {n_verts} vertices")
        times = np.frombuffer(f.read(4 * n_frames), dtype=">f4").astype(np.float64)
        data = np.frombuffer(f.read(), dtype=">f4")
    fps = None
    if n_frames > 1:
        span = times[-1] - times[0]
        if not span > 0:
            fail(path, f"frame times must increase, got {times[0]:g} .. {times[-1]:g}")
        # float32 times: the mean step over the whole span, rounded past their precision
        fps = round((n_frames - 1) / span, 3)
    return VertexCache(data.reshape(n_frames, n_verts, 3).astype(np.float32), fps, os.fspath(path))


def count_frames(path) -> int:
    """The frame count a written MDD's header announces; -1 for a file too short to tell."""
    head = read_head(path, HEADER.size)
    return HEADER.unpack(head)[FIELDS.index("n_frames")] if len(head) == HEADER.size else -1
