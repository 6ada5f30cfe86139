"""Motion sequences: AMASS `.npz`, Meshcapade `.smpl`, plain pose arrays; resampling.

Each reader states the up axis its files use: AMASS and MoSh++ `.npz` are Z-up by
convention (unless the file has an `up_axis` entry, as the procedural motions do),
`.smpl` and plain pose `.npy` are in the body model's own frame, Y-up."""
from __future__ import annotations

import os
import zipfile
from dataclasses import dataclass, replace

import numpy as np

from ..core.families import FAMILIES, default_joint_names, family_by_width, normalize_gender, type_of
from ..core.inputs import VALUE_LIMITS, out_of_range
from ..core.limits import MAX_ARRAY_BYTES, MAX_FRAMES, check_frames, npy_header, npy_shapes
from ..core.rotations import axis_angle_from_quat, quat_from_axis_angle, slerp

DEFAULT_FPS = 30.0
# Frame rates a job takes, from a file or an option: beyond them frame times overflow or
# vanish in outputs' float32 (an MDD's times of a 1e-300 fps file are Inf)
FPS_RANGE = (0.001, 10000.0)
# Files that hold a subject's shape but no motion (AMASS shape.npz, MoSh++ stage I).
SHAPE_ONLY_NAMES = ("shape.npz",)
SHAPE_ONLY_SUFFIXES = ("_stagei.npz",)


class MotionError(ValueError):
    """A motion file that cannot be used; the message names the file and the problem."""


class NotASequence(MotionError):
    """A file that holds a shape but no motion: skipped, not failed."""


@dataclass
class MotionSequence:
    """One sequence: pose T×3J axis-angle (J = joints of its source model), trans T×3,
    betas (n,), frames per second, gender ('male', 'female', 'neutral'), model type,
    the up axis ('y' or 'z') its world coordinates use, SMPL-X expression T×e (None:
    the file has none) and whether the file holds non-zero DMPL soft-tissue
    coefficients (`dmpls`, which smplgpu has no model to apply)."""

    path: str
    pose: np.ndarray
    trans: np.ndarray
    betas: np.ndarray
    fps: float
    gender: str = "neutral"
    model_type: str = "smpl"
    up: str = "y"
    expression: np.ndarray | None = None
    has_dmpls: bool = False

    @property
    def n_frames(self) -> int:
        return self.pose.shape[0]


def _fail(path, msg):
    raise MotionError(f"{path}: {msg}")


def is_shape_only_name(name: str) -> bool:
    name = name.lower()
    return name in SHAPE_ONLY_NAMES or name.endswith(SHAPE_ONLY_SUFFIXES)


def tidy_fps(fps: float) -> float:
    """Rates stored as float32 (120.00004577636719) back to the integer they mean."""
    return float(round(fps)) if abs(fps - round(fps)) < 1e-4 else float(fps)


def _expression(path, value, n_frames):
    """A file's expression, (e,) for every frame or T×e, as T×e float64."""
    value = np.asarray(_real(path, "expression", value), np.float64)
    if value.ndim == 1:
        value = np.broadcast_to(value, (n_frames, value.size))
    if value.ndim != 2 or value.shape[0] != n_frames:
        _fail(path, f"expression must be (e,) or per frame ({n_frames}, e), got shape {value.shape}")
    if out_of_range("betas", value):  # the engine holds expression to betas' bound
        _fail(path, f"expression holds NaN or Inf as float32, or values beyond ±{VALUE_LIMITS['betas']:g}")
    return np.ascontiguousarray(value)


def _check(path, pose, trans, betas, fps):
    if pose.ndim != 2 or pose.shape[0] == 0 or pose.shape[1] % 3:
        _fail(path, f"poses must be T×3J with T >= 1, got shape {pose.shape}")
    if trans.shape != (pose.shape[0], 3):
        _fail(path, f"trans must be ({pose.shape[0]}, 3), got shape {trans.shape}")
    # as the engine will check them (finite in float32, within its bounds), so that a bad
    # file fails alone here rather than stopping a job in the kernels
    for name, key, arr in (("poses", "pose", pose), ("trans", "trans", trans), ("betas", "betas", betas)):
        if out_of_range(key, arr):
            _fail(path, f"{name} holds NaN or Inf as float32, or values beyond ±{VALUE_LIMITS[key]:g}")
    if not fps_in_range(fps):
        _fail(path, f"frame rate must be between {FPS_RANGE[0]:g} and {FPS_RANGE[1]:g} fps, got {fps}")


def fps_in_range(fps) -> bool:
    return bool(np.isfinite(fps) and FPS_RANGE[0] <= fps <= FPS_RANGE[1])


