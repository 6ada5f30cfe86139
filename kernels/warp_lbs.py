"""Warp kernels: forward kinematics (the terms of each joint a thread, then the chain a
thread per body), the shape + pose blend as one tiled GEMM, then sparse LBS a thread per
vertex. Sizes come from array shapes, so one compiled module serves every model.

Model data may stack M models of one topology, model first (J_template M·K, v_template
M·N, blend M·F rows, ...); each body then names its model, and the GEMM's row tiles are
of one model each (bodies sorted by model, each model's group padded to whole tiles),
so a tile reads one model's blend rows. With one model the tables are empty and every
kernel reads model 0, as it always did.

Precision modes of the blend GEMM (the template is added in fp32 outside it in every
mode): "fp32", one fp32 product (FMA, no tensor cores); "tf32" one TF32 tensor-core
product; "fp16"/"bf16" operands stored in that type. All accumulate in fp32. (Three
TF32 products on hi/lo splits give fp32 accuracy on tensor cores, but ran slower than the
fp32 product: the kernel is not bound by its GEMM; bench/RESULTS.md.)"""
import functools
from typing import Any

import warp as wp

wp.set_module_options({"enable_backward": False})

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




@wp.kernel
def joint_terms(
    rotations: wp.array2d(dtype=wp.mat33),  # B×K, read when pose_is_matrix != 0
    axis_angle: wp.array2d(dtype=wp.vec3),  # B×K, read otherwise
    pose_is_matrix: int,
    betas: wp.array2d(dtype=float),  # B×n, or 1×n when shared_betas != 0
    shared_betas: int,
    J_template: wp.array(dtype=wp.vec3),  # M·K
    J_shapedirs: wp.array2d(dtype=wp.vec3),  # M·K×S
    model_index: wp.array(dtype=int),  # B: each body's model; empty: one model
    feature_row: wp.array(dtype=int),  # B: each body's row of features; empty: row b
    n_pose: int,  # pose feature columns: 9(K-1), or 0 when the pose blend is skipped
    local_R: wp.array2d(dtype=wp.mat33),  # out K×B: each joint's rotation
    rest: wp.array2d(dtype=wp.vec3),  # out K×B: rest joints of this body's shape
    features: wp.array2d(dtype=Any),  # out rows×F: [R_k - I for k >= 1 | betas | 0...]
):
    # thread per (joint, body), body fastest: everything that does not wait for the
    # parent, so the chain below is left with a few loads and products a joint; the
    # scratch is joint-major so that the chain's threads (one a body) read it coalesced
    k, b = wp.tid()
    row = b * (1 - shared_betas)
    first_joint = int(0)  # of the body's model in the stacked joint data
    if model_index.shape[0] > 0:
        first_joint = model_index[b] * local_R.shape[0]
    f = b
    if feature_row.shape[0] > 0:
        f = feature_row[b]
    R = wp.identity(n=3, dtype=float)
    if pose_is_matrix != 0:
        R = rotations[b, k]
    else:
        R = rodrigues(axis_angle[b, k])
    local_R[k, b] = R
    rest[k, b] = rest_joint(J_template, J_shapedirs, betas, row, first_joint + k)
    if k >= 1 and n_pose > 0:
        for r in range(3):
            for c in range(3):
                identity = float(0.0)
                if r == c:
                    identity = 1.0
                features[f, (k - 1) * 9 + r * 3 + c] = features.dtype(R[r, c] - identity)
    else:  # the GEMM's left operand beyond the pose features: betas, then zeros to F
        for c in range(n_pose, features.shape[1]):
            value = float(0.0)
            if c < n_pose + betas.shape[1]:
                value = betas[row, c - n_pose]
            features[f, c] = features.dtype(value)


