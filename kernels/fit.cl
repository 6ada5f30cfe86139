// smplgpu fitting kernels (OpenCL C 1.2, float32): the per-vertex passes of smplgpu.fit.
// Compile-time sizes (-D): K joints, M fitted vertices, T influences per vertex, VB
// vertices per work-item of fit_residual.
// Layouts: xyz data packed [.., 3] (vload3/vstore3); transforms B×K×12 row-major [R | t];
// per-frame inputs (targets, vertex weights) hold every frame of the fit, and `first`
// is the chunk's first frame among them.

// Work-item per (vertex block, body): the posed vertex, its residual ρ = ω (v - y), the
// blended rotation's transpose applied to ρ, and the block's Σρ, Σ|v - y|, max |v - y|.
__kernel void fit_residual(
    __global const float *rest,          // b×M×3 rest vertices, blend shapes applied
    __global const float *target,        // B×M×3
    __global const float *weights,       // B×M vertex weights ω
    __global const float *transforms,    // b×K×12
    __global const float *trans,         // b×3
    __global const int *skin_joints,     // M×T
    __global const float *skin_weights,  // M×T
    __global float *rho,                 // out b×M×3
    __global float *turned,              // out b×M×3: B_iᵀ ρ_i
    __global float *partial,             // out b×NB×5, NB = get_global_size(0)
    int first, int batch) {
    int blk = get_global_id(0), b = get_global_id(1);
    if (b >= batch) return;
    __global const float *G = transforms + b * K * 12;
    float3 t = vload3(b, trans);
    float3 sum = (float3)(0.0f);
    float dsum = 0.0f, dmax = 0.0f;
    int v1 = min((blk + 1) * VB, M);
    for (int v = blk * VB; v < v1; ++v) {
        float B[12];
        for (int e = 0; e < 12; ++e) B[e] = 0.0f;
        for (int s = 0; s < T; ++s) {
            float w = skin_weights[v * T + s];
            __global const float *Gk = G + skin_joints[v * T + s] * 12;
            for (int e = 0; e < 12; ++e) B[e] += w * Gk[e];
        }
        float3 x = vload3(b * M + v, rest);
        float3 p = (float3)(B[0] * x.x + B[1] * x.y + B[2] * x.z + B[3],
                            B[4] * x.x + B[5] * x.y + B[6] * x.z + B[7],
                            B[8] * x.x + B[9] * x.y + B[10] * x.z + B[11]) + t;
        int row = (first + b) * M + v;
        float3 d = p - vload3(row, target);
        float dist = length(d);
        float3 r = weights[row] * d;
        vstore3(r, b * M + v, rho);
        vstore3((float3)(B[0] * r.x + B[4] * r.y + B[8] * r.z, B[1] * r.x + B[5] * r.y + B[9] * r.z,
                         B[2] * r.x + B[6] * r.y + B[10] * r.z), b * M + v, turned);
        sum += r;
        dsum += dist;
        dmax = fmax(dmax, dist);
    }
    __global float *out = partial + (b * get_global_size(0) + blk) * 5;
    out[0] = sum.x; out[1] = sum.y; out[2] = sum.z; out[3] = dsum; out[4] = dmax;
}

// Work-item per (joint, body): over the vertices that joint k weighs (CSR rows
// start[k]..start[k+1] of vertex, coef), Σ c s_i r_i x̂_iᵀ (12, row-major 3×4) and
// Σ c ω_i x̂_i (4), x̂ = [rest; 1], s_i = ω_i when scale_by_weight else 1.
__kernel void fit_moments(
    __global const float *rest,    // b×M×3
    __global const float *vec,     // r: b×M×3 (first = 0) or B×M×3 (first = the chunk's)
    __global const float *weights, // B×M
    int scale_by_weight,
    __global const int *start,     // K+1
    __global const int *vertex,    // start[K]
    __global const float *coef,    // start[K]
    __global float *moments,       // out b×K×16
    int vec_first, int first, int batch) {
    int k = get_global_id(0), b = get_global_id(1);
    if (b >= batch) return;
    float acc[16];
    for (int e = 0; e < 16; ++e) acc[e] = 0.0f;
    for (int e = start[k]; e < start[k + 1]; ++e) {
        int v = vertex[e];
        float3 x = vload3(b * M + v, rest);
        float om = weights[(first + b) * M + v];
        float cw = coef[e] * om;
        float3 r = vload3((vec_first + b) * M + v, vec) * (scale_by_weight ? cw : coef[e]);
        acc[0] += r.x * x.x; acc[1] += r.x * x.y; acc[2] += r.x * x.z; acc[3] += r.x;
        acc[4] += r.y * x.x; acc[5] += r.y * x.y; acc[6] += r.y * x.z; acc[7] += r.y;
        acc[8] += r.z * x.x; acc[9] += r.z * x.y; acc[10] += r.z * x.z; acc[11] += r.z;
        acc[12] += cw * x.x; acc[13] += cw * x.y; acc[14] += cw * x.z; acc[15] += cw;
    }
    __global float *out = moments + (b * K + k) * 16;
    for (int e = 0; e < 16; ++e) out[e] = acc[e];
}
