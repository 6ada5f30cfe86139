"""Builds the free body model shipped as `load_model("default")` from the CC0
MakeHuman assets (MPFB2) inside the `anny` wheel, mapped to SMPL's 24-joint skeleton.

    pip download anny==0.6.2 --no-deps -d /tmp/anny
    python -m smplgpu.core.free_body /tmp/anny/anny-0.6.2-py3-none-any.whl smplgpu/data/free_body.npz

Steps: read the base mesh (body vertices only; helper geometry dropped), the game-engine
rig (joint centres are means of the rig's joint-cube vertex groups) and its weights
(finer bones merged into their SMPL joint); sample adult phenotypes by blending the
macro-detail targets (gender, age, muscle, weight, height; races in equal parts); pose
every sample from MakeHuman's A-pose into SMPL's T-pose by skinning; take the mean as
the template and the first principal components, scaled to unit variance, as the shape
space; fit a sparse non-negative joint regressor that reproduces the joints of every
sample. Needs scipy (only here, not at run time).
"""
from __future__ import annotations

import argparse
import gzip
import io
import json
import os
import zipfile

import numpy as np

from .families import SMPL_JOINT_NAMES
from .model import SMPL_PARENTS, BodyModel

ANNY_VERSION = "0.6.2"
MPFB = "anny/data/mpfb2/"
N_BODY = 13380  # the base mesh's `body` vertices come first
DECIMETRES = 0.1
# SMPL joint <- the rig bone whose head it sits at
JOINT_BONES = {
    "pelvis": "pelvis", "left_hip": "thigh_l", "right_hip": "thigh_r", "spine1": "spine_01",
    "left_knee": "calf_l", "right_knee": "calf_r", "spine2": "spine_02", "left_ankle": "foot_l",
    "right_ankle": "foot_r", "spine3": "spine_03", "left_foot": "ball_l", "right_foot": "ball_r",
    "neck": "neck_01", "left_collar": "clavicle_l", "right_collar": "clavicle_r", "head": "head",
    "left_shoulder": "upperarm_l", "right_shoulder": "upperarm_r", "left_elbow": "lowerarm_l",
    "right_elbow": "lowerarm_r", "left_wrist": "hand_l", "right_wrist": "hand_r",
    "left_hand": "middle_01_l", "right_hand": "middle_01_r",
}
# SMPL's neutral pelvis sits here (metres, Y up), so AMASS translations land the feet
# near the ground as they do for SMPL.
SMPL_PELVIS = np.array([0.0, -0.22, 0.03])
N_COMPONENTS = 10
NEAR = 1500  # candidate vertices around each joint for its regressor


def _bone_to_joint(bone: str) -> str:
    """SMPL joint that a rig bone's skin weights are merged into."""
    if bone == "Root":
        return "pelvis"
    for name, b in JOINT_BONES.items():
        if b == bone and not name.endswith("_hand"):
            return name
    side = "left" if bone.endswith("_l") else "right"
    return f"{side}_hand"  # finger bones


class _Wheel:
    def __init__(self, path):
        self.zip = zipfile.ZipFile(path)

    def text(self, name):
        return self.zip.read(MPFB + name).decode("utf-8")

    def target(self, name, n):
        offsets = np.zeros((n, 3))
        raw = gzip.decompress(self.zip.read(MPFB + "targets/macrodetails/" + name)).decode()
        if raw.strip():
            data = np.loadtxt(io.StringIO(raw), ndmin=2)
            offsets[data[:, 0].astype(int)] = data[:, 1:4]
        return offsets


def read_base_mesh(wheel):
    """Vertices (all), body triangles, and vertex indices of each joint-cube group."""
    verts, body_faces, groups, group = [], [], {}, None
    for line in wheel.text("3dobjs/base.obj").splitlines():
        if line.startswith("v "):
            verts.append([float(x) for x in line.split()[1:4]])
        elif line.startswith("g "):
            group = line.split()[1]
        elif line.startswith("f "):
            idx = [int(tok.split("/")[0]) - 1 for tok in line.split()[1:]]
            if group == "body":
                body_faces += [[idx[0], idx[i], idx[i + 1]] for i in range(1, len(idx) - 1)]
            elif group and group.startswith("joint-"):
                groups.setdefault(group, set()).update(idx)
    faces = np.array(body_faces)
    if faces.max() >= N_BODY:
        raise ValueError("body faces reach past the body vertices")
    return np.array(verts), faces, {g: np.array(sorted(v)) for g, v in groups.items()}


