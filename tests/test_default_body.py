"""The free body shipped with the package, procedural motion, and `smplgpu demo`."""
import os
import subprocess
import sys

import numpy as np
import pytest
from conftest import TOLERANCE

import smplgpu
from smplgpu.core.families import SMPL_JOINT_NAMES
from smplgpu.core.model import SMPL_PARENTS
from smplgpu.synth import procedural


@pytest.fixture(scope="module")
def body():
    return smplgpu.load_model("default")


def test_default_body_loads_and_validates(body):
    assert (body.n_verts, body.n_joints, body.n_betas) == (13380, 24, 10)
    assert body.joint_names == SMPL_JOINT_NAMES and tuple(body.parents) == SMPL_PARENTS
    assert body.faces.shape == (26756, 3) and len(np.unique(body.faces)) == body.n_verts
    # orthonormal-direction shape space: components are uncorrelated over vertices
    flat = body.shapedirs.reshape(-1, body.n_betas).astype(np.float64)
    gram = flat.T @ flat
    np.testing.assert_allclose(gram - np.diag(np.diag(gram)), 0, atol=1e-4 * np.diag(gram).max())


def test_adult_t_pose_proportions(body):
    v = body.v_template
    height = np.ptp(v[:, 1])
    span = np.ptp(v[:, 0])
    assert 1.55 < height < 1.85 and 0.9 < span / height < 1.1  # arm span about the height
    j = dict(zip(body.joint_names, body.J_template))
    for side, x in (("left", 1), ("right", -1)):  # SMPL: +X is the body's left; arms level
        assert x * j[f"{side}_wrist"][0] > x * j[f"{side}_elbow"][0] > x * j[f"{side}_shoulder"][0] > 0
        assert abs(j[f"{side}_wrist"][1] - j[f"{side}_shoulder"][1]) < 0.02
    assert j["head"][1] > j["neck"][1] > j["pelvis"][1] > j["left_knee"][1] > j["left_ankle"][1]
    assert j["left_foot"][2] > j["left_ankle"][2]  # toes point forward (+Z)


def test_left_and_right_mirror(body):
    v = body.v_template.astype(np.float64)
    mirrored = v * [-1, 1, 1]
    from scipy.spatial import cKDTree
    dist, _ = cKDTree(v).query(mirrored)
    assert np.percentile(dist, 99) < 0.005
    j = body.J_template
    left = [i for i, n in enumerate(body.joint_names) if n.startswith("left_")]
    right = [body.joint_names.index(body.joint_names[i].replace("left_", "right_")) for i in left]
    np.testing.assert_allclose(j[left] * [-1, 1, 1], j[right], atol=0.005)


def test_bending_an_elbow_moves_forearm_and_hand_only(body):
    eng = smplgpu.Engine(body, backend="numpy")
    pose = np.zeros((1, 72))
    pose[0, 3 * body.joint_names.index("left_elbow") + 1] = -1.2  # bend forward
    rest = eng.forward(np.zeros((1, 72))).vertices[0]
    bent = eng.forward(pose).vertices[0]
    moved = np.linalg.norm(bent - rest, axis=1) > 0.01
    elbow_x = body.J_template[body.joint_names.index("left_elbow"), 0]
    assert moved.sum() > 300
    assert rest[moved, 0].min() > elbow_x - 0.08  # only beyond the elbow, on the left arm
    legs = rest[:, 1] < body.J_template[0, 1]
    assert not moved[legs].any()


def test_shape_space_spans_plausible_adults(body):
    rng = np.random.default_rng(0)
    heights = [np.ptp((body.v_template + body.shapedirs @ rng.normal(size=10))[:, 1]) for _ in range(200)]
    assert 1.5 < np.mean(heights) < 1.85 and 0.04 < np.std(heights) < 0.15


@pytest.mark.parametrize("kind", procedural.MOTIONS)
def test_procedural_motion(kind, body, tmp_path):
    seq = procedural.generate(kind, seconds=2.0, fps=20.0, seed=3)
    assert seq.pose.shape == (40, 72) and seq.trans.shape == (40, 3) and np.isfinite(seq.pose).all()
    assert np.ptp(seq.pose, axis=0).max() > 0.05  # it moves
    again = procedural.generate(kind, seconds=2.0, fps=20.0, seed=3)
    np.testing.assert_array_equal(seq.pose, again.pose)
    assert not np.array_equal(seq.pose, procedural.generate(kind, 2.0, 20.0, seed=4).pose)
    out = smplgpu.Engine(body, backend="numpy").forward(seq.pose, seq.betas, seq.trans).vertices
    soles = out[:, :, 1].min(axis=1)
    assert soles.min() > -0.15 and (kind == "jump" or soles.max() < 0.25)  # on the ground
    procedural.write_amass_npz(seq, tmp_path / "m.npz")
    back = smplgpu.formats.motion.read_motion(tmp_path / "m.npz")
    np.testing.assert_allclose(back.pose, seq.pose, atol=1e-6)
    assert back.fps == 20.0


