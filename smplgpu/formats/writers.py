"""Vertex-cache writers and the one table of output formats (PC2 and MDD each have their
own module, `pc2` and `mdd`). A writer fills a temporary (named by the job that owns it),
frames appended in order; `finish` makes it durable and returns its SHA-256; the job
renames it into place (`jobs.files`), never the writer."""
from __future__ import annotations

import hashlib
import io
import os
from dataclasses import dataclass

import numpy as np

from ..core.atomic import DISK_FULL, file_hash, fsync_dir, remove_path
from ..core.limits import npy_header
from . import mdd, pc2
from .stream import StreamWriter, raw_frames

# Up-axis conventions an output can declare or be rotated into (right-handed, metres).
UP_AXES = ("y", "z")


class NPYWriter(StreamWriter):
    """T × N × 3 .npy (float32 or float16), memory-mappable with np.load(mmap_mode='r')."""

    def header(self):
        buf = io.BytesIO()
        np.lib.format.write_array_header_1_0(buf, {
            "descr": np.lib.format.dtype_to_descr(self.dtype.newbyteorder("<")),
            "fortran_order": False, "shape": (self.n_frames, self.n_verts, 3)})
        return buf.getvalue()

    def encode(self, frames):
        return raw_frames(frames, self.dtype.newbyteorder("<"))


class USDWriter:
    """A UsdGeomMesh with topology once and time-sampled points (usd-core); the stage
    declares the up axis of the coordinates it holds."""

    def __init__(self, tmp, n_frames, n_verts, fps, faces, dtype=np.float32, up="y"):
        from pxr import Sdf, Usd, UsdGeom, Vt
        self._Vt = Vt
        self.tmp = tmp
        self.n_frames, self.written = n_frames, 0
        self.layer = Sdf.Layer.CreateNew(self.tmp, args={"format": "usdc"})
        if self.layer is None:
            raise OSError(f"{self.tmp}: USD could not create the layer")
        self.stage = Usd.Stage.Open(self.layer)
        UsdGeom.SetStageUpAxis(self.stage, UsdGeom.Tokens.z if up == "z" else UsdGeom.Tokens.y)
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

    def finish(self) -> str:
        if self.written != self.n_frames:
            raise ValueError(f"{self.tmp}: {self.written} of {self.n_frames} frames written")
        try:
            saved = self.layer.Save()
        except RuntimeError as e:  # Tf.ErrorException: a full disk must stop the job as one line
            raise _save_error(self.tmp, e) from None
        if not saved:
            raise OSError(f"{self.tmp}: USD could not save the layer")
        del self.stage, self.layer
        with open(self.tmp, "rb") as f:
            os.fsync(f.fileno())
        return file_hash(self.tmp)

    def abort(self):
        self.stage = self.layer = None
        remove_path(self.tmp)


def pxr_reason(e) -> str:
    """The last line of a Tf error, without the pxr source file it names."""
    lines = [line.strip() for line in str(e).splitlines() if line.strip()]
    return lines[-1].split(" : ", 1)[-1].strip("'") if lines else type(e).__name__


def _save_error(tmp, e) -> OSError:
    """USD's failed save as an OSError: with the errno of a full disk or a file-size
    limit when its message has that error's text (pxr keeps no errno), so the job
    stops as for any full disk; else an error of this output alone."""
    for code in DISK_FULL:
        if os.strerror(code) in str(e):
            return OSError(code, os.strerror(code), tmp)
    return OSError(f"{tmp}: USD could not save the layer ({pxr_reason(e)})")