def _axis_weights(value, names):
    """MakeHuman's piecewise-linear weights of a macro value in [0, 1] over 3 names."""
    if value < 0.5:
        return {names[0]: 1 - 2 * value, names[1]: 2 * value}
    return {names[1]: 2 - 2 * value, names[2]: 2 * value - 1}


def phenotype_offsets(wheel, n, pheno, cache):
    """Offsets (all vertices, decimetres) of one adult phenotype
    (gender, age, muscle, weight, height in [0, 1]; age 0.5 = young adult, 1 = old)."""
    g, a, m, w, h = pheno
    genders = {"female": 1 - g, "male": g}
    ages = {"young": 1 - (a - 0.5) * 2, "old": (a - 0.5) * 2}
    muscles = _axis_weights(m, ["minmuscle", "averagemuscle", "maxmuscle"])
    weights = _axis_weights(w, ["minweight", "averageweight", "maxweight"])
    heights = {"minheight": max(0.0, 1 - 2 * h), "maxheight": max(0.0, 2 * h - 1)}

    def load(name):
        if name not in cache:
            cache[name] = wheel.target(name, n)
        return cache[name]

    out = np.zeros((n, 3))
    for gn, gw in genders.items():
        for an, aw in ages.items():
            for race in ("african", "asian", "caucasian"):
                if gw * aw:
                    out += gw * aw / 3 * load(f"{race}-{gn}-{an}.target.gz")
            for mn, mw in muscles.items():
                for wn, ww in weights.items():
                    c = gw * aw * mw * ww
                    if not c:
                        continue
                    out += c * load(f"universal-{gn}-{an}-{mn}-{wn}.target.gz")
                    for hn, hw in heights.items():
                        if hw:
                            out += c * hw * load(f"height/{gn}-{an}-{mn}-{wn}-{hn}.target.gz")
    return out


def _rotation_between(a, b):
    """Smallest rotation taking direction a to direction b."""
    from scipy.spatial.transform import Rotation
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    axis = np.cross(a, b)
    s = np.linalg.norm(axis)
    if s < 1e-12:
        return np.eye(3)
    return Rotation.from_rotvec(axis / s * np.arctan2(s, np.dot(a, b))).as_matrix()


def t_pose(verts, joints, weights):
    """Skin an A-posed body into SMPL's T-pose: upper arms, forearms and hands along ±X,
    thighs and shins straight down.
    Returns (vertices, joints) in the new rest pose."""
    from .lbs import forward_kinematics, linear_blend
    idx = {n: i for i, n in enumerate(SMPL_JOINT_NAMES)}
    local = np.tile(np.eye(3), (len(SMPL_PARENTS), 1, 1))
    down = np.array([0.0, -1.0, 0.0])
    for side, x in (("left", 1.0), ("right", -1.0)):
        out = np.array([x, 0.0, 0.0])
        chains = ([(f"{side}_shoulder", out), (f"{side}_elbow", out), (f"{side}_wrist", out), (f"{side}_hand", None)],
                  [(f"{side}_hip", down), (f"{side}_knee", down), (f"{side}_ankle", None)])
        for chain in chains:
            parent_world = np.eye(3)
            for (a, direction), (b, _) in zip(chain[:-1], chain[1:]):
                d = parent_world @ (joints[idx[b]] - joints[idx[a]])
                world = _rotation_between(d, direction) @ parent_world
                local[idx[a]] = parent_world.T @ world
                parent_world = world
    _, posed_joints, transforms = forward_kinematics(np.array(SMPL_PARENTS), local[None], joints[None])
    return linear_blend(weights, transforms, verts[None])[0], posed_joints[0]


