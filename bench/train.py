"""Training time and recovery of a known model: the free body's geometry cut to
--verts vertices (exactly symmetric), smooth pose blend shapes, a multi-pose set and a
multi-shape set posed by the float64 reference (plus --noise metres per axis),
training from the degraded start (diffused weights, ring regressor, no 𝒫). Held out:
new poses of the training subjects, and new subjects; vertex errors against the clean
registrations; a third set of new poses ("validation") is for choosing the --lambda-*
values and is the set training scores its steps on (a step that raises its error is
rejected), so the two reported sets never are. Issue 28's wide-pose scenario:
--spread 0.2 --regressor own (the free body's own regressor as the truth's). JSON rows, one per run; --pictures writes
the weights and correctives.

    .venv/bin/python bench/train.py --verts 6890 --subjects 40 --poses 45 --shapes 3800 \\
        --iterations 4 --json bench/results/train_cpu.json
    python bench/train.py ... --backend warp --device cuda    # the model step on a GPU
    python bench/train.py --compile-only --arch 90 --cache DIR  # here, no GPU: the Warp
        training kernels for sm_90 into Warp kernel cache DIR, so a GPU session runs them at once
"""
import argparse
import json
import os
import platform
import time

import numpy as np
import training_data

import smplgpu
from smplgpu import training
from smplgpu.backends.registry import backend_names
from smplgpu.benchmark import write_json
from smplgpu.training import pictures as training_pictures
from smplgpu.training.trainer import evaluate


