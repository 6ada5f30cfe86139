"""Warp kernels of smplgpu.fit's Gauss-Newton solve (float64, as the host solver): the
step's shape moments of its distinct shapes, the gradients from the per-vertex pass's
results, the blocks; per frame the damped frame block is factored and eliminated, per
shape group the reduced shape system is summed over its frames and solved, then every
frame's step is back-substituted. The NumPy spec is smplgpu.fitting.normal_equations (shape_moments,
normal_equations and the blocks) and smplgpu.fitting.solve.HostSolver.

Layouts (b frames, K joints, Pn joint pairs, F frame unknowns, S betas, G shape groups,
Gs distinct shapes, D = 3S + 4): transforms b×K×12 ([R | t] row-major), world_rot, rot
(local) b×K×9 (row-major), world_pos b×K×3, shape_d b×K×3×S; below K×K (1 where the
column joint is the row joint or below it); pair Pn×D×D and single K×D, the pair
moments (fitting.normal_equations.Moments); Z Gs×Pn×16, Y Gs×Pn×12×S and single Gs×K×4, the step's
shape moments of its Gs distinct shapes (fitting.normal_equations.ShapeMoments, row-major), shape_of b
each frame's; joint_single K×3×S, Σ_i ω w_ik S_i; the pairs' pair_k, pair_l, phi
Pn×3×S×3S, psi Pn×3×S, zeta, count Pn (fitting.normal_equations.shape_pairs); the per-vertex pass's
moments b×K×16 (E row-major 3×4, then 4 unused), sums b×5, grad b×(P+S) (float32);
h_ff b×F×F; rhs b×F×(1+S), [g_f | H_fs]; solved b×F×(1+S) H_ff⁻¹ rhs; products
b×(1+S)×(1+S), rhsᵀ solved; h_ss b×S×S, g_s b×S; reduced_h G×S×S, reduced_g G×S."""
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
    # fitting.normal_equations.shape_block's sum over the joint pairs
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
    local = wp.mat33d(rot[b, j, 0], rot[b, j, 1], rot[b, j, 2], rot[b, j, 3], rot[b, j, 4],
                      rot[b, j, 5], rot[b, j, 6], rot[b, j, 7], rot[b, j, 8])
    x = local * wp.skew(wp.vec3d(wp.float64(1.0), wp.float64(0.0), wp.float64(0.0)))
    y = local * wp.skew(wp.vec3d(wp.float64(0.0), wp.float64(1.0), wp.float64(0.0)))
    z = local * wp.skew(wp.vec3d(wp.float64(0.0), wp.float64(0.0), wp.float64(1.0)))
    for r in range(3):
        for s in range(3):
            for c in range(3):
                jac[b, j, 3 * r + s, c] = (x[r, s] * world_rot[b, j, 3 * c] + y[r, s] * world_rot[b, j, 3 * c + 1]
                                           + z[r, s] * world_rot[b, j, 3 * c + 2])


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


@wp.func
def vee(m: wp.mat33d):
    # twice the axial vector of m's antisymmetric part (fitting.normal_equations.vee)
    return wp.vec3d(m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1])


@wp.kernel
def gradient_rows(transforms: wp.array3d(dtype=wp.float64), world_pos: wp.array3d(dtype=wp.float64),
                  world_rot: wp.array3d(dtype=wp.float64), rot: wp.array3d(dtype=wp.float64),
                  moments: wp.array3d(dtype=float), sums: wp.array2d(dtype=float),
                  grad: wp.array2d(dtype=float), below: wp.array2d(dtype=int), with_pose: int,
                  rhs: wp.array3d(dtype=wp.float64)):
    # thread per (frame, joint j; one joint without pose): g_f into rhs column 0, joint
    # j's rotation rows -vee(Σ_{k below j} G_k E_kᵀ - p_j ⊗ Σ n_k) plus the pose blend
    # shapes' R_world_j vee(R_jᵀ Q_j) (Q_j = q's 3×3 of joint j); joint 0's thread the
    # translation rows Σ ρ (fitting.normal_equations.normal_equations)
    b, j = wp.tid()
    f = rhs.shape[1]
    if with_pose != 0:
        lever = wp.mat33d()
        n = wp.vec3d()
        for k in range(transforms.shape[1]):
            if below[j, k] != 0:
                for c in range(3):
                    for d in range(3):
                        acc = wp.float64(0.0)
                        for r in range(4):
                            acc += transforms[b, k, 4 * c + r] * wp.float64(moments[b, k, 4 * d + r])
                        lever[c, d] = lever[c, d] + acc
                    n[c] = n[c] + wp.float64(moments[b, k, 4 * c + 3])
        lever -= wp.outer(wp.vec3d(world_pos[b, j, 0], world_pos[b, j, 1], world_pos[b, j, 2]), n)
        g = -vee(lever)
        if j >= 1:
            q = wp.mat33d()
            for r in range(3):
                for c in range(3):
                    q[r, c] = wp.float64(grad[b, 9 * (j - 1) + 3 * r + c])
            local = wp.mat33d(rot[b, j, 0], rot[b, j, 1], rot[b, j, 2], rot[b, j, 3], rot[b, j, 4],
                              rot[b, j, 5], rot[b, j, 6], rot[b, j, 7], rot[b, j, 8])
            world = wp.mat33d(world_rot[b, j, 0], world_rot[b, j, 1], world_rot[b, j, 2], world_rot[b, j, 3],
                              world_rot[b, j, 4], world_rot[b, j, 5], world_rot[b, j, 6], world_rot[b, j, 7],
                              world_rot[b, j, 8])
            g += world * vee(wp.transpose(local) * q)
        for c in range(3):
            rhs[b, 3 * j + c, 0] = g[c]
    if j == 0:
        for c in range(3):
            rhs[b, f - 3 + c, 0] = wp.float64(sums[b, c])


