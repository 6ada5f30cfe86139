"""Procedural SMPL motion (walk, run, jump, wave, squat, idle) with seeded variations,
so the main job has input on a fresh machine. Poses are SMPL's 24 joints (T×72
axis-angle) in the body's own frame: Y up, facing +Z, T-pose at rest."""
from __future__ import annotations

import os

import numpy as np

from ..core.atomic import atomic_write
from ..core.families import SMPL_JOINT_NAMES
from ..core.rotations import axis_angle_from_matrix
from ..formats.motion import MotionSequence

MOTIONS = ("walk", "run", "jump", "wave", "squat", "idle")
# Height of the free body's pelvis above its soles at rest: trans that stands it on y = 0.
STAND_HEIGHT = 1.11
J = {name: i for i, name in enumerate(SMPL_JOINT_NAMES)}


def _rot(axis, angle):
    """T×3×3 rotations about a world axis (0 x, 1 y, 2 z) by T angles (radians)."""
    angle = np.asarray(angle, dtype=np.float64)
    c, s = np.cos(angle), np.sin(angle)
    m = np.tile(np.eye(3), angle.shape + (1, 1))
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    m[..., i, i], m[..., i, j], m[..., j, i], m[..., j, j] = c, -s, s, c
    return m


rx = lambda a: _rot(0, a)  # noqa: E731  flexion of legs (-) and spine (+)
ry = lambda a: _rot(1, a)  # noqa: E731  heading, elbow bend
rz = lambda a: _rot(2, a)  # noqa: E731  arms up and down


class _Pose:
    """Local joint rotations for T frames, composed per joint."""

    def __init__(self, t):
        self.t = t
        self.rot = np.tile(np.eye(3), (len(t), 24, 1, 1))

    def __setitem__(self, joint, rot):
        self.rot[:, J[joint]] = rot

    def arms_down(self, angle=np.radians(70), swing=0.0, elbow=np.radians(15)):
        """Arms hanging (angle below horizontal), swung forward (-) or back (+), elbows bent."""
        swing = np.broadcast_to(swing, self.t.shape)
        for side, sign in (("left", -1), ("right", 1)):
            s = swing if side == "left" else -swing
            self[f"{side}_shoulder"] = rx(s) @ rz(sign * angle * np.ones_like(self.t))
            self[f"{side}_elbow"] = ry(sign * np.broadcast_to(elbow, self.t.shape))

    def axis_angle(self):
        return axis_angle_from_matrix(self.rot).reshape(len(self.t), 72)


def _gait(p, phase, hip, knee, swing, elbow, lean):
    p.arms_down(swing=swing * np.sin(phase), elbow=elbow)
    p["left_hip"] = rx(-hip * np.sin(phase))
    p["right_hip"] = rx(hip * np.sin(phase))
    p["left_knee"] = rx(knee * np.maximum(0, np.sin(phase + 0.6)))
    p["right_knee"] = rx(knee * np.maximum(0, np.sin(phase + np.pi + 0.6)))
    p["spine1"] = rx(lean + 0.03 * np.cos(2 * phase))


