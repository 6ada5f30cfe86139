// smplgpu synth kernels (OpenCL C 1.2, float32): the sampling of smplgpu/synth_sampling.py
// from the counter-based generator of smplgpu/counter_rng.py (32-bit hashes bit-identical
// to it), cameras, 2D joints, and the projected mesh's bounding box.
// Compile-time values (-D): K joints; DRAW_* the draw layout (counter_rng.DRAWS); the
// sampling constants of synth_sampling.KERNEL_CONSTANTS (FOCAL_LO, ...); CAMERA floats a
// camera (focal, principal point 2, R row-major 9, t 3) and VCHUNK vertices per
// work-item of project_vertices (synth_sampling).
#define GOLDEN 0x9E3779B9u
#define UNIT (1.0f / 16777216.0f)

uint mix32(uint x) {  // lowbias32
    x ^= x >> 16;
    x *= 0x7FEB352Du;
    x ^= x >> 15;
    x *= 0x846CA68Bu;
    return x ^ (x >> 16);
}

uint draw_bits(ulong seed, ulong index, uint draw) {
    uint h = mix32(draw + GOLDEN);
    h = mix32(h ^ (uint)index);
    h = mix32(h ^ (uint)(index >> 32));
    h = mix32(h ^ (uint)(seed >> 32));
    return mix32(h ^ (uint)seed);
}

float uniform(ulong seed, ulong index, uint draw, float lo, float hi) {
    return lo + (hi - lo) * ((float)(draw_bits(seed, index, draw) >> 8) * UNIT);
}

float normal(ulong seed, ulong index, uint draw) {  // Box-Muller; u1 in (0, 1]
    float u1 = ((float)(draw_bits(seed, index, draw) >> 8) + 1.0f) * UNIT;
    float u2 = (float)(draw_bits(seed, index, draw + 1) >> 8) * UNIT;
    return sqrt(-2.0f * log(u1)) * cos(2.0f * M_PI_F * u2);
}

// Work-item per sample: a bank frame, its root turned by a random yaw about +Y (as
// quaternions: no matrix log), placed on the ground; betas.
__kernel void sample_bodies(
    ulong seed, ulong first,                 // first: the shard's first global sample index
    __global const int *rows, int n,         // rows of the shard (n)
    __global const float *bank_pose,         // F×3K axis-angle
    __global const float *bank_height,       // F pelvis heights
    uint n_frames, int n_betas,
    __global float *pose,                    // out n×3K
    __global float *betas,                   // out n×n_betas
    __global float *trans) {                 // out n×3
    int i = get_global_id(0);
    if (i >= n) return;
    ulong g = first + (ulong)rows[i];
    uint f = draw_bits(seed, g, DRAW_FRAME) % n_frames;
    __global const float *src = bank_pose + (size_t)f * 3 * K;
    __global float *dst = pose + (size_t)i * 3 * K;
    for (int c = 3; c < 3 * K; ++c) dst[c] = src[c];
    float3 w = vload3(0, src);
    float theta = length(w);
    float s = theta < 1e-4f ? 0.5f - theta * theta / 48.0f : sin(0.5f * theta) / theta;
    float qw = cos(0.5f * theta);
    float3 qv = s * w;
    float half_yaw = 0.5f * uniform(seed, g, DRAW_YAW, -M_PI_F, M_PI_F);
    float3 up = (float3)(0.0f, sin(half_yaw), 0.0f);
    float rw = cos(half_yaw) * qw - dot(up, qv);
    float3 rv = cos(half_yaw) * qv + qw * up + cross(up, qv);
    if (rw < 0.0f) { rw = -rw; rv = -rv; }  // the rotation angle in [0, π]
    float len = length(rv);
    vstore3(rv * (len < 1e-6f ? 2.0f / rw : 2.0f * atan2(len, rw) / len), 0, dst);
    vstore3((float3)(uniform(seed, g, DRAW_X, -PLACEMENT, PLACEMENT), bank_height[f],
                     uniform(seed, g, DRAW_Z, -PLACEMENT, PLACEMENT)), i, trans);
    for (int c = 0; c < n_betas; ++c)
        betas[i * n_betas + c] = normal(seed, g, DRAW_BETAS + 2 * c);
}

