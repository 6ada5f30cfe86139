"""Warp kernels: forward kinematics (a thread per body) and fused shape blend + pose
blend + sparse LBS (a block per tile of bodies and vertices). Sizes come from array
shapes, so one compiled module serves every model.

Precision modes of the blend GEMM (the template is added in fp32 outside it in every
mode): "fp32", three TF32 tensor-core products on hi/lo splits of both operands (hi
exact in TF32, lo the rest: a·b ≈ ah·bh + ah·bl + al·bh); "tf32" one TF32 product;
"fp16"/"bf16" operands stored in that type. All accumulate in fp32."""
import functools
from typing import Any

import warp as wp

# fuse_fp off: the TF32 split below must not be contracted into an FMA, which would
# compute x·8192 exactly instead of rounding x·8193 and leave hi inexact in TF32
wp.set_module_options({"enable_backward": False, "fuse_fp": False})

PRECISIONS = ("fp32", "tf32", "fp16", "bf16")
# the GEMM operands' storage type per mode
OPERAND_DTYPE = {"fp32": wp.float32, "tf32": wp.float32, "fp16": wp.float16, "bf16": wp.bfloat16}

mat34 = wp.types.matrix(shape=(3, 4), dtype=wp.float32)


@wp.func
def rodrigues(w: wp.vec3) -> wp.mat33:
    """Axis-angle to rotation; the series below 1e-4 rad keeps it exact at zero."""
    theta = wp.length(w)
    a = float(1.0)
    b = float(0.5)
    if theta < 1.0e-4:
        a = 1.0 - theta * theta / 6.0
        b = 0.5 - theta * theta / 24.0
    else:
        a = wp.sin(theta) / theta
        s = wp.sin(0.5 * theta) / theta
        b = 2.0 * s * s  # (1 - cos θ)/θ² without cancellation
    k = wp.skew(w)
    return wp.identity(n=3, dtype=float) + a * k + b * (k @ k)


@wp.func
def rest_joint(J_template: wp.array(dtype=wp.vec3), J_shapedirs: wp.array2d(dtype=wp.vec3),
               betas: wp.array2d(dtype=float), row: int, k: int) -> wp.vec3:
    j = J_template[k]
    for s in range(betas.shape[1]):
        j += J_shapedirs[k, s] * betas[row, s]
    return j


@wp.func
def store_feature(hi: wp.array2d(dtype=Any), lo: wp.array2d(dtype=Any), b: int, c: int, value: float):
    """features[b, c] = value in the operand type; with a lo array (fp32 mode) as
    hi + lo, hi rounded to TF32's 11 significant bits by Veltkamp's split (2^13 + 1)."""
    if lo.shape[0] > 0:
        scaled = value * 8193.0
        high = scaled - (scaled - value)
        hi[b, c] = hi.dtype(high)
        lo[b, c] = lo.dtype(value - high)
    else:
        hi[b, c] = hi.dtype(value)


