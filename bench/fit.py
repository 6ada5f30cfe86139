"""Fitting benchmark: fits/s and error against iterations at several batch sizes, for
smplgpu.fit and (when installed) smplfitter's PyTorch fitter on the same model and the
same inputs, in one process. Writes JSON rows and a picture of the worst frame.

    python bench/fit.py --batch 64 256 --iterations 0 1 2 3 --json fit.json --plot fit.png
    python bench/fit.py --backend numpy opencl --batch 64 256 --iterations 3 4
    python bench/fit.py --backend warp --device cuda --batch 4096 --json fit_gpu.json  # a GPU
    python bench/fit.py --compile-only --arch 90 --cache DIR   # here, no GPU: the Warp fit
        kernels for sm_90 into Warp kernel cache DIR, so a GPU session runs them at once

Each backend in --backend is timed beside smplfitter in the same process, smplfitter on
the same CUDA device when --device is one (else on the CPU), set up as its authors
would for the data at hand: `beta_regularizer` 0 on noise-free targets (its default 1
is meant for noisy network output and alone leaves ~12 mm at the true pose; with
--noise both 0 and 1 are run), each of --smplfitter-iterations, and the same shape
sharing as ours (`--share sequence`: ours gets the start/count table, smplfitter is
called once per sequence with share_beta=True; `--share frame`: both fit shape per
frame). The rates are compared at matched error: each of our rows gets smplfitter's
rate at our mean error, interpolated log-log between its two nearest settings (no
ratio where ours is below its best error); `--plot-rates` draws fits/s against error.

Inputs: --model `synthetic` (SMPL size, large random pose blend shapes that are hard
for both fitters), `smooth` (the same with small, smooth pose blend shapes local to each
joint, like SMPL's: tests/training_data.ground_truth, so run with PYTHONPATH=tests) or
`free` (the shipped free body); procedural motion (every kind), a random β per
sequence of 32 frames, posed by the float64 reference; `--noise` adds Gaussian noise
(metres, per axis). Errors are to the clean meshes: mean and max vertex distance.
smplfitter gets the model through its published-file loader (the SMPL v1.1.0 pickle
name and an all-zero kid_template.npy) and the same float32 inputs as ours.
"""
from __future__ import annotations

import argparse
import inspect
import os
import platform
import tempfile
import time
from functools import partial

import helpers
import numpy as np

import smplgpu
from smplgpu import benchmark, reference
from smplgpu.core.random_model import write_published_pkl
from smplgpu.fitting.fitter import fit
from smplgpu.synth import procedural

SEQUENCE_FRAMES = 32