float2 project(const float *cam, float3 p) {
    float3 c = (float3)(cam[3] * p.x + cam[4] * p.y + cam[5] * p.z + cam[12],
                        cam[6] * p.x + cam[7] * p.y + cam[8] * p.z + cam[13],
                        cam[9] * p.x + cam[10] * p.y + cam[11] * p.z + cam[14]);
    float inv = 1.0f / c.z;
    return (float2)(cam[0] * c.x * inv + cam[1], cam[0] * c.y * inv + cam[2]);
}

// Floats as ints of the same order, for atomic_min/max (OpenCL 1.2 has no float atomics);
// the map is its own inverse (smplgpu.synth_device decodes on the host).
int ordered(float x) {
    int i = as_int(x);
    return i >= 0 ? i : i ^ 0x7FFFFFFF;
}

// Work-item per body: a camera that keeps it in view, its 2D joints, an empty box.
__kernel void place_cameras(
    ulong seed, ulong first, __global const int *rows, int n,
    __global const float *joints,   // n×K×3
    float width, float height,
    __global float *cameras,        // out n×CAMERA
    __global float *joints2d,       // out n×K×2
    __global int *boxes) {          // out n×4 (ordered ints), emptied for project_vertices
    int i = get_global_id(0);
    if (i >= n) return;
    ulong g = first + (ulong)rows[i];
    __global const float *J = joints + (size_t)i * K * 3;
    float3 lo = vload3(0, J), hi = lo;
    for (int k = 1; k < K; ++k) {
        lo = fmin(lo, vload3(k, J));
        hi = fmax(hi, vload3(k, J));
    }
    float3 mid = 0.5f * (lo + hi);
    float radius = 0.0f;
    for (int k = 0; k < K; ++k) radius = fmax(radius, length(vload3(k, J) - mid));
    radius += FLESH;
    float focal = uniform(seed, g, DRAW_FOCAL, FOCAL_LO, FOCAL_HI) * fmax(width, height);
    float cx = width * (0.5f + uniform(seed, g, DRAW_CX, -CENTER_JITTER, CENTER_JITTER));
    float cy = height * (0.5f + uniform(seed, g, DRAW_CY, -CENTER_JITTER, CENTER_JITTER));
    float fill = uniform(seed, g, DRAW_FILL, FILL_LO, FILL_HI);
    float distance = focal * radius / (0.5f * fmin(width, height) * fill);
    float azimuth = uniform(seed, g, DRAW_AZIMUTH, -M_PI_F, M_PI_F);
    float elevation = uniform(seed, g, DRAW_ELEVATION, ELEVATION_LO, ELEVATION_HI);
    float3 eye = mid + distance * (float3)(sin(azimuth) * cos(elevation), sin(elevation),
                                           cos(azimuth) * cos(elevation));
    float3 look = (float3)(normal(seed, g, DRAW_LOOK), normal(seed, g, DRAW_LOOK + 2),
                           normal(seed, g, DRAW_LOOK + 4));
    float3 forward = normalize(mid + LOOK_JITTER * look - eye);
    float3 right = normalize(cross(forward, (float3)(0.0f, 1.0f, 0.0f)));
    float3 down = cross(forward, right);
    float cam[CAMERA] = {focal, cx, cy, right.x, right.y, right.z, down.x, down.y, down.z,
                         forward.x, forward.y, forward.z,
                         -dot(right, eye), -dot(down, eye), -dot(forward, eye)};
    for (int c = 0; c < CAMERA; ++c) cameras[i * CAMERA + c] = cam[c];
    for (int k = 0; k < K; ++k)
        vstore2(project(cam, vload3(i * K + k, joints)), i * K + k, joints2d);
    vstore4((int4)(INT_MAX, INT_MAX, INT_MIN, INT_MIN), i, boxes);
}

