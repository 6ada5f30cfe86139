"""Warp kernels of smplgpu.fit's Gauss-Newton solve (float64, as the host solver):
per frame the damped frame block is factored and eliminated, per shape group the
reduced shape system is summed over its frames and solved, then every frame's step is
back-substituted. The NumPy spec is fit_solve.HostSolver.

Layouts (b frames, K joints, Pn joint pairs, F frame unknowns, S betas, G shape groups):
transforms b×K×12 ([R | t] row-major), world_rot, rot (local) b×K×9 (row-major),
world_pos b×K×3, shape_d b×K×3×S; below K×K (1 where the column joint is the row
joint or below it); Z Gs×Pn×16, Y Gs×Pn×12×S and single Gs×K×4, the step's shape
moments of its Gs distinct shapes (fitting's _ShapeMoments, row-major), shape_of b
each frame's; joint_single K×3×S, Σ_i ω w_ik S_i; the pairs' pair_k, pair_l, phi
Pn×3×S×3S, psi Pn×3×S, zeta, count Pn (fitting.shape_pairs); h_ff b×F×F; rhs
b×F×(1+S), [g_f | H_fs]; solved b×F×(1+S) H_ff⁻¹ rhs; products b×(1+S)×(1+S),
rhsᵀ solved; h_ss b×S×S, g_s b×S; reduced_h G×S×S, reduced_g G×S."""
import functools

import warp as wp

# the fallback Cholesky (no cuSolverDx): these kernels build without libmathdx, so
# bench/fit.py --compile-only compiles them on a machine without a GPU
OPTIONS = {"enable_backward": False, "enable_mathdx_solver": False}
wp.set_module_options(OPTIONS)


@wp.kernel
def damp_diagonal(h: wp.array3d(dtype=wp.float64), relative: wp.float64, floor: wp.float64):
    # thread per (system, diagonal entry): Marquardt damping, h_ii + relative h_ii + floor
    b, i = wp.tid()
    h[b, i, i] = h[b, i, i] + relative * h[b, i, i] + floor


@wp.kernel
def shape_block(world_rot: wp.array3d(dtype=wp.float64), shape_d: wp.array4d(dtype=wp.float64),
                pair_k: wp.array(dtype=int), pair_l: wp.array(dtype=int),
                phi: wp.array4d(dtype=wp.float64), psi: wp.array3d(dtype=wp.float64),
                zeta: wp.array(dtype=wp.float64), count: wp.array(dtype=wp.float64),
                h_ss: wp.array3d(dtype=wp.float64)):
    # thread per (frame, s, t): H_ss[s, t] (unsymmetrised) = Σ_p count_p (Σ_cd (R_kᵀ R_l)_cd
    # phi_p[c, s, d, t] + ((R_k psi_p)ᵀ D_l + D_kᵀ R_l psi_p + zeta_p D_kᵀ D_l)[s, t]),
    # fitting.shape_block's sum over the joint pairs
    b, s, t = wp.tid()
    n_betas = shape_d.shape[3]
    acc = wp.float64(0.0)
    for p in range(pair_k.shape[0]):
        jk = pair_k[p]
        jl = pair_l[p]
        term = wp.float64(0.0)
        for c in range(3):
            rk_psi = wp.float64(0.0)
            rl_psi = wp.float64(0.0)
            for e in range(3):
                rk_psi += world_rot[b, jk, 3 * c + e] * psi[p, e, s]
                rl_psi += world_rot[b, jl, 3 * c + e] * psi[p, e, t]
                turn = wp.float64(0.0)
                for f in range(3):
                    turn += world_rot[b, jk, 3 * f + c] * world_rot[b, jl, 3 * f + e]
                term += turn * phi[p, c, s, e * n_betas + t]
            dk = shape_d[b, jk, c, s]
            dl = shape_d[b, jl, c, t]
            term += rk_psi * dl + dk * rl_psi + zeta[p] * dk * dl
        acc += count[p] * term
    h_ss[b, s, t] = acc


