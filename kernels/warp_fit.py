"""Warp kernels of smplgpu.fit: the per-vertex passes (those of fit.cl) and the two
blend-shape GEMMs (which the OpenCL path runs on the host's BLAS), so a fit's meshes
stay on the device and only per-body moments and sums come back.

Layouts: rest, rho B×M vec3; turned (B_iᵀ ρ_i) Bp×3Mp scalars, the GEMMs' operand;
features Bp×Fp; dirs Fp×3Mp and dirs_t 3Mp×Fp (pose then shape blend shapes, zero
padding); Bp, Mp, Fp padded to whole tiles, so every tile load is in bounds. Per-frame
inputs (targets, vertex weights) hold every frame of the fit, and `first` is the
chunk's first frame among them."""
import functools

import warp as wp

from .warp_lbs import mat34

wp.set_module_options({"enable_backward": False})

# threads per body in fit_residual, each summing its own vertices (reduced after, in a
# fixed order, so reruns agree bit for bit)
LANES = wp.constant(256)
PARTIALS = 5  # Σρ (3), Σ|v - y|, max |v - y|


@wp.kernel
def fit_residual(
    rest: wp.array2d(dtype=wp.vec3),  # b×M rest vertices, blend shapes applied
    target: wp.array2d(dtype=wp.vec3),  # B×M
    weights: wp.array2d(dtype=float),  # B×M vertex weights ω
    transforms: wp.array2d(dtype=mat34),  # b×K [R | t]
    trans: wp.array(dtype=wp.vec3),  # b
    skin_joints: wp.array2d(dtype=int),  # M×T
    skin_weights: wp.array2d(dtype=float),  # M×T
    first: int,
    rho: wp.array2d(dtype=wp.vec3),  # out b×M: ω (v - y)
    turned: wp.array2d(dtype=float),  # out b×3Mp: B_iᵀ ρ_i (padding columns untouched)
    partial: wp.array3d(dtype=float),  # out b×LANES×PARTIALS
):
    # thread per (body, lane): vertices lane, lane + LANES, ..., so neighbouring threads
    # read neighbouring vertices
    b, lane = wp.tid()
    row = first + b
    t = trans[b]
    total = wp.vec3(0.0)
    dsum = float(0.0)
    dmax = float(0.0)
    for v in range(lane, rest.shape[1], LANES):
        B = mat34()
        for s in range(skin_joints.shape[1]):
            B += skin_weights[v, s] * transforms[b, skin_joints[v, s]]
        x = rest[b, v]
        p = wp.vec3(B[0, 0] * x[0] + B[0, 1] * x[1] + B[0, 2] * x[2] + B[0, 3],
                    B[1, 0] * x[0] + B[1, 1] * x[1] + B[1, 2] * x[2] + B[1, 3],
                    B[2, 0] * x[0] + B[2, 1] * x[1] + B[2, 2] * x[2] + B[2, 3]) + t
        d = p - target[row, v]
        dist = wp.length(d)
        r = weights[row, v] * d
        rho[b, v] = r
        turned[b, 3 * v] = B[0, 0] * r[0] + B[1, 0] * r[1] + B[2, 0] * r[2]
        turned[b, 3 * v + 1] = B[0, 1] * r[0] + B[1, 1] * r[1] + B[2, 1] * r[2]
        turned[b, 3 * v + 2] = B[0, 2] * r[0] + B[1, 2] * r[1] + B[2, 2] * r[2]
        total += r
        dsum += dist
        dmax = wp.max(dmax, dist)
    partial[b, lane, 0] = total[0]
    partial[b, lane, 1] = total[1]
    partial[b, lane, 2] = total[2]
    partial[b, lane, 3] = dsum
    partial[b, lane, 4] = dmax


@wp.kernel
def count_nonfinite(target: wp.array2d(dtype=wp.vec3), count: wp.array(dtype=int)):
    # thread per (frame, vertex): NaN or Inf counted (an integer atomic: any order gives
    # the same count)
    b, v = wp.tid()
    if not wp.isfinite(target[b, v]):
        wp.atomic_add(count, 0, 1)


@wp.kernel
def sum_partials(partial: wp.array3d(dtype=float), sums: wp.array2d(dtype=float)):
    # thread per body: the lanes' sums added and their maxima taken, lane by lane
    b = wp.tid()
    acc = wp.vec4(0.0)
    dmax = float(0.0)
    for lane in range(partial.shape[1]):
        acc += wp.vec4(partial[b, lane, 0], partial[b, lane, 1], partial[b, lane, 2], partial[b, lane, 3])
        dmax = wp.max(dmax, partial[b, lane, 4])
    for e in range(4):
        sums[b, e] = acc[e]
    sums[b, 4] = dmax


vec16 = wp.types.vector(length=16, dtype=float)