@wp.kernel
def forward_kinematics(
    rotations: wp.array2d(dtype=wp.mat33),  # B×K, read when pose_is_matrix != 0
    axis_angle: wp.array2d(dtype=wp.vec3),  # B×K, read otherwise
    pose_is_matrix: int,
    betas: wp.array2d(dtype=float),  # B×n, or 1×n when shared_betas != 0
    shared_betas: int,
    trans: wp.array(dtype=wp.vec3),  # B
    J_template: wp.array(dtype=wp.vec3),  # K
    J_shapedirs: wp.array2d(dtype=wp.vec3),  # K×S
    parents: wp.array(dtype=int),  # K, parent < child
    n_pose: int,  # pose feature columns: 9(K-1), or 0 when the pose blend is skipped
    transforms: wp.array2d(dtype=mat34),  # out B×K: [R | g - R j]
    joints: wp.array2d(dtype=wp.vec3),  # out B×K
    features: wp.array2d(dtype=Any),  # out B×F: [R_k - I for k >= 1 | betas | 0...]
    features_lo: wp.array2d(dtype=Any),  # out B×F, the TF32 residual (fp32 mode), else 0×0
):
    # thread per body: the chain runs in joint order, parents already done
    b = wp.tid()
    row = b * (1 - shared_betas)
    # the skinning GEMM's left operand beyond the pose features: betas, then zeros up
    # to the padded width
    for c in range(n_pose, features.shape[1]):
        value = float(0.0)
        if c < n_pose + betas.shape[1]:
            value = betas[row, c - n_pose]
        store_feature(features, features_lo, b, c, value)
    for k in range(parents.shape[0]):
        R = wp.identity(n=3, dtype=float)
        if pose_is_matrix != 0:
            R = rotations[b, k]
        else:
            R = rodrigues(axis_angle[b, k])
        j = rest_joint(J_template, J_shapedirs, betas, row, k)
        p = parents[k]
        world_R = R
        world_t = j
        if p >= 0:
            parent = transforms[b, p]
            parent_R = wp.mat33(parent[0, 0], parent[0, 1], parent[0, 2],
                                parent[1, 0], parent[1, 1], parent[1, 2],
                                parent[2, 0], parent[2, 1], parent[2, 2])
            offset = j - rest_joint(J_template, J_shapedirs, betas, row, p)
            world_R = parent_R @ R
            world_t = joints[b, p] + parent_R @ offset
            if n_pose > 0:
                for r in range(3):
                    for c in range(3):
                        identity = float(0.0)
                        if r == c:
                            identity = 1.0
                        store_feature(features, features_lo, b, (k - 1) * 9 + r * 3 + c, R[r, c] - identity)
        t = world_t - world_R @ j
        transforms[b, k] = mat34(world_R[0, 0], world_R[0, 1], world_R[0, 2], t[0],
                                 world_R[1, 0], world_R[1, 1], world_R[1, 2], t[1],
                                 world_R[2, 0], world_R[2, 1], world_R[2, 2], t[2])
        joints[b, k] = world_t
    for k in range(parents.shape[0]):
        joints[b, k] = joints[b, k] + trans[b]


# one compiled forward_kinematics per operand type (declared, so ahead-of-time
# compilation builds them all)
for _dtype in (wp.float32, wp.float16, wp.bfloat16):
    wp.overload(forward_kinematics, {"features": wp.array2d(dtype=_dtype),
                                     "features_lo": wp.array2d(dtype=_dtype)})


