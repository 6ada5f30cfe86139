"""Warp kernels: forward kinematics (a thread per body) and fused shape blend + pose
blend + sparse LBS (a thread per body and vertex). Sizes come from array shapes, so
one compiled module serves every model."""
import warp as wp

wp.set_module_options({"enable_backward": False})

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
    transforms: wp.array2d(dtype=mat34),  # out B×K: [R | g - R j]
    joints: wp.array2d(dtype=wp.vec3),  # out B×K
    pose_feature: wp.array2d(dtype=float),  # out B×9(K-1): R_k - I, k >= 1
):
    # thread per body: the chain runs in joint order, parents already done
    b = wp.tid()
    row = b * (1 - shared_betas)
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
            for r in range(3):
                for c in range(3):
                    identity = float(0.0)
                    if r == c:
                        identity = 1.0
                    pose_feature[b, (k - 1) * 9 + r * 3 + c] = R[r, c] - identity
        t = world_t - world_R @ j
        transforms[b, k] = mat34(world_R[0, 0], world_R[0, 1], world_R[0, 2], t[0],
                                 world_R[1, 0], world_R[1, 1], world_R[1, 2], t[1],
                                 world_R[2, 0], world_R[2, 1], world_R[2, 2], t[2])
        joints[b, k] = world_t
    for k in range(parents.shape[0]):
        joints[b, k] = joints[b, k] + trans[b]


# Bodies per skinning thread: each blend-shape entry a thread loads serves this many
# bodies. Measured on an H100 at batch 16384 (bench/RESULTS.md), bodies/s: 1: 393k,
# 2: 710k, 4: 824k, 8: 753k, 16: 699k, 32: 677k.
BODY_TILE = wp.constant(4)
body_tile_xyz = wp.types.matrix(shape=(BODY_TILE, 3), dtype=wp.float32)


@wp.kernel
def skin_vertices(
    v_template: wp.array(dtype=wp.vec3),  # N
    shapedirs: wp.array2d(dtype=wp.vec3),  # S×N
    posedirs: wp.array2d(dtype=wp.vec3),  # P×N
    skin_joints: wp.array2d(dtype=int),  # N×T
    skin_weights: wp.array2d(dtype=float),  # N×T
    betas: wp.array2d(dtype=float),  # B×n or 1×n
    shared_betas: int,
    pose_feature: wp.array2d(dtype=float),  # B×P
    transforms: wp.array2d(dtype=mat34),  # B×K
    trans: wp.array(dtype=wp.vec3),  # B
    vertices: wp.array2d(dtype=wp.vec3),  # out B×N
):
    # thread per (tile of BODY_TILE bodies, vertex), vertex fastest: a warp shares its
    # bodies' pose features (broadcast loads) and reads neighbouring blend-shape entries
    tile, v = wp.tid()
    batch = pose_feature.shape[0]
    b0 = tile * BODY_TILE
    x = body_tile_xyz()
    base = v_template[v]
    for t in range(wp.static(BODY_TILE)):
        row = wp.min(b0 + t, batch - 1) * (1 - shared_betas)
        xt = base
        for s in range(betas.shape[1]):
            xt += shapedirs[s, v] * betas[row, s]
        x[t] = xt
    for p in range(pose_feature.shape[1]):
        d = posedirs[p, v]
        for t in range(wp.static(BODY_TILE)):
            x[t] = x[t] + d * pose_feature[wp.min(b0 + t, batch - 1), p]
    for t in range(wp.static(BODY_TILE)):
        b = b0 + t
        if b < batch:
            xt = x[t]
            out = wp.vec3(0.0)
            for i in range(skin_joints.shape[1]):
                M = transforms[b, skin_joints[v, i]]
                out += skin_weights[v, i] * wp.vec3(
                    M[0, 0] * xt[0] + M[0, 1] * xt[1] + M[0, 2] * xt[2] + M[0, 3],
                    M[1, 0] * xt[0] + M[1, 1] * xt[1] + M[1, 2] * xt[2] + M[1, 3],
                    M[2, 0] * xt[0] + M[2, 1] * xt[1] + M[2, 2] * xt[2] + M[2, 3])
            vertices[b, v] = out + trans[b]


@wp.kernel
def count_nonfinite(x: wp.array(dtype=float), counts: wp.array(dtype=int), slot: int):
    # thread per element; for checking device inputs
    i = wp.tid()
    if not wp.isfinite(x[i]):
        wp.atomic_add(counts, slot, 1)