def compile_warp_kernels(arch):
    """The Warp training kernels (kernels/warp_train.py, plain kernels only) for CUDA
    `arch` into the kernel cache, at wp.launch's block size, ahead of a GPU session."""
    import warp as wp
    from smplgpu.kernels import warp_train
    module = wp.get_module(warp_train.__name__)
    module.options["block_dim"] = 256  # what wp.launch hashes
    for use_ptx in (False, True):
        wp.compile_aot_module(module, arch=arch, use_ptx=use_ptx)
    print("compiled", module.name, 256, flush=True)
    return 0


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--verts", type=int, default=6890)
    p.add_argument("--subjects", type=int, default=40)
    p.add_argument("--poses", type=int, default=45, help="per subject (40 × 45 = 1800, the paper's 1786)")
    p.add_argument("--shapes", type=int, default=3800,
                   help="multi-shape set size; 0: the shape space from the pose subjects' templates")
    p.add_argument("--held-out", type=int, default=2, help="poses per subject in each held-out set")
    p.add_argument("--noise", type=float, default=0.0, help="metres per axis")
    p.add_argument("--spread", type=float, default=training_data.POSE_SPREAD,
                   help="radians per axis added to every joint of the poses")
    p.add_argument("--regressor", default="ring", choices=("ring", "own"),
                   help="the truth's regressor: ring averages, or the free body's own (far vertices)")
    p.add_argument("--iterations", type=int, default=4)
    p.add_argument("--fit-iterations", type=int, default=5)
    p.add_argument("--max-cg", type=int, default=40)
    paper = training.Lambdas()
    for key in ("Y", "U", "J", "P", "W"):
        p.add_argument(f"--lambda-{key.lower()}", type=float, default=getattr(paper, key),
                       help=f"λ_{key} before the data-volume scaling (default: the paper's)")
    p.add_argument("--backend", default="numpy", choices=backend_names("training"),
                   help="where the model step runs")
    p.add_argument("--device", help="with --backend warp: cuda, cuda:N or cpu")
    p.add_argument("--json", help="append the JSON row here (required unless --compile-only)")
    p.add_argument("--pictures", help="folder for weights.png and correctives.png")
    p.add_argument("--cache", help="Warp kernel cache directory")
    p.add_argument("--compile-only", action="store_true")
    p.add_argument("--arch", type=int, default=90, help="with --compile-only: CUDA arch")
    args = p.parse_args()
    if args.cache or args.compile_only or args.backend == "warp":
        import warp as wp
        if args.cache:
            wp.config.kernel_cache_dir = args.cache
        wp.init()
    if args.compile_only:
        return compile_warp_kernels(args.arch)
    if not args.json:
        p.error("--json is required")

    base = training_data.subset_model(smplgpu.load_model("default"), args.verts, seed=0,
                                      regressor=args.regressor)
    truth = training_data.ground_truth(base, seed=1)
    spread = {"spread": args.spread}
    verts, subjects, _, _, betas, _ = training_data.pose_set(truth, args.subjects, args.poses, seed=2,
                                                             noise=args.noise, **spread)
    _, seen_subjects, seen_clean, seen_pose, *_ = training_data.pose_set(
        truth, args.subjects, args.held_out, seed=3, betas=betas, **spread)
    _, new_subjects, new_clean, *_ = training_data.pose_set(truth, args.subjects, args.held_out, seed=6, **spread)
    # a third set, for choosing λs and scoring training's steps, never used to report
    _, val_subjects, val_clean, *_ = training_data.pose_set(truth, args.subjects, args.held_out, seed=7,
                                                            betas=betas, **spread)
    shapes = training_data.shape_set(truth, args.shapes, seed=4, noise=args.noise)[0] if args.shapes else None
    seg = np.argmax(truth.weights, axis=1)
    init = training.initial_model(truth, seg, steps=2)
    check = np.random.default_rng(5).normal(0, 1, (50, truth.n_betas))

    lambdas = training.Lambdas(Y=args.lambda_y, U=args.lambda_u, J=args.lambda_j, P=args.lambda_p,
                               W=args.lambda_w)
    start = time.perf_counter()
    result = training.train(verts, subjects, init, segmentation=seg, shapes=shapes, lambdas=lambdas,
                            held_out=(val_clean, val_subjects),
                            iterations=args.iterations, fit_iterations=args.fit_iterations,
                            diffusion_steps=2, max_cg=args.max_cg, backend=args.backend,
                            device=args.device, progress=True)
    seconds = time.perf_counter() - start
    m = result.model
    held = {name: {"initial": evaluate(init, v, s), "trained": evaluate(m, v, s),
                   "truth": evaluate(truth, v, s)}
            for name, (v, s) in (("seen_subjects", (seen_clean, seen_subjects)),
                                 ("new_subjects", (new_clean, new_subjects)),
                                 ("validation", (val_clean, val_subjects)))}
    row = {
        "machine": platform.node(), "cpu": platform.processor() or platform.machine(),
        "cores": os.cpu_count(), "date": time.strftime("%Y-%m-%d"),
        "vertices": truth.n_verts, "registrations": len(verts), "subjects": args.subjects,
        "shapes": args.shapes, "noise_m": args.noise, "spread": args.spread, "regressor": args.regressor,
        "iterations": args.iterations,
        "max_cg": args.max_cg, "backend": args.backend, "device": args.device, "seconds": seconds,
        "seconds_model": sum(r["seconds_model"] for r in result.report["iterations"]),
        "seconds_pose": sum(r["seconds_pose"] for r in result.report["iterations"]),
        "train_rms_mm": result.report["iterations"][-1]["rms_mm"],
        "held_out": held,
        "trained": training_data.recovery(m, truth, seen_pose, check),
        "initial": training_data.recovery(init, truth, seen_pose, check),
        "report": result.report,
    }
    print(json.dumps({k: v for k, v in row.items() if k != "report"}))
    rows = json.load(open(args.json)) if os.path.exists(args.json) else []
    write_json(rows + [row], args.json)
    if args.pictures:
        os.makedirs(args.pictures, exist_ok=True)
        models, titles = [init, m, truth], ["start", "learned", "truth"]
        training_pictures.save_weights_picture(models, titles, os.path.join(args.pictures, "weights.png"))
        training_pictures.save_corrective_picture(models[1:], titles[1:],
                                                  os.path.join(args.pictures, "correctives.png"))


if __name__ == "__main__":
    raise SystemExit(main())
