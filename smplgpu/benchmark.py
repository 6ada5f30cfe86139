"""`smplgpu bench`: forward-pass throughput (bodies/s) against batch size, for every
available backend and, on the same model and inputs in the same process, the PyTorch
peers: smplx (the standard), smplfitter's BodyModel, and the strongest PyTorch
formulation we could write (`TorchGemmRunner`), so ratios are against the best a
PyTorch user could do, not only against the standard library.

A runner (ours or a peer) has `label`, `device_name`, `prepare(pose, betas, trans)` -> a
callable that runs one batch with inputs already on the device, `sync()` and
`vertices(...)` (NumPy)."""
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
from .core.random_model import write_published_pkl
from .engine import PRECISIONS, Engine

DEFAULT_BATCHES = (1, 4, 16, 64, 256, 1024, 4096, 16384)
# Largest batch worth timing on paths that are correctness paths, not speed paths, and
# for smplx on the CPU, whose per-vertex 4×4 matrices need about 1 MB a body.
SLOW_PATH_LIMIT = {"numpy": 64, "warp-cpu": 256, "smplx-torch-cpu": 4096}
# CUDA graphs (torch.compile's "reduce-overhead") pay where launch overhead dominates
GRAPH_BATCH_LIMIT = 256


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
    """One of our backends in one precision mode, inputs and outputs resident on its device."""

    def __init__(self, model, backend, device, precision="fp32", vertex_dtype="float32"):
        self.engine = Engine(model, backend=backend, device=device, precision=precision)
        self.precision, self.vertex_dtype = precision, vertex_dtype
        self.label = (f"{backend}-{self.engine.device}" if backend != "numpy" else "numpy") + (
            "" if precision == "fp32" else f"-{precision}") + ("-f16out" if vertex_dtype == "float16" else "")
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
        return lambda: self.engine.forward(*args, vertex_dtype=self.vertex_dtype)

    def vertices(self, pose, betas, trans):
        out = self.engine.forward(pose, betas, trans, vertex_dtype=self.vertex_dtype).vertices
        return np.asarray(out, dtype=np.float64)


# Dense arithmetic peaks (FLOP/s, boost clock) by card name and the product's mode: FP32
# FMA, TF32 / FP16 / BF16 tensor cores (NVIDIA's H100 and H200 datasheets, SXM parts)
PEAKS = {"H100 80GB HBM3": {"fp32": 66.9e12, "tf32": 494.7e12, "fp16": 989.4e12, "bf16": 989.4e12},
         "H200": {"fp32": 66.9e12, "tf32": 494.7e12, "fp16": 989.4e12, "bf16": 989.4e12}}


def _on_cuda(runner) -> bool:
    device = runner.engine.device if isinstance(runner, EngineRunner) else getattr(runner, "device", "")
    return str(device).startswith("cuda")


def arithmetic_peak(device_name: str, precision: str) -> float | None:
    for card, peaks in PEAKS.items():
        if card in device_name:
            return peaks.get(precision)
    return None


def blend_flops(model) -> int:
    """FLOPs of the blend product a body, features (P + S) by 3N, P = 0 for a model
    without pose correctives (its pose blend is skipped): the bulk of the work (SMPL:
    217 × 20670 × 2 = 8.97 MFLOP; skinning adds ~1 %)."""
    pose = model.n_pose_features if model.has_pose_blend else 0
    return 2 * (pose + model.n_betas) * 3 * model.n_verts