def generate(kind: str, seconds: float = 3.0, fps: float = 30.0, seed: int = 0) -> MotionSequence:
    """One sequence of `kind` (one of MOTIONS); `seed` varies speed, amplitude, heading,
    phase and body shape."""
    if kind not in MOTIONS:
        raise ValueError(f"kind must be one of {MOTIONS}, got {kind!r}")
    if not (seconds > 0 and fps > 0):
        raise ValueError(f"seconds and fps must be positive, got {seconds} and {fps}")
    rng = np.random.default_rng([seed, MOTIONS.index(kind)])
    amp, tempo = rng.uniform(0.85, 1.15), rng.uniform(0.9, 1.1)
    t = np.arange(max(1, int(round(seconds * fps)))) / fps
    p = _Pose(t)
    trans = np.zeros((len(t), 3))
    trans[:, 1] = STAND_HEIGHT
    phase0 = rng.uniform(0, 2 * np.pi)
    if kind in ("walk", "run"):
        period, speed = (1.1, 1.3) if kind == "walk" else (0.7, 3.0)
        phase = 2 * np.pi * t / (period / tempo) + phase0
        if kind == "walk":
            _gait(p, phase, amp * np.radians(25), amp * np.radians(55), amp * np.radians(20), np.radians(15), 0.0)
        else:
            _gait(p, phase, amp * np.radians(40), amp * np.radians(95), amp * np.radians(35), np.radians(85),
                  np.radians(10))
        trans[:, 2] = speed * tempo * t
        trans[:, 1] += (0.02 if kind == "walk" else 0.05) * amp * np.cos(2 * phase)
    elif kind == "jump":
        period = 1.2 / tempo
        u = (t / period) % 1.0  # crouch 0..0.35, flight 0.35..0.75, land 0.75..1
        crouch = (np.where(u < 0.35, np.sin(np.pi * u / 0.35), 0)
                  + np.where(u > 0.75, np.sin(np.pi * (u - 0.75) / 0.25), 0))
        crouch *= amp
        p.arms_down(angle=np.radians(70) - np.radians(140) * np.clip((u - 0.3) / 0.2, 0, 1) * (u < 0.75),
                    elbow=np.radians(10))
        p["left_hip"] = p["right_hip"] = rx(-np.radians(70) * crouch)
        p["left_knee"] = p["right_knee"] = rx(np.radians(100) * crouch)
        p["left_ankle"] = p["right_ankle"] = rx(-np.radians(25) * crouch)
        p["spine1"] = rx(np.radians(25) * crouch)
        flight = np.clip((u - 0.35) / 0.4, 0, 1)
        trans[:, 1] += 0.35 * amp * 4 * flight * (1 - flight) - 0.3 * crouch
    elif kind == "wave":
        p.arms_down()
        wave = 2 * np.pi * 1.5 * tempo * t + phase0
        p["right_shoulder"] = rz(-np.radians(60) * np.ones_like(t))
        p["right_elbow"] = rz(-np.radians(50) - amp * np.radians(25) * np.sin(wave))
        p["head"] = ry(np.radians(10) * np.sin(0.5 * wave))
    elif kind == "squat":
        u = amp * (0.5 - 0.5 * np.cos(2 * np.pi * t / (2.5 / tempo) + phase0))
        p["left_hip"] = p["right_hip"] = rx(-np.radians(100) * u)
        p["left_knee"] = p["right_knee"] = rx(np.radians(115) * u)
        p["left_ankle"] = p["right_ankle"] = rx(-np.radians(20) * u)
        p["spine1"] = rx(np.radians(25) * u)
        p["left_shoulder"] = ry(-np.radians(90) * u) @ rz(-np.radians(70) * (1 - u))
        p["right_shoulder"] = ry(np.radians(90) * u) @ rz(np.radians(70) * (1 - u))
        trans[:, 1] -= 0.42 * u
    else:  # idle
        p.arms_down(angle=np.radians(75), elbow=np.radians(10))
        sway = 2 * np.pi * 0.25 * tempo * t + phase0
        p["pelvis"] = rz(np.radians(2) * amp * np.sin(sway))
        p["spine2"] = rx(np.radians(2) * np.sin(2 * np.pi * 0.3 * t))  # breathing
        p["head"] = ry(np.radians(20) * amp * np.sin(0.5 * sway))
    heading = rng.uniform(-0.8, 0.8)  # radians: facing mostly towards +Z
    p.rot[:, 0] = ry(np.full(len(t), heading)) @ p.rot[:, 0]
    forward = trans[:, 2].copy()  # travel along the body's facing direction
    trans[:, 0], trans[:, 2] = forward * np.sin(heading), forward * np.cos(heading)
    return MotionSequence(path=f"{kind}_{seed:03d}", pose=p.axis_angle(), trans=trans,
                          betas=rng.normal(0, 0.8, 10), fps=float(fps), gender="neutral",
                          model_type="smpl", up="y")


def write_amass_npz(seq: MotionSequence, path) -> None:
    """Save as an AMASS-style .npz (poses, trans, betas, gender, mocap_framerate), with
    `up_axis` saying which way is up (AMASS files have none: they are Z-up)."""
    atomic_write(os.fspath(path), lambda f: write_amass(seq, f))


def write_amass(seq: MotionSequence, f) -> None:
    """write_amass_npz's bytes, into an open file."""
    np.savez(f, poses=seq.pose.astype(np.float32), trans=seq.trans.astype(np.float32),
             betas=seq.betas.astype(np.float32), gender=np.array(seq.gender),
             mocap_framerate=np.array(seq.fps), up_axis=np.array(seq.up))
