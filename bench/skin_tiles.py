"""Tile shapes of the blend GEMM and precision modes of the Warp skinning: bodies/s for each,
checked against the NumPy reference, at the batch sizes that fill a GPU. Writes JSON
rows and prints a table.

    python bench/skin_tiles.py --json bench/out/skin_tiles.json          # on a GPU
    python bench/skin_tiles.py --compile-only --arch 90 --cache DIR     # here, no GPU:
        compile every (shape, mode) for sm_90 into Warp kernel cache DIR (cuBLASDx
        compiles take tens of seconds each), so a short GPU session only runs them
"""
import argparse
import os
import sys

import numpy as np

SHIPPED = ((128, 64, 32), 128)
# (rows, columns, K chunk) of the blend GEMM per block, threads per block: the shipped
# shape and the runners-up of the design probe (bench/RESULTS.md)
SHAPES = [SHIPPED, ((128, 128, 32), 256), ((128, 256, 32), 256)]


def variants(shapes, precisions, vertex_dtypes):
    """(tile, threads, precision, vertex dtype) to time."""
    out = []
    for tile, threads in shapes:
        for precision in precisions:
            for dtype in vertex_dtypes:
                # float16 vertices and the fast modes at the shipped shape only: other
                # shapes compare on the default mode (each cuBLASDx compile is minutes)
                if (tile, threads) == SHIPPED or (dtype, precision) == ("float32", "fp32"):
                    out.append((tile, threads, precision, dtype))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", default="4096,16384", help="comma-separated batch sizes")
    ap.add_argument("--precision", help="comma-separated modes (default: every one of the engine)")
    ap.add_argument("--vertex-dtype", default="float32,float16", help="comma-separated")
    ap.add_argument("--json", help="write rows here")
    ap.add_argument("--cache", help="Warp kernel cache directory")
    ap.add_argument("--compile-only", action="store_true")
    ap.add_argument("--only", help="one shape, 'rows,columns,k,threads'")
    ap.add_argument("--arch", type=int, default=90, help="with --compile-only: CUDA arch")
    ap.add_argument("--model-size", choices=["smpl", "smplx"], default="smpl",
                    help="synthetic model of SMPL's sizes or SMPL-X's (10475 vertices, 55 joints, 20 betas)")
    args = ap.parse_args(argv)

    import warp as wp
    if args.cache:
        wp.config.kernel_cache_dir = args.cache
    wp.init()
    from smplgpu.kernels import warp_lbs

    from smplgpu import benchmark, reference, synthetic_model

    shapes = SHAPES
    if args.only:
        *tile, threads = map(int, args.only.split(","))
        shapes = [(tuple(tile), threads)]
    precisions = args.precision.split(",") if args.precision else list(benchmark.PRECISIONS)
    jobs = variants(shapes, precisions, args.vertex_dtype.split(","))
    if args.compile_only:
        modules = [(wp.get_module(warp_lbs.__name__), 256)]
        gemms = {(tile, threads, p) for tile, threads, p, _ in jobs}  # the vertex type is skin's overload
        modules += [(warp_lbs.blend_kernel(*tile, p).module, threads) for tile, threads, p in sorted(gemms)]
        for module, block_dim in modules:
            module.options["block_dim"] = block_dim  # what launch_tiled(block_dim=...) hashes
            for use_ptx in (False, True):
                wp.compile_aot_module(module, arch=args.arch, use_ptx=use_ptx)
            print("compiled", module.name, block_dim, flush=True)
        return 0

    from smplgpu.engine import Engine
    model = synthetic_model() if args.model_size == "smpl" else synthetic_model(n_verts=10475, n_joints=55, n_betas=20)
    flops = benchmark.blend_flops(model)
    check = benchmark.random_inputs(8, model.n_joints, model.n_betas, seed=1)
    expected = reference.forward(model, *check).vertices
    rows = []
    for tile, block_dim, precision, dtype in jobs:
        os.environ["SMPLGPU_WARP_TILE"] = ",".join(map(str, (*tile, block_dim)))
        engine = Engine(model, backend="warp", device="cuda:0", precision=precision)
        try:
            got = engine.forward(*check, vertex_dtype=dtype).vertices.astype(np.float64)
        except Exception as e:  # noqa: BLE001 (a shape this card cannot run: the others still run)
            print(f"tile {tile} threads {block_dim} {precision}: {e}", flush=True)
            continue
        error = float(np.abs(got - expected).max())
        for batch in map(int, args.batch.split(",")):
            inputs = [wp.array(a, device=engine.device)
                      for a in benchmark.random_inputs(batch, model.n_joints, model.n_betas, seed=batch)]
            seconds, reps = benchmark.time_call(
                lambda e=engine, x=inputs, d=dtype: e.forward(*x, vertex_dtype=d, check_inputs=False),
                lambda e=engine: wp.synchronize_device(e.device))
            peak = benchmark.arithmetic_peak(engine.device_info["name"], precision)
            rows.append({"tile": tile, "block_dim": block_dim, "precision": precision,
                         "vertex_dtype": dtype, "batch": batch, "seconds": seconds,
                         "bodies_per_s": batch / seconds, "max_error_m": error,
                         "model_size": args.model_size, "blend_flops_per_s": batch * flops / seconds,
                         "fraction_of_arithmetic_peak": batch * flops / seconds / peak if peak else None,
                         "device_name": engine.device_info["name"], "reps": reps})
            share = f"  {batch * flops / seconds / peak:6.1%} of {precision} peak" if peak else ""
            print(f"tile {tile} threads {block_dim:4d} {precision} {dtype} B={batch:6d} "
                  f"{batch / seconds / 1e6:7.3f}M bodies/s  max error {error:.2e} m{share}", flush=True)
    if args.json:
        benchmark.write_json(rows, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
