"""Joint names of the SMPL family, in each model's joint order."""
SMPL_JOINT_NAMES = (
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2",
    "left_ankle", "right_ankle", "spine3", "left_foot", "right_foot", "neck",
    "left_collar", "right_collar", "head", "left_shoulder", "right_shoulder",
    "left_elbow", "right_elbow", "left_wrist", "right_wrist", "left_hand", "right_hand",
)

_FINGERS = [f"{finger}{i}" for finger in ("index", "middle", "pinky", "ring", "thumb")
            for i in (1, 2, 3)]
_BODY = SMPL_JOINT_NAMES[:22]
_LEFT_HAND = tuple(f"left_{f}" for f in _FINGERS)
_RIGHT_HAND = tuple(f"right_{f}" for f in _FINGERS)

SMPLH_JOINT_NAMES = _BODY + _LEFT_HAND + _RIGHT_HAND
SMPLX_JOINT_NAMES = _BODY + ("jaw", "left_eye_smplhf", "right_eye_smplhf") + _LEFT_HAND + _RIGHT_HAND
MANO_JOINT_NAMES = ("wrist",) + tuple(_FINGERS)

BY_JOINT_COUNT = {24: SMPL_JOINT_NAMES, 52: SMPLH_JOINT_NAMES, 55: SMPLX_JOINT_NAMES,
                  16: MANO_JOINT_NAMES}


def default_joint_names(n_joints: int) -> tuple:
    return BY_JOINT_COUNT.get(n_joints, tuple(f"joint_{k}" for k in range(n_joints)))