def copy_bandwidth(device: str, nbytes: int = 1 << 30) -> float:
    """Measured device-to-device copy bandwidth in bytes/s, counting bytes read plus
    bytes written (the usual convention), median of 10 copies."""
    import warp as wp
    src = wp.zeros(nbytes // 4, dtype=float, device=device)
    dst = wp.empty_like(src)
    seconds, _ = time_call(lambda: wp.copy(dst, src), lambda: wp.synchronize_device(device),
                           min_time=0.0, max_reps=10)
    return 2 * nbytes / seconds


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


def make_runners(model, backends, with_smplx=True, precisions=("fp32",), vertex_dtypes=("float32",)):
    """Runners for the requested backends ('warp', 'opencl', 'numpy', 'warp-cpu', or
    'all' for every one that starts here), each precision mode and vertex type on CUDA
    (the CPU backends compute every mode in fp32: timed once), and the PyTorch peers
    (smplx, smplfitter, the torch GEMM formulation) on each device kind used."""
    runners, skipped = [], []
    want = set(backends)
    candidates = []
    if want & {"all", "warp"}:
        try:
            import warp as wp

            from .backends.warp_device import init_warp
            init_warp()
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
        cuda = str(device).startswith("cuda")
        modes = [(p, v) for p in precisions for v in vertex_dtypes] if cuda else [("fp32", "float32")]
        for precision, vertex_dtype in modes:
            try:
                runners.append(EngineRunner(model, backend, device, precision, vertex_dtype))
            except (ImportError, RuntimeError, ValueError) as e:
                skipped.append(f"{backend}: {e}")
                break
    devices = {"cuda" if r.engine.device.startswith("cuda") else "cpu" for r in runners}
    peers, missing = make_peers(model, devices or {"cpu"}, precisions, with_smplx)
    return runners + peers, skipped + missing


# --- the PyTorch peers --------------------------------------------------------------

def _torch_device_name(torch, device):
    return torch.cuda.get_device_name() if device.startswith("cuda") else platform.processor() or "cpu"


class _TorchRunner:
    def __init__(self, device):
        import torch
        self.torch, self.device = torch, device
        self.device_name = _torch_device_name(torch, device)
        self.sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)

    def prepare(self, pose, betas, trans):
        args = [self.torch.from_numpy(a).to(self.device) for a in (pose, betas, trans)]
        return lambda: self._call(*args)

    def vertices(self, pose, betas, trans):
        return self.prepare(pose, betas, trans)().float().cpu().numpy()


class SmplxRunner(_TorchRunner):
    """smplx (eager PyTorch) on the same model, CPU or CUDA."""

    def __init__(self, model, device):
        import smplx
        super().__init__(device)
        with tempfile.TemporaryDirectory() as d:
            model.save_npz(f"{d}/SMPL_NEUTRAL.npz")
            with np.load(f"{d}/SMPL_NEUTRAL.npz") as data:
                struct = type("DataStruct", (), {k: data[k] for k in data.files})()
            self.model = smplx.SMPL(model_path=d, data_struct=struct,
                                    num_betas=model.n_betas).to(device)
        self.label = f"smplx-torch-{device}"

    def _call(self, pose, betas, trans):
        with self.torch.no_grad():
            return self.model(global_orient=pose[:, :3], body_pose=pose[:, 3:], betas=betas,
                              transl=trans).vertices


def smplfitter_model_root(model) -> str:
    """A folder holding `model` under the file names smplfitter's loader wants (SMPL's
    v1.1.0 neutral pickle and an all-zero kid_template.npy); the caller removes it."""
    root = tempfile.mkdtemp(prefix="smplfitter-model-")
    write_published_pkl(model, os.path.join(root, "basicmodel_neutral_lbs_10_207_0_v1.1.0.pkl"),
                        version="1.1.0")
    np.save(os.path.join(root, "kid_template.npy"), np.zeros((model.n_verts, 3)))
    return root


class SmplfitterRunner(_TorchRunner):
    """smplfitter's PyTorch BodyModel (its forward pass), through its own file loader."""

    def __init__(self, model, device):
        import shutil

        from smplfitter.pt import BodyModel
        super().__init__(device)
        root = smplfitter_model_root(model)
        try:
            self.model = BodyModel("smpl", "neutral", model_root=root).to(device)
        finally:
            shutil.rmtree(root, ignore_errors=True)
        self.label = f"smplfitter-torch-{device}"

    def _call(self, pose, betas, trans):
        with self.torch.no_grad():
            return self.model(pose_rotvecs=pose, shape_betas=betas, trans=trans)["vertices"]


