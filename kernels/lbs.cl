// smplgpu OpenCL kernels (OpenCL C 1.2, float32; float16 vertices as storage only).
// Compile-time sizes (-D): K joints, N vertices, NPAD = 16 × the blocks (the vertices
// regrouped in blocks of at most 16, padded to whole chunks of VB), P = 9(K-1)
// pose features, S shape components in the model, VB vertices (a multiple of 16) and BT
// bodies per skinning tile; POSE_BLEND 0 when the pose blend shapes are all zero;
// MIXED 1 when the model data holds several models of this topology (stacked, model
// first) and each body names its own; 0 for one model, whose code is as it always was.
// Layouts: joint data packed [.., 3] (vload3/vstore3); the template and the blend shapes
// component-major with rows planar per block of 16 vertices, padded to 3·NPAD:
// shapedirs[m][s][48·(v / 16) + 16c + v % 16], posedirs and v_template alike; vertices out
// packed [B][N][3].

float3 rest_joint(__global const float *J_template, __global const float *J_shapedirs,
                  __global const float *betas, int n_betas, int k) {
    float3 j = vload3(k, J_template);
    for (int s = 0; s < n_betas; ++s)
        j += vload3(k * S + s, J_shapedirs) * betas[s];
    return j;
}

// Axis-angle to a row-major 3×3 rotation; the series below 1e-4 rad keeps it exact at 0.
void rodrigues(float3 w, float *R) {
    float theta = length(w);
    float a, b;
    if (theta < 1e-4f) {
        a = 1.0f - theta * theta / 6.0f;
        b = 0.5f - theta * theta / 24.0f;
    } else {
        a = sin(theta) / theta;
        float s = sin(0.5f * theta) / theta;
        b = 2.0f * s * s;  // (1 - cos θ)/θ² without cancellation
    }
    float x = w.x, y = w.y, z = w.z;
    R[0] = 1.0f - b * (y * y + z * z); R[1] = -a * z + b * x * y;      R[2] = a * y + b * x * z;
    R[3] = a * z + b * x * y;          R[4] = 1.0f - b * (x * x + z * z); R[5] = -a * x + b * y * z;
    R[6] = -a * y + b * x * z;         R[7] = a * x + b * y * z;      R[8] = 1.0f - b * (x * x + y * y);
}

// Work-item per body: the chain runs in joint order (parents come first).
__kernel void forward_kinematics(
    __global const float *pose,        // B×K×3 axis-angle, or B×K×9 when pose_is_matrix
    int pose_is_matrix,
    __global const float *betas,       // B×n_betas, or n_betas when shared_betas
    int n_betas, int shared_betas,
    __global const float *trans,       // B×3
    __global const float *J_template,  // M×K×3
    __global const float *J_shapedirs, // M×K×S×3
    __global const int *parents,       // K
    __global const int *model_index,   // B, each body's model (read when MIXED)
    __global float *transforms,        // out B×K×12: [R | g - R j] row-major
    __global float *joints,            // out B×K×3
    __global float *pose_feature,      // out B×P: R_k - I, k >= 1
    int batch) {
    int b = get_global_id(0);
    if (b >= batch) return;
#if MIXED
    J_template += model_index[b] * K * 3;
    J_shapedirs += model_index[b] * K * S * 3;
#endif
    __global const float *beta = betas + (shared_betas ? 0 : b * n_betas);
    __global float *G = transforms + b * K * 12;
    float3 trans_b = vload3(b, trans);
    for (int k = 0; k < K; ++k) {
        float R[9];
        if (pose_is_matrix) {
            for (int i = 0; i < 9; ++i) R[i] = pose[(b * K + k) * 9 + i];
        } else {
            rodrigues(vload3(b * K + k, pose), R);
        }
        float3 j = rest_joint(J_template, J_shapedirs, beta, n_betas, k);
        float W[9];
        float3 g = j;
        int p = parents[k];
        if (p >= 0) {
            __global const float *Gp = G + p * 12;
            float3 offset = j - rest_joint(J_template, J_shapedirs, beta, n_betas, p);
            for (int r = 0; r < 3; ++r)
                for (int c = 0; c < 3; ++c)
                    W[r * 3 + c] = Gp[r * 4] * R[c] + Gp[r * 4 + 1] * R[3 + c] + Gp[r * 4 + 2] * R[6 + c];
            float3 gp = vload3(b * K + p, joints);
            g = gp + (float3)(dot(vload3(0, Gp), offset), dot(vload3(0, Gp + 4), offset),
                              dot(vload3(0, Gp + 8), offset));
            for (int i = 0; i < 9; ++i)
                pose_feature[b * P + (k - 1) * 9 + i] = R[i] - ((i % 4 == 0) ? 1.0f : 0.0f);
        } else {
            for (int i = 0; i < 9; ++i) W[i] = R[i];
        }
        __global float *Gk = G + k * 12;
        for (int r = 0; r < 3; ++r) {
            float3 row = (float3)(W[r * 3], W[r * 3 + 1], W[r * 3 + 2]);
            vstore3(row, 0, Gk + r * 4);
            Gk[r * 4 + 3] = (r == 0 ? g.x : r == 1 ? g.y : g.z) - dot(row, j);
        }
        vstore3(g, b * K + k, joints);  // without trans until the chain is done
    }
    for (int k = 0; k < K; ++k)
        vstore3(vload3(b * K + k, joints) + trans_b, b * K + k, joints);
}