// Work-item per (chunk of VCHUNK vertices, body): projects the chunk, widens the body's
// box by the chunk's (min and max are exact, so the order of the atomics is not seen),
// and stores the pixels when asked (store: 0 none, 1 float32, 2 float16).
__kernel void project_vertices(
    __global const float *vertices,   // n×N×3
    int n_verts,
    __global const float *cameras,    // n×CAMERA
    __global int *boxes,              // n×4, from place_cameras
    __global float *vertices2d,       // out n×N×2 when store == 1
    __global half *vertices2d_half,   // out n×N×2 when store == 2 (storage only)
    int store, int n) {
    int i = get_global_id(1);
    if (i >= n) return;
    int v0 = get_global_id(0) * VCHUNK;
    int v1 = min(v0 + VCHUNK, n_verts);
    float cam[CAMERA];
    for (int c = 0; c < CAMERA; ++c) cam[c] = cameras[i * CAMERA + c];
    float2 lo = (float2)(INFINITY), hi = (float2)(-INFINITY);
    for (int v = v0; v < v1; ++v) {
        size_t o = (size_t)i * n_verts + v;
        float2 uv = project(cam, vload3(o, vertices));
        lo = fmin(lo, uv);
        hi = fmax(hi, uv);
        if (store == 1) vstore2(uv, o, vertices2d);
        if (store == 2) vstore_half2_rte(uv, o, vertices2d_half);
    }
    if (v0 < v1) {
        atomic_min(boxes + 4 * i, ordered(lo.x));
        atomic_min(boxes + 4 * i + 1, ordered(lo.y));
        atomic_max(boxes + 4 * i + 2, ordered(hi.x));
        atomic_max(boxes + 4 * i + 3, ordered(hi.y));
    }
}

// Work-item per (index, draw): the generator's raw words, for holding every backend to
// smplgpu.counter_rng bit for bit.
__kernel void hash_draws(ulong seed, __global const ulong *index, uint first_draw, int n_draws,
                         __global uint *out, int n) {
    int i = get_global_id(0), d = get_global_id(1);
    if (i < n && d < n_draws) out[i * n_draws + d] = draw_bits(seed, index[i], first_draw + d);
}

// Work-item per BB bodies, work-groups of one work-item (PoCL keeps private arrays for a
// whole work-group): the box of each body's projected mesh without storing a vertex, the
// mesh laid out by smplgpu/mesh_blocks.py (models without pose blend shapes). Each group
// of blocks first bounds its blocks, 16 lanes: the group's transforms applied to each
// block's representative vertex, blended within the block's range of weights, grown by
// its radius and projected; the representatives' own pixels give a box of real
// vertices. Then only the blocks whose bound is not inside the box found so far are
// shape-blended, skinned over their joints' dense weights and projected, 16 vertices as
// float16 (16-lane float32) vectors. A skipped block lies inside: the boxes are those of
// every vertex, bit for bit. Requires focal > 0 (synth_sampling's cameras).
// -D S (shape components), JB (joints a block at most), JG (joints a group at most),
// NG (groups), BB (bodies a work-item: each group's and block's data is read once for
// BB bodies).
// Operators, not fmin()/select(): some CPU runtimes call those builtins out of line.
#define LESS(a, b) ((a) < (b) ? (a) : (b))
#define MORE(a, b) ((a) > (b) ? (a) : (b))
// The bound's radius grows by this much of the hull's distance from the camera and of
// the representative's distance from the model's origin (the vertices round at both
// sizes: a template far from the origin rounds coarser than the camera-space hull):
// far above float32 rounding of both (~1e-6 of them), so a block is skipped only when
// its float32 pixels lie inside the box too.
#define BOUND_SLACK 1e-4f

// 16 points (x, y, z vectors at base) plus their shape blend (dirs: S×3 vectors).
void blend_shapes(__global const float16 *base, __global const float16 *dirs, const float *beta,
                  float16 *x, float16 *y, float16 *z) {
    float16 a = base[0], b = base[1], c = base[2];
    for (int s = 0; s < S; ++s) {
        a += dirs[3 * s] * beta[s];
        b += dirs[3 * s + 1] * beta[s];
        c += dirs[3 * s + 2] * beta[s];
    }
    *x = a; *y = b; *z = c;
}

// A transform (camera space, 3×4 row-major) applied to 16 points: one expression for
// the representatives and the blocks, so both round alike.
#define APPLY(M, x, y, z, r) ((M)[4 * (r)] * (x) + (M)[4 * (r) + 1] * (y) + (M)[4 * (r) + 2] * (z) + (M)[4 * (r) + 3])