@wp.kernel
def pair_transforms(transforms: wp.array3d(dtype=wp.float64), Z: wp.array3d(dtype=wp.float64),
                    shape_of: wp.array(dtype=int), pair_k: wp.array(dtype=int), pair_l: wp.array(dtype=int),
                    pair_x: wp.array3d(dtype=wp.float64)):
    # thread per (frame, joint pair (k, l)): the pair's moments through both transforms,
    # [G_k Z G_lᵀ (9, row-major), G_k Z[:, 3] (3), G_l Z[:, 3] (3), Z[3, 3]]
    b, p = wp.tid()
    g = shape_of[b]
    jk = pair_k[p]
    jl = pair_l[p]
    for c in range(3):
        for d in range(3):
            acc = wp.float64(0.0)
            for r in range(4):
                gz = wp.float64(0.0)
                for e in range(4):
                    gz += transforms[b, jk, 4 * c + e] * Z[g, p, 4 * e + r]
                acc += gz * transforms[b, jl, 4 * d + r]
            pair_x[b, p, 3 * c + d] = acc
        left = wp.float64(0.0)
        right = wp.float64(0.0)
        for r in range(4):
            left += transforms[b, jk, 4 * c + r] * Z[g, p, 4 * r + 3]
            right += transforms[b, jl, 4 * c + r] * Z[g, p, 4 * r + 3]
        pair_x[b, p, 9 + c] = left
        pair_x[b, p, 12 + c] = right
    pair_x[b, p, 15] = Z[g, p, 15]


@wp.kernel
def pose_blend_jacobian(rot: wp.array3d(dtype=wp.float64), world_rot: wp.array3d(dtype=wp.float64),
                        jac: wp.array4d(dtype=wp.float64)):
    # thread per (frame, joint j >= 1): F_j = d vec(R_j) / dδ_j (9×3): turning joint j
    # by δ (world frame) changes its local rotation by R_j [R_world_jᵀ δ]×
    b, i = wp.tid()
    j = i + 1
    for a in range(3):
        axis = wp.vec3d(wp.float64(0.0), wp.float64(0.0), wp.float64(0.0))
        axis[a] = wp.float64(1.0)
        turned = wp.mat33d(rot[b, j, 0], rot[b, j, 1], rot[b, j, 2], rot[b, j, 3], rot[b, j, 4],
                           rot[b, j, 5], rot[b, j, 6], rot[b, j, 7], rot[b, j, 8]) * wp.skew(axis)
        for r in range(3):
            for s in range(3):
                for c in range(3):
                    jac[b, j, 3 * r + s, c] = jac[b, j, 3 * r + s, c] + turned[r, s] * world_rot[b, j, 3 * c + a]


@wp.kernel
def rotation_block(pair_x: wp.array3d(dtype=wp.float64), pair_k: wp.array(dtype=int),
                   pair_l: wp.array(dtype=int), below: wp.array2d(dtype=int),
                   world_pos: wp.array3d(dtype=wp.float64), jac: wp.array4d(dtype=wp.float64),
                   posedirs_gram: wp.array2d(dtype=wp.float64), h_ff: wp.array3d(dtype=wp.float64)):
    # thread per (frame, joint j, joint m): the 3×3 block H_jm = tr(Q) I - Qᵀ, Q the pairs
    # (k, l) with k below j and l below m (both orders of a pair) through the lever arms'
    # origins p_j, p_m, plus the pose blend curvature F_jᵀ Gram_jm F_m (j, m >= 1)
    b, j, m = wp.tid()
    t2 = wp.mat33d()
    tl = wp.vec3d()
    tr = wp.vec3d()
    zeta = wp.float64(0.0)
    for p in range(pair_k.shape[0]):
        jk = pair_k[p]
        jl = pair_l[p]
        x = wp.mat33d(pair_x[b, p, 0], pair_x[b, p, 1], pair_x[b, p, 2], pair_x[b, p, 3], pair_x[b, p, 4],
                      pair_x[b, p, 5], pair_x[b, p, 6], pair_x[b, p, 7], pair_x[b, p, 8])
        left = wp.vec3d(pair_x[b, p, 9], pair_x[b, p, 10], pair_x[b, p, 11])
        right = wp.vec3d(pair_x[b, p, 12], pair_x[b, p, 13], pair_x[b, p, 14])
        if below[j, jk] != 0 and below[m, jl] != 0:
            t2 += x
            tl += left
            tr += right
            zeta += pair_x[b, p, 15]
        if jk != jl and below[j, jl] != 0 and below[m, jk] != 0:
            t2 += wp.transpose(x)
            tl += right
            tr += left
            zeta += pair_x[b, p, 15]
    pj = wp.vec3d(world_pos[b, j, 0], world_pos[b, j, 1], world_pos[b, j, 2])
    pm = wp.vec3d(world_pos[b, m, 0], world_pos[b, m, 1], world_pos[b, m, 2])
    q = t2 - wp.outer(tl, pm) - wp.outer(pj, tr) + zeta * wp.outer(pj, pm)
    h = wp.trace(q) * wp.identity(n=3, dtype=wp.float64) - wp.transpose(q)
    if j >= 1 and m >= 1:
        for c in range(3):
            for d in range(3):
                acc = wp.float64(0.0)
                for e in range(9):
                    inner = wp.float64(0.0)
                    for f in range(9):
                        inner += posedirs_gram[9 * (j - 1) + e, 9 * (m - 1) + f] * jac[b, m, f, d]
                    acc += jac[b, j, e, c] * inner
                h[c, d] = h[c, d] + acc
    for c in range(3):
        for d in range(3):
            h_ff[b, 3 * j + c, 3 * m + d] = h[c, d]