class TorchGemmRunner(_TorchRunner):
    """The strongest PyTorch formulation we could write, set up as a PyTorch expert would:
    shape and pose blend as one cuBLAS GEMM, features [R_k - I | betas] (B×F) @ blend
    (F×3N); forward kinematics; skinning as a gather of each vertex's few joints'
    transforms and the per-vertex 3×3 product spelled out elementwise. On CUDA the whole
    forward is `torch.compile`d with `dynamic=False` (one static graph per batch size:
    with dynamic shapes Inductor materialised B×N×3×4 blended transforms, 7× slower at
    B = 16384) under `inference_mode`; `graphs=True` adds `mode="reduce-overhead"` (CUDA
    graphs, for small batches, where launch overhead dominates). `precision`: "fp32"
    (TF32 off), "tf32" (cuBLAS on TF32 tensor cores), "fp16" or "bf16" (half operands
    and cuBLAS's fp32 accumulation; template and output fp32): the same modes as ours."""

    MODES = PRECISIONS
    # one compiled graph per batch size and mode: room for every batch the bench times
    RECOMPILE_LIMIT = 64

    def __init__(self, model, device, precision="fp32", compile=None, graphs=False):
        super().__init__(device)
        if precision not in self.MODES:
            raise ValueError(f"precision must be one of {self.MODES}, got {precision!r}")
        torch = self.torch
        f32 = lambda a: torch.as_tensor(np.asarray(a, np.float32), device=device)  # noqa: E731
        n, p = model.n_verts, model.n_pose_features
        blend = np.concatenate([model.posedirs.reshape(3 * n, p).T,
                                model.shapedirs.reshape(3 * n, model.n_betas).T])
        self.operand = {"fp16": torch.float16, "bf16": torch.bfloat16}.get(precision, torch.float32)
        self.blend = f32(blend).to(self.operand)
        self.v_template = f32(model.v_template)
        self.J_template, self.J_shapedirs = f32(model.J_template), f32(model.J_shapedirs)
        self.parents = [int(x) for x in model.parents]
        self.precision, self.tf32 = precision, precision == "tf32"
        compile = device.startswith("cuda") if compile is None else compile
        # compiled: each vertex gathers its few joints' transforms, which Inductor fuses
        # with the blend's epilogue into one pass over the vertices; eager: the dense
        # weights as one GEMM (a gather would materialise B×N×T×12 floats)
        self.compiled = compile
        self.weights = f32(model.weights)  # N×K
        self.skin_joints = torch.as_tensor(model.skin_joints.astype(np.int64), device=device)
        self.skin_weights = f32(model.skin_weights)
        if compile:
            import torch._dynamo.config as dynamo_config
            for name in ("recompile_limit", "cache_size_limit"):  # the newer name, the older
                if hasattr(dynamo_config, name):
                    setattr(dynamo_config, name, max(getattr(dynamo_config, name), self.RECOMPILE_LIMIT))
            mode = "reduce-overhead" if graphs else None
            self._forward = torch.compile(self._eager, dynamic=False, mode=mode)
        else:
            self._forward = self._eager
        self.max_batch = GRAPH_BATCH_LIMIT if graphs else None
        self.label = f"torch-gemm{'-compiled' if compile else ''}{'-graphs' if graphs else ''}-{device}" + (
            "" if precision == "fp32" else f"-{precision}")

    def _call(self, pose, betas, trans):
        torch = self.torch
        with torch.inference_mode():
            before = torch.backends.cuda.matmul.allow_tf32
            torch.backends.cuda.matmul.allow_tf32 = self.tf32
            try:
                return self._forward(pose, betas, trans)
            finally:
                torch.backends.cuda.matmul.allow_tf32 = before

    def _eager(self, pose, betas, trans):
        torch = self.torch
        b, k = pose.shape[0], len(self.parents)
        R = _rodrigues(torch, pose.reshape(b, k, 3))
        eye = torch.eye(3, device=pose.device, dtype=pose.dtype)
        features = torch.cat([(R[:, 1:] - eye).reshape(b, -1), betas], dim=1)
        offsets = (features.to(self.operand) @ self.blend).float()
        rest = self.v_template + offsets.reshape(b, -1, 3)
        joints = self.J_template + torch.einsum("kcs,bs->bkc", self.J_shapedirs, betas)
        world_R, world_t = [R[:, 0]], [joints[:, 0]]
        for j in range(1, k):
            parent = self.parents[j]
            world_R.append(world_R[parent] @ R[:, j])
            world_t.append(world_t[parent] + (world_R[parent] @ (joints[:, j] - joints[:, parent])[..., None])[..., 0])
        Rw, tw = torch.stack(world_R, 1), torch.stack(world_t, 1)
        A = torch.cat([Rw, (tw - (Rw @ joints[..., None])[..., 0])[..., None]], dim=3)  # B×K×3×4
        if self.compiled:
            T = (self.skin_weights[..., None, None] * A[:, self.skin_joints]).sum(2)  # B×N×3×4
        else:
            T = torch.einsum("nk,bkc->bnc", self.weights, A.reshape(b, k, 12)).reshape(b, -1, 3, 4)
        # the 3×3 product spelled out: elementwise work Inductor fuses, not a batched GEMM
        return (T[..., :3] * rest[:, :, None, :]).sum(-1) + T[..., 3] + trans[:, None]


