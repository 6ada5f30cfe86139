"""A batch of bodies of three models of one topology (female, male, neutral; SMPL-size
synthetic models) through one multi-model engine, against what a caller did before it:
an engine per model, the batch split by model, each part posed, the vertices gathered
back in the batch's order; and one engine of one model on the whole batch (the rate a
mixed batch can reach). Runs alternate within each repeat, so load on the machine falls
on all of them alike; the median is reported, of wall time and of the process's CPU
time (all its threads: steadier than wall time on a shared machine).

    python bench/mixed_models.py --json bench/results/mixed_models_cpu.json
"""
import argparse
import dataclasses
import time

import numpy as np
from helpers import provenance

import smplgpu
from smplgpu.benchmark import random_inputs, write_json

NAMES = ("female", "male", "neutral")


def family():
    first = smplgpu.synthetic_model(seed=0)
    return [first] + [dataclasses.replace(smplgpu.synthetic_model(seed=s), faces=first.faces) for s in (1, 2)]


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--backend", action="append", help="opencl, warp-cpu, numpy (default: opencl, warp-cpu)")
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--warp-batch", type=int, default=128, help="batch for warp-cpu (one thread)")
    p.add_argument("--repeat", type=int, default=9)
    p.add_argument("--json")
    args = p.parse_args()
    models = family()
    rows = []
    for spec in args.backend or ["opencl", "warp-cpu"]:
        backend, _, device = spec.partition("-")
        batch = args.warp_batch if backend == "warp" else args.batch
        pose, betas, trans = random_inputs(batch, 24, 10)
        idx = np.random.default_rng(1).integers(0, len(models), batch)  # unsorted, every model
        mixed = smplgpu.Engine(dict(zip(NAMES, models)), backend=backend, device=device or None)
        single = [smplgpu.Engine(m, backend=backend, device=device or None) for m in models]
        parts = [np.flatnonzero(idx == i) for i in range(len(models))]

        def per_model():
            vertices = np.empty((batch, models[0].n_verts, 3), np.float32)
            for engine, part in zip(single, parts):
                vertices[part] = engine.forward(pose[part], betas[part], trans[part]).vertices
            return vertices

        runs = {"one engine, three models": lambda: mixed.forward(pose, betas, trans, model=idx).vertices,
                "engine per model, split and gathered": per_model,
                "one engine, one model (all bodies)": lambda: single[0].forward(pose, betas, trans).vertices}
        assert np.array_equal(runs["one engine, three models"](), per_model())  # same bytes
        times = {name: [] for name in runs}
        cpu = {name: [] for name in runs}
        for name, run in runs.items():
            run()  # warm: workspaces, kernels
        for _ in range(args.repeat):
            for name, run in runs.items():
                t0, c0 = time.perf_counter(), time.process_time()
                run()
                times[name].append(time.perf_counter() - t0)
                cpu[name].append(time.process_time() - c0)
        for name in runs:
            rate = batch / float(np.median(times[name]))
            per_cpu_s = batch / float(np.median(cpu[name]))
            rows.append({"bench": "mixed_models", "backend": spec, "run": name, "batch": batch,
                         "bodies_per_s": rate, "bodies_per_cpu_s": per_cpu_s,
                         "device_name": mixed.device_info["name"], **provenance()})
            print(f"{spec:9s} {name:38s} batch {batch:5d} {rate:9.0f} bodies/s {per_cpu_s:9.0f} bodies/CPU-s")
    if args.json:
        write_json(rows, args.json)


if __name__ == "__main__":
    main()
