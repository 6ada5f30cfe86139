"""A design probe for the skinning kernel (issue #12): how fast Warp's tile GEMM
(`wp.tile_matmul`, cuBLASDx) runs the blend product alone at larger tiles than the fused
kernel can afford, and what a two-pass design (the product written to device memory,
then a thread per vertex adds the template and skins) would give in bodies/s, beside
the shipped fused kernel on the same card. Writes JSON rows and prints a table.

    python bench/tile_gemm.py --json bench/out/tile_gemm.json          # on a GPU
    python bench/tile_gemm.py --compile-only --arch 90 --cache DIR    # here, no GPU
"""
import argparse
import functools
import sys

import numpy as np

# (rows of bodies, columns, K chunk) per block, threads per block
SHAPES = [((64, 64, 32), 128), ((128, 64, 32), 128), ((128, 128, 32), 256), ((128, 256, 32), 256)]
PRECISIONS = ("fp32", "tf32", "fp16")


@functools.cache
def gemm_kernel(wp, tm, tn, tk, precision):
    from smplgpu.kernels.warp_lbs import OPERAND_DTYPE
    operand = OPERAND_DTYPE[precision]
    tf32 = precision == "tf32"

    @wp.kernel(module="unique", module_options={"enable_backward": False})
    def gemm(a: wp.array2d(dtype=operand), b: wp.array2d(dtype=operand), c: wp.array2d(dtype=float)):
        i, j, _lane = wp.tid()
        acc = wp.tile_zeros(shape=(tm, tn), dtype=float)
        for k0 in range(0, a.shape[1], tk):
            ta = wp.tile_load(a, shape=(tm, tk), offset=(i * tm, k0), storage="shared")
            tb = wp.tile_load(b, shape=(tk, tn), offset=(k0, j * tn), storage="shared")
            if wp.static(tf32):
                wp.tile_matmul(ta, tb, acc, precision="tf32")
            else:
                wp.tile_matmul(ta, tb, acc)
        wp.tile_store(c, acc, offset=(i * tm, j * tn))

    return gemm


@functools.cache
def skin_from_rest_kernel(wp):
    from smplgpu.kernels.warp_lbs import mat34

    @wp.kernel(module="unique", module_options={"enable_backward": False})
    def skin_from_rest(offsets: wp.array2d(dtype=float), v_template: wp.array(dtype=wp.vec3),
                       skin_joints: wp.array2d(dtype=int), skin_weights: wp.array2d(dtype=float),
                       transforms: wp.array2d(dtype=mat34), trans: wp.array(dtype=wp.vec3),
                       vertices: wp.array2d(dtype=wp.vec3)):
        b, v = wp.tid()
        t = v_template[v]
        x = offsets[b, 3 * v] + t[0]
        y = offsets[b, 3 * v + 1] + t[1]
        z = offsets[b, 3 * v + 2] + t[2]
        out = wp.vec3(0.0)
        for s in range(skin_joints.shape[1]):
            M = transforms[b, skin_joints[v, s]]
            out += skin_weights[v, s] * wp.vec3(
                M[0, 0] * x + M[0, 1] * y + M[0, 2] * z + M[0, 3],
                M[1, 0] * x + M[1, 1] * y + M[1, 2] * z + M[1, 3],
                M[2, 0] * x + M[2, 1] * y + M[2, 2] * z + M[2, 3])
        vertices[b, v] = out + trans[b]

    return skin_from_rest