@wp.kernel(module="unique")  # its own module: launched with its own block size
def chain(
    local_R: wp.array2d(dtype=wp.mat33),  # K×B, from joint_terms
    rest: wp.array2d(dtype=wp.vec3),  # K×B, from joint_terms
    parents: wp.array(dtype=int),  # K, parent < child
    trans: wp.array(dtype=wp.vec3),  # B
    world_R: wp.array2d(dtype=wp.mat33),  # scratch K×B: world rotations
    world_t: wp.array2d(dtype=wp.vec3),  # scratch K×B: world joint positions
    transforms: wp.array2d(dtype=mat34),  # out B×K: [R | g - R j]
    joints: wp.array2d(dtype=wp.vec3),  # out B×K
):
    # thread per body: the chain runs in joint order, parents already done; parents
    # are read back from joint-major scratch (coalesced across the warp's bodies), the
    # body-major outputs are only written
    b = wp.tid()
    for k in range(parents.shape[0]):
        R = local_R[k, b]
        j = rest[k, b]
        p = parents[k]
        g_R = R
        g_t = j
        if p >= 0:
            parent_R = world_R[p, b]
            g_R = parent_R @ R
            g_t = world_t[p, b] + parent_R @ (j - rest[p, b])
        world_R[k, b] = g_R
        world_t[k, b] = g_t
        t = g_t - g_R @ j
        transforms[b, k] = mat34(g_R[0, 0], g_R[0, 1], g_R[0, 2], t[0],
                                 g_R[1, 0], g_R[1, 1], g_R[1, 2], t[1],
                                 g_R[2, 0], g_R[2, 1], g_R[2, 2], t[2])
        joints[b, k] = g_t + trans[b]


# threads per block of the chain: a thread is a body walking its joints one after another,
# so small blocks spread a batch over more SMs (in one large block the bodies' scattered
# stores of body-major transforms share one SM; measured in bench/RESULTS.md, H100
# 2026-12-15 15:39)
CHAIN_BLOCK_DIM = 32


# one compiled joint_terms per operand type (declared, so ahead-of-time compilation
# builds them all)
for _dtype in (wp.float32, wp.float16, wp.bfloat16):
    wp.overload(joint_terms, {"features": wp.array2d(dtype=_dtype)})