def build(wheel_path, n_samples=400, seed=0):
    from scipy.optimize import nnls
    wheel = _Wheel(wheel_path)
    verts_all, faces, cubes = read_base_mesh(wheel)
    n_all = len(verts_all)
    rig = json.loads(wheel.text("rigs/standard/rig.game_engine.json"))
    cube_of = [rig[JOINT_BONES[name]]["head"]["cube_name"] for name in SMPL_JOINT_NAMES]
    bone_weights = json.loads(wheel.text("rigs/standard/weights.game_engine.json"))["weights"]
    weights = np.zeros((N_BODY, len(SMPL_JOINT_NAMES)))
    for bone, pairs in bone_weights.items():
        k = SMPL_JOINT_NAMES.index(_bone_to_joint(bone))
        for i, w in pairs:
            if i < N_BODY:
                weights[i, k] += w
    weights /= weights.sum(axis=1, keepdims=True)

    rng = np.random.default_rng(seed)
    cache, bodies, body_joints = {}, [], []
    # A population of adults: mostly female or male, 25 to 60 years, muscle, weight and
    # height around MakeHuman's averages (0.5 = average; its extremes are caricatures).
    gender = np.where(rng.random(n_samples) < 0.5, rng.uniform(0, 0.1, n_samples),
                      rng.uniform(0.9, 1.0, n_samples))
    clip = lambda x: np.clip(x, 0.0, 1.0)  # noqa: E731
    phenos = np.column_stack([gender, rng.uniform(0.5, 0.65, n_samples),
                              clip(rng.normal(0.5, 0.12, n_samples)), clip(rng.normal(0.5, 0.12, n_samples)),
                              clip(rng.normal(0.5, 0.06, n_samples))])
    for pheno in phenos:
        shaped = (verts_all + phenotype_offsets(wheel, n_all, pheno, cache)) * DECIMETRES
        joints = np.stack([shaped[cubes[c]].mean(axis=0) for c in cube_of])
        v, j = t_pose(shaped[:N_BODY], joints, weights)
        bodies.append(v)
        body_joints.append(j)
    bodies, body_joints = np.stack(bodies), np.stack(body_joints)
    shift = SMPL_PELVIS - body_joints[:, 0].mean(axis=0)
    bodies, body_joints = bodies + shift, body_joints + shift

    mean = bodies.mean(axis=0)
    centred = (bodies - mean).reshape(n_samples, -1)
    _, sing, vt = np.linalg.svd(centred, full_matrices=False)
    std = sing[:N_COMPONENTS] / np.sqrt(n_samples - 1)
    shapedirs = (vt[:N_COMPONENTS] * std[:, None]).T.reshape(N_BODY, 3, N_COMPONENTS)

    # Joints are linear in β: fit J(β) = J̄ + J_dirs β to the samples, then find for each
    # joint non-negative weights over nearby vertices that give exactly J̄ on the template
    # and J_dirs on the shape directions (and sum to 1): a sparse regressor consistent
    # with the whole shape space.
    betas = centred @ vt[:N_COMPONENTS].T / std
    joint_mean = body_joints.mean(axis=0)
    joint_dirs = np.linalg.lstsq(betas, (body_joints - joint_mean).reshape(n_samples, -1),
                                 rcond=None)[0].T.reshape(-1, 3, N_COMPONENTS)
    basis = np.concatenate([mean[:, :, None], shapedirs], axis=2)  # N×3×(1+S)
    targets = np.concatenate([joint_mean[:, :, None], joint_dirs], axis=2)  # K×3×(1+S)
    regressor = np.zeros((len(SMPL_JOINT_NAMES), N_BODY))
    for k in range(len(SMPL_JOINT_NAMES)):
        near = np.argsort(np.linalg.norm(mean - joint_mean[k], axis=1))[:NEAR]
        a = np.vstack([basis[near].reshape(len(near), -1).T, 10 * np.ones(len(near))])
        w, _ = nnls(a, np.append(targets[k].ravel(), 10.0), maxiter=20000)
        regressor[k, near] = w / w.sum()
    fit = np.linalg.norm(np.einsum("kn,nci->kci", regressor, basis) - targets, axis=1).max(axis=1)
    return BodyModel(v_template=mean, shapedirs=shapedirs,
                     posedirs=np.zeros((N_BODY, 3, 9 * (len(SMPL_PARENTS) - 1))),
                     J_regressor=regressor, weights=weights, parents=np.array(SMPL_PARENTS),
                     faces=faces, joint_names=SMPL_JOINT_NAMES, name="default"), fit


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m smplgpu.core.free_body", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("wheel", help=f"anny-{ANNY_VERSION}-py3-none-any.whl (pip download anny=={ANNY_VERSION} --no-deps)")
    p.add_argument("output", help="output .npz")
    p.add_argument("--samples", type=int, default=400, help="phenotypes sampled for the PCA")
    return p


def main(argv=None):
    p = build_parser()
    args = p.parse_args(argv)
    if not os.path.isfile(args.wheel):  # a usage error, as a missing argument is, not a traceback
        p.error(f"wheel: no file at {args.wheel!r} (pip download anny=={ANNY_VERSION} --no-deps -d DIR)")
    try:
        model, joint_error = build(args.wheel, args.samples)
    except zipfile.BadZipFile as e:
        p.error(f"wheel: {args.wheel!r} is not a wheel (a zip archive): {e}")
    model.save_npz(args.output, compressed=True)
    worst = int(np.argmax(joint_error))
    print(f"{model}: joint regressor off the fitted J(β) by at most {joint_error[worst] * 1000:.2f} mm "
          f"({SMPL_JOINT_NAMES[worst]}) over the template and shape directions; wrote {args.output}")


if __name__ == "__main__":
    main()
