"""Training time and error against alternation iterations at SMPL size: the free body's
geometry cut to about 6890 vertices (exactly symmetric), smooth pose blend shapes, a
multi-pose set and a multi-shape set posed by the float64 reference, training from the
degraded start (diffused weights, ring regressor, no 𝒫). JSON rows, one per run.

    .venv/bin/python bench/train.py --verts 6890 --subjects 40 --poses 45 --shapes 400 \\
        --iterations 1 2 4 --json bench/results/train_cpu.json
"""
import argparse
import json
import platform
import time

import numpy as np

import smplgpu
from smplgpu import training, training_data
from smplgpu.benchmark import write_json


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--verts", type=int, default=6890)
    p.add_argument("--subjects", type=int, default=40)
    p.add_argument("--poses", type=int, default=45, help="per subject (40 × 45 = 1800, the paper's 1786)")
    p.add_argument("--shapes", type=int, default=400)
    p.add_argument("--held-out", type=int, default=2, help="unseen poses per subject")
    p.add_argument("--noise", type=float, default=0.0, help="metres per axis")
    p.add_argument("--iterations", type=int, nargs="+", default=[1, 2, 4])
    p.add_argument("--fit-iterations", type=int, default=5)
    p.add_argument("--fit-vertices", type=int, default=None)
    p.add_argument("--json", required=True)
    args = p.parse_args()

    base = training_data.subset_model(smplgpu.load_model("default"), args.verts, seed=0)
    truth = training_data.ground_truth(base, seed=1)
    verts, subjects, *_ = training_data.pose_set(truth, args.subjects, args.poses, seed=2, noise=args.noise)
    _, held_subjects, held_clean, *_ = training_data.pose_set(truth, args.subjects, args.held_out, seed=3)
    shapes, _, _ = training_data.shape_set(truth, args.shapes, seed=4, noise=args.noise)
    seg = np.argmax(truth.weights, axis=1)
    init = training.initial_model(truth, seg, steps=2)
    check = np.random.default_rng(5).normal(0, 1, (50, truth.n_betas))
    rows = []
    for iterations in args.iterations:
        start = time.perf_counter()
        result = training.train(verts, subjects, init, segmentation=seg, shapes=shapes,
                                held_out=(held_clean, held_subjects), iterations=iterations,
                                fit_iterations=args.fit_iterations, fit_vertices=args.fit_vertices,
                                diffusion_steps=2, progress=True)
        m = result.model
        rows.append({
            "machine": platform.node(), "cpu": platform.processor(), "date": time.strftime("%Y-%m-%d"),
            "vertices": truth.n_verts, "registrations": len(verts), "subjects": args.subjects,
            "shapes": args.shapes, "noise_m": args.noise, "iterations": iterations,
            "seconds": time.perf_counter() - start,
            "train_rms_mm": result.report["iterations"][-1]["rms_mm"],
            "held_out": result.report["held_out"],
            "weights_error": training_data.weights_error(m.weights, truth.weights),
            "weights_error_initial": training_data.weights_error(init.weights, truth.weights),
            "posedirs_error": training_data.posedirs_error(m.posedirs, truth.posedirs),
            "joint_error_mm": training_data.joint_error(m.J_regressor, truth, check) * 1e3,
            "joint_error_initial_mm": training_data.joint_error(init.J_regressor, truth, check) * 1e3,
            "shape_captured": training_data.shape_captured(m.shapedirs, truth.shapedirs),
            "report": result.report,
        })
        print(json.dumps({k: v for k, v in rows[-1].items() if k != "report"}))
        write_json(rows, args.json)


if __name__ == "__main__":
    main()
