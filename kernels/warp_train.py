"""Warp kernels of smplgpu.train's linear step (smplgpu/training_warp.py): the data
term's map from (T̂, Ĵ, 𝒫, δ𝒲) to the skinned registrations and its transpose, in
float64 (the conjugate gradients they feed run on normal equations, whose condition
squares the data's).

Layouts, for a chunk of b registrations of S subjects, N vertices, K joints, P pose
features, C candidate joints a vertex, T weights a vertex (sparse, zero padded):
world b×K, blend b×N (3×3); feat bp×Pp (rows padded to whole ROWS, columns to whole
ROWS, zeros); rest coordinates flattened as 3N columns (x, y, z of a vertex together);
rows S×2 (start, count) of each subject's registrations in the chunk, which sorts them
by subject. Every sum over registrations, vertices or joints is one thread's loop in a
fixed order: reruns agree bit for bit."""
import warp as wp

wp.set_module_options({"enable_backward": False})

f64 = wp.float64
# registrations (pose_offsets) or pose features (pose_adjoint) per thread: each load of
# the other operand serves ROWS products
ROWS = wp.constant(8)
rows_vec = wp.types.vector(length=8, dtype=wp.float64)
# threads per registration in squared_norms, each summing its own vertices
LANES = wp.constant(64)


@wp.kernel
def blend_rotations(world: wp.array2d(dtype=wp.mat33d), skin_joints: wp.array2d(dtype=int),
                    skin_weights: wp.array2d(dtype=f64), blend: wp.array2d(dtype=wp.mat33d)):
    # thread per (registration, vertex): Σ_k w_ik R_k over the vertex's non-zero weights
    b, n = wp.tid()
    acc = wp.mat33d()
    for t in range(skin_joints.shape[1]):
        acc += skin_weights[n, t] * world[b, skin_joints[n, t]]
    blend[b, n] = acc


@wp.kernel
def pose_offsets(feat: wp.array2d(dtype=f64), posedirs_t: wp.array2d(dtype=f64),
                 out: wp.array2d(dtype=f64)):
    # thread per (ROWS registrations, rest coordinate): feat (bp×Pp) @ posedirs_t (P×3N),
    # out bp×3N; coordinate fastest, so the posedirs loads coalesce
    block, col = wp.tid()
    acc = rows_vec()
    for p in range(posedirs_t.shape[0]):
        d = posedirs_t[p, col]
        for i in range(ROWS):
            acc[i] = acc[i] + feat[block * ROWS + i, p] * d
    for i in range(ROWS):
        out[block * ROWS + i, col] = acc[i]


@wp.kernel
def joint_translations(world: wp.array2d(dtype=wp.mat33d), joints: wp.array2d(dtype=wp.vec3d),
                       subj: wp.array(dtype=int), parents: wp.array(dtype=int),
                       posed: wp.array2d(dtype=wp.vec3d), out: wp.array2d(dtype=wp.vec3d)):
    # thread per registration, the tree root first (parents precede children): posed
    # joints g_k = g_p + R_p (j_k − j_p), skinning translations t_k = g_k − R_k j_k
    b = wp.tid()
    s = subj[b]
    for k in range(parents.shape[0]):
        p = parents[k]
        g = joints[s, k]
        if p >= 0:
            g = posed[b, p] + world[b, p] @ (joints[s, k] - joints[s, p])
        posed[b, k] = g
        out[b, k] = g - world[b, k] @ joints[s, k]


