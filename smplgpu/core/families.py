"""The SMPL family in one table: joint names in each model's order, pose widths, how
AMASS files split a pose into parts, and genders. Loaders, the model library, the motion
readers and the procedural generator all read it."""
from __future__ import annotations

from dataclasses import dataclass

SMPL_JOINT_NAMES = (
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2",
    "left_ankle", "right_ankle", "spine3", "left_foot", "right_foot", "neck",
    "left_collar", "right_collar", "head", "left_shoulder", "right_shoulder",
    "left_elbow", "right_elbow", "left_wrist", "right_wrist", "left_hand", "right_hand",
)
_FINGERS = tuple(f"{finger}{i}" for finger in ("index", "middle", "pinky", "ring", "thumb")
                 for i in (1, 2, 3))
_BODY = SMPL_JOINT_NAMES[:22]
_HANDS = tuple(f"left_{f}" for f in _FINGERS) + tuple(f"right_{f}" for f in _FINGERS)

GENDERS = ("female", "male", "neutral")


@dataclass(frozen=True)
class Family:
    """One model type. `parts`: the (key, width) arrays AMASS/MoSh++ files use instead
    of a whole `poses` array, in joint order; widths sum to 3 × joints."""

    name: str
    joint_names: tuple
    parts: tuple

    @property
    def n_joints(self) -> int:
        return len(self.joint_names)

    @property
    def pose_width(self) -> int:
        return 3 * self.n_joints


FAMILIES = {f.name: f for f in (
    Family("smpl", SMPL_JOINT_NAMES, (("root_orient", 3), ("pose_body", 63), ("pose_hand", 6))),
    Family("smplh", _BODY + _HANDS, (("root_orient", 3), ("pose_body", 63), ("pose_hand", 90))),
    Family("smplx", _BODY + ("jaw", "left_eye_smplhf", "right_eye_smplhf") + _HANDS,
           (("root_orient", 3), ("pose_body", 63), ("pose_jaw", 3), ("pose_eye", 6), ("pose_hand", 90))),
    Family("mano", ("wrist",) + _FINGERS, (("root_orient", 3), ("pose_hand", 45))),
)}
_BY_JOINTS = {f.n_joints: f for f in FAMILIES.values()}


def family_by_joints(n_joints: int) -> Family | None:
    return _BY_JOINTS.get(n_joints)


def family_by_width(width: int) -> Family | None:
    return _BY_JOINTS.get(width // 3) if width % 3 == 0 else None


def type_of(n_joints: int) -> str:
    """The family name of a model or pose with `n_joints` joints, or "custom"."""
    family = family_by_joints(n_joints)
    return family.name if family else "custom"


def default_joint_names(n_joints: int) -> tuple:
    family = family_by_joints(n_joints)
    return family.joint_names if family else tuple(f"joint_{k}" for k in range(n_joints))


def hand_joint_columns(joint_names, side: str) -> list[int]:
    """Indices, in `joint_names`, of a hand's 15 finger joints in smplx's order (that of
    hands_meanl/hands_meanr/hands_mean): side "left" or "right" (SMPL-H, SMPL-X), or
    "mano" (MANO's unprefixed finger names). [] if the model lacks any of them."""
    prefix = "" if side == "mano" else f"{side}_"
    where = {name: k for k, name in enumerate(joint_names)}
    columns = [where.get(prefix + finger) for finger in _FINGERS]
    return [] if None in columns else columns


def normalize_gender(value) -> str:
    """'male', 'female' or 'neutral' from what files hold (b'female', 'F', 'm', ...)."""
    if hasattr(value, "item"):
        value = value.item()
    if isinstance(value, bytes):
        value = value.decode("utf-8", "replace")
    g = str(value).strip().lower()
    return {"m": "male", "f": "female", "n": "neutral"}.get(g, g if g in GENDERS else "neutral")
