"""Rotation conversions (NumPy, float64): axis-angle, quaternions, slerp, matrices."""
import numpy as np


def rodrigues(axis_angle: np.ndarray) -> np.ndarray:
    """...×3 axis-angle to ...×3×3 rotation matrices, exact at and near zero angle."""
    w = np.asarray(axis_angle, dtype=np.float64)
    theta = np.linalg.norm(w, axis=-1)[..., None, None]
    # sin(θ)/θ and (1 - cos θ)/θ² = 2 sin²(θ/2)/θ², with their limits at θ = 0
    a = np.sinc(theta / np.pi)
    b = 0.5 * np.sinc(theta / (2 * np.pi)) ** 2
    x, y, z = w[..., 0], w[..., 1], w[..., 2]
    zero = np.zeros_like(x)
    skew = np.stack([zero, -z, y, z, zero, -x, -y, x, zero], axis=-1).reshape(w.shape[:-1] + (3, 3))
    return np.eye(3) + a * skew + b * (skew @ skew)


def quat_from_axis_angle(aa):
    """...×3 axis-angle to ...×4 unit quaternions (w, x, y, z)."""
    theta = np.linalg.norm(aa, axis=-1, keepdims=True)
    half = 0.5 * theta
    scale = 0.5 * np.sinc(half / np.pi)  # sin(θ/2)/θ, 1/2 at θ = 0
    return np.concatenate([np.cos(half), aa * scale], axis=-1)


def axis_angle_from_quat(q):
    """...×4 quaternions (w, x, y, z) to axis-angle with angle in [0, π]."""
    q = q * np.where(q[..., :1] < 0, -1.0, 1.0)  # w >= 0: angle in [0, π]
    s = np.linalg.norm(q[..., 1:], axis=-1, keepdims=True)
    angle = 2 * np.arctan2(s, q[..., :1])
    # angle / sin(angle/2), with its limit 2 as s -> 0
    factor = np.where(s > 1e-12, angle / np.maximum(s, 1e-12), 2.0)
    return q[..., 1:] * factor


def slerp(q0, q1, t):
    """Spherical interpolation along the shorter arc; t broadcasts against ...×1."""
    dot = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)  # shorter arc
    dot = np.abs(dot).clip(max=1.0)
    omega = np.arccos(dot)
    so = np.sin(omega)
    small = so < 1e-8
    w0 = np.where(small, 1 - t, np.sin((1 - t) * omega) / np.where(small, 1, so))
    w1 = np.where(small, t, np.sin(t * omega) / np.where(small, 1, so))
    q = w0 * q0 + w1 * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def axis_angle_from_matrix(rot):
    """...×3×3 rotation matrices to axis-angle (through quaternions, stable near 0 and π)."""
    m = np.asarray(rot, dtype=np.float64)
    tr = np.trace(m, axis1=-2, axis2=-1)
    # Shepperd's method: build from the largest of 4 candidate components
    cand = np.stack([1 + tr, 1 + 2 * m[..., 0, 0] - tr, 1 + 2 * m[..., 1, 1] - tr,
                     1 + 2 * m[..., 2, 2] - tr], axis=-1)
    best = np.argmax(cand, axis=-1)[..., None]
    s = np.sqrt(np.maximum(np.take_along_axis(cand, best, -1), 1e-300))  # 2|q_best|
    w = np.stack([cand[..., 0], m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0],
                  m[..., 1, 0] - m[..., 0, 1]], axis=-1)
    x = np.stack([m[..., 2, 1] - m[..., 1, 2], cand[..., 1], m[..., 0, 1] + m[..., 1, 0],
                  m[..., 0, 2] + m[..., 2, 0]], axis=-1)
    y = np.stack([m[..., 0, 2] - m[..., 2, 0], m[..., 0, 1] + m[..., 1, 0], cand[..., 2],
                  m[..., 1, 2] + m[..., 2, 1]], axis=-1)
    z = np.stack([m[..., 1, 0] - m[..., 0, 1], m[..., 0, 2] + m[..., 2, 0],
                  m[..., 1, 2] + m[..., 2, 1], cand[..., 3]], axis=-1)
    rows = np.stack([w, x, y, z], axis=-2)  # ...×4 candidates×4 components
    q = np.take_along_axis(rows, best[..., None], axis=-2)[..., 0, :] / (2 * s)
    return axis_angle_from_quat(q)


__all__ = ["rodrigues", "quat_from_axis_angle", "axis_angle_from_quat", "slerp", "axis_angle_from_matrix"]