def inputs(model, batch, seed):
    """(clean vertices B×N×3, start/count table, true pose, betas, trans)."""
    rng = np.random.default_rng(seed)
    poses, betas, trans = [], [], []
    n_seq = -(-batch // SEQUENCE_FRAMES)
    for i in range(n_seq):
        seq = procedural.generate(procedural.MOTIONS[i % len(procedural.MOTIONS)], seconds=2.0,
                                  fps=30, seed=seed * 1000 + i)
        start = int(rng.integers(0, seq.n_frames - SEQUENCE_FRAMES))
        poses.append(seq.pose[start:start + SEQUENCE_FRAMES])
        trans.append(seq.trans[start:start + SEQUENCE_FRAMES])
        betas.append(np.tile(rng.normal(0, 1, model.n_betas), (SEQUENCE_FRAMES, 1)))
    pose, betas, trans = (np.concatenate(a)[:batch] for a in (poses, betas, trans))
    starts = np.arange(0, batch, SEQUENCE_FRAMES)
    table = np.stack([starts, np.minimum(SEQUENCE_FRAMES, batch - starts)], axis=1)
    verts = reference.forward(model, pose, betas, trans).vertices
    return verts, table, pose, betas, trans


def mesh_errors(model, pose, betas, trans, clean):
    fitted = reference.forward(model, pose, betas, trans).vertices
    dist = np.linalg.norm(fitted - clean, axis=-1)
    return dist, fitted


class Smplfitter:
    """smplfitter's PyTorch BodyFitter on our model, through its own file loader."""

    def __init__(self, model, device):
        import torch
        from smplfitter.pt import BodyFitter, BodyModel
        self.torch = torch
        self.root = tempfile.mkdtemp(prefix="smplfitter-model-")
        write_published_pkl(model, os.path.join(self.root, "basicmodel_neutral_lbs_10_207_0_v1.1.0.pkl"),
                            version="1.1.0")
        np.save(os.path.join(self.root, "kid_template.npy"), np.zeros((model.n_verts, 3)))
        self.device = torch.device(device)
        body = BodyModel("smpl", "neutral", model_root=self.root).to(self.device)
        self.fitter = BodyFitter(body).to(self.device)

    def default_iterations(self):
        return inspect.signature(self.fitter.fit).parameters["num_iter"].default

    def fit(self, verts, iterations=None, beta_regularizer=None, sequences=None):
        """Its fit of `verts`; iterations or beta_regularizer None: its default. With a
        start/count table `sequences`, one call per sequence with share_beta=True (its
        share_beta shares over the whole batch it is given)."""
        torch = self.torch
        target = torch.as_tensor(verts, dtype=torch.float32, device=self.device)
        given = {} if iterations is None else {"num_iter": iterations}
        if beta_regularizer is not None:
            given["beta_regularizer"] = beta_regularizer
        keys = ("pose_rotvecs", "shape_betas", "trans")
        parts = [(0, len(target))] if sequences is None else [(int(a), int(n)) for a, n in sequences]
        outs = []
        for start, count in parts:
            out = self.fitter.fit(target[start:start + count], requested_keys=list(keys),
                                  share_beta=sequences is not None, **given)
            outs.append([out[k].detach() for k in keys])
        if self.device.type == "cuda":
            torch.cuda.synchronize()
        return [torch.cat([o[i].expand(len(o[0]), -1) for o in outs]).cpu().numpy().astype(np.float64)
                for i in range(len(keys))]

    def default_beta_regularizer(self):
        return inspect.signature(self.fitter.fit).parameters["beta_regularizer"].default


def timed(run, warm_up, repeat):
    """Best of `repeat` calls of `run`, after `warm_up` (the same call on one sequence's
    frames: compilation, caches and first touch, at a small share of a large batch's
    time)."""
    warm_up()
    best = float("inf")
    for _ in range(repeat):
        start = time.perf_counter()
        result = run()
        best = min(best, time.perf_counter() - start)
    return best, result


def plot_worst(model, target, fitted, dist, path, title):
    """Fitted mesh (error as colour) beside the input mesh, for one frame."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig = plt.figure(figsize=(10, 6))
    for i, (pts, colour, name) in enumerate(((target, None, "input"), (fitted, dist, "fitted"))):
        ax = fig.add_subplot(1, 2, i + 1, projection="3d")
        # the body's Y is up; matplotlib's Z is
        x, y, z = pts[:, 0], pts[:, 2], pts[:, 1]
        if colour is None:
            ax.scatter(x, y, z, s=1, c="0.5")
        else:
            sc = ax.scatter(x, y, z, s=1, c=colour * 1e3, cmap="inferno")
            fig.colorbar(sc, ax=ax, shrink=0.6, label="vertex error (mm)")
        ax.set_title(name)
        ax.set_box_aspect((np.ptp(x), np.ptp(y), np.ptp(z)))
        ax.set_axis_off()
    fig.suptitle(title)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)


def device_name(device):
    """The card's name when `device` is a CUDA device, else the CPU's."""
    if (device or "").startswith("cuda"):
        import warp as wp
        return wp.get_device(device).name
    return platform.processor() or platform.machine()


def compile_warp_kernels(arch):
    """The Warp fit kernels for CUDA `arch` into the kernel cache, ahead of a GPU session:
    the plain kernels' modules (the passes', the parameters' and the solver's) at
    wp.launch's block size, each tiled kernel's at the tile shape and block size that
    WarpPass launches it with on CUDA, and the solver's eliminate kernels
    (kernels/warp_solve.py) at the system sizes of this benchmark's model."""
    import warp as wp
    from smplgpu.kernels import warp_fit, warp_fit_params, warp_solve

    from smplgpu.fitting.passes import WarpPass
    from smplgpu.fitting.solve import WarpSolver
    rest_tile, turned_tile, _, block_dim, moment_threads = WarpPass.TILES["cuda"]
    model = smplgpu.synthetic_model(seed=0)
    modules = [(wp.get_module(warp_fit.__name__), 256), (wp.get_module(warp_fit_params.__name__), 256),
               (warp_fit.blend_rest_kernel(*rest_tile).module, block_dim),
               (warp_fit.blend_transposed_kernel(*turned_tile).module, block_dim),
               (warp_fit.fit_moments_kernel(moment_threads).module, moment_threads),
               (wp.get_module(warp_solve.__name__), 256)]
    modules += [(warp_solve.eliminate_kernel(*shape).module, WarpSolver.BLOCK_DIM)
                for shape in WarpSolver.system_shapes(model.n_joints, model.n_betas)]
    for module, threads in modules:
        module.options["block_dim"] = threads  # what launch(block_dim=...) hashes
        for use_ptx in (False, True):
            wp.compile_aot_module(module, arch=arch, use_ptx=use_ptx)
        print("compiled", module.name, threads, flush=True)
    return 0


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--batch", type=int, nargs="+", default=[32, 128])
    parser.add_argument("--iterations", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    parser.add_argument("--smplfitter-iterations", type=int, nargs="+", default=[1, 3, 6, 10])
    parser.add_argument("--beta-regularizer", type=float, nargs="+", default=None,
                        help="smplfitter's beta_regularizer values (default: 0 noise-free, 0 and 1 with --noise)")
    parser.add_argument("--share", choices=["sequence", "frame"], default="sequence",
                        help="shape shared per sequence (both fitters) or fitted per frame (both)")
    parser.add_argument("--model", choices=list(MODELS), default="synthetic")
    parser.add_argument("--plot-rates", help="PNG of fits/s against mean error, both fitters")
    parser.add_argument("--backend", nargs="+", default=["opencl"])
    parser.add_argument("--device", default=None,
                        help="our fitter's device; smplfitter runs on cuda:N when this is one, "
                             "else on the CPU")
    parser.add_argument("--noise", type=float, default=0.0, help="Gaussian noise, metres per axis")
    parser.add_argument("--repeat", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-smplfitter", action="store_true")
    parser.add_argument("--json", help="write the JSON rows here")
    parser.add_argument("--plot", help="PNG of the worst frame of our largest run")
    parser.add_argument("--profile", action="store_true",
                        help="after the runs, one Warp fit per batch and iteration count under Warp's "
                             "activity timer and cProfile: device time by kernel, host time by function")
    parser.add_argument("--pool-release-threshold", type=float, default=None,
                        help="the CUDA memory pool's release threshold for our Warp fits, replacing "
                             "the library's (0: CUDA's default, freed memory handed back at each sync)")
    parser.add_argument("--cache", help="Warp kernel cache directory")
    parser.add_argument("--compile-only", action="store_true")
    parser.add_argument("--arch", type=int, default=90, help="with --compile-only: CUDA arch")
    args = parser.parse_args(argv)
    if args.cache or args.compile_only or "warp" in args.backend:
        import warp as wp
        if args.cache:
            wp.config.kernel_cache_dir = args.cache
        wp.init()
    if args.compile_only:
        return compile_warp_kernels(args.arch)

    model = MODELS[args.model]()
    regularizers = args.beta_regularizer or ([0.0, 1.0] if args.noise else [0.0])
    peer = None
    if not args.no_smplfitter:
        try:
            peer = Smplfitter(model, args.device if (args.device or "").startswith("cuda") else "cpu")
        except ImportError as e:
            print(f"smplfitter not run: {e}")
    common = dict(model=model.name, model_kind=args.model, share=args.share, n_verts=model.n_verts,
                  noise_m=args.noise, device_name=device_name(args.device),
                  pool_release_threshold=args.pool_release_threshold,
                  host=platform.node(), cpus=os.cpu_count(), date=time.strftime("%Y-%m-%d"))
    rows, worst = [], None
    for batch in args.batch:
        clean, table, *_ = inputs(model, batch, args.seed)
        rng = np.random.default_rng(args.seed + 1)
        target = (clean + rng.normal(0, args.noise, clean.shape)) if args.noise else clean
        # what a vertex cache holds: float32, frame-major (the reference returns its
        # vertices transposed; copying that layout cost the H100 fit 160-185 ms a batch)
        target = np.ascontiguousarray(target, dtype=np.float32)
        def ours(frames, sequences, n, backend):
            if backend == "warp" and args.pool_release_threshold is not None:
                from smplgpu.backends.warp_backend import warp_device
                device = warp_device(args.device)  # the library's setting first, then this one
                if device.is_cuda:
                    value = args.pool_release_threshold
                    wp.set_mempool_release_threshold(device, int(value) if value == 0 or value > 1 else value)
            return fit(model, frames, sequences=sequences, share_betas=sequences is not None,
                       iterations=n, backend=backend, device=args.device)

        shared = table if args.share == "sequence" else None
        first = target[:SEQUENCE_FRAMES]
        first_table = None if shared is None else table[:1]
        # smplfitter's (short) runs first, so a run stopped by a time limit still has the
        # comparison; rows are written as they come
        settings = [(n, r) for r in regularizers for n in args.smplfitter_iterations]
        runs = [] if peer is None else [
            (("smplfitter", "torch"), (n, r), partial(peer.fit, target, n, r, shared),
             partial(peer.fit, first, n, r, first_table)) for n, r in settings]
        if peer is not None and peer.device.type == "cuda":
            # its time without the upload: the same inputs already on the card
            on_card = peer.torch.as_tensor(target, device=peer.device)
            runs += [(("smplfitter", "torch, inputs on the card"), (n, r), partial(peer.fit, on_card, n, r, shared),
                      partial(peer.fit, on_card[:SEQUENCE_FRAMES], n, r, first_table)) for n, r in settings]
        runs += [(("smplgpu", backend), (n, None), partial(ours, target, shared, n, backend),
                  partial(ours, first, first_table, n, backend)) for backend in args.backend for n in args.iterations]
        for (name, backend), (n, regularizer), run, warm_up in runs:
            seconds, out = timed(run, warm_up, args.repeat)
            pose, betas, trans = (out.pose, out.betas, out.trans) if name == "smplgpu" else out
            dist, fitted = mesh_errors(model, pose, betas, trans, clean)
            row = dict(common, fitter=name, batch=batch, iterations=n, beta_regularizer=regularizer,
                       backend=backend,
                       device=args.device or "cpu", seconds=seconds, fits_per_s=batch / seconds,
                       mean_error_mm=float(dist.mean() * 1e3), max_error_mm=float(dist.max() * 1e3))
            rows.append(row)
            if args.json:
                benchmark.write_json(rows, args.json)
            extra = "" if regularizer is None else f", beta_regularizer {regularizer:g}"
            print(f"{name:10s} {backend:6s} batch {batch:5d} iterations {n}{extra}: "
                  f"{row['fits_per_s']:9.1f} fits/s, error mean {row['mean_error_mm']:.4f} mm, "
                  f"max {row['max_error_mm']:.4f} mm")
            if name == "smplgpu" and n == max(args.iterations):
                frame = int(np.argmax(dist.mean(axis=1)))
                worst = (target[frame], fitted[frame], dist[frame],
                         f"smplgpu.fit, batch {batch}, {n} iterations: worst frame {frame}, "
                         f"mean {dist[frame].mean() * 1e3:.3f} mm")
            if args.profile and name == "smplgpu" and backend == "warp":
                row["profile"] = profile_fit(run)
                if args.json:
                    benchmark.write_json(rows, args.json)
    matched_error_ratios(rows)
    if args.json:
        benchmark.write_json(rows, args.json)
    if args.plot and worst is not None:
        plot_worst(model, *worst[:3], args.plot, worst[3])
    if args.plot_rates:
        plot_rates(rows, args.plot_rates)
    return rows


def peer_rate_at(error, peer_rows):
    """smplfitter's fits/s at mean error `error`, interpolated log-log between its two
    settings nearest in error (its rows of one batch and input kind); None where `error`
    is below its best (no rate of its reaches it) or no row brackets it from above."""
    points = sorted((r["mean_error_mm"], r["fits_per_s"]) for r in peer_rows)
    if not points or error < points[0][0]:
        return None
    for (e0, r0), (e1, r1) in zip(points, points[1:]):
        if e0 <= error <= e1:
            if e1 == e0:
                return max(r0, r1)
            t = (np.log(error) - np.log(e0)) / (np.log(e1) - np.log(e0))
            return float(np.exp(np.log(r0) + t * (np.log(r1) - np.log(r0))))
    return points[-1][1] if error >= points[-1][0] else None


def matched_error_ratios(rows):
    """Each smplgpu row gets `peer_fits_per_s_at_matched_error` and `ratio_at_matched_error`
    against smplfitter at its best regularizer for the same batch and host inputs, or
    `peer_best_error_mm` and its rate where ours is below the peer's best; printed."""
    for ours in (r for r in rows if r["fitter"] == "smplgpu"):
        peer = [r for r in rows if r["fitter"] == "smplfitter" and r["backend"] == "torch"
                and r["batch"] == ours["batch"]]
        if not peer:
            continue
        rate = peer_rate_at(ours["mean_error_mm"], peer)
        if rate is None:
            best = min(peer, key=lambda r: r["mean_error_mm"])
            ours.update(peer_best_error_mm=best["mean_error_mm"], peer_best_fits_per_s=best["fits_per_s"])
            print(f"smplgpu {ours['backend']} batch {ours['batch']} iterations {ours['iterations']}: "
                  f"{ours['mean_error_mm']:.4f} mm is below smplfitter's best "
                  f"({best['mean_error_mm']:.4f} mm at {best['fits_per_s']:.1f} fits/s): no ratio")
        else:
            ours.update(peer_fits_per_s_at_matched_error=rate, ratio_at_matched_error=ours["fits_per_s"] / rate)
            print(f"smplgpu {ours['backend']} batch {ours['batch']} iterations {ours['iterations']}: "
                  f"{ours['fits_per_s'] / rate:.2f}x smplfitter at {ours['mean_error_mm']:.4f} mm "
                  f"({rate:.1f} fits/s interpolated)")


def plot_rates(rows, path):
    """Fits/s against mean error (log-log), a line per fitter, backend, batch and setting."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(7, 5))
    keys = sorted({(r["fitter"], r["backend"], r["batch"], r.get("beta_regularizer")) for r in rows},
                  key=str)
    for fitter, backend, batch, regularizer in keys:
        line = sorted((r for r in rows if (r["fitter"], r["backend"], r["batch"], r.get("beta_regularizer"))
                       == (fitter, backend, batch, regularizer)), key=lambda r: r["iterations"])
        extra = "" if regularizer is None else f", beta_regularizer {regularizer:g}"
        ax.plot([r["mean_error_mm"] for r in line], [r["fits_per_s"] for r in line], "o-",
                label=f"{fitter} ({backend}), batch {batch}{extra}")
        for r in line:
            ax.annotate(str(r["iterations"]), (r["mean_error_mm"], r["fits_per_s"]), fontsize=7)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("mean vertex error to the clean mesh (mm)")
    ax.set_ylabel("fits/s")
    first = rows[0]
    ax.set_title(f"{first['model_kind']} model, {first['device_name']}, shape per {first['share']}\n"
                 "(numbers: iterations; right and down is worse)")
    ax.legend(fontsize=7)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)


def smooth_model():
    """The SMPL-size synthetic model with small, smooth pose blend shapes local to each
    joint, like SMPL's (tests/training_data.py builds them for training's truth)."""
    import training_data
    return training_data.ground_truth(smplgpu.synthetic_model(seed=0), seed=1)


MODELS = {"synthetic": lambda: smplgpu.synthetic_model(seed=0), "smooth": smooth_model,
          "free": lambda: smplgpu.load_model("default")}


def profile_fit(run, top=12):
    """Where one fit's time goes: wall time, device time summed by kernel or copy
    (Warp's activity timer), and the host functions with the most time of their own
    (helpers.host_profile: waits for the device show up where the host blocks).
    Printed and returned."""
    import warp as wp
    wp.synchronize()
    phases = phase_times(run)
    wp.timing_begin(cuda_filter=wp.TIMING_ALL)
    _, wall, host = helpers.host_profile(lambda: (run(), wp.synchronize()), top)
    device = {}
    for r in wp.timing_end():
        name = r.name.split(" ")[-1] if r.name.startswith("forward kernel") else r.name
        device[name] = device.get(name, 0.0) + r.elapsed * 1e-3
    kernels = sorted(device.items(), key=lambda kv: -kv[1])[:top]
    print(f"profile: wall {wall * 1e3:.1f} ms, device activity {sum(device.values()) * 1e3:.1f} ms")
    for name, t in kernels:
        print(f"  device {t * 1e3:8.2f} ms  {name[:70]}")
    for own, where, calls in host:
        print(f"  host   {own * 1e3:8.2f} ms  {where[:70]} ({calls} calls)")
    for name, t in phases.items():
        print(f"  phase  {t * 1e3:8.2f} ms  {name}")
    return {"wall_s": wall, "device_s": dict(kernels), "host_own_s": {w: t for t, w, _ in host},
            "phases_s": phases}


def phase_times(run):
    """One more fit with the device synchronised around each phase of the device loop
    (the upload, the workspace, the scan, the Kabsch starts, the steps, the errors, the
    read-back) and around the whole call: seconds by phase, "other" the call's rest
    (input checks and host-side preparation)."""
    import warp as wp

    from smplgpu.backends import warp_upload
    from smplgpu.fitting import device_loop as fit_device
    from smplgpu.fitting import passes as fit_passes
    times = {}

    def timed_phase(owner, attr, name):
        inner = getattr(owner, attr)

        def wrapper(*a, **kw):
            wp.synchronize()
            t0 = time.perf_counter()
            out = inner(*a, **kw)
            wp.synchronize()
            times[name] = times.get(name, 0.0) + time.perf_counter() - t0
            return out
        return inner, wrapper

    patches = [(warp_upload, "upload", "upload (every array)"),
               (fit_device.DeviceFit, "__init__", "DeviceFit setup (uploads included)"),
               (fit_passes.WarpPass, "targets_finite", "NaN/Inf scan"),
               (fit_device.DeviceFit, "kabsch", "kabsch"), (fit_device.DeviceFit, "step", "steps"),
               (fit_device.DeviceFit, "errors", "errors"), (fit_device.DeviceFit, "results", "read-back")]
    saved = []
    for owner, attr, name in patches:
        inner, wrapper = timed_phase(owner, attr, name)
        saved.append((owner, attr, inner))
        setattr(owner, attr, wrapper)
    try:
        wp.synchronize()
        t0 = time.perf_counter()
        run()
        wp.synchronize()
        total = time.perf_counter() - t0
    finally:
        for owner, attr, inner in saved:
            setattr(owner, attr, inner)
    inside = sum(t for n, t in times.items() if n != "upload (every array)")
    return {**times, "other": total - inside, "total (synchronised)": total}


if __name__ == "__main__":
    main()