@functools.cache
def fit_moments_kernel(block_dim: int):
    """Moments over CSR rows per joint, launched with `wp.launch_tiled` over (bodies,
    joints) with `block_dim` threads: a block per body and joint, its threads reading
    neighbouring entries of the joint's row (vertices ascending, so neighbouring threads
    read nearby vertices of one body), then one block sum (a fixed order for a fixed
    block_dim, so reruns agree bit for bit)."""

    @wp.kernel(module="unique", module_options={"enable_backward": False})
    def fit_moments(
        rest: wp.array2d(dtype=wp.vec3),  # b×M
        vec: wp.array2d(dtype=wp.vec3),  # r: b×M (vec_first = 0) or B×M (vec_first = the chunk's)
        weights: wp.array2d(dtype=float),  # B×M
        scale_by_weight: int,
        row_start: wp.array(dtype=int),  # K+1, into vertex and coef
        vertex: wp.array(dtype=int),  # the joints' CSR rows, joint after joint
        coef: wp.array(dtype=float),
        vec_first: int,
        first: int,
        moments: wp.array3d(dtype=float),  # out b×K×16
    ):
        # over the row's vertices, Σ c s_i r_i x̂_iᵀ (12, row-major 3×4) and Σ c ω_i x̂_i
        # (4), x̂ = [rest; 1], s_i = ω_i when scale_by_weight else 1
        b, k, lane = wp.tid()
        acc = vec16()
        for e in range(row_start[k] + lane, row_start[k + 1], wp.block_dim()):
            v = vertex[e]
            x = rest[b, v]
            cw = coef[e] * weights[first + b, v]
            scale = coef[e]
            if scale_by_weight != 0:
                scale = cw
            r = vec[vec_first + b, v] * scale
            acc += vec16(r[0] * x[0], r[0] * x[1], r[0] * x[2], r[0],
                         r[1] * x[0], r[1] * x[1], r[1] * x[2], r[1],
                         r[2] * x[0], r[2] * x[1], r[2] * x[2], r[2],
                         cw * x[0], cw * x[1], cw * x[2], cw)
        total = wp.tile_sum(wp.tile(acc), axis=1)  # (16, block_dim) summed over the threads
        wp.tile_store(moments[b, k], total)

    return fit_moments


@wp.kernel
def sum_splits(partial: wp.array2d(dtype=float), first_column: int, out: wp.array2d(dtype=float)):
    # thread per (body, column from first_column): the splits of blend_transposed
    # (partial (splits·Bp)×Fp, split-major) added in order
    b, c = wp.tid()
    col = first_column + c
    acc = float(0.0)
    for s in range(partial.shape[0] // out.shape[0]):
        acc += partial[s * out.shape[0] + b, col]
    out[b, col] = acc


@functools.cache
def blend_rest_kernel(tile_bodies: int, tile_verts: int, tile_k: int):
    """Rest vertices with the blend shapes applied, features (Bp×Fp) @ dirs (Fp×3Mp) +
    template, launched with `wp.launch_tiled` over (vertex tiles, body tiles)."""
    tile_cols = 3 * tile_verts

    @wp.kernel(module="unique", module_options={"enable_backward": False})
    def blend_rest(
        features: wp.array2d(dtype=float),  # Bp×Fp
        dirs: wp.array2d(dtype=float),  # Fp×3Mp
        v_template: wp.array(dtype=wp.vec3),  # M
        rest: wp.array2d(dtype=wp.vec3),  # out b×M
    ):
        # block per (vertex tile, body tile): the tile's blend offsets in shared memory,
        # then the template added, vertex fastest across threads
        vertex_tile, body_tile, lane = wp.tid()
        b0 = body_tile * tile_bodies
        v0 = vertex_tile * tile_verts
        acc = wp.tile_zeros(shape=(tile_bodies, tile_cols), dtype=float, storage="shared")
        for k0 in range(0, features.shape[1], tile_k):
            a = wp.tile_load(features, shape=(tile_bodies, tile_k), offset=(b0, k0), storage="shared")
            d = wp.tile_load(dirs, shape=(tile_k, tile_cols), offset=(k0, 3 * v0), storage="shared")
            wp.tile_matmul(a, d, acc)
        for e in range(lane, tile_bodies * tile_verts, wp.block_dim()):
            i = e // tile_verts
            j = e - i * tile_verts
            b = b0 + i
            v = v0 + j
            if b < rest.shape[0] and v < rest.shape[1]:
                rest[b, v] = v_template[v] + wp.vec3(acc[i, 3 * j], acc[i, 3 * j + 1], acc[i, 3 * j + 2])

    return blend_rest


@functools.cache
def blend_transposed_kernel(tile_bodies: int, tile_cols: int, tile_k: int):
    """turned (Bp×3Mp) @ dirs_t (3Mp×Fp) in splits of the vertex range, launched with
    `wp.launch_tiled` over (column tiles from first_tile, body tiles, splits); each split
    writes its own rows of partial ((splits·Bp)×Fp, split-major), added by sum_splits."""

    @wp.kernel(module="unique", module_options={"enable_backward": False})
    def blend_transposed(
        turned: wp.array2d(dtype=float),  # Bp×3Mp
        dirs_t: wp.array2d(dtype=float),  # 3Mp×Fp
        first_tile: int,
        partial: wp.array2d(dtype=float),  # out (splits·Bp)×Fp
    ):
        # block per (column tile, body tile, split): Σ over the split's share of the
        # 3Mp rows, in shared memory, stored whole
        col_tile, body_tile, split, lane = wp.tid()
        b0 = body_tile * tile_bodies
        c0 = (first_tile + col_tile) * tile_cols
        n_chunks = turned.shape[1] // tile_k
        splits = partial.shape[0] // turned.shape[0]
        per_split = (n_chunks + splits - 1) // splits
        k_end = wp.min(n_chunks, (split + 1) * per_split) * tile_k
        acc = wp.tile_zeros(shape=(tile_bodies, tile_cols), dtype=float, storage="shared")
        for k0 in range(split * per_split * tile_k, k_end, tile_k):
            a = wp.tile_load(turned, shape=(tile_bodies, tile_k), offset=(b0, k0), storage="shared")
            d = wp.tile_load(dirs_t, shape=(tile_k, tile_cols), offset=(k0, c0), storage="shared")
            wp.tile_matmul(a, d, acc)
        wp.tile_store(partial, acc, offset=(split * turned.shape[0] + b0, c0))

    return blend_transposed
