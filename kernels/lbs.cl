// smplgpu OpenCL kernels (OpenCL C 1.2, float32).
// Compile-time sizes (-D): K joints, N vertices, P = 9(K-1) pose features,
// T influences per vertex, S shape components in the model, BT bodies per skinning work-item.
// Layouts: xyz data packed [.., 3] (vload3/vstore3); blend shapes component-major,
// coordinate-planar: shapedirs[(s*3 + c)*N + v], posedirs[(p*3 + c)*N + v], so
// neighbouring work-items read neighbouring floats.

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
    __global const float *J_template,  // K×3
    __global const float *J_shapedirs, // K×S×3
    __global const int *parents,       // K
    __global float *transforms,        // out B×K×12: [R | g - R j] row-major
    __global float *joints,            // out B×K×3
    __global float *pose_feature,      // out B×P: R_k - I, k >= 1
    int batch) {
    int b = get_global_id(0);
    if (b >= batch) return;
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

// Work-item per (vertex, tile of BT bodies): each blend-shape row is read once per tile.
__kernel void skin_vertices(
    __global const float *v_template,   // N×3
    __global const float *shapedirs,    // S×3×N
    __global const float *posedirs,     // P×3×N
    __global const int *skin_joints,    // N×T
    __global const float *skin_weights, // N×T
    __global const float *betas, int n_betas, int shared_betas,
    __global const float *pose_feature, // B×P
    __global const float *transforms,   // B×K×12
    __global const float *trans,        // B×3
    __global float *vertices,           // out B×N×3
    int batch) {
    int v = get_global_id(0);
    int b0 = get_global_id(1) * BT;
    if (v >= N) return;
    int nb = min(BT, batch - b0);
    float3 base = vload3(v, v_template);
    float3 x[BT];
    for (int t = 0; t < BT; ++t) x[t] = base;
    for (int s = 0; s < n_betas; ++s) {
        float3 d = (float3)(shapedirs[(s * 3) * N + v], shapedirs[(s * 3 + 1) * N + v],
                            shapedirs[(s * 3 + 2) * N + v]);
        for (int t = 0; t < BT; ++t) {
            int row = shared_betas ? 0 : min(b0 + t, batch - 1);
            x[t] += d * betas[row * n_betas + s];
        }
    }
    for (int p = 0; p < P; ++p) {
        float3 d = (float3)(posedirs[(p * 3) * N + v], posedirs[(p * 3 + 1) * N + v],
                            posedirs[(p * 3 + 2) * N + v]);
        for (int t = 0; t < BT; ++t)
            x[t] += d * pose_feature[min(b0 + t, batch - 1) * P + p];
    }
    for (int t = 0; t < nb; ++t) {
        int b = b0 + t;
        float3 out = vload3(b, trans);
        for (int i = 0; i < T; ++i) {
            __global const float *M = transforms + (b * K + skin_joints[v * T + i]) * 12;
            float w = skin_weights[v * T + i];
            float4 h = (float4)(x[t], 1.0f);
            out += w * (float3)(dot(vload4(0, M), h), dot(vload4(0, M + 4), h), dot(vload4(0, M + 8), h));
        }
        vstore3(out, b * N + v, vertices);
    }
}
