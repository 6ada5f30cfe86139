"""Motion sequences: AMASS `.npz`, Meshcapade `.smpl`, plain pose arrays; resampling."""
from __future__ import annotations

import os
import zipfile
from dataclasses import dataclass, replace

import numpy as np

from .joint_names import default_joint_names
from .rotations import axis_angle_from_quat, quat_from_axis_angle, slerp

# Pose widths of the SMPL family (3 × joints).
MODEL_TYPE_BY_WIDTH = {72: "smpl", 156: "smplh", 165: "smplx", 48: "mano"}
SMPLX_PARTS = (("root_orient", 3), ("pose_body", 63), ("pose_jaw", 3), ("pose_eye", 6),
               ("pose_hand", 90))
DEFAULT_FPS = 30.0


class MotionError(ValueError):
    """A motion file that cannot be used; the message names the file and the problem."""


@dataclass
class MotionSequence:
    """One sequence: pose T×3J axis-angle (J = joints of its source model), trans T×3,
    betas (n,), frames per second, gender ('male', 'female', 'neutral') and model type."""

    path: str
    pose: np.ndarray
    trans: np.ndarray
    betas: np.ndarray
    fps: float
    gender: str = "neutral"
    model_type: str = "smpl"

    @property
    def n_frames(self) -> int:
        return self.pose.shape[0]


def _fail(path, msg):
    raise MotionError(f"{path}: {msg}")


def _gender(value) -> str:
    g = value.item() if isinstance(value, np.ndarray) else value
    if isinstance(g, bytes):
        g = g.decode("utf-8", "replace")
    g = str(g).strip().lower()
    return {"m": "male", "f": "female", "n": "neutral"}.get(g, g if g in ("male", "female") else "neutral")


def _check(path, pose, trans, betas, fps):
    if pose.ndim != 2 or pose.shape[0] == 0 or pose.shape[1] % 3:
        _fail(path, f"poses must be T×3J with T >= 1, got shape {pose.shape}")
    if trans.shape != (pose.shape[0], 3):
        _fail(path, f"trans must be ({pose.shape[0]}, 3), got shape {trans.shape}")
    for name, arr in (("poses", pose), ("trans", trans), ("betas", betas)):
        if not np.all(np.isfinite(arr)):
            _fail(path, f"{name} holds NaN or Inf")
    if not (np.isfinite(fps) and fps > 0):
        _fail(path, f"frame rate must be positive, got {fps}")


def read_npz(path) -> MotionSequence:
    try:
        with np.load(path, allow_pickle=False) as data:
            keys = set(data.files)
            if "poses" in keys:
                pose = data["poses"]
            elif "root_orient" in keys and "pose_body" in keys:
                frames = data["root_orient"].shape[0]
                pose = np.concatenate([data[k] if k in keys else np.zeros((frames, w))
                                       for k, w in SMPLX_PARTS], axis=1)
            elif "pose" in keys:
                pose = data["pose"]
            else:
                _fail(path, f"no 'poses' (or root_orient/pose_body) array; keys are {sorted(keys)}")
            pose = np.asarray(pose, dtype=np.float64)
            if pose.ndim > 2:  # T×J×3
                pose = pose.reshape(pose.shape[0], int(np.prod(pose.shape[1:])))
            trans = data["trans"] if "trans" in keys else np.zeros((len(pose), 3))
            betas = data["betas"].ravel() if "betas" in keys else np.zeros(0)
            fps = next((float(data[k]) for k in ("mocap_framerate", "mocap_frame_rate", "fps")
                        if k in keys), DEFAULT_FPS)
            gender = _gender(data["gender"]) if "gender" in keys else "neutral"
    except MotionError:
        raise
    except (OSError, zipfile.BadZipFile, EOFError, ValueError, KeyError, TypeError) as e:
        _fail(path, f"not a readable motion .npz ({type(e).__name__}: {e})")
    trans = np.asarray(trans, dtype=np.float64)
    _check(path, pose, trans, np.asarray(betas, dtype=np.float64), fps)
    return MotionSequence(str(path), pose, trans, np.asarray(betas, np.float64), fps, gender,
                          MODEL_TYPE_BY_WIDTH.get(pose.shape[1], "custom"))


def read_npy(path) -> MotionSequence:
    try:
        pose = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as e:
        _fail(path, f"not a readable .npy ({e})")
    if pose.dtype.kind != "f" or pose.ndim < 2:
        _fail(path, f"expected a T×3J float pose array, got {pose.dtype} {pose.shape}")
    pose = pose.reshape(len(pose), -1).astype(np.float64)
    trans = np.zeros((len(pose), 3))
    _check(path, pose, trans, np.zeros(0), DEFAULT_FPS)
    return MotionSequence(str(path), pose, trans, np.zeros(0), DEFAULT_FPS, "neutral",
                          MODEL_TYPE_BY_WIDTH.get(pose.shape[1], "custom"))