@wp.kernel
def skin(blend: wp.array2d(dtype=wp.mat33d), templates: wp.array2d(dtype=wp.vec3d),
         pose_off: wp.array2d(dtype=f64), subj: wp.array(dtype=int),
         translations: wp.array2d(dtype=wp.vec3d), skin_joints: wp.array2d(dtype=int),
         skin_weights: wp.array2d(dtype=f64), offset: wp.array2d(dtype=wp.vec3d), subtract: int,
         out: wp.array2d(dtype=wp.vec3d)):
    # thread per (registration, vertex): blend (T̂_s + 𝒫 f) + Σ_k w_ik t_k, less the
    # registration when `subtract` (a residual)
    b, n = wp.tid()
    rest = templates[subj[b], n] + wp.vec3d(pose_off[b, 3 * n], pose_off[b, 3 * n + 1], pose_off[b, 3 * n + 2])
    t = wp.vec3d()
    for i in range(skin_joints.shape[1]):
        t += skin_weights[n, i] * translations[b, skin_joints[n, i]]
    v = blend[b, n] @ rest + t
    if subtract != 0:
        v -= offset[b, n]
    out[b, n] = v


@wp.kernel
def rest_points(templates: wp.array2d(dtype=wp.vec3d), pose_off: wp.array2d(dtype=f64),
                subj: wp.array(dtype=int), out: wp.array2d(dtype=wp.vec3d)):
    # thread per (registration, vertex): T̂_s + 𝒫 f, the rest mesh a weight step moves
    b, n = wp.tid()
    out[b, n] = templates[subj[b], n] + wp.vec3d(pose_off[b, 3 * n], pose_off[b, 3 * n + 1],
                                                 pose_off[b, 3 * n + 2])


@wp.func
def candidate_point(world: wp.array2d(dtype=wp.mat33d), rest: wp.array2d(dtype=wp.vec3d),
                    translations: wp.array2d(dtype=wp.vec3d), b: int, n: int, k: int) -> wp.vec3d:
    """Vertex n of registration b moved by joint k alone: R_k x + t_k."""
    return world[b, k] @ rest[b, n] + translations[b, k]


@wp.kernel
def add_weight_step(world: wp.array2d(dtype=wp.mat33d), rest: wp.array2d(dtype=wp.vec3d),
                    translations: wp.array2d(dtype=wp.vec3d), candidates: wp.array2d(dtype=int),
                    dw: wp.array2d(dtype=f64), out: wp.array2d(dtype=wp.vec3d)):
    # thread per (registration, vertex): out += Σ_c δw_ic (R_c x + t_c) at the
    # linearisation point (rest, translations)
    b, n = wp.tid()
    acc = out[b, n]
    for c in range(candidates.shape[1]):
        acc += dw[n, c] * candidate_point(world, rest, translations, b, n, candidates[n, c])
    out[b, n] = acc


@wp.kernel
def skin_adjoint(blend: wp.array2d(dtype=wp.mat33d), resid: wp.array2d(dtype=wp.vec3d),
                 back: wp.array2d(dtype=f64)):
    # thread per (registration, vertex): blendᵀ r into the rest coordinates
    b, n = wp.tid()
    v = wp.transpose(blend[b, n]) @ resid[b, n]
    for c in range(3):
        back[b, 3 * n + c] = v[c]


@wp.kernel
def subject_sums(values: wp.array2d(dtype=f64), rows: wp.array2d(dtype=int), out: wp.array2d(dtype=f64)):
    # thread per (subject, column): that subject's registrations added in order
    s, col = wp.tid()
    acc = f64(0.0)
    for b in range(rows[s, 0], rows[s, 0] + rows[s, 1]):
        acc += values[b, col]
    out[s, col] = acc


@wp.kernel
def pose_adjoint(back: wp.array2d(dtype=f64), feat: wp.array2d(dtype=f64), n_rows: int,
                 out: wp.array2d(dtype=f64)):
    # thread per (ROWS pose features, rest coordinate): backᵀ (3N×b) @ feat (b×P) over
    # the chunk's n_rows registrations in order; coordinate fastest, so back coalesces
    block, col = wp.tid()
    acc = rows_vec()
    for b in range(n_rows):
        r = back[b, col]
        for i in range(ROWS):
            acc[i] = acc[i] + r * feat[b, block * ROWS + i]
    for i in range(ROWS):
        p = block * ROWS + i
        if p < out.shape[1]:
            out[col, p] = acc[i]


