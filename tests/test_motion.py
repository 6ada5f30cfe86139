"""Motion readers, pose mapping between models, resampling."""
import numpy as np
import pytest

from smplgpu.core.families import FAMILIES, SMPL_JOINT_NAMES
from smplgpu.core.rotations import rodrigues
from smplgpu.formats.motion import MotionError, estimate_frames, pose_for_model, read_motion, resample

SMPLH_JOINT_NAMES = FAMILIES["smplh"].joint_names
SMPLX_JOINT_NAMES = FAMILIES["smplx"].joint_names


def test_amass_npz(tmp_path):
    rng = np.random.default_rng(0)
    path = tmp_path / "a.npz"
    np.savez(path, poses=rng.normal(size=(7, 156)), trans=rng.normal(size=(7, 3)),
             betas=rng.normal(size=16), gender=np.array(b"female"), mocap_framerate=np.array(120.0))
    seq = read_motion(path)
    assert seq.n_frames == 7 and seq.fps == 120.0 and seq.gender == "female"
    assert seq.model_type == "smplh" and seq.betas.shape == (16,)
    assert estimate_frames(path) == 7 and estimate_frames(path, 60.0) == 4


def test_smplx_parts_are_assembled_in_smplx_order(tmp_path):
    t = 3
    parts = {k: np.full((t, w), i, float) for i, (k, w) in enumerate(
        [("root_orient", 3), ("pose_body", 63), ("pose_jaw", 3), ("pose_eye", 6), ("pose_hand", 90)])}
    np.savez(tmp_path / "x.npz", trans=np.zeros((t, 3)), mocap_frame_rate=np.array(30.0),
             gender=np.array("male"), **parts)
    seq = read_motion(tmp_path / "x.npz")
    joints = seq.pose.reshape(t, 55, 3)[0, :, 0]
    assert joints[0] == 0 and joints[1] == 1 and joints[22] == 2 and joints[23] == 3 and joints[25] == 4
    assert seq.model_type == "smplx"


@pytest.mark.parametrize("make, message", [
    (lambda p: np.savez(p, poses=np.zeros((0, 72))), "T >= 1"),
    (lambda p: np.savez(p, poses=np.full((2, 72), np.inf)), "poses holds NaN"),
    (lambda p: np.savez(p, poses=np.zeros((2, 71))), "T×3J"),
    (lambda p: np.savez(p, foo=np.zeros(2)), "no 'poses'"),
    (lambda p: np.savez(p, poses=np.zeros((2, 72)), trans=np.zeros((3, 3))), r"trans must be \(2, 3\)"),
    (lambda p: p.write_bytes(b"PK\x03\x04" + bytes(20)), "not a readable motion .npz"),
    (lambda p: np.savez(p, poses=np.zeros((2, 72)), trans=np.full((2, 3), "a")), "trans must hold real numbers"),
    (lambda p: np.savez(p, poses=np.zeros((2, 72)), trans=np.ones((2, 3), bool)), "trans must hold real numbers"),
    (lambda p: np.savez(p, poses=np.zeros((2, 72)), betas=np.array(["1", "2"])), "betas must hold real numbers"),
    (lambda p: np.savez(p, poses=np.zeros((2, 72)), betas=np.zeros((2, 2, 2))), r"betas must be \(n,\) or per frame"),
    (lambda p: np.savez(p, poses=np.zeros((2, 72)), betas=np.zeros((0, 10))), r"betas must be \(n,\) or per frame"),
])
def test_bad_motion_files_name_file_and_problem(tmp_path, make, message):
    path = tmp_path / "bad.npz"
    make(path)
    with pytest.raises(MotionError, match="bad.npz: .*" + message):
        read_motion(path)


def test_smpl_codec_file(tmp_path):
    smplcodec = pytest.importorskip("smplcodec")
    rng = np.random.default_rng(1)
    codec = smplcodec.SMPLCodec(smpl_version=smplcodec.SMPLVersion.SMPLH,
                                gender=smplcodec.SMPLGender.MALE, shape_parameters=rng.normal(size=10),
                                frame_count=4, frame_rate=50.0, body_translation=rng.normal(size=(4, 3)),
                                body_pose=rng.normal(size=(4, 22, 3)),
                                left_hand_pose=rng.normal(size=(4, 15, 3)),
                                right_hand_pose=rng.normal(size=(4, 15, 3)))
    codec.write(str(tmp_path / "m.smpl"))
    seq = read_motion(tmp_path / "m.smpl")
    assert seq.n_frames == 4 and seq.fps == 50.0 and seq.gender == "male" and seq.pose.shape == (4, 156)
    np.testing.assert_allclose(seq.pose.reshape(4, 52, 3)[:, :22], codec.body_pose, rtol=1e-6)


def test_pose_mapping_by_joint_name():
    rng = np.random.default_rng(2)
    smplx = rng.normal(size=(2, 165))
    to_smpl = pose_for_model(smplx, SMPL_JOINT_NAMES).reshape(2, 24, 3)
    np.testing.assert_array_equal(to_smpl[:, :22], smplx.reshape(2, 55, 3)[:, :22])
    assert not to_smpl[:, 22:].any()  # SMPL's hand joints have no SMPL-X counterpart
    to_smplh = pose_for_model(smplx, SMPLH_JOINT_NAMES).reshape(2, 52, 3)
    np.testing.assert_array_equal(to_smplh[:, 22:], smplx.reshape(2, 55, 3)[:, 25:])
    back = pose_for_model(to_smplh.reshape(2, -1), SMPLX_JOINT_NAMES).reshape(2, 55, 3)
    assert not back[:, 22:25].any()
    with pytest.raises(ValueError, match="99 wide"):
        pose_for_model(np.zeros((2, 99)), SMPL_JOINT_NAMES)