def read_smpl(path) -> MotionSequence:
    """Meshcapade's `.smpl` through smplcodec."""
    try:
        from smplcodec import SMPLCodec
    except ImportError:
        _fail(path, "reading .smpl files needs smplcodec: pip install smplcodec")
    try:
        codec = SMPLCodec.from_file(str(path))
        pose = np.asarray(codec.full_pose, dtype=np.float64)
    except Exception as e:  # smplcodec raises many types on bad files
        _fail(path, f"not a readable .smpl file ({type(e).__name__}: {e})")
    pose = pose.reshape(len(pose), -1)
    trans = codec.body_translation if codec.body_translation is not None else np.zeros((len(pose), 3))
    betas = codec.shape_parameters if codec.shape_parameters is not None else np.zeros(0)
    fps = float(codec.frame_rate or DEFAULT_FPS)
    trans, betas = np.asarray(trans, np.float64), np.asarray(betas, np.float64).ravel()
    _check(path, pose, trans, betas, fps)
    return MotionSequence(str(path), pose, trans, betas, fps, codec.gender.name.lower(),
                          codec.smpl_version.name.lower())


READERS = {".npz": read_npz, ".npy": read_npy, ".smpl": read_smpl}


def read_motion(path) -> MotionSequence:
    """Read one motion file (by extension); raises MotionError naming the file."""
    ext = os.path.splitext(str(path))[1].lower()
    if ext not in READERS:
        _fail(path, f"unknown motion format {ext!r}; expected one of {sorted(READERS)}")
    return READERS[ext](path)


def pose_for_model(pose: np.ndarray, joint_names) -> np.ndarray:
    """Map T×3J source pose onto a model's joints by name (SMPL-H hands onto SMPL-X,
    SMPL-X body onto SMPL, ...); joints the source lacks keep zero rotation."""
    n_src = pose.shape[1] // 3
    if n_src == len(joint_names):
        return pose
    if n_src * 3 not in MODEL_TYPE_BY_WIDTH:
        raise ValueError(f"poses are {pose.shape[1]} wide: not SMPL (72), SMPL-H (156), SMPL-X "
                         f"(165), MANO (48), nor this model's {3 * len(joint_names)}")
    src_names = default_joint_names(n_src)
    src = {name: i for i, name in enumerate(src_names)}
    out = np.zeros((pose.shape[0], len(joint_names), 3), dtype=pose.dtype)
    per_joint = pose.reshape(pose.shape[0], -1, 3)
    for k, name in enumerate(joint_names):
        if name in src:
            out[:, k] = per_joint[:, src[name]]
    return out.reshape(pose.shape[0], -1)


# --- resampling -----------------------------------------------------------------------

def resample(seq: MotionSequence, fps: float) -> MotionSequence:
    """Resample to `fps`: slerp on joint rotations, linear on translation. Frame i of
    the result is at time i/fps; the last is at or before the source's last frame."""
    if fps <= 0 or not np.isfinite(fps):
        raise ValueError(f"fps must be positive, got {fps}")
    if abs(fps - seq.fps) < 1e-9 or seq.n_frames == 1:
        return replace(seq, fps=fps) if seq.n_frames == 1 else seq
    duration = (seq.n_frames - 1) / seq.fps
    n_out = int(np.floor(duration * fps + 1e-9)) + 1
    src_pos = np.arange(n_out) * (seq.fps / fps)
    i0 = np.minimum(np.floor(src_pos).astype(int), seq.n_frames - 1)
    i1 = np.minimum(i0 + 1, seq.n_frames - 1)
    t = (src_pos - i0)[:, None]
    q = quat_from_axis_angle(seq.pose.reshape(seq.n_frames, -1, 3))
    pose = axis_angle_from_quat(slerp(q[i0], q[i1], t[:, :, None])).reshape(n_out, -1)
    trans = seq.trans[i0] * (1 - t) + seq.trans[i1] * t
    return replace(seq, pose=pose, trans=trans, fps=float(fps))


def _npy_shape(f):
    """Shape from an open .npy stream's header, without reading the data."""
    major, _ = np.lib.format.read_magic(f)
    read = np.lib.format.read_array_header_1_0 if major == 1 else np.lib.format.read_array_header_2_0
    return read(f)[0]


def estimate_frames(path, fps: float | None = None) -> int:
    """Frames the sequence will have, from the file's headers alone (for progress
    totals, without reading the poses); 0 when unknown."""
    try:
        ext = os.path.splitext(str(path))[1].lower()
        src_fps, frames = DEFAULT_FPS, 0
        if ext == ".npy":
            with open(path, "rb") as f:
                frames = _npy_shape(f)[0]
        elif ext == ".npz":
            with zipfile.ZipFile(path) as z:
                names = set(z.namelist())
                key = next(k for k in ("poses.npy", "root_orient.npy", "pose.npy") if k in names)
                with z.open(key) as f:
                    frames = _npy_shape(f)[0]
                for k in ("mocap_framerate", "mocap_frame_rate", "fps"):
                    if k + ".npy" in names:
                        with z.open(k + ".npy") as f:
                            src_fps = float(np.lib.format.read_array(f))
                        break
        if fps and frames:
            return int(np.floor((frames - 1) / src_fps * fps + 1e-9)) + 1
        return int(frames)
    except Exception:  # a broken file is reported when it is read, not here
        return 0
