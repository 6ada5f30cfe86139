"""Warp kernels of smplgpu.fit's parameters on the device (float64, as the host's
NumPy): the blend-shape features, the kinematics and their shape derivative, the
closed-form start's Kabsch rotations, the Gauss-Newton update, the errors and the
pose's axis-angle read-back. The NumPy spec is smplgpu.fitting.normal_equations
(blend_features, Kinematics), smplgpu.fitting.host_loop (kabsch, rotate, errors) and
rotations.axis_angle_from_matrix.

Layouts (B frames of the fit, b of a chunk, K joints, S betas, F frame unknowns):
rot (local), world_rot B×K×9 and transforms B×K×12 ([R | t] row-major), world_pos,
rest_joints B×K×3, shape_d B×K×3×S, betas B×S, trans B×3; features b×Fp float32 (pose
rows [R_k - I for k >= 1] then β, padding columns untouched); J_template K×3,
J_shapedirs K×3×S; step B×F [δ_0..δ_{K-1}, trans] (or trans only), beta_solution G×S."""
import warp as wp

from .warp_lbs import mat34

wp.set_module_options({"enable_backward": False})


@wp.func
def load33(a: wp.array3d(dtype=wp.float64), b: int, k: int):
    return wp.mat33d(a[b, k, 0], a[b, k, 1], a[b, k, 2], a[b, k, 3], a[b, k, 4], a[b, k, 5],
                     a[b, k, 6], a[b, k, 7], a[b, k, 8])


@wp.func
def store33(a: wp.array3d(dtype=wp.float64), b: int, k: int, m: wp.mat33d):
    for r in range(3):
        for c in range(3):
            a[b, k, 3 * r + c] = m[r, c]


@wp.func
def load3(a: wp.array3d(dtype=wp.float64), b: int, k: int):
    return wp.vec3d(a[b, k, 0], a[b, k, 1], a[b, k, 2])


@wp.kernel
def identity_rotations(rot: wp.array3d(dtype=wp.float64)):
    # thread per (frame, joint, entry): the fit's starting rotations, made on the device
    b, k, e = wp.tid()
    rot[b, k, e] = wp.float64(1.0) if e == 0 or e == 4 or e == 8 else wp.float64(0.0)


@wp.kernel
def features(rot: wp.array3d(dtype=wp.float64), betas: wp.array2d(dtype=wp.float64), first: int,
             out: wp.array2d(dtype=float)):
    # thread per (chunk frame, feature): [R_k - I (k >= 1, row-major) | β] in float32
    b, f = wp.tid()
    row = first + b
    n_pose = 9 * (rot.shape[1] - 1)
    if f < n_pose:
        k = 1 + f // 9
        e = f - 9 * (k - 1)
        value = rot[row, k, e]
        if e == 0 or e == 4 or e == 8:
            value = value - wp.float64(1.0)
        out[b, f] = float(value)
    else:
        out[b, f] = float(betas[row, f - n_pose])


@wp.kernel
def kinematics(rot: wp.array3d(dtype=wp.float64), betas: wp.array2d(dtype=wp.float64),
               trans: wp.array2d(dtype=wp.float64), parents: wp.array(dtype=int),
               J_template: wp.array2d(dtype=wp.float64), J_shapedirs: wp.array3d(dtype=wp.float64),
               rest_joints: wp.array3d(dtype=wp.float64), world_rot: wp.array3d(dtype=wp.float64),
               world_pos: wp.array3d(dtype=wp.float64), transforms: wp.array3d(dtype=wp.float64),
               transforms32: wp.array2d(dtype=mat34), trans32: wp.array(dtype=wp.vec3)):
    # thread per frame, joints in tree order (parents before children): the shaped rest
    # joints, world rotations and positions, skinning transforms [R | p - R j] in float64
    # and as the per-vertex pass's float32, and trans in float32
    b = wp.tid()
    for k in range(parents.shape[0]):
        joint = wp.vec3d()
        for c in range(3):
            acc = J_template[k, c]
            for s in range(betas.shape[1]):
                acc += J_shapedirs[k, c, s] * betas[b, s]
            joint[c] = acc
            rest_joints[b, k, c] = acc
        local = load33(rot, b, k)
        p = parents[k]
        world = local
        pos = joint
        if p >= 0:
            parent = load33(world_rot, b, p)
            world = parent * local
            pos = load3(world_pos, b, p) + parent * (joint - load3(rest_joints, b, p))
        store33(world_rot, b, k, world)
        t = pos - world * joint
        g = mat34()
        for c in range(3):
            world_pos[b, k, c] = pos[c]
            for d in range(3):
                transforms[b, k, 4 * c + d] = world[c, d]
                g[c, d] = float(world[c, d])
            transforms[b, k, 4 * c + 3] = t[c]
            g[c, 3] = float(t[c])
        transforms32[b, k] = g
    trans32[b] = wp.vec3(float(trans[b, 0]), float(trans[b, 1]), float(trans[b, 2]))