def blend_rows(n_pose: int, n_betas: int, tile_k: int) -> int:
    """Width of the skinning GEMM: pose features and betas, padded to whole K chunks."""
    return -(-(n_pose + n_betas) // tile_k) * tile_k


def tf32_split(x):
    """float32 NumPy x as (hi, lo): hi rounded to TF32 (10 stored mantissa bits), lo =
    x - hi exactly; the host-side twin of store_feature."""
    import numpy as np
    bits = np.ascontiguousarray(x, dtype=np.float32).view(np.uint32)
    hi = ((bits + np.uint32(0x1000)) & np.uint32(0xFFFFE000)).view(np.float32)
    return hi, (x - hi).astype(np.float32)


@functools.cache
def skin_kernel(tile_bodies: int, tile_verts: int, tile_k: int, precision: str = "fp32",
                vertex_dtype: str = "float32"):
    """The fused skinning kernel for one tile shape, precision mode and vertex type,
    launched with `wp.launch_tiled` over (vertex tiles, body tiles).

    Shape and pose blend are one GEMM per block, features (B×F) @ blend (F×3N), with
    blend = [posedirs; shapedirs; 0] and columns x,y,z per vertex, so the blend offsets
    come out of cuBLASDx in shared memory (fp32); each thread then adds the template
    in fp32, skins vertices of that tile with their joints and writes only the final
    vertex, as float32 or float16."""
    tile_cols = 3 * tile_verts
    operand = OPERAND_DTYPE[precision]
    split = precision == "fp32"
    tf32 = precision == "tf32"
    out_vec = wp.vec3 if vertex_dtype == "float32" else wp.vec3h

    @wp.kernel(module="unique", module_options={"enable_backward": False, "fuse_fp": True})
    def skin_vertices(
        features: wp.array2d(dtype=operand),  # B×F, from forward_kinematics
        features_lo: wp.array2d(dtype=operand),  # B×F TF32 residual (fp32 mode), else 0×0
        blend: wp.array2d(dtype=operand),  # F×3N
        blend_lo: wp.array2d(dtype=operand),  # F×3N TF32 residual (fp32 mode), else 0×0
        v_template: wp.array(dtype=wp.vec3),  # N
        skin_joints: wp.array2d(dtype=int),  # N×T
        skin_weights: wp.array2d(dtype=float),  # N×T
        transforms: wp.array2d(dtype=mat34),  # B×K
        trans: wp.array(dtype=wp.vec3),  # B
        vertices: wp.array2d(dtype=out_vec),  # out B×N
    ):
        vertex_tile, body_tile, lane = wp.tid()
        b0 = body_tile * tile_bodies
        v0 = vertex_tile * tile_verts
        rest = wp.tile_zeros(shape=(tile_bodies, tile_cols), dtype=float, storage="shared")
        for k0 in range(0, features.shape[1], tile_k):
            a = wp.tile_load(features, shape=(tile_bodies, tile_k), offset=(b0, k0), storage="shared")
            d = wp.tile_load(blend, shape=(tile_k, tile_cols), offset=(k0, 3 * v0), storage="shared")
            if wp.static(split):
                a_lo = wp.tile_load(features_lo, shape=(tile_bodies, tile_k), offset=(b0, k0), storage="shared")
                d_lo = wp.tile_load(blend_lo, shape=(tile_k, tile_cols), offset=(k0, 3 * v0), storage="shared")
                wp.tile_matmul(a_lo, d, rest, precision="tf32")
                wp.tile_matmul(a, d_lo, rest, precision="tf32")
                wp.tile_matmul(a, d, rest, precision="tf32")
            elif wp.static(tf32):
                wp.tile_matmul(a, d, rest, precision="tf32")
            else:
                wp.tile_matmul(a, d, rest)
        # vertex fastest across threads: neighbouring threads write neighbouring vertices
        for e in range(lane, tile_bodies * tile_verts, wp.block_dim()):
            i = e // tile_verts
            j = e - i * tile_verts
            b = b0 + i
            v = v0 + j
            if b < vertices.shape[0] and v < vertices.shape[1]:
                t = v_template[v]
                x = rest[i, 3 * j] + t[0]
                y = rest[i, 3 * j + 1] + t[1]
                z = rest[i, 3 * j + 2] + t[2]
                out = wp.vec3(0.0)
                for s in range(skin_joints.shape[1]):
                    M = transforms[b, skin_joints[v, s]]
                    out += skin_weights[v, s] * wp.vec3(
                        M[0, 0] * x + M[0, 1] * y + M[0, 2] * z + M[0, 3],
                        M[1, 0] * x + M[1, 1] * y + M[1, 2] * z + M[1, 3],
                        M[2, 0] * x + M[2, 1] * y + M[2, 2] * z + M[2, 3])
                vertices[b, v] = out_vec(out + trans[b])

    return skin_vertices


# (bodies, vertices, K chunk) per block and threads per block: the fastest of the shapes
# in bench/skin_tiles.py on an H100 at batch 16384 (bench/RESULTS.md); the spread was
# 1.21M to 1.39M bodies/s
SKIN_TILE = (64, 32, 16)
SKIN_BLOCK_DIM = 128


@wp.kernel
def count_nonfinite(x: wp.array(dtype=float), counts: wp.array(dtype=int), slot: int, limit: float):
    # thread per element; for checking device inputs (NaN fails the comparison too)
    i = wp.tid()
    if not (wp.abs(x[i]) <= limit):
        wp.atomic_add(counts, slot, 1)
