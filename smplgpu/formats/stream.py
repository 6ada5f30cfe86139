"""What the cache formats share: the VertexCache a reader returns, the writer of a
single-file format (a header then frames: PC2, MDD, NPY), and the checks a reader makes
of a header against the file before anything is allocated."""
from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from ..core.atomic import BackgroundHash, remove_path


@dataclass
class VertexCache:
    """vertices T×N×3 float32; fps frames per second or None; path as given."""

    vertices: np.ndarray
    fps: float | None
    path: str


def raw_frames(frames, dtype):
    """Frames as bytes in `dtype`, without a further copy (a view of one converted array)."""
    return memoryview(np.ascontiguousarray(frames, dtype=dtype)).cast("B")


class StreamWriter:
    """Base for single-file formats written as `header()` then `encode(frames)`."""

    def __init__(self, tmp, n_frames, n_verts, fps, faces, dtype=np.float32, up="y"):
        self.tmp = tmp
        self.n_frames, self.n_verts, self.fps, self.faces = n_frames, n_verts, fps, faces
        self.dtype = np.dtype(dtype)
        self.written = 0
        self.hash = BackgroundHash()
        self.file = open(self.tmp, "xb")  # a job's temporaries are its own: never reuse one
        try:
            self._put(self.header())
        except BaseException:
            self.abort()
            raise

    def _put(self, data):
        self.file.write(data)
        self.hash.update(data)

    def write(self, frames: np.ndarray):
        """Append frames (n × N × 3 float32) in order."""
        if self.written + len(frames) > self.n_frames:
            raise ValueError(f"{self.tmp}: more frames than the {self.n_frames} announced")
        self._put(self.encode(frames))
        self.written += len(frames)

    def finish(self) -> str:
        """Flush and fsync the temporary; returns the SHA-256 of its bytes."""
        if self.written != self.n_frames:
            raise ValueError(f"{self.tmp}: {self.written} of {self.n_frames} frames written")
        self.file.flush()
        os.fsync(self.file.fileno())
        self.file.close()
        return self.hash.hexdigest()

    def abort(self):
        try:
            self.file.close()  # may fail again flushing onto a full disk
        except OSError:
            pass
        self.hash.hexdigest()  # ends its thread
        remove_path(self.tmp)

    def encode(self, frames):
        return raw_frames(frames, "<f4")


def fail(path, msg):
    raise ValueError(f"{path}: {msg}")


def check_size(path, expected, what):
    actual = os.path.getsize(path)
    if actual != expected:
        fail(path, f"{what} needs {expected} bytes, the file has {actual}")


def check_counts(path, n_frames, n_verts):
    if n_frames < 1 or n_verts < 1:
        fail(path, f"header gives {n_frames} frames of {n_verts} vertices; expected >= 1 of each")


def read_head(path, size: int) -> bytes:
    """The first `size` bytes of the file at `path` (fewer if it is shorter)."""
    with open(path, "rb") as f:
        return f.read(size)
