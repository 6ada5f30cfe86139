"""Forward of the free body (all-zero pose blend shapes, skipped) against the same model
with one tiny non-zero pose blend entry (the pose blend runs), same process, on OpenCL
or Warp (its GEMM then carries the 207 pose feature columns).

    python bench/pose_blend_skip.py --json bench/results/pose_blend_skip_cpu.json
    python bench/pose_blend_skip.py --backend warp --device cpu --batch 32
"""
import argparse
import dataclasses
import time

import numpy as np
from helpers import provenance

import smplgpu
from smplgpu.benchmark import random_inputs, write_json


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--repeat", type=int, default=7)
    p.add_argument("--backend", default="opencl", choices=["opencl", "warp"])
    p.add_argument("--device")
    p.add_argument("--json")
    args = p.parse_args()
    body = smplgpu.load_model("default")
    posedirs = body.posedirs.copy()
    posedirs[0, 0, 0] = 1e-12  # not all zero: the kernel keeps its pose blend loop
    fields = {f.name: getattr(body, f.name) for f in dataclasses.fields(body) if f.init}
    with_blend = smplgpu.BodyModel(**{**fields, "posedirs": posedirs})
    pose, betas, trans = random_inputs(args.batch, body.n_joints, body.n_betas)
    rows = []
    for name, model in (("pose blend run", with_blend), ("pose blend skipped", body)):
        engine = smplgpu.Engine(model, backend=args.backend, device=args.device)
        engine.forward(pose, betas, trans)
        times = []
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            engine.forward(pose, betas, trans)
            times.append(time.perf_counter() - t0)
        rate = args.batch / float(np.median(times))
        rows.append({"bench": "pose_blend_skip", "run": name, "backend": args.backend, "batch": args.batch,
                     "bodies_per_s": rate,
                     "device_name": engine.device_info["name"], **provenance()})
        print(f"{name:20s} {rate:8.0f} bodies/s")
    if args.json:
        write_json(rows, args.json)


if __name__ == "__main__":
    main()
