"""The PyTorch peers a forward-pass benchmark runs beside our backends, on the same model
and inputs: smplx (the standard), smplfitter's BodyModel, and the strongest PyTorch
formulation we could write (`TorchGemmRunner`), so ratios are against the best a
PyTorch user could do, not only against the standard library.

A runner has `label`, `device_name`, `prepare(pose, betas, trans)` -> a callable that
runs one batch with inputs already on the device, `sync()` and `vertices(...)` (NumPy)."""
from __future__ import annotations

import os
import platform
import tempfile

import numpy as np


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
    from .core.random_model import write_published_pkl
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
    """The strongest PyTorch formulation we could write: shape and pose blend as one
    GEMM, features [R_k - I | betas] (B×F) @ blend (F×3N); skinning as the weights'
    GEMM with the joint transforms and one fused per-vertex product; on CUDA the whole
    forward is `torch.compile`d (one compilation for every batch size). `precision`:
    "fp32" (TF32 off), "tf32" (cuBLAS on TF32 tensor cores) or "fp16" (half operands,
    fp32 accumulation and template), the same modes as ours."""

    PRECISIONS = ("fp32", "tf32", "fp16")

    def __init__(self, model, device, precision="fp32", compile=None):
        super().__init__(device)
        if precision not in self.PRECISIONS:
            raise ValueError(f"precision must be one of {self.PRECISIONS}, got {precision!r}")
        torch = self.torch
        f32 = lambda a: torch.as_tensor(np.asarray(a, np.float32), device=device)  # noqa: E731
        n, p = model.n_verts, model.n_pose_features
        blend = np.concatenate([model.posedirs.reshape(3 * n, p).T,
                                model.shapedirs.reshape(3 * n, model.n_betas).T])
        self.operand = torch.float16 if precision == "fp16" else torch.float32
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
        self._forward = torch.compile(self._eager, dynamic=True) if compile else self._eager
        self.label = f"torch-gemm{'-compiled' if compile else ''}-{device}" + (
            "" if precision == "fp32" else f"-{precision}")

    def _call(self, pose, betas, trans):
        torch = self.torch
        with torch.no_grad():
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
        modes = [p for p in precisions if p in TorchGemmRunner.PRECISIONS] if dev == "cuda" else ["fp32"]
        kinds += [("torch-gemm", lambda d=dev, p=p: TorchGemmRunner(model, d, p)) for p in modes]
        for name, make in kinds:
            try:
                runners.append(make())
            except ImportError as e:
                skipped.append(f"{name}: {e}")
    return runners, skipped