def _seq(pose, trans, fps):
    from smplgpu.formats.motion import MotionSequence
    return MotionSequence("x", pose, trans, np.zeros(0), fps)


def test_resample_slerps_rotations_and_lerps_translation():
    rng = np.random.default_rng(3)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    pose = np.stack([axis * 0.2, axis * 1.0, axis * 3.0])[:, None, :].repeat(24, 1).reshape(3, 72)
    trans = np.array([[0, 0, 0], [1, 2, 3], [3, 2, 1]], float)
    out = resample(_seq(pose, trans, 10.0), 20.0)
    assert out.n_frames == 5 and out.fps == 20.0
    np.testing.assert_allclose(out.pose[2], pose[1], atol=1e-9)
    np.testing.assert_allclose(out.pose[1].reshape(24, 3)[0], axis * 0.6, atol=1e-9)  # same axis: angles lerp
    np.testing.assert_allclose(out.trans[3], [2, 2, 2], atol=1e-12)
    # general rotations: the midpoint is the geodesic midpoint
    a, b = rng.normal(size=(2, 72))
    mid = resample(_seq(np.stack([a, b]), np.zeros((2, 3)), 1.0), 2.0).pose[1].reshape(24, 3)
    ra, rb, rm = rodrigues(a.reshape(24, 3)), rodrigues(b.reshape(24, 3)), rodrigues(mid)
    rel_a = np.einsum("kji,kjl->kil", ra, rm)  # Ra^T Rm
    rel_b = np.einsum("kji,kjl->kil", rm, rb)  # Rm^T Rb
    np.testing.assert_allclose(rel_a, rel_b, atol=1e-9)
    same = resample(_seq(pose, trans, 10.0), 10.0)
    np.testing.assert_array_equal(same.pose, pose)
    assert resample(_seq(pose, trans, 10.0), 4.0).n_frames == 1  # 0.2 s at 4 fps: one frame


def test_stage_one_and_shape_files_hold_no_motion(tmp_path):
    """MoSh++ writes {gender}_stagei.npz (shape only) into every AMASS SMPL-X subject."""
    from smplgpu.formats.motion import NotASequence, is_shape_only_name
    np.savez(tmp_path / "female_stagei.npz", betas=np.zeros(16), gender=np.array("female"),
             surface_model_type=np.array("smplx"))
    with pytest.raises(NotASequence):
        read_motion(tmp_path / "female_stagei.npz")
    assert is_shape_only_name("female_stagei.npz") and is_shape_only_name("shape.npz")
    assert not is_shape_only_name("walk_stageii.npz")


@pytest.mark.parametrize("model_type, width", [("smplh", 156), ("smplx", 165), ("smpl", 72)])
def test_parts_only_files_are_typed_by_surface_model_type(tmp_path, model_type, width):
    rng = np.random.default_rng(0)
    parts = {"root_orient": rng.normal(size=(4, 3)), "pose_body": rng.normal(size=(4, 63)),
             "pose_hand": rng.normal(size=(4, 90 if model_type != "smpl" else 6))}
    np.savez(tmp_path / "p.npz", trans=np.zeros((4, 3)), surface_model_type=np.array(model_type),
             mocap_frame_rate=np.array(120.00004577636719, np.float64), **parts)
    seq = read_motion(tmp_path / "p.npz")
    assert seq.model_type == model_type and seq.pose.shape == (4, width)
    np.testing.assert_array_equal(seq.pose[:, -parts["pose_hand"].shape[1]:], parts["pose_hand"])
    assert seq.fps == 120.0 and seq.up == "z"  # a float32 rate read back as the integer it means


def test_values_finite_in_float64_but_not_in_float32_are_refused(tmp_path):
    np.savez(tmp_path / "big.npz", poses=np.full((2, 72), 1e300), trans=np.zeros((2, 3)))
    with pytest.raises(MotionError, match="big.npz: poses holds NaN or Inf as float32"):
        read_motion(tmp_path / "big.npz")


def test_declared_sizes_are_checked_before_reading(tmp_path):
    header = tmp_path / "h.npy"
    with open(header, "wb") as f:
        np.lib.format.write_array_header_1_0(f, {"descr": "<f8", "fortran_order": False, "shape": (10**9, 72)})
    with pytest.raises(MotionError, match="h.npy.*(declares|limit)"):
        read_motion(header)
    np.savez_compressed(tmp_path / "zeros.npz", poses=np.zeros((20000, 156)), trans=np.zeros((20000, 3)))
    with pytest.raises(MotionError, match="expands"):
        read_motion(tmp_path / "zeros.npz")


def test_string_entries_as_bytes_and_other_spellings(tmp_path):
    rng = np.random.default_rng(1)
    np.savez(tmp_path / "b.npz", root_orient=rng.normal(size=(2, 3)), pose_body=rng.normal(size=(2, 63)),
             pose_hand=rng.normal(size=(2, 90)), trans=np.zeros((2, 3)), surface_model_type=np.array(b"SMPL-H"),
             up_axis=np.array(b"Y"), betas=np.tile(np.arange(16.0), (2, 1)))
    seq = read_motion(tmp_path / "b.npz")
    assert seq.model_type == "smplh" and seq.up == "y" and seq.pose.shape == (2, 156)
    np.testing.assert_array_equal(seq.betas, np.arange(16.0))  # per-frame rows of one body
    np.savez(tmp_path / "v.npz", poses=np.zeros((2, 72)), trans=np.zeros((2, 3)), betas=rng.normal(size=(2, 10)))
    with pytest.raises(MotionError, match="betas change over the sequence"):
        read_motion(tmp_path / "v.npz")