def _rodrigues(torch, w):
    """B×K×3 axis-angle to rotations; the series below 1e-4 rad keeps zero exact."""
    theta2 = (w * w).sum(-1, keepdim=True)[..., None]
    theta = theta2.sqrt()
    small = theta < 1e-4
    safe = torch.where(small, torch.ones_like(theta), theta)
    a = torch.where(small, 1 - theta2 / 6, torch.sin(safe) / safe)
    half = torch.sin(0.5 * safe) / safe
    b = torch.where(small, 0.5 - theta2 / 24, 2 * half * half)
    x, y, z = w.unbind(-1)
    zero = torch.zeros_like(x)
    K = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).reshape(*w.shape[:-1], 3, 3)
    return torch.eye(3, device=w.device, dtype=w.dtype) + a * K + b * (K @ K)


def make_peers(model, devices, precisions=("fp32",), with_smplx=True):
    """(runners, skipped): smplx, smplfitter and the torch GEMM formulation on each
    device kind ("cpu", "cuda"), those whose packages are installed."""
    runners, skipped = [], []
    for dev in sorted(devices):
        kinds = [("smplx", lambda d=dev: SmplxRunner(model, d))] if with_smplx else []
        kinds.append(("smplfitter", lambda d=dev: SmplfitterRunner(model, d)))
        modes = [p for p in precisions if p in TorchGemmRunner.MODES] if dev == "cuda" else ["fp32"]
        kinds += [("torch-gemm", lambda d=dev, p=p: TorchGemmRunner(model, d, p)) for p in modes]
        if dev == "cuda":  # CUDA graphs for the small batches, where launches dominate
            kinds += [("torch-gemm", lambda d=dev, p=p: TorchGemmRunner(model, d, p, graphs=True)) for p in modes]
        for name, make in kinds:
            try:
                runners.append(make())
            except ImportError as e:
                skipped.append(f"{name}: {e}")
    return runners, skipped