def padded(n, m):
    return -(-n // m) * m


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, default=16384)
    ap.add_argument("--precision", default=",".join(PRECISIONS))
    ap.add_argument("--json")
    ap.add_argument("--cache", help="Warp kernel cache directory")
    ap.add_argument("--compile-only", action="store_true")
    ap.add_argument("--arch", type=int, default=90)
    ap.add_argument("--device", default="cuda:0", help="cpu: a smoke test of the script")
    args = ap.parse_args(argv)

    import warp as wp
    if args.cache:
        wp.config.kernel_cache_dir = args.cache
    wp.init()
    precisions = args.precision.split(",")
    jobs = [(tile, threads, p) for tile, threads in SHAPES for p in precisions]
    if args.compile_only:
        modules = [(gemm_kernel(wp, *tile, p).module, threads) for tile, threads, p in jobs]
        modules.append((skin_from_rest_kernel(wp).module, 256))
        for module, block_dim in modules:
            module.options["block_dim"] = block_dim
            for use_ptx in (False, True):
                wp.compile_aot_module(module, arch=args.arch, use_ptx=use_ptx)
            print("compiled", module.name, block_dim, flush=True)
        return 0

    from smplgpu.kernels.warp_lbs import OPERAND_DTYPE, mat34

    from smplgpu import Engine, benchmark, synthetic_model
    model = synthetic_model()
    dev = args.device
    sync = lambda: wp.synchronize_device(dev)  # noqa: E731
    rng = np.random.default_rng(0)
    B, F, C = args.batch, model.n_pose_features + model.n_betas, 3 * model.n_verts
    rows = []
    # the shipped fused kernel and forward kinematics alone, same card, same run
    engine = Engine(model, backend="warp", device=dev)
    inputs = [wp.array(a, device=dev) for a in benchmark.random_inputs(B, model.n_joints, model.n_betas, seed=B)]
    fused, _ = benchmark.time_call(lambda: engine.forward(*inputs, check_inputs=False), sync)
    fk, _ = benchmark.time_call(lambda: engine.forward_kinematics(*inputs, check_inputs=False), sync)
    print(f"shipped fused kernel fp32: {B / fused / 1e6:.3f}M bodies/s; forward kinematics alone {fk * 1e3:.3f} ms")
    rows.append({"design": "fused", "precision": "fp32", "batch": B, "seconds": fused,
                 "bodies_per_s": B / fused, "fk_seconds": fk})
    transforms = wp.array(np.tile(np.eye(3, 4, dtype=np.float32), (B, model.n_joints, 1, 1)), dtype=mat34, device=dev)
    trans = wp.array(rng.normal(0, 1, (B, 3)).astype(np.float32), dtype=wp.vec3, device=dev)
    skin = skin_from_rest_kernel(wp)
    model_arrays = [wp.array(model.v_template, dtype=wp.vec3, device=dev),
                    wp.array(model.skin_joints, dtype=int, device=dev),
                    wp.array(model.skin_weights, dtype=float, device=dev)]
    vertices = wp.empty((B, model.n_verts), dtype=wp.vec3, device=dev)
    for (tm, tn, tk), threads, precision in jobs:
        np_type = np.float16 if precision == "fp16" else np.float32
        a_host = rng.normal(0, 0.3, (padded(B, tm), padded(F, tk))).astype(np_type)
        b_host = rng.normal(0, 0.01, (padded(F, tk), padded(C, tn))).astype(np_type)
        a = wp.array(a_host, dtype=OPERAND_DTYPE[precision], device=dev)
        b = wp.array(b_host, dtype=OPERAND_DTYPE[precision], device=dev)
        c = wp.zeros((a_host.shape[0], b_host.shape[1]), dtype=float, device=dev)
        kernel = gemm_kernel(wp, tm, tn, tk, precision)
        grid = (a_host.shape[0] // tm, b_host.shape[1] // tn)
        try:
            run = lambda: wp.launch_tiled(kernel, dim=grid, block_dim=threads, inputs=[a, b, c], device=dev)  # noqa: E731
            run()
            sync()
        except Exception as e:  # noqa: BLE001 (a shape this card cannot run)
            print(f"gemm {tm}x{tn}x{tk} {threads} {precision}: {e}")
            continue
        check = slice(0, 64)
        error = float(np.abs(c.numpy()[check] - a_host[check].astype(np.float64) @ b_host.astype(np.float64)).max())
        gemm_s, _ = benchmark.time_call(run, sync)
        flops = 2 * B * F * C
        skin_s, _ = benchmark.time_call(lambda: wp.launch(skin, dim=(B, model.n_verts), device=dev, inputs=[
            c, *model_arrays, transforms, trans, vertices]), sync)
        total = fk + gemm_s + skin_s
        rows.append({"design": "two-pass", "tile": [tm, tn, tk], "block_dim": threads, "precision": precision,
                     "batch": B, "gemm_seconds": gemm_s, "gemm_flops_per_s": flops / gemm_s,
                     "skin_seconds": skin_s, "fk_seconds": fk, "seconds": total,
                     "bodies_per_s": B / total, "gemm_max_abs_error": error,
                     "device_name": engine.device_info["name"]})
        print(f"gemm {tm:3d}x{tn:3d}x{tk:2d} {threads:3d} {precision}: {flops / gemm_s / 1e12:6.1f} TFLOP/s "
              f"({gemm_s * 1e3:.3f} ms, err {error:.1e}); skin {skin_s * 1e3:.3f} ms; two-pass "
              f"{B / total / 1e6:.3f}M bodies/s", flush=True)
    if args.json:
        benchmark.write_json(rows, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