def test_default_body_on_every_backend(engine, body):
    from conftest import BACKENDS  # noqa: F401  (the engine fixture is parametrized over them)
    assert not body.has_pose_blend  # every backend skips its pose blend
    eng = smplgpu.Engine(body, backend=engine.backend, device=engine.device if engine.backend == "warp" else None)
    seq = procedural.generate("run", seconds=0.5, fps=10.0, seed=1)
    ref = smplgpu.reference.forward(body, seq.pose, np.tile(seq.betas, (5, 1)), seq.trans)
    out = eng.forward(seq.pose, seq.betas, seq.trans)
    np.testing.assert_allclose(out.vertices, ref.vertices, atol=TOLERANCE["vertices"], rtol=0)


def test_demo_end_to_end(tmp_path):
    from PIL import Image
    out = tmp_path / "demo"
    r = subprocess.run([sys.executable, "-m", "smplgpu", "demo", "-o", str(out), "-q"],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    for fmt, ext in (("pc2", ".pc2"), ("mdd", ".mdd"), ("usd", ".usd"), ("npy", ".npy")):
        assert len(list((out / "caches" / fmt).glob("*_0*" + ext))) == 6
    assert len(list((out / "caches" / "obj" / "wave_short.obj.d").glob("*.obj"))) == 10
    assert (out / "caches" / "npy" / "faces-default.npy").exists()
    assert (out / "caches" / "pc2" / "topology-default.obj").exists()
    sheet = np.asarray(Image.open(out / "contact_sheet.png").convert("RGB"))
    assert sheet.shape[0] > 500 and (sheet < 250).mean() > 0.02  # bodies drawn on white
    gif = Image.open(out / "walk.gif")
    frames = []
    for k in range(gif.n_frames):
        gif.seek(k)
        frames.append(np.asarray(gif.convert("RGB"), dtype=np.int16))
    assert len(frames) == 90
    assert all((f < 250).mean() > 0.01 for f in frames)
    assert np.abs(frames[0] - frames[len(frames) // 2]).mean() > 0.5  # frames differ


def test_demo_never_replaces_a_file_it_did_not_write(tmp_path):
    from smplgpu.jobs.demo import run_demo
    kw = dict(backend="numpy", sequences=1, seconds=0.5, progress=False, size=32)
    run_demo(str(tmp_path / "a"), **kw)
    first = (tmp_path / "a" / "walk.gif").read_bytes()
    run_demo(str(tmp_path / "a"), **kw)  # its own files it replaces
    assert (tmp_path / "a" / "walk.gif").read_bytes() == first
    (tmp_path / "b" / "motion").mkdir(parents=True)
    (tmp_path / "b" / "walk.gif").write_bytes(b"the user's own")
    # a file holding exactly what the demo writes is kept (as the cache job keeps one)
    (tmp_path / "b" / "motion" / "walk_000.npz").write_bytes((tmp_path / "a" / "motion" / "walk_000.npz").read_bytes())
    with pytest.raises(ValueError, match="walk.gif exists and was not written by smplgpu demo"):
        run_demo(str(tmp_path / "b"), **kw)
    assert (tmp_path / "b" / "walk.gif").read_bytes() == b"the user's own"


def test_a_killed_demos_temporaries_are_removed_by_the_next_run(tmp_path):
    from smplgpu.core.atomic import temporary_path
    from smplgpu.jobs.demo import run_demo
    out = tmp_path / "demo"
    (out / "motion").mkdir(parents=True)
    # what a demo killed mid-write leaves: a temporary named by a job that holds no lock
    dead = temporary_path(str(out / "motion" / "walk_000.npz"), "j1-0badc0de")
    open(dead, "wb").close()
    users = out / "motion" / ".smplgpu-tmp-mine.txt"  # not a job id: the user's
    users.write_bytes(b"keep")
    run_demo(str(out), backend="numpy", sequences=1, seconds=0.5, progress=False, size=32)
    assert not os.path.exists(dead)
    assert users.read_bytes() == b"keep"
