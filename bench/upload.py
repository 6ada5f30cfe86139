"""Host → device upload of a fit's targets: `wp.array` from pageable NumPy memory (the
baseline, in the same process) against smplgpu's staged upload
(smplgpu.backends.warp_upload) at several host thread counts, float32 and float64
inputs. Median of --repeat synchronised calls (benchmark.time_call); GB/s of the float32 bytes that arrive.

    python bench/upload.py --frames 4096 --json upload.json     # a CUDA device
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from smplgpu import benchmark
from smplgpu.backends import warp_upload


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=4096)
    parser.add_argument("--verts", type=int, default=6890)
    parser.add_argument("--device", default="cuda:0")
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2, 4, 8])
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--json")
    args = parser.parse_args(argv)
    import warp as wp
    wp.init()
    device = wp.get_device(args.device)
    rng = np.random.default_rng(0)
    host64 = rng.normal(0, 1, (args.frames, args.verts, 3))
    host32 = host64.astype(np.float32)
    arrived = host32.nbytes
    rows = []

    def row(method, dtype, threads, seconds):
        rows.append(dict(method=method, input_dtype=dtype, threads=threads, frames=args.frames,
                         bytes=arrived, seconds=seconds, gb_per_s=arrived / seconds / 1e9,
                         device=device.name, date=time.strftime("%Y-%m-%d")))
        print(f"{method:28s} {dtype:8s} threads {threads!s:>4s}: {seconds * 1e3:7.2f} ms, "
              f"{arrived / seconds / 1e9:6.2f} GB/s")
        if args.json:
            benchmark.write_json(rows, args.json)

    def median_seconds(run):  # every one of --repeat calls, after one warm-up
        return benchmark.time_call(run, wp.synchronize, min_time=float("inf"), max_reps=args.repeat, warmup=1)[0]

    row("wp.array (pageable)", "float32", "-",
        median_seconds(lambda: wp.array(host32, dtype=wp.vec3, device=device)))
    row("wp.array after astype", "float64", "-", median_seconds(
        lambda: wp.array(host64.astype(np.float32), dtype=wp.vec3, device=device)))
    for threads in args.threads:
        warp_upload.COPY_THREADS = threads
        warp_upload._pool = None  # a pool of this size
        for name, host in (("float32", host32), ("float64", host64)):
            row("smplgpu staged upload", name, str(threads), median_seconds(
                lambda host=host: warp_upload.upload(host, wp.vec3, device)))
    return rows


if __name__ == "__main__":
    main()