@wp.kernel
def translation_rows(transforms: wp.array3d(dtype=wp.float64), world_pos: wp.array3d(dtype=wp.float64),
                     single: wp.array3d(dtype=wp.float64), shape_of: wp.array(dtype=int),
                     below: wp.array2d(dtype=int), mass: wp.float64, h_ff: wp.array3d(dtype=wp.float64)):
    # thread per (frame, joint j): rotation-translation [Σ_i ω a_ij]× and its transpose;
    # joint 0's thread also writes the translation block, mass I
    b, j = wp.tid()
    g = shape_of[b]
    n_joints = transforms.shape[1]
    a = wp.vec3d()
    weight = wp.float64(0.0)
    for k in range(n_joints):
        if below[j, k] != 0:
            for c in range(3):
                acc = wp.float64(0.0)
                for r in range(4):
                    acc += transforms[b, k, 4 * c + r] * single[g, k, r]
                a[c] = a[c] + acc
            weight += single[g, k, 3]
    a -= weight * wp.vec3d(world_pos[b, j, 0], world_pos[b, j, 1], world_pos[b, j, 2])
    cross = wp.skew(a)
    t = 3 * n_joints
    for c in range(3):
        for d in range(3):
            h_ff[b, 3 * j + c, t + d] = cross[c, d]
            h_ff[b, t + d, 3 * j + c] = cross[c, d]
            if j == 0:
                h_ff[b, t + c, t + d] = wp.where(c == d, mass, wp.float64(0.0))


@wp.kernel
def gradient_column(g_f: wp.array2d(dtype=wp.float64), rhs: wp.array3d(dtype=wp.float64)):
    # thread per (frame, frame unknown): g_f as the right-hand sides' first column
    b, f = wp.tid()
    rhs[b, f, 0] = g_f[b, f]


@wp.kernel
def joint_coupling(world_rot: wp.array3d(dtype=wp.float64), shape_d: wp.array4d(dtype=wp.float64),
                   Y: wp.array4d(dtype=wp.float64), Z: wp.array3d(dtype=wp.float64),
                   shape_of: wp.array(dtype=int), pair_k: wp.array(dtype=int), pair_l: wp.array(dtype=int),
                   per_joint: wp.array4d(dtype=wp.float64)):
    # thread per (frame, joint k, beta s): Σ over the pairs that hold k of the other
    # joint's R Y + Z[:, 3] ⊗ D (4×3, row-major; per_joint zeroed before)
    b, k, s = wp.tid()
    g = shape_of[b]
    for p in range(pair_k.shape[0]):
        other = int(-1)
        if pair_k[p] == k:
            other = pair_l[p]
        elif pair_l[p] == k:
            other = pair_k[p]
        if other >= 0:
            for r in range(4):
                for c in range(3):
                    acc = Z[g, p, 4 * r + 3] * shape_d[b, other, c, s]
                    for e in range(3):
                        acc += world_rot[b, other, 3 * c + e] * Y[g, p, 3 * r + e, s]
                    per_joint[b, k, 3 * r + c, s] = per_joint[b, k, 3 * r + c, s] + acc


@wp.kernel
def coupling_rows(transforms: wp.array3d(dtype=wp.float64), world_pos: wp.array3d(dtype=wp.float64),
                  per_joint: wp.array4d(dtype=wp.float64), below: wp.array2d(dtype=int),
                  rhs: wp.array3d(dtype=wp.float64)):
    # thread per (frame, joint j, beta s): joint j's rotation rows of H_fs, -vee(E) with
    # E = Σ_{k below j} (G_k per_joint_k - p_j ⊗ per_joint_k[3]), into rhs column 1 + s
    b, j, s = wp.tid()
    e = wp.mat33d()
    w = wp.vec3d()
    for k in range(transforms.shape[1]):
        if below[j, k] != 0:
            for cp in range(3):
                for c in range(3):
                    acc = wp.float64(0.0)
                    for r in range(4):
                        acc += transforms[b, k, 4 * cp + r] * per_joint[b, k, 3 * r + c, s]
                    e[cp, c] = e[cp, c] + acc
            for c in range(3):
                w[c] = w[c] + per_joint[b, k, 9 + c, s]
    e -= wp.outer(wp.vec3d(world_pos[b, j, 0], world_pos[b, j, 1], world_pos[b, j, 2]), w)
    rhs[b, 3 * j, 1 + s] = e[1, 2] - e[2, 1]
    rhs[b, 3 * j + 1, 1 + s] = e[2, 0] - e[0, 2]
    rhs[b, 3 * j + 2, 1 + s] = e[0, 1] - e[1, 0]


