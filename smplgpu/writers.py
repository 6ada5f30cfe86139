"""Vertex-cache writers. Each output is written under a temporary name beside its final
path, frames appended in order, and renamed into place only when complete."""
from __future__ import annotations

import hashlib
import os
import queue
import shutil
import struct
import threading

import numpy as np

TMP_PREFIX = ".smplgpu-tmp-"
FORMATS = ("pc2", "mdd", "usd", "npy", "obj", "ply")
EXTENSIONS = {"pc2": ".pc2", "mdd": ".mdd", "usd": ".usd", "npy": ".npy", "obj": "", "ply": ""}


def temporary_path(path: str) -> str:
    head, tail = os.path.split(path)
    return os.path.join(head, TMP_PREFIX + tail)


def remove_temporaries(root: str) -> int:
    """Remove what a killed run left half-written under `root`; returns how many."""
    removed = 0
    for dirpath, dirnames, filenames in os.walk(root):
        for name in [d for d in dirnames if d.startswith(TMP_PREFIX)]:
            shutil.rmtree(os.path.join(dirpath, name), ignore_errors=True)
            dirnames.remove(name)
            removed += 1
        for name in filenames:
            if name.startswith(TMP_PREFIX) or name.startswith(".tmp-"):
                os.unlink(os.path.join(dirpath, name))
                removed += 1
    return removed


class BackgroundHash:
    """SHA-256 fed on its own thread, in order: hashing a cache costs about as much as
    writing it, and both release the GIL, so the two overlap instead of adding up.
    Buffers handed to `update` must not change afterwards."""

    def __init__(self, depth=2):
        self._hash = hashlib.sha256()
        self._queue = queue.Queue(maxsize=depth)  # bounds the bytes waiting to be hashed
        self._thread = threading.Thread(target=self._run, name="hash", daemon=True)
        self._thread.start()

    def _run(self):
        while (data := self._queue.get()) is not None:
            self._hash.update(data)

    def update(self, data):
        self._queue.put(data)

    def hexdigest(self) -> str:
        self._queue.put(None)
        self._thread.join()
        return self._hash.hexdigest()


class _StreamWriter:
    """Base for single-file formats written as a header then frames."""

    def __init__(self, path, n_frames, n_verts, fps, faces, dtype=np.float32):
        self.path, self.tmp = path, temporary_path(path)
        self.n_frames, self.n_verts, self.fps, self.faces = n_frames, n_verts, fps, faces
        self.dtype = np.dtype(dtype)
        self.written = 0
        self.hash = BackgroundHash()
        os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
        self.file = open(self.tmp, "wb")
        self._put(self.header())

    def _put(self, data: bytes):
        self.file.write(data)
        self.hash.update(data)

    def write(self, frames: np.ndarray):
        """Append frames (n × N × 3 float32) in order."""
        if self.written + len(frames) > self.n_frames:
            raise ValueError(f"{self.path}: more frames than the {self.n_frames} announced")
        self._put(self.encode(frames))
        self.written += len(frames)

    def close(self) -> str:
        if self.written != self.n_frames:
            raise ValueError(f"{self.path}: {self.written} of {self.n_frames} frames written")
        self.file.flush()
        os.fsync(self.file.fileno())
        self.file.close()
        os.replace(self.tmp, self.path)
        return self.hash.hexdigest()

    def abort(self):
        self.file.close()
        self.hash.hexdigest()  # ends its thread
        if os.path.exists(self.tmp):
            os.unlink(self.tmp)

    def encode(self, frames):
        return _raw(frames, "<f4")


def _raw(frames, dtype):
    """Frames as bytes in `dtype`, without a further copy (a view of one converted array)."""
    return memoryview(np.ascontiguousarray(frames, dtype=dtype)).cast("B")


class PC2Writer(_StreamWriter):
    """Blender/Houdini/3ds Max point cache: little-endian header, float32 xyz frames."""

    def header(self):
        return struct.pack("<12siiffi", b"POINTCACHE2\0", 1, self.n_verts, 0.0, 1.0, self.n_frames)


class MDDWriter(_StreamWriter):
    """LightWave MDD: big-endian frame and vertex counts, frame times, float32 xyz frames."""

    def header(self):
        times = (np.arange(self.n_frames) / self.fps).astype(">f4")  # big-endian seconds
        return struct.pack(">ii", self.n_frames, self.n_verts) + times.tobytes()

    def encode(self, frames):
        return _raw(frames, ">f4")


class NPYWriter(_StreamWriter):
    """T × N × 3 .npy (float32 or float16), memory-mappable with np.load(mmap_mode='r')."""

    def header(self):
        import io
        buf = io.BytesIO()
        np.lib.format.write_array_header_1_0(buf, {
            "descr": np.lib.format.dtype_to_descr(self.dtype.newbyteorder("<")),
            "fortran_order": False, "shape": (self.n_frames, self.n_verts, 3)})
        return buf.getvalue()

    def encode(self, frames):
        return _raw(frames, self.dtype.newbyteorder("<"))


