"""The host's share of a fit on Warp's CPU device: wall time less the time inside Warp
kernel launches (which on the CPU run the kernels in the call), per frame and per
Gauss-Newton step, after a warm-up fit (model preparation and uploads cached). On a GPU
the same host work is what the device waits on between kernels. Reported twice: the
whole fit call's (input checks, uploads, allocations and read-back included: once a
fit, but counted per step so that it compares with the host loop's figures), and the
device loop's alone (fit_device.DeviceFit's Kabsch starts, steps and errors: what the
host does per step), with the number of launches a step makes.

    python bench/fit_host_time.py --batch 256 1024 --json fit_host.json
"""
from __future__ import annotations

import argparse
import cProfile
import pstats
import time

import fit as bench_fit
import numpy as np

import smplgpu
from smplgpu import benchmark
from smplgpu.fitting.fitter import fit

LOOP = ("kabsch", "step", "errors")  # fit_device.DeviceFit's per-step methods


def host_share(model, verts, table, iterations):
    """(wall seconds, seconds inside Warp's kernel calls, seconds in the device loop's
    methods, launches) of one fit."""
    profile = cProfile.Profile()
    start = time.perf_counter()
    profile.enable()
    fit(model, verts, sequences=table, iterations=iterations, backend="warp", device="cpu")
    profile.disable()
    wall = time.perf_counter() - start
    stats = pstats.Stats(profile).stats
    # the kernels run inside Warp's native call (invoke); launch's own Python is host work
    # (launch_tiled calls launch: count launch alone)
    inside = sum(v[3] for k, v in stats.items() if k[2] in ("invoke", "invoke_cpu_blocks") and "warp" in k[0])
    launches = sum(v[1] for k, v in stats.items() if k[2] == "launch" and "warp" in k[0])
    loop = sum(v[3] for k, v in stats.items() if k[2] in LOOP and k[0].endswith("fit_device.py"))
    return wall, inside, loop, launches


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--batch", type=int, nargs="+", default=[256, 1024])
    parser.add_argument("--iterations", type=int, default=4)
    parser.add_argument("--json", help="write the JSON rows here")
    args = parser.parse_args(argv)
    import warp as wp
    wp.config.quiet = True
    model = smplgpu.synthetic_model(seed=0)
    steps = 2 + args.iterations  # the closed-form stage's two steps, then the iterations
    rows = []
    for batch in args.batch:
        verts, table, *_ = bench_fit.inputs(model, batch, 0)
        verts = verts.astype(np.float32)  # what a vertex cache holds, as bench/fit.py fits
        fit(model, verts[:bench_fit.SEQUENCE_FRAMES], iterations=1, backend="warp", device="cpu")
        wall, inside, loop, launches = host_share(model, verts, table, args.iterations)
        host, loop_host = (wall - inside) / batch, (loop - inside) / batch
        rows.append(dict(batch=batch, iterations=args.iterations, wall_ms_per_frame=wall / batch * 1e3,
                         host_ms_per_frame=host * 1e3, host_ms_per_frame_step=host / steps * 1e3,
                         loop_host_ms_per_frame_step=loop_host / steps * 1e3, launches_per_step=launches / steps,
                         date=time.strftime("%Y-%m-%d")))
        print(f"batch {batch}: wall {wall / batch * 1e3:.2f} ms a frame; host, whole call {host * 1e3:.3f} ms a "
              f"frame, {host / steps * 1e3:.4f} ms a frame per step; host, device loop "
              f"{loop_host / steps * 1e3:.4f} ms a frame per step ({launches / steps:.0f} launches a step)")
        if args.json:
            benchmark.write_json(rows, args.json)
    return rows


if __name__ == "__main__":
    main()
