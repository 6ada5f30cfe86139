"""Forward-pass throughput (bodies/s) against batch size, for every available backend
and for smplx on the same model and inputs in the same process."""
from __future__ import annotations

import datetime
import importlib.metadata
import json
import os
import platform
import statistics
import tempfile
import time

import numpy as np

from . import reference
from .engine import Engine

DEFAULT_BATCHES = (1, 4, 16, 64, 256, 1024, 4096, 16384)
# Largest batch worth timing on paths that are correctness paths, not speed paths, and
# for smplx on the CPU, whose per-vertex 4×4 matrices need about 1 MB a body.
SLOW_PATH_LIMIT = {"numpy": 64, "warp-cpu": 256, "smplx-torch-cpu": 4096}


def versions() -> dict:
    out = {}
    for pkg in ("smplgpu", "warp-lang", "pyopencl", "torch", "smplx", "numpy"):
        try:
            out[pkg] = importlib.metadata.version(pkg)
        except importlib.metadata.PackageNotFoundError:
            pass
    return out


def random_inputs(batch: int, n_joints: int, n_betas: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    return (rng.normal(0, 0.8, (batch, 3 * n_joints)).astype(np.float32),
            rng.normal(0, 1, (batch, n_betas)).astype(np.float32),
            rng.normal(0, 1, (batch, 3)).astype(np.float32))


class EngineRunner:
    """One of our backends, inputs and outputs resident on its device."""

    def __init__(self, model, backend, device):
        self.engine = Engine(model, backend=backend, device=device)
        self.label = f"{backend}-{self.engine.device}" if backend != "numpy" else "numpy"
        self.device_name = self.engine.device_info["name"]

    def prepare(self, pose, betas, trans):
        native = self.engine.native_device
        if self.engine.backend == "warp":
            import warp as wp
            args = [wp.array(a, dtype=float, device=native) for a in (pose, betas, trans)]
            self.sync = lambda: wp.synchronize_device(native)
        elif self.engine.backend == "opencl":
            import pyopencl.array as cla
            args = [cla.to_device(native, a) for a in (pose, betas, trans)]
            self.sync = native.finish
        else:
            args, self.sync = [pose, betas, trans], lambda: None
        return lambda: self.engine.forward(*args)

    def vertices(self, pose, betas, trans):
        return np.asarray(self.engine.forward(pose, betas, trans).vertices)


class SmplxRunner:
    """smplx (eager PyTorch) on the same model, CPU or CUDA."""

    def __init__(self, model, device):
        import tempfile

        import smplx
        import torch
        self.torch, self.device = torch, device
        with tempfile.TemporaryDirectory() as d:
            model.save_npz(f"{d}/SMPL_NEUTRAL.npz")
            with np.load(f"{d}/SMPL_NEUTRAL.npz") as data:
                struct = type("DataStruct", (), {k: data[k] for k in data.files})()
            self.model = smplx.SMPL(model_path=d, data_struct=struct,
                                    num_betas=model.n_betas).to(device)
        self.label = f"smplx-torch-{device}"
        self.device_name = torch.cuda.get_device_name() if device.startswith("cuda") else platform.processor() or "cpu"

    def _call(self, pose, betas, trans):
        with self.torch.no_grad():
            return self.model(global_orient=pose[:, :3], body_pose=pose[:, 3:], betas=betas,
                              transl=trans)

    def prepare(self, pose, betas, trans):
        args = [self.torch.from_numpy(a).to(self.device) for a in (pose, betas, trans)]
        self.sync = self.torch.cuda.synchronize if self.device.startswith("cuda") else (lambda: None)
        return lambda: self._call(*args)

    def vertices(self, pose, betas, trans):
        return self.prepare(pose, betas, trans)().vertices.cpu().numpy()


def copy_bandwidth(device: str, nbytes: int = 1 << 30) -> float:
    """Measured device-to-device copy bandwidth in bytes/s, counting bytes read plus
    bytes written (the usual convention), median of 10 copies."""
    import warp as wp
    src = wp.zeros(nbytes // 4, dtype=float, device=device)
    dst = wp.empty_like(src)
    seconds, _ = time_call(lambda: wp.copy(dst, src), lambda: wp.synchronize_device(device),
                           min_time=0.0, max_reps=10)
    return 2 * nbytes / seconds


def disk_write_rate(folder: str, nbytes: int = 1 << 30, block: int = 8 << 20) -> float:
    """The disk's sequential write rate in bytes/s, as `dd bs=8M conv=fsync` measures it:
    `nbytes` of random bytes (not compressible, not sparse) written to a file in
    `folder` and fsynced, the file removed after."""
    import numpy as np
    chunk = np.random.default_rng(0).integers(0, 256, block, dtype=np.uint8).tobytes()
    fd, path = tempfile.mkstemp(prefix=".smplgpu-disk-rate-", dir=folder)
    try:
        t0 = time.perf_counter()
        with os.fdopen(fd, "wb", buffering=0) as f:
            for _ in range(max(1, nbytes // block)):
                f.write(chunk)
            os.fsync(f.fileno())
        return max(1, nbytes // block) * block / (time.perf_counter() - t0)
    finally:
        os.remove(path)


def time_call(run, sync, min_time=0.3, max_reps=50, warmup=2):
    """Median seconds of one call (synchronised), over repeats filling `min_time`."""
    for _ in range(warmup):
        run()
    sync()
    times, start = [], time.perf_counter()
    while len(times) < max_reps and (len(times) < 3 or time.perf_counter() - start < min_time):
        t0 = time.perf_counter()
        run()
        sync()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), len(times)


def make_runners(model, backends, with_smplx=True):
    """Runners for the requested backends ('warp', 'opencl', 'numpy', 'warp-cpu', or
    'all' for every one that starts here) and smplx on each device kind used."""
    runners, skipped = [], []
    want = set(backends)
    candidates = []
    if want & {"all", "warp"}:
        try:
            import warp as wp
            wp.init()
            candidates += [("warp", f"cuda:{i}") for i in range(wp.get_cuda_device_count())]
        except ImportError as e:
            skipped.append(f"warp: {e}")
    if want & {"all", "opencl"}:
        candidates.append(("opencl", None))
    if want & {"all", "warp-cpu"} or ("warp" in want and not candidates):
        candidates.append(("warp", "cpu"))
    if want & {"all", "numpy"}:
        candidates.append(("numpy", None))
    for backend, device in candidates:
        try:
            runners.append(EngineRunner(model, backend, device))
        except (ImportError, RuntimeError, ValueError) as e:
            skipped.append(f"{backend}: {e}")
    if with_smplx:
        devices = {"cuda" if r.engine.device.startswith("cuda") else "cpu" for r in runners}
        for dev in sorted(devices or {"cpu"}):
            try:
                runners.append(SmplxRunner(model, dev))
            except ImportError as e:
                skipped.append(f"smplx: {e}")
    return runners, skipped


def run_benchmark(model, backends=("all",), batches=DEFAULT_BATCHES, with_smplx=True,
                  min_time=0.3, progress=True):
    """Rows of {label, device, batch, seconds, bodies_per_s, max_error_m, ...}."""
    from tqdm import tqdm

    runners, skipped = make_runners(model, backends, with_smplx)
    check = random_inputs(4, model.n_joints, model.n_betas, seed=1)
    expected = reference.forward(model, *check).vertices
    meta = {"date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "host": platform.node(), "versions": versions(), "model": model.name,
            "n_verts": model.n_verts, "n_joints": model.n_joints}
    jobs = [(r, b) for r in runners for b in batches if b <= SLOW_PATH_LIMIT.get(r.label, b)]
    bandwidth = {r.label: copy_bandwidth(r.engine.device) for r in runners
                 if isinstance(r, EngineRunner) and r.engine.device.startswith("cuda")}
    rows = []
    errors = {r.label: float(np.abs(r.vertices(*check) - expected).max()) for r in runners}
    bar = tqdm(jobs, desc="bench", unit="config", disable=None if progress else True)
    for runner, batch in bar:
        bar.set_postfix_str(f"{runner.label} B={batch}")
        inputs = random_inputs(batch, model.n_joints, model.n_betas, seed=batch)
        seconds, reps = time_call(runner.prepare(*inputs), runner.sync, min_time=min_time)
        rows.append({**meta, "label": runner.label, "device_name": runner.device_name,
                     "batch": batch, "seconds": seconds, "reps": reps,
                     "bodies_per_s": batch / seconds,
                     "vertex_bytes_per_s": batch * model.n_verts * 12 / seconds,
                     "max_error_m": errors[runner.label]})
        if runner.label in bandwidth:
            rows[-1]["copy_bandwidth_bytes_per_s"] = bandwidth[runner.label]
            rows[-1]["fraction_of_copy_bandwidth"] = rows[-1]["vertex_bytes_per_s"] / bandwidth[runner.label]
    return rows, skipped


def table(rows) -> str:
    labels = list(dict.fromkeys(r["label"] for r in rows))
    batches = sorted({r["batch"] for r in rows})
    by = {(r["label"], r["batch"]): r["bodies_per_s"] for r in rows}
    width = max(len(lb) for lb in labels) + 2
    lines = ["bodies/s".ljust(width) + "".join(f"{b:>11}" for b in batches)]
    for lb in labels:
        lines.append(lb.ljust(width) + "".join(
            f"{by[(lb, b)]:>11.4g}" if (lb, b) in by else f"{'-':>11}" for b in batches))
    return "\n".join(lines)


def plot(rows, path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5), dpi=120)
    for label in dict.fromkeys(r["label"] for r in rows):
        pts = sorted((r["batch"], r["bodies_per_s"]) for r in rows if r["label"] == label)
        ax.plot(*zip(*pts), marker="o", label=label, linestyle="--" if "smplx" in label else "-")
    ax.set(xscale="log", yscale="log", xlabel="batch size (bodies)", ylabel="bodies / s",
           title=f"forward pass, {rows[0]['model']} ({rows[0]['n_verts']} vertices)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def write_json(rows, path) -> None:
    from .jobfiles import atomic_write
    atomic_write(str(path), lambda f: f.write(json.dumps(rows, indent=1).encode()))
