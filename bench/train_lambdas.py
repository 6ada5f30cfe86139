"""Choosing the training's λ_P and λ_W on validation registrations: the recovery
problem of bench/train.py at a small size, trained once per (λ_P, λ_W, noise), scored
on a validation set of new poses (seed 7) beside the reported held-out sets (seeds 3
and 6), so the choice never sees them. The λs are applied at the paper's strength per
vertex: λ × R / 1786 (`scale_lambdas=False`), which is what `Lambdas.scaled` gives at
the paper's 6890 vertices, so a value chosen here carries over to the paper's size.
Writes JSON rows and a plot of validation error against λ_P.

    python bench/train_lambdas.py --lambda-p 25 10 5 2.5 1 --lambda-w 1 0.1 --noise 0 0.002 \\
        --json bench/results/train_lambdas_cpu.json --plot bench/results/train_lambdas_cpu.png
"""
import argparse
import itertools
import json
import os
import time

import numpy as np
import training_data

import smplgpu
from smplgpu import training
from smplgpu.benchmark import write_json
from smplgpu.training.trainer import evaluate

PAPER_REGISTRATIONS = 1786


def problem(verts, subjects, poses, shapes, noise):
    """(truth, init, segmentation, registrations, their subjects, shapes, scored sets)."""
    base = training_data.subset_model(smplgpu.load_model("default"), verts, seed=0)
    truth = training_data.ground_truth(base, seed=1)
    regs, subj, _, _, betas, _ = training_data.pose_set(truth, subjects, poses, seed=2, noise=noise)
    scored = {}
    for name, seed, known in (("validation", 7, True), ("seen_subjects", 3, True), ("new_subjects", 6, False)):
        _, s, clean, *_ = training_data.pose_set(truth, subjects, 2, seed=seed, betas=betas if known else None)
        scored[name] = (clean, s)
    shape_regs = training_data.shape_set(truth, shapes, seed=4, noise=noise)[0]
    seg = np.argmax(truth.weights, axis=1)
    return truth, training.initial_model(truth, seg, steps=2), seg, regs, subj, shape_regs, scored


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--verts", type=int, default=700)
    p.add_argument("--subjects", type=int, default=20)
    p.add_argument("--poses", type=int, default=40)
    p.add_argument("--shapes", type=int, default=500)
    p.add_argument("--iterations", type=int, default=3)
    p.add_argument("--lambda-p", type=float, nargs="+", default=[25.0, 10.0, 5.0, 2.5, 1.0])
    p.add_argument("--lambda-w", type=float, nargs="+", default=[1.0, 0.1])
    p.add_argument("--noise", type=float, nargs="+", default=[0.0, 0.002], help="metres per axis")
    p.add_argument("--json", required=True)
    p.add_argument("--plot", help="PNG: validation error against λ_P, a line per (λ_W, noise)")
    args = p.parse_args()
    paper = training.Lambdas()
    rows = json.load(open(args.json)) if os.path.exists(args.json) else []
    for noise in args.noise:
        truth, init, seg, regs, subj, shapes, scored = problem(args.verts, args.subjects, args.poses,
                                                              args.shapes, noise)
        strength = len(regs) / PAPER_REGISTRATIONS
        for lam_p, lam_w in itertools.product(args.lambda_p, args.lambda_w):
            lam = training.Lambdas(Y=paper.Y * strength, U=paper.U, J=paper.J * strength,
                                   P=lam_p * strength, W=lam_w * strength)
            start = time.perf_counter()
            result = training.train(regs, subj, init, segmentation=seg, shapes=shapes, lambdas=lam,
                                    scale_lambdas=False, iterations=args.iterations, fit_iterations=5,
                                    diffusion_steps=2)
            row = {"date": time.strftime("%Y-%m-%d"), "vertices": truth.n_verts, "registrations": len(regs),
                   "shapes": len(shapes), "noise_m": noise, "iterations": args.iterations,
                   "lambda_p": lam_p, "lambda_w": lam_w, "lambdas_used": lam.__dict__,
                   "seconds": time.perf_counter() - start,
                   "rms_mm": [r["rms_mm"] for r in result.report["iterations"]],
                   **{name: evaluate(result.model, *data)["mean_mm"] for name, data in scored.items()}}
            print(json.dumps(row), flush=True)
            rows.append(row)
            write_json(rows, args.json)
    if args.plot:
        plot(rows, args.plot)


def plot(rows, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6, 4))
    for (noise, lam_w), group in itertools.groupby(
            sorted(rows, key=lambda r: (r["noise_m"], r["lambda_w"], r["lambda_p"])),
            key=lambda r: (r["noise_m"], r["lambda_w"])):
        group = list(group)
        ax.plot([r["lambda_p"] for r in group], [r["validation"] for r in group], "o-",
                label=f"noise {noise * 1e3:g} mm, λ_W {lam_w:g}")
    ax.set_xscale("log")
    ax.set_xlabel("λ_P at the paper's strength per vertex (paper: 25)")
    ax.set_ylabel("validation vertex error (mm)")
    ax.axhline(1.0, color="grey", lw=0.8, ls="--")
    ax.legend(fontsize=8)
    ax.set_title("Training: validation error against λ_P")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())