@wp.kernel
def shape_derivative(world_rot: wp.array3d(dtype=wp.float64), parents: wp.array(dtype=int),
                     J_shapedirs: wp.array3d(dtype=wp.float64), shape_d: wp.array4d(dtype=wp.float64)):
    # thread per (frame, beta s), joints in tree order: d t_k / d β_s of [R_k | t_k],
    # t_k = p_k - R_k j_k, with dp_k = dp_parent + R_parent (JS_k - JS_parent) down the
    # tree (dp_parent read back as shape_d_parent + R_parent JS_parent)
    b, s = wp.tid()
    for k in range(parents.shape[0]):
        js = wp.vec3d(J_shapedirs[k, 0, s], J_shapedirs[k, 1, s], J_shapedirs[k, 2, s])
        dpos = js
        p = parents[k]
        if p >= 0:
            parent = load33(world_rot, b, p)
            js_p = wp.vec3d(J_shapedirs[p, 0, s], J_shapedirs[p, 1, s], J_shapedirs[p, 2, s])
            dp = wp.vec3d(shape_d[b, p, 0, s], shape_d[b, p, 1, s], shape_d[b, p, 2, s]) + parent * js_p
            dpos = dp + parent * (js - js_p)
        d = dpos - load33(world_rot, b, k) * js
        for c in range(3):
            shape_d[b, k, c, s] = d[c]


@wp.kernel
def kabsch_parts(moments: wp.array3d(dtype=float), world: wp.array3d(dtype=wp.float64)):
    # thread per (chunk frame, part k): the part's world rotation by weighted Kabsch from
    # its moments (Σ ω y x̂ᵀ 12, row-major 3×4, then Σ ω x̂ 4): Σ ω (y - ȳ)(x - x̄)ᵀ =
    # U Σ Vᵀ with U, V proper rotations (svd3's smallest singular value carries the
    # sign), so U Vᵀ is the closest rotation, NumPy's U diag(1, 1, det) Vᵀ
    b, k = wp.tid()
    mass = wp.max(wp.float64(moments[b, k, 15]), wp.float64(1e-300))
    cov = wp.mat33d()
    for r in range(3):
        for c in range(3):
            cov[r, c] = wp.float64(moments[b, k, 4 * r + c]) - (
                wp.float64(moments[b, k, 4 * r + 3]) * (wp.float64(moments[b, k, 12 + c]) / mass))
    U, sigma, V = wp.svd3(cov)
    store33(world, b, k, U * wp.transpose(V))


@wp.kernel
def kabsch_tree(world: wp.array3d(dtype=wp.float64), parents: wp.array(dtype=int),
                enough: wp.array(dtype=int), first: int, rot: wp.array3d(dtype=wp.float64)):
    # thread per chunk frame, joints in tree order: parts with too few vertices take
    # their parent's world rotation (identity at the root), then the local rotations
    # R_k = W_parentᵀ W_k into rot at the chunk's frames
    b = wp.tid()
    for k in range(parents.shape[0]):
        p = parents[k]
        if enough[k] == 0:
            fallback = wp.identity(n=3, dtype=wp.float64)
            if p >= 0:
                fallback = load33(world, b, p)
            store33(world, b, k, fallback)
        local = load33(world, b, k)
        if p >= 0:
            local = wp.transpose(load33(world, b, p)) * local
        store33(rot, first + b, k, local)


