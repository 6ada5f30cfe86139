"""The float64 primitives of the model that the reference, the fit and the training
share (NumPy, loops over joints allowed): the pose feature, world rotations, forward
kinematics and linear blend skinning."""
from __future__ import annotations

import numpy as np


def pose_feature(rot):
    """B×9(K−1): (R_k − I) row-major for joints 1..K−1, the pose blend shapes' input."""
    return (rot[:, 1:] - np.eye(3)).reshape(len(rot), -1)


def world_rotations(parents, rot):
    """B×K×3×3 world rotations of B×K×3×3 local ones (parents precede children)."""
    world = rot.copy()
    for j in range(1, len(parents)):
        world[:, j] = world[:, parents[j]] @ rot[:, j]
    return world


def forward_kinematics(parents, rot, rest_joints):
    """World rotations B×K×3×3, joint positions B×K×3 and skinning transforms B×K×3×4
    ([R | t] with the rest pose removed: G'_k x = R_k (x - j_k) + g_k)."""
    b, k = rot.shape[:2]
    world_rot = np.zeros((b, k, 3, 3))
    world_pos = np.zeros((b, k, 3))
    for j in range(k):
        p = parents[j]
        if p < 0:
            world_rot[:, j], world_pos[:, j] = rot[:, j], rest_joints[:, j]
        else:
            offset = rest_joints[:, j] - rest_joints[:, p]
            world_rot[:, j] = world_rot[:, p] @ rot[:, j]
            world_pos[:, j] = world_pos[:, p] + np.einsum("bij,bj->bi", world_rot[:, p], offset)
    skin_t = world_pos - np.einsum("bkij,bkj->bki", world_rot, rest_joints)
    return world_rot, world_pos, np.concatenate([world_rot, skin_t[..., None]], axis=-1)


def linear_blend(weights, transforms, vertices):
    """Σ_k w_ik G'_k v_i for B×N×3 vertices, N×K weights and B×K×3×4 transforms."""
    blend = np.einsum("vk,bkij->bvij", weights, transforms, optimize=True)
    return np.einsum("bvij,bvj->bvi", blend[..., :3], vertices) + blend[..., 3]