@wp.kernel
def shape_gradient(shape_d: wp.array4d(dtype=wp.float64), moments: wp.array3d(dtype=float),
                   grad: wp.array2d(dtype=float), n_pose: int, g_s: wp.array2d(dtype=wp.float64)):
    # thread per (frame, beta s): g_s = Σ_i S_iᵀ B_iᵀ ρ_i (the transposed product's shape
    # column) + Σ_k D_kᵀ n_k
    b, s = wp.tid()
    acc = wp.float64(grad[b, n_pose + s])
    for k in range(shape_d.shape[1]):
        for c in range(3):
            acc += shape_d[b, k, c, s] * wp.float64(moments[b, k, 4 * c + 3])
    g_s[b, s] = acc


@wp.kernel
def mass_block(mass: wp.float64, h: wp.array3d(dtype=wp.float64)):
    # thread per (frame, row, column): the frame block without pose, mass I (damped in
    # place after, so written again every step)
    b, r, c = wp.tid()
    h[b, r, c] = wp.where(r == c, mass, wp.float64(0.0))


@wp.func
def shaped_index(c: int, t: int, n_betas: int):
    # the t-th feature of coordinate c of the shaped rest vertex [T + S β; 1] among a
    # moment's D = 3S + 4 features [S_i (3S, row-major), T_i, 1]: β_t's, then T's (or 1's)
    if c == 3:
        return 3 * n_betas + 3
    if t < n_betas:
        return c * n_betas + t
    return 3 * n_betas + c


@wp.func
def shaped_coef(betas: wp.array2d(dtype=wp.float64), row: int, c: int, t: int):
    # its coefficient: β_t, 1 for the template (or the homogeneous 1), 0 where c = 3 has none
    n_betas = betas.shape[1]
    if t == n_betas:
        return wp.float64(1.0)
    if c == 3:
        return wp.float64(0.0)
    return betas[row, t]


@wp.kernel
def shape_moments(pair: wp.array3d(dtype=wp.float64), betas: wp.array2d(dtype=wp.float64),
                  slot_frame: wp.array(dtype=int), Z: wp.array3d(dtype=wp.float64),
                  Y: wp.array4d(dtype=wp.float64)):
    # thread per (shape, joint pair, entry): the pair moments (Pn×D×D) contracted with
    # the shape's rest vertex (its β: betas of frame slot_frame[shape]); entries 0..15
    # Z[a, c] = Σ h_a h_c pair, then Y[(3c + e)S + s] = Σ pair[eS + s, :] h_c
    # (fitting.normal_equations.shape_moments)
    g, p, e = wp.tid()
    row = slot_frame[g]
    n_betas = betas.shape[1]
    acc = wp.float64(0.0)
    if e < 16:
        a = e // 4
        c = e - 4 * a
        for t in range(n_betas + 1):
            ca = shaped_coef(betas, row, a, t)
            ia = shaped_index(a, t, n_betas)
            for u in range(n_betas + 1):
                acc += ca * shaped_coef(betas, row, c, u) * pair[p, ia, shaped_index(c, u, n_betas)]
        Z[g, p, e] = acc
    else:
        y = e - 16
        s = y % n_betas
        ce = y // n_betas
        c = ce // 3
        axis = ce - 3 * c
        for u in range(n_betas + 1):
            acc += shaped_coef(betas, row, c, u) * pair[p, axis * n_betas + s, shaped_index(c, u, n_betas)]
        Y[g, p, ce, s] = acc


@wp.kernel
def shape_singles(single: wp.array2d(dtype=wp.float64), betas: wp.array2d(dtype=wp.float64),
                  slot_frame: wp.array(dtype=int), out: wp.array3d(dtype=wp.float64)):
    # thread per (shape, joint, coordinate of x̂): Σ_i ω w_ik x̂_i from the K×D singles
    g, k, c = wp.tid()
    row = slot_frame[g]
    acc = wp.float64(0.0)
    for u in range(betas.shape[1] + 1):
        acc += shaped_coef(betas, row, c, u) * single[k, shaped_index(c, u, betas.shape[1])]
    out[g, k, c] = acc


@wp.kernel
def joint_coupling(world_rot: wp.array3d(dtype=wp.float64), shape_d: wp.array4d(dtype=wp.float64),
                   Y: wp.array4d(dtype=wp.float64), Z: wp.array3d(dtype=wp.float64),
                   shape_of: wp.array(dtype=int), pair_k: wp.array(dtype=int), pair_l: wp.array(dtype=int),
                   per_joint: wp.array4d(dtype=wp.float64)):
    # thread per (frame, joint k, beta s): Σ over the pairs that hold k of the other
    # joint's R Y + Z[:, 3] ⊗ D (4×3, row-major)
    b, k, s = wp.tid()
    g = shape_of[b]
    for r in range(4):
        for c in range(3):
            acc = wp.float64(0.0)
            for p in range(pair_k.shape[0]):
                other = int(-1)
                if pair_k[p] == k:
                    other = pair_l[p]
                elif pair_l[p] == k:
                    other = pair_k[p]
                if other >= 0:
                    acc += Z[g, p, 4 * r + 3] * shape_d[b, other, c, s]
                    for e in range(3):
                        acc += world_rot[b, other, 3 * c + e] * Y[g, p, 3 * r + e, s]
            per_joint[b, k, 3 * r + c, s] = acc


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
