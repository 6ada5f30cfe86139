"""The scale-out path's overhead: one `smplgpu cache` job run locally, on a worker
process per device (`--devices`) and on a local Ray cluster (`--ray local`), same
corpus, same machine, same process; outputs checked byte-identical. Writes JSON.

    python bench/scale_out.py --frames 100000 --backend opencl --json bench/results/scale_out_cpu.json
    python bench/scale_out.py --frames 300000 --backend warp --devices all --runs local,devices \
        --workdir /dev/shm/scale --json ...   # on a GPU host without Ray, outputs in RAM
"""
import argparse
import os
import shutil
import subprocess
import tempfile
import time

import numpy as np
from helpers import provenance

from smplgpu import synthetic_model
from smplgpu.benchmark import write_json
from smplgpu.jobs.cache import CacheSettings, run_cache
from smplgpu.synth.procedural import MOTIONS, generate, write_amass_npz


def corpus(work, frames, model):
    rng = np.random.default_rng(0)
    root, total, k = os.path.join(work, "corpus"), 0, 0
    while total < frames:
        seq = generate(MOTIONS[k % len(MOTIONS)], seconds=float(rng.uniform(10, 40)), fps=60.0, seed=k)
        write_amass_npz(seq, os.path.join(root, f"s{k % 8}", f"seq_{k:05d}.npz"))
        total += seq.n_frames
        k += 1
    return root, total


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--frames", type=int, default=100_000)
    p.add_argument("--backend", default="opencl")
    p.add_argument("--devices", default=None, help="for the --devices run, e.g. cuda:0 or opencl:0:0,opencl:0:0")
    p.add_argument("--batch", type=int, default=1024)
    p.add_argument("--runs", default="local,ray-local,devices",
                   help="which of local, ray-local, devices (with --devices) to run; local always runs")
    p.add_argument("--workdir", default=None)
    p.add_argument("--json")
    args = p.parse_args()
    work = args.workdir or tempfile.mkdtemp(prefix="smplgpu-scale-")
    model = synthetic_model(n_joints=52, n_betas=16, seed=0)
    model_path = os.path.join(work, "model.npz")
    model.save_npz(model_path)
    root, frames = corpus(work, args.frames, model)
    base = dict(model=model_path, backend=args.backend, batch=args.batch, format="npy", dtype="float16",
                progress=False)
    wanted = set(args.runs.split(","))
    runs = {"local": {}}
    if "ray-local" in wanted:
        runs["ray-local"] = {"ray": "local"}
    if args.devices and "devices" in wanted:
        runs["devices"] = {"devices": tuple(args.devices.split(","))}
    rows = []
    for name, extra in runs.items():
        out = os.path.join(work, name)
        t0 = time.perf_counter()
        summary = run_cache([root], CacheSettings(outdir=out, **base, **extra))
        wall = time.perf_counter() - t0
        rows.append({"bench": "scale_out", "run": name, "frames": summary.frames, "wall_s": wall,
                     "frames_per_s": summary.frames / wall, "workers": len(summary.workers) or 1,
                     "backend": args.backend, "batch": args.batch, **provenance()})
        print(f"{name:10s} {summary.frames} frames in {wall:.1f} s: {summary.frames / wall:.0f} frames/s "
              f"({rows[-1]['workers']} workers)")
    for name in runs:
        if name != "local":
            same = subprocess.run(["diff", "-r", "-q", "-x", "manifest.jsonl", "-x", ".smplgpu-locks",
                                   os.path.join(work, "local"), os.path.join(work, name)]).returncode == 0
            print(f"{name}: outputs {'byte-identical to' if same else 'DIFFER from'} the local run")
            next(r for r in rows if r["run"] == name)["identical"] = same
    local = rows[0]["frames_per_s"]
    for r in rows:
        r["rate_vs_local"] = r["frames_per_s"] / local
    if args.json:
        write_json(rows, args.json)
    if not args.workdir:
        shutil.rmtree(work)


if __name__ == "__main__":
    main()
