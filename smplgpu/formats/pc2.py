"""PC2, the point cache of Blender, Houdini and 3ds Max: the one spelling of its header,
with its writer, reader and frame counter. Little-endian: signature, version 1, vertex
count, start frame, samples per frame, frame count; then float32 xyz frames. PC2 has no
frame rate (the header's rate is samples per frame)."""
from __future__ import annotations

import os
import struct

import numpy as np

from .stream import StreamWriter, VertexCache, check_counts, check_size, fail, read_head

HEADER = struct.Struct("<12siiffi")
FIELDS = ("signature", "version", "n_verts", "start", "rate", "n_frames")  # HEADER's, in order
SIGNATURE = b"POINTCACHE2\0"
VERSION = 1


def header(n_frames: int, n_verts: int) -> bytes:
    """The header of a PC2 of `n_frames` frames of `n_verts` vertices, as this package writes it."""
    return HEADER.pack(SIGNATURE, VERSION, n_verts, 0.0, 1.0, n_frames)


class PC2Writer(StreamWriter):
    """Float32 xyz frames after the header; the job reports the frame rate PC2 lacks."""

    def header(self):
        return header(self.n_frames, self.n_verts)


def read_pc2(path) -> VertexCache:
    """Vertices T×N×3 float32 and fps None: its sample rate is not a frame rate."""
    head = read_head(path, HEADER.size)
    if len(head) < HEADER.size:
        fail(path, f"a PC2 header is {HEADER.size} bytes, the file has {len(head)}")
    signature, version, n_verts, _start, _rate, n_frames = HEADER.unpack(head)
    if signature != SIGNATURE:
        fail(path, f"not a PC2 file (signature {signature!r})")
    if version != VERSION:
        fail(path, f"PC2 version {version} is not supported (expected {VERSION})")
    check_counts(path, n_frames, n_verts)
    check_size(path, HEADER.size + 12 * n_frames * n_verts, f"{n_frames} frames of {n_verts} vertices")
    data = np.fromfile(os.fspath(path), dtype="<f4", offset=HEADER.size)
    return VertexCache(data.reshape(n_frames, n_verts, 3).astype(np.float32), None, os.fspath(path))


def count_frames(path) -> int:
    """The frame count a written PC2's header announces; -1 for a file too short to tell."""
    head = read_head(path, HEADER.size)
    return HEADER.unpack(head)[FIELDS.index("n_frames")] if len(head) == HEADER.size else -1