// Work-item per (chunk of VB vertices, run of bodies_per_item slots). One model: slot b is
// body b. MIXED: slots hold the bodies sorted by model, each model's group padded to whole
// BT tiles (padding slots hold body -1), so every tile blends one model's rows, and runs
// (run_start) never cross from one model to the next: a CPU runtime walks the chunks of
// one run index before the next, so it streams one model's blend shapes at a time, as
// separate launches per model would. The pose blend is
// a blocked matrix product: 3*VB columns of each blend-shape row are loaded as float16
// vectors once per tile of BT bodies, and a work-item walks all its bodies over the same
// columns, so on a CPU its slice of posedirs stays in cache (posedirs is read from memory
// once per call, not once per body). Rows are planar per block of 16 vertices (16 x, then
// 16 y, then 16 z), so the skinning runs on 16 vertices at once: per block, each joint
// that any of its vertices uses adds its 3×4 transform, scaled by a 16-lane weight vector
// (zero for the vertices it does not move), to the blended transforms (the sum of w·G).
// The hot loops use operators and aligned vector loads, not fma()/vload16()/dot():
// some CPU runtimes (PoCL builds among them) call those builtins, min() too, out of line.
#define CH (3 * VB / 16)  // float16 chunks per work-item (VB is a multiple of 16)
typedef __global const float16 *rows16;  // 3·NPAD rows start 64-byte aligned
#define UNROLL _Pragma("unroll")  // so the accumulators live in registers
#define CLAMP(a, hi) ((a) < (hi) ? (a) : (hi))
#if MIXED
#define TILE_MODEL(b0) tile_model[(b0) / BT]
#define BODY(slot) slot_body[slot]
#define IS_BODY(b) ((b) >= 0)
#define READ_BODY(slot) (slot_body[slot] < 0 ? 0 : slot_body[slot])  // padding reads body 0, never written
#define RUN_FIRST run_start[run0 + get_global_id(1)]
#define RUN_LAST run_start[run0 + get_global_id(1) + 1]
#else
#define TILE_MODEL(b0) 0
#define BODY(slot) (slot)
#define IS_BODY(b) 1
#define READ_BODY(slot) CLAMP(slot, batch - 1)
#define RUN_FIRST ((run0 + get_global_id(1)) * bodies_per_item)
#define RUN_LAST CLAMP(first + bodies_per_item, batch)
#endif
__kernel void skin_vertices(
    __global const float *v_template,   // M×3·NPAD (zero-padded)
    __global const float *shapedirs,    // M×S×3·NPAD
    __global const float *posedirs,     // M×P×3·NPAD
    __global const int *block_vertex,   // NPAD: the vertex of each lane of each block of 16
    __global const int *block_size,     // NPAD/16: how many of its lanes are its own (the
                                        // rest repeat them, or pad: 0)
    __global const int *block_start,    // M·NPAD/16 + 1: each block's first (joint, weights) pair
    __global const int *block_joint,    // pairs: the joint
    __global const float *block_weight, // pairs × 16: its weight at each vertex of the block
    __global const float *betas, int n_betas, int shared_betas,
    __global const float *pose_feature, // B×P
    __global const float *transforms,   // B×K×12
    __global const float *trans,        // B×3
    __global float *vertices,           // out B×N×3 float32, when !half_out
    __global half *vertices_half,       // out B×N×3 float16 (round to nearest even), when half_out
    __global const int *slot_body,      // slots: the body in each (-1: padding), when MIXED
    __global const int *tile_model,     // slots / BT: each tile's model, when MIXED
    __global const int *run_start,      // runs + 1: each run's first slot, then the end, when MIXED
    int half_out, int bodies_per_item, int batch,  // batch: the number of slots
    int run0) {  // the launch's first run
    int chunk = get_global_id(0);
    int col = chunk * CH;  // in float16 units
    int first = RUN_FIRST;
    int last = RUN_LAST;
    for (int b0 = first; b0 < last; b0 += BT) {
        int m = TILE_MODEL(b0);  // the tile's model data (one model: 0, the only one)
        __global const float *tmpl = v_template + m * 3 * NPAD;
        __global const float *shape_rows = shapedirs + m * S * 3 * NPAD;
        __global const float *pose_rows = posedirs + m * P * 3 * NPAD;
        int block0 = m * (NPAD / 16) + chunk * (VB / 16);  // the chunk's first block of 16
        int rb[BT];  // the bodies whose inputs the tile reads (padding: a stand-in, never written)
        UNROLL for (int t = 0; t < BT; ++t) rb[t] = READ_BODY(b0 + t);
        float16 acc[BT][CH];
        UNROLL for (int t = 0; t < BT; ++t)
            UNROLL for (int c = 0; c < CH; ++c) acc[t][c] = ((rows16)tmpl)[col + c];
        for (int s = 0; s < n_betas; ++s) {
            rows16 row = (rows16)(shape_rows + s * 3 * NPAD) + col;
            UNROLL for (int t = 0; t < BT; ++t) {
                float beta = betas[(shared_betas ? 0 : rb[t]) * n_betas + s];
                UNROLL for (int c = 0; c < CH; ++c) acc[t][c] += row[c] * beta;
            }
        }
        for (int p = 0; p < P * POSE_BLEND; ++p) {  // POSE_BLEND 0: all-zero pose blend shapes
            rows16 row = (rows16)(pose_rows + p * 3 * NPAD) + col;
            float16 d[CH];
            UNROLL for (int c = 0; c < CH; ++c) d[c] = row[c];
            UNROLL for (int t = 0; t < BT; ++t) {
                float f = pose_feature[rb[t] * P + p];
                UNROLL for (int c = 0; c < CH; ++c) acc[t][c] += d[c] * f;
            }
        }
        // constant trip counts wherever acc is indexed, so it stays in registers
        UNROLL for (int t = 0; t < BT; ++t) {
            int b = BODY(b0 + t);
            if (b0 + t < last && IS_BODY(b)) {
                __global const float *tb = trans + 3 * b;
                __global const float *G = transforms + b * K * 12;
                for (int sb = 0; sb < VB / 16; ++sb) {
                    float16 x = acc[t][3 * sb], y = acc[t][3 * sb + 1], z = acc[t][3 * sb + 2];
                    float16 a[12];  // the block's blended transforms, a lane per vertex
                    UNROLL for (int i = 0; i < 12; ++i) a[i] = (float16)(0.0f);
                    int q_end = block_start[block0 + sb + 1];
                    for (int q = block_start[block0 + sb]; q < q_end; ++q) {
                        __global const float *M = G + block_joint[q] * 12;
                        float16 w = ((rows16)block_weight)[q];
                        UNROLL for (int i = 0; i < 12; ++i) a[i] += w * M[i];
                    }
                    float16 o[3];
                    o[0] = a[0] * x + a[1] * y + a[2] * z + a[3] + tb[0];
                    o[1] = a[4] * x + a[5] * y + a[6] * z + a[7] + tb[1];
                    o[2] = a[8] * x + a[9] * y + a[10] * z + a[11] + tb[2];
                    const float *os = (const float *)o;
                    int blk = chunk * (VB / 16) + sb;
                    __global const int *vs = block_vertex + 16 * blk;
                    int n_out = block_size[blk];
                    if (half_out) {  // storage-only half: no cl_khr_fp16 needed
                        __global half *hb = vertices_half + 3 * (size_t)b * N;
                        for (int u = 0; u < n_out; ++u)
                            for (int c = 0; c < 3; ++c)
                                vstore_half_rte(os[16 * c + u], 3 * vs[u] + c, hb);
                    } else {
                        __global float *fb = vertices + 3 * (size_t)b * N;
                        for (int u = 0; u < n_out; ++u)
                            for (int c = 0; c < 3; ++c)
                                fb[3 * vs[u] + c] = os[16 * c + u];
                    }
                }
            }
        }
    }
}