class MeshFramesWriter:
    """One OBJ or PLY per frame (trimesh) in a folder `<sequence>.<obj|ply>.d/`: a name
    no other output (a file, or another sequence's folder) can take."""

    def __init__(self, tmp, n_frames, n_verts, fps, faces, dtype=np.float32, up="y", file_type="obj"):
        import trimesh
        self._trimesh = trimesh
        self.tmp = tmp
        self.n_frames, self.faces, self.file_type, self.written = n_frames, faces, file_type, 0
        self.hash = hashlib.sha256()
        os.mkdir(self.tmp)

    def write(self, frames):
        for frame in frames:
            mesh = self._trimesh.Trimesh(vertices=frame, faces=self.faces, process=False)
            data = mesh.export(file_type=self.file_type)
            data = data.encode() if isinstance(data, str) else data
            with open(os.path.join(self.tmp, frame_name(self.written, self.file_type)), "xb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())  # durable before the folder is renamed into place
            self.hash.update(data)
            self.written += 1

    def finish(self) -> str:
        if self.written != self.n_frames:
            raise ValueError(f"{self.tmp}: {self.written} of {self.n_frames} frames written")
        fsync_dir(self.tmp)
        return self.hash.hexdigest()

    def abort(self):
        remove_path(self.tmp)


def frame_name(index: int, file_type: str) -> str:
    return f"frame_{index:06d}.{file_type}"


def _mesh_frames(file_type):
    return lambda *args, **kw: MeshFramesWriter(*args, **kw, file_type=file_type)


# --- reading back what a writer wrote: frame counts for the resume check ----------------

def _npy_frames(path):
    with open(path, "rb") as f:
        return npy_header(f)[0][0]


def _usd_frames(path):
    from pxr import Sdf
    layer = Sdf.Layer.FindOrOpen(path)
    return -1 if layer is None else int(round(layer.endTimeCode - layer.startTimeCode)) + 1


def _folder_frames(file_type):
    return lambda path: sum(1 for n in os.listdir(path) if n.endswith("." + file_type))


def output_size(path: str) -> int:
    """Bytes of an output: a file's size, or the sum over a per-frame folder's files."""
    if os.path.isdir(path):
        return sum(os.path.getsize(os.path.join(path, n)) for n in os.listdir(path))
    return os.path.getsize(path)


def output_hash(path: str) -> str:
    """SHA-256 as the writer computed it: of the file, or of a folder's frames in order."""
    if not os.path.isdir(path):
        return file_hash(path)
    h = hashlib.sha256()
    for name in sorted(os.listdir(path)):
        with open(os.path.join(path, name), "rb") as f:
            h.update(f.read())
    return h.hexdigest()


@dataclass(frozen=True)
class OutputFormat:
    """One cache format: what `--format` names, the suffix of its outputs, its writer,
    whether it needs the topology beside it (point-only formats), the vertex dtypes it
    stores, and how to count the frames of a written output."""

    name: str
    suffix: str
    writer: object
    needs_topology: bool
    dtypes: tuple
    count_frames: object

    def open(self, tmp, n_frames, n_verts, fps, faces, dtype, up):
        return self.writer(tmp, n_frames, n_verts, fps, faces, np.dtype(dtype), up)


FORMATS = {f.name: f for f in (
    OutputFormat("pc2", ".pc2", pc2.PC2Writer, True, ("float32",), pc2.count_frames),
    OutputFormat("mdd", ".mdd", mdd.MDDWriter, True, ("float32",), mdd.count_frames),
    OutputFormat("usd", ".usd", USDWriter, False, ("float32",), _usd_frames),
    OutputFormat("npy", ".npy", NPYWriter, True, ("float32", "float16"), _npy_frames),
    OutputFormat("obj", ".obj.d", _mesh_frames("obj"), False, ("float32",), _folder_frames("obj")),
    OutputFormat("ply", ".ply.d", _mesh_frames("ply"), False, ("float32",), _folder_frames("ply")),
)}


# Names in an output folder that belong to the job, never to a sequence's output.
def topology_names(key: str) -> tuple:
    return f"topology-{key}.obj", f"faces-{key}.npy"


def topology_bytes(key: str, model) -> dict:
    """The rest mesh (OBJ) and faces (.npy) written once per output folder for formats
    that store only points: import the OBJ, then apply the PC2/MDD cache to it."""
    import trimesh
    obj_name, faces_name = topology_names(key)
    buf = io.BytesIO()
    np.save(buf, model.faces)
    obj = trimesh.Trimesh(model.v_template, model.faces, process=False).export(file_type="obj")
    return {obj_name: obj.encode(), faces_name: buf.getvalue()}
