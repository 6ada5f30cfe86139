"""Tile shapes of the Warp skinning kernel: bodies/s for each, checked against the
NumPy reference, at the batch sizes that fill a GPU. Writes JSON rows and prints a table.

    python bench/skin_tiles.py --json bench/out/skin_tiles.json          # on a GPU
    python bench/skin_tiles.py --compile-only --arch 90 --cache DIR     # here, no GPU:
        compile every shape for sm_90 into Warp kernel cache DIR (cuBLASDx compiles
        take tens of seconds each), so a short GPU session only runs them
"""
import argparse
import json
import os
import sys

import numpy as np

# (bodies, vertices, K chunk) per block, threads per block
SHAPES = [((64, 32, 32), 128), ((64, 32, 16), 128), ((32, 32, 32), 128), ((64, 32, 32), 256),
          ((128, 32, 16), 256), ((64, 64, 16), 256), ((32, 64, 32), 128),
          ((128, 32, 16), 128), ((64, 64, 16), 128), ((64, 32, 16), 64), ((128, 64, 16), 256),
          ((32, 32, 16), 64), ((64, 32, 8), 128)]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", default="4096,16384", help="comma-separated batch sizes")
    ap.add_argument("--json", help="write rows here")
    ap.add_argument("--cache", help="Warp kernel cache directory")
    ap.add_argument("--compile-only", action="store_true")
    ap.add_argument("--only", help="one shape, 'bodies,vertices,k,threads'")
    ap.add_argument("--arch", type=int, default=90, help="with --compile-only: CUDA arch")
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
    if args.compile_only:
        jobs = [(wp.get_module(warp_lbs.__name__), 256)]
        jobs += [(warp_lbs.skin_kernel(*tile).module, block_dim) for tile, block_dim in shapes]
        for module, block_dim in jobs:
            module.options["block_dim"] = block_dim  # what launch_tiled(block_dim=...) hashes
            for use_ptx in (False, True):
                wp.compile_aot_module(module, arch=args.arch, use_ptx=use_ptx)
            print("compiled", module.name, block_dim, flush=True)
        return 0

    from smplgpu.engine import Engine
    model = synthetic_model()
    check = benchmark.random_inputs(8, model.n_joints, model.n_betas, seed=1)
    expected = reference.forward(model, *check).vertices
    rows = []
    for tile, block_dim in shapes:
        os.environ["SMPLGPU_WARP_TILE"] = ",".join(map(str, (*tile, block_dim)))
        engine = Engine(model, backend="warp", device="cuda:0")
        try:
            error = float(np.abs(engine.forward(*check).vertices - expected).max())
        except Exception as e:  # a shape this card cannot run (shared memory): the others still run
            print(f"tile {tile} threads {block_dim}: {e}", flush=True)
            continue
        for batch in map(int, args.batch.split(",")):
            inputs = [wp.array(a, device=engine.device)
                      for a in benchmark.random_inputs(batch, model.n_joints, model.n_betas, seed=batch)]
            seconds, reps = benchmark.time_call(lambda e=engine, x=inputs: e.forward(*x),
                                                lambda e=engine: wp.synchronize_device(e.device))
            rows.append({"tile": tile, "block_dim": block_dim, "batch": batch, "seconds": seconds,
                         "bodies_per_s": batch / seconds, "max_error_m": error,
                         "device_name": engine.device_info["name"], "reps": reps})
            print(f"tile {tile} threads {block_dim:4d} B={batch:6d} {batch / seconds / 1e3:9.1f}k bodies/s"
                  f"  max error {error:.2e} m", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
