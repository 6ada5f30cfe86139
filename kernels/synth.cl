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

// Work-item per body: the box of its projected mesh without storing a vertex, the mesh
// laid out by smplgpu/mesh_blocks.py (models without pose blend shapes): each block of
// 16 vertices is shape-blended, skinned over its joints' dense weights and projected as
// float16 vectors. -D S (shape components), JB (joints a block at most).
// Operators, not fmin()/select(): some CPU runtimes call those builtins out of line.
#define LESS(a, b) ((a) < (b) ? (a) : (b))
#define MORE(a, b) ((a) > (b) ? (a) : (b))
__kernel void mesh_boxes(
    __global const float16 *block_template,  // blocks×3
    __global const float16 *block_shapes,    // blocks×S×3
    __global const float16 *block_weights,   // blocks×JB
    __global const int *block_joints,        // blocks×JB
    __global const int *block_count,         // blocks
    int n_blocks,
    __global const float *betas,             // n×S
    __global const float *transforms,        // n×K×12 [R | t] row-major
    __global const float *trans,             // n×3
    __global const float *cameras,           // n×CAMERA
    __global int *boxes,                     // out n×4 ordered ints
    int n) {
    int i = get_global_id(0);
    if (i >= n) return;
    float beta[S];
    for (int s = 0; s < S; ++s) beta[s] = betas[i * S + s];
    float cam[CAMERA];
    for (int k = 0; k < CAMERA; ++k) cam[k] = cameras[i * CAMERA + k];
    float3 o = vload3(i, trans);
    __global const float *G = transforms + (size_t)i * K * 12;
    float16 u_lo = (float16)(INFINITY), v_lo = u_lo, u_hi = -u_lo, v_hi = -u_lo;
    for (int b = 0; b < n_blocks; ++b) {
        float16 x = block_template[3 * b], y = block_template[3 * b + 1], z = block_template[3 * b + 2];
        __global const float16 *d = block_shapes + (size_t)b * S * 3;
        for (int s = 0; s < S; ++s) {
            x += d[3 * s] * beta[s];
            y += d[3 * s + 1] * beta[s];
            z += d[3 * s + 2] * beta[s];
        }
        float16 px = (float16)(o.x), py = (float16)(o.y), pz = (float16)(o.z);
        for (int j = 0; j < block_count[b]; ++j) {
            __global const float *M = G + block_joints[b * JB + j] * 12;
            float16 w = block_weights[b * JB + j];
            px += w * (M[0] * x + M[1] * y + M[2] * z + M[3]);
            py += w * (M[4] * x + M[5] * y + M[6] * z + M[7]);
            pz += w * (M[8] * x + M[9] * y + M[10] * z + M[11]);
        }
        float16 cx = cam[3] * px + cam[4] * py + cam[5] * pz + cam[12];
        float16 cy = cam[6] * px + cam[7] * py + cam[8] * pz + cam[13];
        float16 inv = 1.0f / (cam[9] * px + cam[10] * py + cam[11] * pz + cam[14]);
        float16 u = cam[0] * cx * inv + cam[1], v = cam[0] * cy * inv + cam[2];
        u_lo = LESS(u, u_lo);
        u_hi = MORE(u, u_hi);
        v_lo = LESS(v, v_lo);
        v_hi = MORE(v, v_hi);
    }
    float4 box = (float4)(u_lo.s0, v_lo.s0, u_hi.s0, v_hi.s0);
    const float *a = (const float *)&u_lo, *b = (const float *)&v_lo;
    const float *c = (const float *)&u_hi, *e = (const float *)&v_hi;
    for (int l = 1; l < 16; ++l)
        box = (float4)(LESS(a[l], box.x), LESS(b[l], box.y), MORE(c[l], box.z), MORE(e[l], box.w));
    vstore4((int4)(ordered(box.x), ordered(box.y), ordered(box.z), ordered(box.w)), i, boxes);
}