@wp.kernel
def translation_coupling(world_rot: wp.array3d(dtype=wp.float64), shape_d: wp.array4d(dtype=wp.float64),
                         joint_single: wp.array3d(dtype=wp.float64), single: wp.array3d(dtype=wp.float64),
                         shape_of: wp.array(dtype=int), first_row: int, rhs: wp.array3d(dtype=wp.float64)):
    # thread per (frame, beta s): the translation rows of H_fs, Σ_k (R_k joint_single_k +
    # single_k[3] D_k), into rows first_row.. of rhs column 1 + s
    b, s = wp.tid()
    g = shape_of[b]
    for c in range(3):
        acc = wp.float64(0.0)
        for k in range(world_rot.shape[1]):
            for d in range(3):
                acc += world_rot[b, k, 3 * c + d] * joint_single[k, d, s]
            acc += single[g, k, 3] * shape_d[b, k, c, s]
        rhs[b, first_row + c, 1 + s] = acc


@wp.kernel
def reduce_groups(h_ss: wp.array3d(dtype=wp.float64), g_s: wp.array2d(dtype=wp.float64),
                  products: wp.array3d(dtype=wp.float64), group_start: wp.array(dtype=int),
                  group_frames: wp.array(dtype=int), reduced_h: wp.array3d(dtype=wp.float64),
                  reduced_g: wp.array2d(dtype=wp.float64)):
    # thread per (group, entry of [H | g], S×(S+1)): the Schur complement's terms
    # H_ss - H_sf H_ff⁻¹ H_fs and g_s - H_sf H_ff⁻¹ g_f summed over the group's frames
    # in frame order (no atomics: reruns agree bit for bit)
    grp, e = wp.tid()
    s = h_ss.shape[1]
    i = e // (s + 1)
    j = e - i * (s + 1)
    acc = wp.float64(0.0)
    for n in range(group_start[grp], group_start[grp + 1]):
        b = group_frames[n]
        if j < s:  # H_ss symmetrised as the host's is
            acc += wp.float64(0.5) * (h_ss[b, i, j] + h_ss[b, j, i]) - products[b, 1 + i, 1 + j]
        else:
            acc += g_s[b, i] - products[b, 1 + i, 0]
    if j < s:
        reduced_h[grp, i, j] = acc
    else:
        reduced_g[grp, i] = acc


@wp.kernel
def back_substitute(solved: wp.array3d(dtype=wp.float64), beta_solution: wp.array2d(dtype=wp.float64),
                    group: wp.array(dtype=int), step: wp.array2d(dtype=wp.float64)):
    # thread per (frame, frame unknown): -(H_ff⁻¹ g_f + H_ff⁻¹ H_fs dβ), dβ = -y its
    # group's (y the reduced system's solution; no columns past the first when the
    # shape is held fixed)
    b, f = wp.tid()
    acc = solved[b, f, 0]
    for s in range(solved.shape[2] - 1):
        acc -= solved[b, f, 1 + s] * beta_solution[group[b], s]
    step[b, f] = -acc


@functools.cache
def eliminate_kernel(n_unknowns: int, n_rhs: int):
    """Per system: solved = H⁻¹ rhs by Cholesky of the (damped) H, and rhsᵀ solved;
    launched with `wp.launch_tiled` over systems. H is n_unknowns², rhs n_unknowns×n_rhs."""

    @wp.kernel(module="unique", module_options=OPTIONS)
    def eliminate(h: wp.array3d(dtype=wp.float64), rhs: wp.array3d(dtype=wp.float64),
                  solved: wp.array3d(dtype=wp.float64), products: wp.array3d(dtype=wp.float64)):
        # block per system (a frame's H_ff, or a group's reduced shape system)
        b, lane = wp.tid()
        # factored in place: SMPL's 75×75 float64 frame block is 45 KB of shared memory
        factor = wp.tile_load(h[b], shape=(n_unknowns, n_unknowns), storage="shared")
        wp.tile_cholesky_inplace(factor)
        y = wp.tile_load(rhs[b], shape=(n_unknowns, n_rhs), storage="shared")
        x = wp.tile_cholesky_solve(factor, y)
        wp.tile_store(solved[b], x)
        wp.tile_store(products[b], wp.tile_matmul(wp.tile_transpose(y), x))

    return eliminate