def _scalar(data, key):
    value = data[key]
    if value.size != 1 or value.dtype.kind not in "iuf":
        raise ValueError(f"{key!r} must be one number, got {value.dtype} {value.shape}")
    return float(value.reshape(()))


def text_of(value) -> str:
    """A string entry as files store it: str, bytes, or a 0-d/1-element array of either."""
    value = value.item() if hasattr(value, "item") and np.size(value) == 1 else value
    return value.decode("utf-8", "replace") if isinstance(value, bytes) else str(value)


def _family_name(value) -> str:
    """'smplx' from 'smplx', b'SMPL-X', 'smpl_x', ..."""
    return "".join(ch for ch in text_of(value).lower() if ch.isalnum())


def _real(path, name, value):
    if value.dtype.kind not in "fiu":  # not strings, booleans, complex or records
        _fail(path, f"{name} must hold real numbers, got {value.dtype}")
    return value


def _one_body(path, betas) -> np.ndarray:
    """A sequence's shape: (n,) or per-frame (T, n) rows that are all equal."""
    betas = np.asarray(betas, dtype=np.float64)
    if betas.ndim > 2 or (betas.ndim == 2 and len(betas) == 0):
        _fail(path, f"betas must be (n,) or per frame (T, n), got shape {betas.shape}")
    if betas.ndim == 2:
        if not np.all(betas == betas[:1]):
            _fail(path, f"betas change over the sequence ({betas.shape}); a sequence has one body shape")
        return betas[0]
    return betas.ravel()


