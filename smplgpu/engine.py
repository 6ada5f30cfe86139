"""Engine: the public entry point that checks inputs and runs a backend."""
from __future__ import annotations

import dataclasses

import numpy as np

from .backends import Ready, auto_choice, backend_class
from .inputs import check_forward_inputs, nonfinite_message
from .loaders import load_model
from .outputs import ForwardOutput


class Engine:
    """Posed meshes for batches of bodies on one backend and device.

    backend: "auto" (Warp on CUDA, else OpenCL, else Warp CPU, else NumPy), "warp",
             "opencl" or "numpy".
    device:  Warp: "cuda:N" or "cpu"; OpenCL: "opencl:P:D" (platform, device index);
             None picks the backend's default.
    Model data is uploaded once, at construction.
    """

    def __init__(self, model, backend: str = "auto", device: str | None = None):
        self.model = load_model(model)
        if not isinstance(backend, str):
            raise TypeError(f"backend must be a string, got {type(backend).__name__}")
        if backend == "auto":
            errors = []
            for name, dev in auto_choice() if device is None else []:
                try:
                    self._backend = backend_class(name)(self.model, dev)
                    break
                except (ImportError, RuntimeError, ValueError) as e:
                    errors.append(f"{name}: {e}")
            else:
                if device is not None:
                    raise ValueError("device must be None with backend='auto'; name the "
                                     f"backend to choose a device, got device={device!r}")
                raise RuntimeError("no backend could start: " + "; ".join(errors))
        else:
            self._backend = backend_class(backend)(self.model, device)

    @property
    def backend(self) -> str:
        return self._backend.name

    @property
    def device(self) -> str:
        return self._backend.device

    @property
    def native_device(self):
        """The backend's own handle for making arrays to pass to `forward`: a Warp
        device ("warp"), a pyopencl.CommandQueue ("opencl"; its `.context` is the
        engine's), or None ("numpy")."""
        return self._backend.native_device

    @property
    def device_info(self) -> dict:
        """What the engine runs on: {"name": ..., "type": "cuda" | "cpu" | "gpu" | ...}
        and, per backend, "arch" (CUDA compute capability) or "compute_units" (OpenCL)."""
        return self._backend.device_info

    @property
    def tile(self):
        """The skinning kernel's tile: Warp (bodies, vertices, K chunk, threads) per
        block (SMPLGPU_WARP_TILE sets it); OpenCL (vertices, bodies) per work-item
        tile; None for numpy."""
        return self._backend.tile

    @property
    def workspaces(self) -> tuple:
        """Keys (smplgpu.backends.WorkspaceKey) of the per-call device buffers held now,
        least recently used first; at most smplgpu.backends.WORKSPACE_LIMIT."""
        held = getattr(self._backend, "workspaces", None)
        return () if held is None else held.keys()

    def forward(self, pose, betas=None, trans=None) -> ForwardOutput:
        """Pose a batch of B bodies.

        pose:  B×3K axis-angle (radians) or B×K×3×3 rotation matrices
        betas: B×n per body or n shared by all, n <= model.n_betas; missing
               components (and None) mean zeros
        trans: B×3 root translation in metres, or None
        All inputs come from one array library: NumPy (outputs are NumPy), torch
        (outputs are torch on the same device) or the backend's own device arrays
        (Warp, PyOpenCL; outputs are the same kind, without host copies).
        Returns vertices B×N×3, joints B×K×3 (translated), transforms B×K×3×4
        (skinning transforms [R | t] with the rest pose removed, before `trans`),
        all float32.
        """
        return self._run(pose, betas, trans, skin=True)

    def submit(self, pose, betas=None, trans=None, vertex_dtype="float32"):
        """Start `forward` without waiting for it; NumPy in, NumPy out, vertices as
        `vertex_dtype` ("float32" or "float16"). Returns an object whose `result()`
        gives the ForwardOutput. On CUDA, batches go through pinned staging buffers on
        separate copy and compute streams, so the copies of one batch overlap the
        kernels of the next (two batches in flight at most), and float16 is converted
        on the device; elsewhere the work is done at once."""
        inputs = check_forward_inputs(pose, betas, trans, self.model.n_joints, self.model.n_betas)
        if inputs.kind != "numpy":
            raise TypeError(f"submit takes NumPy inputs, got {inputs.kind} arrays: use forward")
        try:
            dtype = np.dtype(vertex_dtype)
        except TypeError:
            dtype = None
        if dtype not in (np.float32, np.float16):
            raise ValueError(f"vertex_dtype must be 'float32' or 'float16', got {vertex_dtype!r}")
        if hasattr(self._backend, "submit"):
            return self._backend.submit(inputs, dtype)
        out = self._run(inputs.pose, inputs.betas, inputs.trans, skin=True)
        return Ready(dataclasses.replace(out, vertices=out.vertices.astype(dtype, copy=False)))

    def forward_kinematics(self, pose, betas=None, trans=None) -> ForwardOutput:
        """Like `forward` without skinning: joints and transforms only (vertices None);
        for joint-only datasets, at a small fraction of the cost."""
        return self._run(pose, betas, trans, skin=False)

    def _run(self, pose, betas, trans, skin) -> ForwardOutput:
        inputs = check_forward_inputs(pose, betas, trans, self.model.n_joints, self.model.n_betas)
        if inputs.kind not in ("numpy", "torch"):  # those were checked on the way in
            named = {n: getattr(inputs, n) for n in ("pose", "betas", "trans")
                     if getattr(inputs, n) is not None}
            bad = self._backend.nonfinite(named)
            if bad:
                raise ValueError(nonfinite_message(bad[0]))
        out = self._backend.forward(inputs, skin=skin)
        convert = self._backend.to_numpy if inputs.kind == "numpy" else \
            lambda a: self._backend.wrap_output(a, inputs.kind)
        return ForwardOutput(vertices=convert(out.vertices) if skin else None,
                             joints=convert(out.joints), transforms=convert(out.transforms))

    def __repr__(self):
        return f"Engine({self.model!r}, backend={self.backend!r}, device={self.device!r})"