def blend_rows(n_pose: int, n_betas: int, tile_k: int) -> int:
    """Width of the skinning GEMM: pose features and betas, padded to whole K chunks;
    one chunk (of zeros) at least, for a model without pose blend called without betas."""
    return max(1, -(-(n_pose + n_betas) // tile_k)) * tile_k



@functools.cache
def blend_kernel(tile_rows: int, tile_cols: int, tile_k: int, precision: str = "fp32"):
    """The shape and pose blends of every body as one GEMM, offsets (B×C) = features
    (B×F) @ blend (F×C) with blend = [posedirs; shapedirs; 0] and columns x,y,z per
    vertex (C = 3N padded), on cuBLASDx through `wp.tile_matmul`, accumulated in fp32;
    launched with `wp.launch_tiled` over (row tiles, column tiles).

    Two passes, this GEMM then `skin`, outran one fused kernel (the GEMM and the
    skinning of a tile in one block): the fused kernel's small tiles saturated L1/shared
    memory and held its occupancy down (bench/RESULTS.md, "The skinning kernel on the GPU")."""
    operand = OPERAND_DTYPE[precision]
    tf32 = precision == "tf32"

    @wp.kernel(module="unique", module_options={"enable_backward": False})
    def blend_offsets(
        features: wp.array2d(dtype=operand),  # rows×F, rows padded to whole tiles
        blend: wp.array2d(dtype=operand),  # M·F×C, columns padded to whole tiles
        tile_model: wp.array(dtype=int),  # each row tile's model (-1: no bodies); empty: one model
        offsets: wp.array2d(dtype=float),  # out rows×C
    ):
        row_tile, col_tile, _lane = wp.tid()
        model = int(0)
        if tile_model.shape[0] > 0:
            model = tile_model[row_tile]
            if model < 0:  # a tile beyond the bodies (the grid fits any split): the block returns
                return
        r0 = model * features.shape[1]  # the model's first blend row
        acc = wp.tile_zeros(shape=(tile_rows, tile_cols), dtype=float)
        for k0 in range(0, features.shape[1], tile_k):
            a = wp.tile_load(features, shape=(tile_rows, tile_k), offset=(row_tile * tile_rows, k0),
                             storage="shared")
            d = wp.tile_load(blend, shape=(tile_k, tile_cols), offset=(r0 + k0, col_tile * tile_cols),
                             storage="shared")
            if wp.static(tf32):
                wp.tile_matmul(a, d, acc, precision="tf32")
            else:
                wp.tile_matmul(a, d, acc)
        wp.tile_store(offsets, acc, offset=(row_tile * tile_rows, col_tile * tile_cols))

    return blend_offsets


@wp.kernel
def skin(
    offsets: wp.array2d(dtype=float),  # rows×C, from blend_offsets
    v_template: wp.array(dtype=wp.vec3),  # M·N
    skin_joints: wp.array2d(dtype=int),  # M·N×T
    skin_weights: wp.array2d(dtype=float),  # M·N×T
    transforms: wp.array2d(dtype=mat34),  # B×K
    trans: wp.array(dtype=wp.vec3),  # B
    model_index: wp.array(dtype=int),  # B: each body's model; empty: one model
    feature_row: wp.array(dtype=int),  # B: each body's row of offsets; empty: row b
    vertices: wp.array2d(dtype=Any),  # out B×N, vec3 or vec3h
):
    # thread per (body, vertex), vertex fastest: neighbouring threads read and write
    # neighbouring vertices; the template is added in fp32 in every precision mode
    b, v = wp.tid()
    row = b
    mv = v  # the vertex in the stacked model data
    if model_index.shape[0] > 0:
        row = feature_row[b]
        mv = model_index[b] * vertices.shape[1] + v
    t = v_template[mv]
    x = offsets[row, 3 * v] + t[0]
    y = offsets[row, 3 * v + 1] + t[1]
    z = offsets[row, 3 * v + 2] + t[2]
    out = wp.vec3(0.0)
    for s in range(skin_joints.shape[1]):
        M = transforms[b, skin_joints[mv, s]]
        out += skin_weights[mv, s] * wp.vec3(
            M[0, 0] * x + M[0, 1] * y + M[0, 2] * z + M[0, 3],
            M[1, 0] * x + M[1, 1] * y + M[1, 2] * z + M[1, 3],
            M[2, 0] * x + M[2, 1] * y + M[2, 2] * z + M[2, 3])
    vertices[b, v] = vertices.dtype(out + trans[b])


for _vec in (wp.vec3, wp.vec3h):
    wp.overload(skin, {"vertices": wp.array2d(dtype=_vec)})


# (rows, columns, K chunk) per block and threads per block of the blend GEMM: the
# fastest of bench/skin_tiles.py's shapes on an H100 at batch 16384 (bench/RESULTS.md)
SKIN_TILE = (128, 64, 32)
SKIN_BLOCK_DIM = 128
# batches of at most this many bodies (one model, fp32) run the GEMM in tiles this tall: a
# 128-row tile at batch 1 multiplies 127 rows of zeros, and the call's latency waits for it
SMALL_BATCH_ROWS = 16


@wp.func
def out_of_range(x: wp.array(dtype=float), i: int, limit: float) -> bool:
    # NaN fails the comparison too
    return i < x.shape[0] and not (wp.abs(x[i]) <= limit)


@wp.kernel
def count_nonfinite(pose: wp.array(dtype=float), betas: wp.array(dtype=float), trans: wp.array(dtype=float),
                    limits: wp.vec3, counts: wp.array(dtype=int)):
    # thread per element of the largest input, the three inputs in one launch (the
    # check is on the latency path of every checked call); counts: pose, betas, trans
    i = wp.tid()
    if out_of_range(pose, i, limits[0]):
        wp.atomic_add(counts, 0, 1)
    if out_of_range(betas, i, limits[1]):
        wp.atomic_add(counts, 1, 1)
    if out_of_range(trans, i, limits[2]):
        wp.atomic_add(counts, 2, 1)