class USDWriter:
    """A UsdGeomMesh with topology once and time-sampled points (usd-core)."""

    def __init__(self, path, n_frames, n_verts, fps, faces, dtype=np.float32):
        from pxr import Sdf, Usd, UsdGeom, Vt
        self._Vt = Vt
        self.path, self.tmp = path, temporary_path(path)
        self.n_frames, self.written = n_frames, 0
        os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
        if os.path.exists(self.tmp):
            os.unlink(self.tmp)
        self.layer = Sdf.Layer.CreateNew(self.tmp, args={"format": "usdc"})
        self.stage = Usd.Stage.Open(self.layer)
        UsdGeom.SetStageUpAxis(self.stage, UsdGeom.Tokens.y)
        UsdGeom.SetStageMetersPerUnit(self.stage, 1.0)
        self.stage.SetTimeCodesPerSecond(fps)
        self.stage.SetFramesPerSecond(fps)
        self.stage.SetStartTimeCode(0)
        self.stage.SetEndTimeCode(max(n_frames - 1, 0))
        root = UsdGeom.Xform.Define(self.stage, "/Body")
        self.stage.SetDefaultPrim(root.GetPrim())
        mesh = UsdGeom.Mesh.Define(self.stage, "/Body/Mesh")
        mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(faces), 3, np.int32)))
        mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(np.ascontiguousarray(faces.ravel(), np.int32)))
        mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
        self.points = mesh.CreatePointsAttr()
        self.extent = mesh.CreateExtentAttr()

    def write(self, frames):
        for frame in np.asarray(frames, dtype=np.float32):
            t = float(self.written)
            self.points.Set(self._Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(frame)), t)
            self.extent.Set(self._Vt.Vec3fArray.FromNumpy(np.stack([frame.min(0), frame.max(0)])), t)
            self.written += 1

    def close(self) -> str:
        if self.written != self.n_frames:
            raise ValueError(f"{self.path}: {self.written} of {self.n_frames} frames written")
        self.layer.Save()
        del self.stage, self.layer
        os.replace(self.tmp, self.path)
        return file_hash(self.path)

    def abort(self):
        self.stage = self.layer = None
        if os.path.exists(self.tmp):
            os.unlink(self.tmp)


class MeshFramesWriter:
    """One OBJ or PLY per frame (trimesh) in a folder named after the sequence."""

    def __init__(self, path, n_frames, n_verts, fps, faces, dtype=np.float32, file_type="obj"):
        import trimesh
        self._trimesh = trimesh
        self.path, self.tmp = path, temporary_path(path)
        self.n_frames, self.faces, self.file_type, self.written = n_frames, faces, file_type, 0
        shutil.rmtree(self.tmp, ignore_errors=True)
        os.makedirs(self.tmp)
        self.hash = hashlib.sha256()

    def write(self, frames):
        for frame in frames:
            mesh = self._trimesh.Trimesh(vertices=frame, faces=self.faces, process=False)
            data = mesh.export(file_type=self.file_type)
            data = data.encode() if isinstance(data, str) else data
            with open(os.path.join(self.tmp, f"frame_{self.written:06d}.{self.file_type}"), "wb") as f:
                f.write(data)
            self.hash.update(data)
            self.written += 1

    def close(self) -> str:
        if self.written != self.n_frames:
            raise ValueError(f"{self.path}: {self.written} of {self.n_frames} frames written")
        if os.path.exists(self.path):
            shutil.rmtree(self.path)
        os.replace(self.tmp, self.path)
        return self.hash.hexdigest()

    def abort(self):
        shutil.rmtree(self.tmp, ignore_errors=True)


def file_hash(path):
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def open_writer(fmt, path, n_frames, n_verts, fps, faces, dtype=np.float32):
    """A writer for `fmt` at `path` (the final name, extension included)."""
    if fmt == "pc2":
        return PC2Writer(path, n_frames, n_verts, fps, faces)
    if fmt == "mdd":
        return MDDWriter(path, n_frames, n_verts, fps, faces)
    if fmt == "npy":
        return NPYWriter(path, n_frames, n_verts, fps, faces, dtype)
    if fmt == "usd":
        return USDWriter(path, n_frames, n_verts, fps, faces)
    if fmt in ("obj", "ply"):
        return MeshFramesWriter(path, n_frames, n_verts, fps, faces, file_type=fmt)
    raise ValueError(f"format must be one of {FORMATS}, got {fmt!r}")


def write_topology(folder, key, model):
    """Rest mesh (OBJ) and faces (.npy) once per output folder, for formats that store
    only points: import the OBJ, then apply the PC2/MDD cache to it."""
    import trimesh

    from .model import atomic_write
    obj = os.path.join(folder, f"topology-{key}.obj")
    faces = os.path.join(folder, f"faces-{key}.npy")
    if not os.path.exists(obj):
        data = trimesh.Trimesh(model.v_template, model.faces, process=False).export(file_type="obj")
        atomic_write(obj, lambda f: f.write(data.encode()))
    if not os.path.exists(faces):
        atomic_write(faces, lambda f: np.save(f, model.faces))
