"""Shape training: registrations pose-normalised exactly (their rest meshes under the
learned pose model) and the shape space (T̄, 𝒮) as the PCA of rest meshes."""
from __future__ import annotations

import numpy as np

from ..core.model import BodyModel
from .data import RegistrationChunk, blend_per_vertex, chunk_slices, rotate_per_vertex


def pose_normalise(model: BodyModel, vertices, rot, trans):
    """T_j = argmin_T ‖W(T + B_P(θ_j), 𝒥T, θ_j, 𝒲) + trans_j − V_j‖²: exact (the map is
    square and invertible): per vertex T = A⁻¹(y − 𝒲 C z) with the rest joints z = 𝒥T
    from (I + 𝒥A⁻¹𝒲C) z = 𝒥A⁻¹y, 3K unknowns. vertices B×N×3, rot B×K×3×3, trans B×3;
    returns B×N×3."""
    w = model.weights.astype(np.float64)
    reg = model.J_regressor.astype(np.float64)
    posedirs = model.posedirs.astype(np.float64).reshape(-1, model.n_pose_features)
    support = np.flatnonzero(np.abs(reg).sum(0))
    vertices = np.asarray(vertices, np.float64)
    k = model.n_joints
    out = np.empty_like(vertices)
    for sl in chunk_slices(len(rot), vertices.shape[1], k):
        c = RegistrationChunk(model.parents, w, rot[sl], trans[sl], vertices[sl], np.zeros(len(rot[sl]), np.int64))
        b, n = c.offset.shape[:2]
        inv = np.linalg.inv(c.blend)  # b×N×3×3
        y = c.offset - rotate_per_vertex(c.blend, (c.feat @ posedirs.T).reshape(b, n, 3))
        ay = rotate_per_vertex(inv, y)
        # 𝒥 A⁻¹ (𝒲 ⊗ I): only the regressor's support vertices enter
        ri = np.einsum("kn,bnac,nl->bkalc", reg[:, support], inv[:, support], w[support],
                       optimize=True).reshape(b, 3 * k, 3 * k)
        rhs = np.einsum("kn,bnc->bkc", reg[:, support], ay[:, support]).reshape(b, -1, 1)
        z = np.linalg.solve(np.eye(3 * k) + ri @ c.jac, rhs)
        skin_t = blend_per_vertex(w, (c.jac @ z).reshape(b, k, 3))
        out[sl] = ay - rotate_per_vertex(inv, skin_t)
    return out


def principal_components(x, n: int, seed: int = 0):
    """(singular values n, right singular vectors n×D) of the centred rows x (R×D):
    a direct SVD when small, else a randomised range finder with power iterations
    (O(R·D·n) a pass), accurate to float64 round-off for the leading components."""
    rank = min(x.shape)
    width = n + 10
    if rank <= 4 * width:
        _, sing, vt = np.linalg.svd(x, full_matrices=False)
        return sing[:n], vt[:n]
    q = np.linalg.qr(x @ np.random.default_rng(seed).normal(size=(x.shape[1], width)))[0]
    for _ in range(6):
        q = np.linalg.qr(x @ np.linalg.qr(x.T @ q)[0])[0]
    _, sing, vt = np.linalg.svd(q.T @ x, full_matrices=False)
    return sing[:n], vt[:n]


def shape_space(rest_meshes, n_betas: int):
    """T̄ (N×3), 𝒮 (N×3×n, unit-variance betas) and the variance each component
    explains (fractions of the total), from pose-normalised meshes B×N×3."""
    b, n = rest_meshes.shape[:2]
    n_betas = min(n_betas, b - 1)
    if n_betas < 1:
        raise ValueError(f"shape training needs at least 2 rest meshes, got {b}")
    mean = rest_meshes.mean(0)
    centred = (rest_meshes - mean).reshape(b, -1)
    sing, vt = principal_components(centred, n_betas)
    std = sing / np.sqrt(b - 1)
    total = float((centred ** 2).sum())
    explained = (sing ** 2 / total) if total > 0 else np.zeros_like(sing)
    return mean, (vt * std[:, None]).T.reshape(n, 3, n_betas), explained