float hmin(float16 a) {
    float8 b = LESS(a.lo, a.hi);
    float4 c = LESS(b.lo, b.hi);
    float2 d = LESS(c.lo, c.hi);
    return LESS(d.x, d.y);
}

// Folds pixels into a body's box lanes (u_lo, v_lo, -u_hi, -v_hi).
void widen(float16 *lanes, float16 u, float16 v) {
    lanes[0] = LESS(u, lanes[0]);
    lanes[1] = LESS(v, lanes[1]);
    lanes[2] = LESS(-u, lanes[2]);
    lanes[3] = LESS(-v, lanes[3]);
}

float4 box_of(const float16 *lanes) {
    return (float4)(hmin(lanes[0]), hmin(lanes[1]), -hmin(lanes[2]), -hmin(lanes[3]));
}

__kernel void mesh_boxes(
    __global const float16 *block_template,  // blocks×3
    __global const float16 *block_shapes,    // blocks×S×3
    __global const float16 *block_weights,   // blocks×JB
    __global const int *block_joints,        // blocks×JB
    __global const int *block_count,         // blocks
    __global const int *group_first,         // NG: its first block
    __global const int *group_blocks,        // NG: how many blocks (≤ 16)
    __global const int *group_joints,        // NG×JG, ascending
    __global const int *group_count,         // NG
    __global const int *group_dominant,      // NG: where the dominant joint is in its joints
    __global const float16 *rep,             // NG×3: representative vertices
    __global const float16 *rep_shapes,      // NG×S×3
    __global const float16 *rep_weights,     // NG×JG
    __global const float16 *weight_range,    // NG×JG×2: least, most
    __global const float16 *radius,          // NG×(1+S): ρ, μ_s
    __global const float *betas,             // n×S
    __global const float *transforms,        // n×K×12 [R | t] row-major
    __global const float *trans,             // n×3
    __global const float *cameras,           // n×CAMERA
    __global int *boxes,                     // out n×4 ordered ints
    int n) {
    int i0 = get_global_id(0) * BB;
    if (i0 >= n) return;
    int nb = min(BB, n - i0);
    float beta[BB][S], size[BB][S];  // size: |β|
    float C[BB][K * 12];             // camera rotation × [R | t + trans] + camera t
    float lens[BB][3];               // focal, principal point
    for (int q = 0; q < nb; ++q) {
        int i = i0 + q;
        for (int s = 0; s < S; ++s) {
            beta[q][s] = betas[i * S + s];
            size[q][s] = MORE(beta[q][s], -beta[q][s]);
        }
        __global const float *cam = cameras + i * CAMERA;
        float3 o = vload3(i, trans);
        for (int c = 0; c < 3; ++c) lens[q][c] = cam[c];
        for (int k = 0; k < K; ++k) {
            __global const float *M = transforms + ((size_t)i * K + k) * 12;
            float *D = C[q] + k * 12;
            for (int r = 0; r < 3; ++r) {
                float a = cam[3 + 3 * r], b = cam[4 + 3 * r], c = cam[5 + 3 * r];
                for (int col = 0; col < 3; ++col) D[4 * r + col] = a * M[col] + b * M[4 + col] + c * M[8 + col];
                D[4 * r + 3] = a * (M[3] + o.x) + b * (M[7] + o.y) + c * (M[11] + o.z) + cam[12 + r];
            }
        }
    }
    float16 lanes[BB][4];      // per body: the box so far, as lanes
    float16 bound[BB][NG][4];  // per body and group: each block's bound (u_lo, v_lo, u_hi, v_hi)
    for (int q = 0; q < nb; ++q)
        for (int c = 0; c < 4; ++c) lanes[q][c] = (float16)(INFINITY);
    for (int g = 0; g < NG; ++g) {
        __global const int *J = group_joints + g * JG;
        int count = group_count[g], d = group_dominant[g];
        for (int q = 0; q < nb; ++q) {
            float16 x, y, z, Q[JG][3];
            blend_shapes(rep + 3 * g, rep_shapes + (size_t)g * S * 3, beta[q], &x, &y, &z);
            float16 px = 0.0f, py = 0.0f, pz = 0.0f;
            for (int j = 0; j < count; ++j) {
                const float *M = C[q] + J[j] * 12;
                float16 w = rep_weights[g * JG + j];
                Q[j][0] = APPLY(M, x, y, z, 0);
                Q[j][1] = APPLY(M, x, y, z, 1);
                Q[j][2] = APPLY(M, x, y, z, 2);
                px += w * Q[j][0];
                py += w * Q[j][1];
                pz += w * Q[j][2];
            }
            float16 inv = 1.0f / pz;
            float f = lens[q][0];
            widen(lanes[q], f * px * inv + lens[q][1], f * py * inv + lens[q][2]);
            float16 lo[3], hi[3];
            for (int c = 0; c < 3; ++c) lo[c] = hi[c] = Q[d][c];
            for (int j = 0; j < count; ++j) {
                if (j == d) continue;  // the reference itself
                float16 least = weight_range[(g * JG + j) * 2], most = weight_range[(g * JG + j) * 2 + 1];
                for (int c = 0; c < 3; ++c) {
                    float16 e = Q[j][c] - Q[d][c], a = least * e, b = most * e;
                    lo[c] += LESS(a, b);
                    hi[c] += MORE(a, b);
                }
            }
            float16 r = radius[(size_t)g * (1 + S)];
            for (int s = 0; s < S; ++s) r += radius[(size_t)g * (1 + S) + 1 + s] * size[q][s];
            r += BOUND_SLACK * (MORE(hi[0], -lo[0]) + MORE(hi[1], -lo[1]) + hi[2]
                                + MORE(x, -x) + MORE(y, -y) + MORE(z, -z));
            float16 near = 1.0f / (lo[2] - r), far = 1.0f / (hi[2] + r);
            float16 xl = lo[0] - r, xh = hi[0] + r, yl = lo[1] - r, yh = hi[1] + r;
            float16 *out = bound[q][g];
            out[0] = f * LESS(xl * near, xl * far) + lens[q][1];
            out[1] = f * LESS(yl * near, yl * far) + lens[q][2];
            out[2] = f * MORE(xh * near, xh * far) + lens[q][1];
            out[3] = f * MORE(yh * near, yh * far) + lens[q][2];
            // behind or through the camera: no bound (NaN compares false: not inside)
            out[0] = lo[2] - r > 0.0f ? out[0] : (float16)(NAN);
        }
    }
    float4 box[BB];
    for (int q = 0; q < nb; ++q) box[q] = box_of(lanes[q]);
    for (int g = 0; g < NG; ++g) {
        for (int q = 0; q < nb; ++q) {
            const float16 *bq = bound[q][g];
            float4 bx = box[q];
            int16 inside = (bq[0] >= bx.x) & (bq[1] >= bx.y) & (bq[2] <= bx.z) & (bq[3] <= bx.w);
            const int *in = (const int *)&inside;
            bool grew = false;
            float f = lens[q][0];
            for (int l = 0; l < group_blocks[g]; ++l) {
                if (in[l]) continue;
                int b = group_first[g] + l;
                float16 x, y, z, px = 0.0f, py = 0.0f, pz = 0.0f;
                blend_shapes(block_template + 3 * b, block_shapes + (size_t)b * S * 3, beta[q], &x, &y, &z);
                for (int j = 0; j < block_count[b]; ++j) {
                    const float *M = C[q] + block_joints[b * JB + j] * 12;
                    float16 w = block_weights[b * JB + j];
                    px += w * APPLY(M, x, y, z, 0);
                    py += w * APPLY(M, x, y, z, 1);
                    pz += w * APPLY(M, x, y, z, 2);
                }
                float16 inv = 1.0f / pz;
                widen(lanes[q], f * px * inv + lens[q][1], f * py * inv + lens[q][2]);
                grew = true;
            }
            if (grew) box[q] = box_of(lanes[q]);
        }
    }
    for (int q = 0; q < nb; ++q) {
        float4 b = box[q];
        vstore4((int4)(ordered(b.x), ordered(b.y), ordered(b.z), ordered(b.w)), i0 + q, boxes);
    }
}