def read_npz(path) -> MotionSequence:
    try:
        shapes = npy_shapes(path)  # declared sizes checked before anything is decompressed
        with np.load(path, allow_pickle=False) as data:
            keys = set(data.files)
            declared = _family_name(data["surface_model_type"]) if "surface_model_type" in keys else None
            if "poses" in keys:
                pose = data["poses"]
            elif "root_orient" in keys and "pose_body" in keys:
                family = FAMILIES.get(declared, FAMILIES["smplx"] if declared is None else None)
                if family is None:
                    _fail(path, f"surface_model_type {declared!r} is not one of {sorted(FAMILIES)}")
                frames = shapes["root_orient"][0]
                pose = np.concatenate([data[k].reshape(frames, -1) if k in keys else np.zeros((frames, w))
                                       for k, w in family.parts], axis=1)
            elif "pose" in keys:
                pose = data["pose"]
            elif "betas" in keys:
                raise NotASequence(f"{path}: holds a shape (betas) but no motion")
            else:
                _fail(path, f"no 'poses' (or root_orient/pose_body) array; keys are {sorted(keys)}")
            pose = np.asarray(_real(path, "poses", pose), dtype=np.float64)
            if pose.ndim > 2:  # T×J×3
                pose = pose.reshape(pose.shape[0], int(np.prod(pose.shape[1:])))
            trans = _real(path, "trans", data["trans"]) if "trans" in keys else np.zeros((len(pose), 3))
            betas = _one_body(path, _real(path, "betas", data["betas"])) if "betas" in keys else np.zeros(0)
            fps = next((_scalar(data, k) for k in ("mocap_framerate", "mocap_frame_rate", "fps")
                        if k in keys), DEFAULT_FPS)
            gender = normalize_gender(data["gender"]) if "gender" in keys else "neutral"
            up = text_of(data["up_axis"]).lower() if "up_axis" in keys else "z"
            # AMASS SMPL-X files name it `expression`, some `expressions`
            key = next((k for k in ("expression", "expressions") if k in keys), None)
            expression = None if key is None else _real(path, "expression", data[key])
            has_dmpls = "dmpls" in keys and bool(np.any(_real(path, "dmpls", data["dmpls"])))
    except MotionError:
        raise
    except Exception as e:  # noqa: BLE001 - whatever a malformed file raises fails that file alone
        _fail(path, f"not a readable motion .npz ({type(e).__name__}: {e})")
    if up not in ("y", "z"):
        _fail(path, f"up_axis must be 'y' or 'z', got {up!r}")
    trans = np.asarray(trans, dtype=np.float64)
    _check(path, pose, trans, np.asarray(betas, dtype=np.float64), fps)
    if expression is not None:
        expression = _expression(path, expression, len(pose))
    model_type = type_of(pose.shape[1] // 3) if pose.shape[1] % 3 == 0 else "custom"
    if declared in FAMILIES:
        model_type = declared
    return MotionSequence(str(path), pose, trans, np.asarray(betas, np.float64), tidy_fps(fps), gender,
                          model_type, up, expression, has_dmpls)


def read_npy(path) -> MotionSequence:
    try:
        npy_shapes(path)
        pose = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as e:
        _fail(path, f"not a readable .npy ({e})")
    if pose.dtype.kind != "f" or pose.ndim < 2:
        _fail(path, f"expected a T×3J float pose array, got {pose.dtype} {pose.shape}")
    if pose.size == 0:  # reshape(0, -1) cannot infer the width
        _fail(path, f"holds no frames (shape {pose.shape})")
    pose = pose.reshape(len(pose), -1).astype(np.float64)
    trans = np.zeros((len(pose), 3))
    _check(path, pose, trans, np.zeros(0), DEFAULT_FPS)
    model_type = type_of(pose.shape[1] // 3) if pose.shape[1] % 3 == 0 else "custom"
    return MotionSequence(str(path), pose, trans, np.zeros(0), DEFAULT_FPS, "neutral", model_type, "y")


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
    # smplcodec's expression_parameters: SMPL-X's (FLAME's) expression per frame
    expression = codec.expression_parameters
    if expression is not None:
        expression = _expression(path, expression, len(pose))
    return MotionSequence(str(path), pose, trans, betas, tidy_fps(fps), normalize_gender(codec.gender.name),
                          codec.smpl_version.name.lower(), "y", expression)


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
    if family_by_width(pose.shape[1]) is None:
        widths = ", ".join(f"{f.name} {f.pose_width}" for f in FAMILIES.values())
        raise ValueError(f"poses are {pose.shape[1]} wide: not a family's ({widths}), nor this "
                         f"model's {3 * len(joint_names)}")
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
    """Resample to `fps`: slerp on joint rotations, linear on translation and
    expression. Frame i of
    the result is at time i/fps; the last is at or before the source's last frame."""
    if fps <= 0 or not np.isfinite(fps):
        raise ValueError(f"fps must be positive, got {fps}")
    if abs(fps - seq.fps) < 1e-9 or seq.n_frames == 1:
        return replace(seq, fps=fps) if seq.n_frames == 1 else seq
    n_out = resampled_frames(seq.n_frames, seq.fps, fps)
    check_frames(f"{seq.path} resampled from {seq.fps} to {fps} fps", n_out)
    if n_out * seq.pose.shape[1] * 8 > MAX_ARRAY_BYTES:
        raise MotionError(f"{seq.path}: resampled from {seq.fps} to {fps} fps its poses would take "
                          f"{n_out * seq.pose.shape[1] * 8 / 2**30:.1f} GiB, over the limit of "
                          f"{MAX_ARRAY_BYTES / 2**30:.0f} GiB")
    src_pos = np.arange(n_out) * (seq.fps / fps)
    i0 = np.minimum(np.floor(src_pos).astype(int), seq.n_frames - 1)
    i1 = np.minimum(i0 + 1, seq.n_frames - 1)
    t = (src_pos - i0)[:, None]
    q = quat_from_axis_angle(seq.pose.reshape(seq.n_frames, -1, 3))
    pose = axis_angle_from_quat(slerp(q[i0], q[i1], t[:, :, None])).reshape(n_out, -1)
    trans = seq.trans[i0] * (1 - t) + seq.trans[i1] * t
    expression = None if seq.expression is None else seq.expression[i0] * (1 - t) + seq.expression[i1] * t
    return replace(seq, pose=pose, trans=trans, fps=float(fps), expression=expression)


def resampled_frames(n_frames: int, src_fps: float, fps: float) -> int:
    """Frames at `fps` covering n_frames at src_fps (the last at or before the source's)."""
    return int(np.floor((n_frames - 1) / src_fps * fps + 1e-9)) + 1


def estimate_frames(path, fps: float | None = None) -> int:
    """Frames the sequence will have, from the file's headers alone (for progress
    totals, without reading the poses); 0 when unknown."""
    try:
        ext = os.path.splitext(str(path))[1].lower()
        src_fps, frames = DEFAULT_FPS, 0
        if ext == ".npy":
            with open(path, "rb") as f:
                frames = npy_header(f)[0][0]
        elif ext == ".npz":
            npy_shapes(path)  # nothing is decompressed past the limits, not even for an estimate
            with zipfile.ZipFile(path) as z:
                names = set(z.namelist())
                key = next(k for k in ("poses.npy", "root_orient.npy", "pose.npy") if k in names)
                with z.open(key) as f:
                    frames = npy_header(f)[0][0]
                for k in ("mocap_framerate", "mocap_frame_rate", "fps"):
                    if k + ".npy" in names:
                        with z.open(k + ".npy") as f:
                            src_fps = float(np.lib.format.read_array(f))
                        break
        if fps and frames:
            return min(resampled_frames(frames, src_fps, fps), MAX_FRAMES)
        return min(int(frames), MAX_FRAMES)
    except Exception:  # a broken file is reported when it is read, not here
        return 0
