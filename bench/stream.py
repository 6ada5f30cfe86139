"""End-to-end `smplgpu cache` throughput on a generated corpus of at least 1M frames,
beside the kernel-only rate and the disk's measured sequential write rate (same run,
same folder), with peak RSS and where the time goes. Writes JSON.

    python bench/stream.py --frames 1000000 --json bench/out/stream_cpu.json

Outputs are real files (NPY, float16 by default), deleted after each chunk of
sequences so that the disk holds only one chunk at a time.
"""
import argparse
import os
import resource
import shutil
import sys
import tempfile
import time

import numpy as np
from helpers import disk_write_rate, hash_rate, provenance

from smplgpu import Engine, load_model, synthetic_model
from smplgpu.benchmark import random_inputs, time_call, write_json
from smplgpu.jobs.cache import CacheSettings, default_writers, run_cache
from smplgpu.synth.procedural import MOTIONS, generate, write_amass_npz


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--frames", type=int, default=1_000_000)
    p.add_argument("--model", default="smplh-size", help="model file, 'default', or 'smplh-size' (synthetic)")
    p.add_argument("--backend", default="auto")
    p.add_argument("--device")
    p.add_argument("--batch", type=int, default=1024)
    p.add_argument("--format", default="npy")
    p.add_argument("--dtype", default="float16")
    p.add_argument("--writers", type=int, help="the cache job's writer threads (default: its own)")
    p.add_argument("--chunk", type=int, default=100, help="sequences per cache run (then deleted)")
    p.add_argument("--json")
    p.add_argument("--workdir", default=None)
    args = p.parse_args()

    work = args.workdir or tempfile.mkdtemp(prefix="smplgpu-stream-")
    model = synthetic_model(n_joints=52, n_betas=16, seed=0) if args.model == "smplh-size" else load_model(args.model)
    model_path = os.path.join(work, "model.npz")
    model.save_npz(model_path)
    # corpus: procedural SMPL motion (mapped onto the model's joints by name), 20 to 60 s a sequence
    rng = np.random.default_rng(0)
    corpus, frames, k = os.path.join(work, "corpus"), 0, 0
    while frames < args.frames:
        seconds = float(rng.uniform(20, 60))
        seq = generate(MOTIONS[k % len(MOTIONS)], seconds=seconds, fps=float(rng.choice([30, 60, 120])), seed=k)
        write_amass_npz(seq, os.path.join(corpus, f"chunk_{k // args.chunk:04d}", f"seq_{k:05d}.npz"))
        frames += seq.n_frames
        k += 1
    chunks = sorted(os.listdir(corpus))

    eng = Engine(model, backend=args.backend, device=args.device)
    pose, betas, trans = random_inputs(args.batch, model.n_joints, model.n_betas)
    seconds, _ = time_call(lambda: eng.forward(pose, betas, trans), lambda: None, min_time=1.0)
    kernel_rate = args.batch / seconds  # NumPy in and out: what the cache job sees
    per_batch = batch_breakdown(eng, args.batch, np.dtype(args.dtype)) if eng.device.startswith("cuda") else {}

    os.makedirs(os.path.join(work, "out"), exist_ok=True)
    disk = disk_write_rate(os.path.join(work, "out"), nbytes=4 << 30)  # what the outputs could reach
    totals = {"sequences": 0, "frames": 0, "failures": 0}
    stages = {}
    t0 = time.perf_counter()
    for chunk in chunks:
        out = os.path.join(work, "out", chunk)
        s = run_cache([os.path.join(corpus, chunk)], CacheSettings(
            outdir=out, model=model_path, format=args.format, dtype=args.dtype, backend=args.backend,
            device=args.device, batch=args.batch, progress=sys.stderr.isatty(),
            **({"writers": args.writers} if args.writers else {})))
        totals["sequences"] += s.sequences
        totals["frames"] += s.frames
        totals["failures"] += len(s.failures)
        for key, value in s.stages.items():
            stages[key] = stages.get(key, 0.0) + value
        shutil.rmtree(out)
    wall = time.perf_counter() - t0
    written = totals["frames"] * model.n_verts * 3 * np.dtype(args.dtype).itemsize
    row = {"bench": "stream", "backend": eng.backend, "device": eng.device, "model": args.model,
           "n_verts": model.n_verts, "format": args.format, "dtype": args.dtype, "batch": args.batch,
           **totals, "wall_s": wall, "frames_per_s": totals["frames"] / wall,
           "kernel_frames_per_s": kernel_rate, "writers": args.writers or default_writers(),
           "written_bytes_per_s": written / wall, "disk_write_bytes_per_s": disk,
           "fraction_of_disk": written / wall / disk, "sha256_bytes_per_s": hash_rate(),
           "batch_breakdown_ms": per_batch, "stages_s": stages,
           "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
           **provenance()}
    if args.json:
        write_json(row, args.json)
    if not args.workdir:
        shutil.rmtree(work)
    print(f"{totals['frames']} frames, {totals['sequences']} sequences in {wall:.1f} s: "
          f"{row['frames_per_s']:.0f} frames/s end to end, kernels alone {kernel_rate:.0f} frames/s; "
          f"peak RSS {row['peak_rss_mb']:.0f} MB")
    print(f"written {written / wall / 1e9:.2f} GB/s against the disk's {disk / 1e9:.2f} GB/s "
          f"({100 * row['fraction_of_disk']:.0f} %); SHA-256 on one thread {row['sha256_bytes_per_s'] / 1e9:.2f} GB/s")
    print("time in stages (s): " + ", ".join(f"{k} {v:.1f}" for k, v in stages.items()))
    if per_batch:
        print(f"one batch of {args.batch} on the GPU (ms): " + ", ".join(f"{k} {v:.2f}" for k, v in per_batch.items()))


def batch_breakdown(eng, batch, dtype):
    """Milliseconds for one batch's upload (pinned host to device), kernels (device
    arrays in and out) and download (the vertices in `dtype`, device to pinned host)."""
    import warp as wp
    m, dev = eng.model, eng.device
    sync = lambda: wp.synchronize_device(dev)  # noqa: E731
    host_in = [wp.array(a, device="cpu", pinned=True) for a in random_inputs(batch, m.n_joints, m.n_betas)]
    dev_in = [wp.empty_like(a, device=dev) for a in host_in]
    wp_dtype = wp.float16 if dtype == np.float16 else wp.float32
    dev_out = wp.zeros(batch * m.n_verts * 3, dtype=wp_dtype, device=dev)
    host_out = wp.empty(dev_out.shape, dtype=wp_dtype, device="cpu", pinned=True)

    def upload():
        for h, d in zip(host_in, dev_in):
            wp.copy(d, h)
    upload_s, _ = time_call(upload, sync)
    kernels_s, _ = time_call(lambda: eng.forward(*dev_in), sync)
    download_s, _ = time_call(lambda: wp.copy(host_out, dev_out), sync)
    return {"upload": 1e3 * upload_s, "kernels": 1e3 * kernels_s, "download": 1e3 * download_s}


if __name__ == "__main__":
    main()