@wp.func
def rodrigues(w: wp.vec3d):
    # exact at and near zero angle: sin θ/θ and (1 - cos θ)/θ² by their series there
    theta2 = wp.dot(w, w)
    theta = wp.sqrt(theta2)
    a = wp.float64(1.0) - theta2 / wp.float64(6.0)
    c = wp.float64(0.5) - theta2 / wp.float64(24.0)
    if theta > wp.float64(1e-4):
        half = wp.sin(wp.float64(0.5) * theta) / theta
        a = wp.sin(theta) / theta
        c = wp.float64(2.0) * half * half
    k = wp.skew(w)
    return wp.identity(n=3, dtype=wp.float64) + a * k + c * (k * k)


@wp.kernel
def update(step: wp.array2d(dtype=wp.float64), beta_solution: wp.array2d(dtype=wp.float64),
           group: wp.array(dtype=int), world_rot: wp.array3d(dtype=wp.float64), with_pose: int,
           with_shape: int, rot: wp.array3d(dtype=wp.float64), betas: wp.array2d(dtype=wp.float64),
           trans: wp.array2d(dtype=wp.float64)):
    # thread per (frame, joint; one joint without pose): the damped step's update, R_j ←
    # R_j exp(W_jᵀ δ_j) with W the step's world rotations; joint 0's thread adds trans
    # and its group's dβ = -beta_solution
    b, j = wp.tid()
    f = step.shape[1]
    if with_pose != 0:
        delta = wp.vec3d(step[b, 3 * j], step[b, 3 * j + 1], step[b, 3 * j + 2])
        turn = rodrigues(wp.transpose(load33(world_rot, b, j)) * delta)
        store33(rot, b, j, load33(rot, b, j) * turn)
    if j == 0:
        for c in range(3):
            trans[b, c] = trans[b, c] + step[b, f - 3 + c]
        if with_shape != 0:
            for s in range(betas.shape[1]):
                betas[b, s] = betas[b, s] - beta_solution[group[b], s]


@wp.kernel
def store_errors(sums: wp.array2d(dtype=float), first: int, n_verts: int,
                 error: wp.array(dtype=wp.float64), max_error: wp.array(dtype=wp.float64)):
    # thread per chunk frame: mean and max vertex distance from the residual pass's sums
    b = wp.tid()
    error[first + b] = wp.float64(sums[b, 3]) / wp.float64(n_verts)
    max_error[first + b] = wp.float64(sums[b, 4])


@wp.kernel
def axis_angle(rot: wp.array3d(dtype=wp.float64), out: wp.array2d(dtype=wp.float64)):
    # thread per (frame, joint): the local rotation as axis-angle (rotations.
    # axis_angle_from_matrix: Shepperd's quaternion from the largest of its 4 candidate
    # components, then angle in [0, π]) into out[b, 3k..3k+2]
    b, k = wp.tid()
    m = load33(rot, b, k)
    one = wp.float64(1.0)
    two = wp.float64(2.0)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    best = int(0)
    top = one + tr
    for i in range(1, 4):
        cand = one + two * m[i - 1, i - 1] - tr
        if cand > top:
            best = i
            top = cand
    q = wp.vec4d(one + tr, m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1])
    if best == 1:
        q = wp.vec4d(m[2, 1] - m[1, 2], top, m[0, 1] + m[1, 0], m[0, 2] + m[2, 0])
    elif best == 2:
        q = wp.vec4d(m[0, 2] - m[2, 0], m[0, 1] + m[1, 0], top, m[1, 2] + m[2, 1])
    elif best == 3:
        q = wp.vec4d(m[1, 0] - m[0, 1], m[0, 2] + m[2, 0], m[1, 2] + m[2, 1], top)
    q = q / (two * wp.sqrt(wp.max(top, wp.float64(1e-300))))
    if q[0] < wp.float64(0.0):
        q = -q
    axis = wp.vec3d(q[1], q[2], q[3])
    s = wp.length(axis)
    factor = two  # angle / sin(angle / 2), its limit as s -> 0
    if s > wp.float64(1e-12):
        factor = two * wp.atan2(s, q[0]) / s
    for c in range(3):
        out[b, 3 * k + c] = axis[c] * factor