def run_benchmark(model, backends=("all",), batches=DEFAULT_BATCHES, with_smplx=True,
                  min_time=0.3, progress=True, precisions=("fp32",), vertex_dtypes=("float32",), runs=1):
    """Rows of {label, device, batch, seconds, bodies_per_s, max_error_m, ...}; with
    `runs` > 1 every configuration is timed that many times, the runs interleaved (so
    a busy machine slows every configuration alike), and `seconds` is their median."""
    from tqdm import tqdm

    if runs < 1:
        raise ValueError(f"runs must be at least 1, got {runs}")
    runners, skipped = make_runners(model, backends, with_smplx, precisions, vertex_dtypes)
    # the worst case over 64 fresh bodies: each mode's error is reported beside its rate
    check = random_inputs(64, model.n_joints, model.n_betas, seed=1)
    expected = reference.forward(model, *check).vertices
    meta = {"date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "host": platform.node(), "versions": versions(), "model": model.name,
            "n_verts": model.n_verts, "n_joints": model.n_joints}
    jobs = [(r, b) for r in runners for b in batches
            if b <= (getattr(r, "max_batch", None) or SLOW_PATH_LIMIT.get(r.label, b))]
    cuda = sorted({r.engine.device for r in runners
                   if isinstance(r, EngineRunner) and r.engine.device.startswith("cuda")})
    bandwidth = {dev: copy_bandwidth(dev) for dev in cuda}
    flops = blend_flops(model)
    rows = []
    errors = {r.label: float(np.abs(r.vertices(*check) - expected).max()) for r in runners}
    times = {}
    bar = tqdm([job for _ in range(runs) for job in jobs], desc="bench", unit="config",
               disable=None if progress else True)
    for runner, batch in bar:
        bar.set_postfix_str(f"{runner.label} B={batch}")
        inputs = random_inputs(batch, model.n_joints, model.n_betas, seed=batch)
        times.setdefault((runner.label, batch), []).append(
            time_call(runner.prepare(*inputs), runner.sync, min_time=min_time))
    for runner, batch in jobs:
        measured = times[(runner.label, batch)]
        seconds = statistics.median(t for t, _ in measured)
        reps = sum(n for _, n in measured)
        precision = getattr(runner, "precision", "fp32")
        vertex_bytes = 6 if getattr(runner, "vertex_dtype", "float32") == "float16" else 12
        row = {**meta, "label": runner.label, "device_name": runner.device_name,
               "precision": precision, "vertex_bytes": vertex_bytes,
               "batch": batch, "seconds": seconds, "reps": reps,
               "bodies_per_s": batch / seconds,
               "vertex_bytes_per_s": batch * model.n_verts * vertex_bytes / seconds,
               "blend_flops_per_body": flops, "blend_flops_per_s": batch * flops / seconds,
               "max_error_m": errors[runner.label], "runs": [t for t, _ in measured]}
        if _on_cuda(runner) and cuda:  # the bounds of this card, for the rows run on it (peers included)
            row["copy_bandwidth_bytes_per_s"] = bandwidth[cuda[0]]
            row["fraction_of_copy_bandwidth"] = row["vertex_bytes_per_s"] / bandwidth[cuda[0]]
            peak = arithmetic_peak(runner.device_name, precision)
            if peak:
                row["arithmetic_peak_flops_per_s"] = peak
                row["fraction_of_arithmetic_peak"] = row["blend_flops_per_s"] / peak
        rows.append(row)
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
    """bodies/s against batch size at `path`; with rows from a card of known peaks, the
    roofline beside it (`<name>_roofline.png`)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5), dpi=120)
    for label in dict.fromkeys(r["label"] for r in rows):
        pts = sorted((r["batch"], r["bodies_per_s"]) for r in rows if r["label"] == label)
        ax.plot(*zip(*pts), marker="o", label=label, linestyle="-" if label[:4] in ("warp", "open") else "--")
    ax.set(xscale="log", yscale="log", xlabel="batch size (bodies)", ylabel="bodies / s",
           title=f"forward pass, {rows[0]['model']} ({rows[0]['n_verts']} vertices)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    if any("arithmetic_peak_flops_per_s" in r for r in rows):
        roofline(rows, os.path.splitext(str(path))[0] + "_roofline.png")


def roofline(rows, path) -> None:
    """Each configuration's best batch as a point (blend FLOPs per byte of vertices
    written, FLOP/s achieved) under the card's roofs: the measured copy bandwidth and the
    arithmetic peak of each mode."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    peaked = [r for r in rows if "copy_bandwidth_bytes_per_s" in r]
    best = {}
    for r in peaked:
        if r["bodies_per_s"] > best.get(r["label"], {"bodies_per_s": 0})["bodies_per_s"]:
            best[r["label"]] = r
    bandwidth = peaked[0]["copy_bandwidth_bytes_per_s"]
    peaks = {r["precision"]: r["arithmetic_peak_flops_per_s"] for r in peaked if "arithmetic_peak_flops_per_s" in r}
    fig, ax = plt.subplots(figsize=(7.5, 5), dpi=120)
    x = np.logspace(0, 4, 200)
    ax.plot(x, x * bandwidth, color="k", lw=1, label=f"write floor: {bandwidth / 1e12:.2f} TB/s measured copy")
    for peak in sorted(set(peaks.values())):  # modes of one peak (fp16, bf16) share a line
        modes = "/".join(m for m, p in peaks.items() if p == peak)
        ax.axhline(peak, ls=":", lw=1, color="gray")
        ax.text(1.2, peak * 1.08, f"{modes} peak {peak / 1e12:.0f} TFLOP/s", fontsize=7, color="gray")
    for label, r in best.items():
        intensity = r["blend_flops_per_body"] / (r["vertex_bytes"] * r["n_verts"])
        ax.plot(intensity, r["blend_flops_per_s"], "o" if label[:4] == "warp" else "s",
                label=f"{label} (B={r['batch']}, {r['bodies_per_s'] / 1e6:.2f}M bodies/s)")
    ax.set(xscale="log", yscale="log", xlabel="blend FLOPs per byte of vertices written",
           ylabel="blend FLOP/s", title=f"roofline, {peaked[0]['device_name']}, {rows[0]['model']}")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=6, loc="lower right")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def write_json(rows, path) -> None:
    from .core.atomic import atomic_write
    atomic_write(str(path), lambda f: f.write(json.dumps(rows, indent=1).encode()))