@wp.kernel
def joint_sums(resid: wp.array2d(dtype=wp.vec3d), row_start: wp.array(dtype=int),
               row_vertex: wp.array(dtype=int), row_coef: wp.array(dtype=f64),
               out: wp.array2d(dtype=wp.vec3d)):
    # thread per (registration, joint): Σ_i w_ik r_i over the joint's weight row (CSR)
    b, k = wp.tid()
    acc = wp.vec3d()
    for e in range(row_start[k], row_start[k + 1]):
        acc += row_coef[e] * resid[b, row_vertex[e]]
    out[b, k] = acc


@wp.kernel
def joint_adjoint(world: wp.array2d(dtype=wp.mat33d), per_joint: wp.array2d(dtype=wp.vec3d),
                  parents: wp.array(dtype=int), posed_bar: wp.array2d(dtype=wp.vec3d),
                  joint_bar: wp.array2d(dtype=wp.vec3d), out: wp.array2d(dtype=f64)):
    # thread per registration: joint_translations transposed, the tree leaves first;
    # per_joint holds ∂/∂t_k, out (b×3K) gets ∂/∂j_k
    b = wp.tid()
    n_joints = parents.shape[0]
    for k in range(n_joints):
        posed_bar[b, k] = per_joint[b, k]
        joint_bar[b, k] = -(wp.transpose(world[b, k]) @ per_joint[b, k])
    for i in range(n_joints):
        k = n_joints - 1 - i
        p = parents[k]
        g = posed_bar[b, k]
        if p < 0:
            joint_bar[b, k] = joint_bar[b, k] + g
        else:
            v = wp.transpose(world[b, p]) @ g
            posed_bar[b, p] = posed_bar[b, p] + g
            joint_bar[b, k] = joint_bar[b, k] + v
            joint_bar[b, p] = joint_bar[b, p] - v
    for k in range(n_joints):
        v = joint_bar[b, k]
        for c in range(3):
            out[b, 3 * k + c] = v[c]


@wp.kernel
def weight_adjoint(world: wp.array2d(dtype=wp.mat33d), rest: wp.array2d(dtype=wp.vec3d),
                   translations: wp.array2d(dtype=wp.vec3d), candidates: wp.array2d(dtype=int),
                   resid: wp.array2d(dtype=wp.vec3d), out: wp.array2d(dtype=f64)):
    # thread per (vertex, candidate): Σ_b (R_c x + t_c)·r over the chunk's registrations
    # in order
    n, c = wp.tid()
    k = candidates[n, c]
    acc = f64(0.0)
    for b in range(world.shape[0]):
        acc += wp.dot(candidate_point(world, rest, translations, b, n, k), resid[b, n])
    out[n, c] = acc


@wp.kernel
def weight_moments(world: wp.array2d(dtype=wp.mat33d), rest: wp.array2d(dtype=wp.vec3d),
                   translations: wp.array2d(dtype=wp.vec3d), candidates: wp.array2d(dtype=int),
                   offset: wp.array2d(dtype=wp.vec3d), out: wp.array3d(dtype=f64)):
    # thread per (vertex, candidate c, column col <= C): Σ_b x_c·x_col (col < C) or
    # x_c·y (col = C, y the registration) over the chunk's registrations in order
    n, c, col = wp.tid()
    n_cand = candidates.shape[1]
    k = candidates[n, c]
    other = candidates[n, wp.min(col, n_cand - 1)]
    acc = f64(0.0)
    for b in range(world.shape[0]):
        y = offset[b, n]
        if col < n_cand:
            y = candidate_point(world, rest, translations, b, n, other)
        acc += wp.dot(candidate_point(world, rest, translations, b, n, k), y)
    out[n, c, col] = acc


@wp.kernel
def squared_norms(resid: wp.array2d(dtype=wp.vec3d), partial: wp.array2d(dtype=f64)):
    # thread per (registration, lane): Σ |r_i|² over vertices lane, lane + LANES, ...
    b, lane = wp.tid()
    acc = f64(0.0)
    for n in range(lane, resid.shape[1], LANES):
        acc += wp.dot(resid[b, n], resid[b, n])
    partial[b, lane] = acc
