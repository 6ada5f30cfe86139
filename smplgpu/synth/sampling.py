"""What `smplgpu synth` samples, in float64 NumPy: the specification that the kernels
(kernels/synth.cl, kernels/warp_synth.py) compute in float32, draw for draw. Every
number comes from smplgpu.counter_rng keyed by (seed, global sample index, draw)."""
from __future__ import annotations

import numpy as np

from ..core.rotations import axis_angle_from_matrix, rodrigues
from . import counter_rng as rng

D = rng.DRAWS
# the kernels' layout: a camera is CAMERA floats (focal, principal point 2, R row-major
# 9, t 3); VCHUNK vertices per work-item when projecting meshes
CAMERA = 15
VCHUNK = 256
# the camera: focal length per image size, principal point jitter, how much of the
# image the body fills, direction around it, jitter of the point looked at (metres)
FOCAL = (0.8, 1.8)
CENTER_JITTER = 0.02
FILL = (0.4, 0.85)
ELEVATION = (np.radians(-10.0), np.radians(35.0))
LOOK_JITTER = 0.05
FLESH = 0.25  # metres of body beyond the outermost joint
PLACEMENT = 2.0  # bodies stand in [-2, 2] m × [-2, 2] m
# the same numbers for the kernels
KERNEL_CONSTANTS = {"FOCAL_LO": FOCAL[0], "FOCAL_HI": FOCAL[1], "CENTER_JITTER": CENTER_JITTER,
                    "FILL_LO": FILL[0], "FILL_HI": FILL[1], "ELEVATION_LO": ELEVATION[0],
                    "ELEVATION_HI": ELEVATION[1], "LOOK_JITTER": LOOK_JITTER, "FLESH": FLESH,
                    "PLACEMENT": PLACEMENT}


def sample_bodies(seed, index, bank_pose, bank_height, n_betas):
    """(pose n×3K, betas n×n_betas, trans n×3) for global sample indices `index` (n):
    a frame of the bank (pose F×3K axis-angle, pelvis height F), turned by a random yaw
    about the vertical (composed with its root rotation), placed on the ground."""
    frame = rng.below(seed, index, D["frame"], len(bank_pose))
    pose = np.array(bank_pose[frame], np.float64)
    yaw = rng.uniform(seed, index, D["yaw"], -np.pi, np.pi)
    turn = rodrigues(np.stack([np.zeros_like(yaw), yaw, np.zeros_like(yaw)], 1))
    pose[:, :3] = axis_angle_from_matrix(turn @ rodrigues(pose[:, :3]))
    trans = np.stack([rng.uniform(seed, index, D["x"], -PLACEMENT, PLACEMENT), bank_height[frame],
                      rng.uniform(seed, index, D["z"], -PLACEMENT, PLACEMENT)], 1)
    draws = D["betas"] + 2 * np.arange(n_betas)
    betas = rng.normal(seed, np.asarray(index)[:, None], draws[None])
    return pose, betas.reshape(len(frame), n_betas), trans


def sample_cameras(seed, index, joints, image_size):
    """Cameras (OpenCV: x right, y down, z forward) that keep each body in view: a
    random direction around it, a random focal length and a distance that makes the
    body fill 40-85% of the image. Returns focal (n), center (n×2, the principal
    point), R (n×3×3, rows: camera axes in the world) and t (n×3)."""
    width, height = image_size
    u = lambda name, lo, hi: rng.uniform(seed, index, D[name], lo, hi)  # noqa: E731
    focal = u("focal", *FOCAL) * max(width, height)
    center = np.stack([width * (0.5 + u("cx", -CENTER_JITTER, CENTER_JITTER)),
                       height * (0.5 + u("cy", -CENTER_JITTER, CENTER_JITTER))], 1)
    mid = 0.5 * (joints.min(axis=1) + joints.max(axis=1))
    radius = np.linalg.norm(joints - mid[:, None], axis=2).max(axis=1) + FLESH
    distance = focal * radius / (0.5 * min(width, height) * u("fill", *FILL))
    azimuth, elevation = u("azimuth", -np.pi, np.pi), u("elevation", *ELEVATION)
    eye = mid + distance[:, None] * np.stack(
        [np.sin(azimuth) * np.cos(elevation), np.sin(elevation), np.cos(azimuth) * np.cos(elevation)], 1)
    look = np.stack([rng.normal(seed, index, D["look"] + 2 * c) for c in range(3)], 1)
    forward = mid + LOOK_JITTER * look - eye
    forward /= np.linalg.norm(forward, axis=1, keepdims=True)
    right = np.cross(forward, [0.0, 1.0, 0.0])
    right /= np.linalg.norm(right, axis=1, keepdims=True)
    down = np.cross(forward, right)
    cam_R = np.stack([right, down, forward], axis=1)
    return focal, center, cam_R, -np.einsum("nij,nj->ni", cam_R, eye)


def intrinsics(focal, center):
    """n×3×3 camera matrices K from focal lengths (n) and principal points (n×2)."""
    cam_K = np.zeros((len(focal), 3, 3), np.asarray(focal).dtype)
    cam_K[:, 0, 0] = cam_K[:, 1, 1] = focal
    cam_K[:, :2, 2] = center
    cam_K[:, 2, 2] = 1
    return cam_K


def project(points, focal, center, cam_R, cam_t):
    """n×P×3 world points to n×P×2 pixels."""
    cam = np.einsum("nij,npj->npi", cam_R, points) + cam_t[:, None]
    return focal[:, None, None] * cam[..., :2] / cam[..., 2:] + center[:, None]


def bbox(points2d):
    """n×4 pixel boxes (x_min, y_min, x_max, y_max) of n×P×2 pixels."""
    return np.concatenate([points2d.min(axis=1), points2d.max(axis=1)], axis=1)


def shard_files(seed, shard, n_files, count):
    """Indices (sorted) of the `count` motion files shard `shard` draws its frames
    from: those with the smallest hashes, so the choice is without replacement."""
    keys = rng.bits(seed, shard, rng.FILES + np.arange(n_files))
    return np.sort(np.argsort(keys, kind="stable")[:min(count, n_files)])


def genders(seed, index, choices):
    """The gender of each sample: a code, an index into `choices`."""
    return rng.below(seed, index, D["gender"], len(choices))
