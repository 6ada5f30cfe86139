"""Engine: the public entry point that checks inputs and runs a backend."""
from __future__ import annotations

import dataclasses

import numpy as np

from .backends import PRECISIONS, VERTEX_DTYPES, Ready, auto_candidates, auto_context, device_context
from .core.inputs import VALUE_LIMITS, array_kind, check_forward_inputs, check_no_grad, nonfinite_message, out_of_range
from .core.model_stack import ModelStack
from .core.outputs import ForwardOutput
from .reference import MATRIX_POSE_MEAN, width_message


class Engine:
    """Posed meshes for batches of bodies on one backend and device.

    backend: "auto" (Warp on CUDA, else OpenCL, else Warp CPU, else NumPy), "warp",
             "opencl" or "numpy".
    device:  Warp: "cuda:N" or "cpu"; OpenCL: "opencl:P:D" (platform, device index);
             None picks the backend's default.
    precision: the blend GEMM's mode on Warp CUDA: "fp32" (default; fp32 FMA, float32
             accuracy), "tf32" (one TF32 tensor-core pass), "fp16" or "bf16"
             (operands in that type); all accumulate in fp32 and add
             the template in fp32. Warp CPU computes the same modes in software
             (fp16/bf16 operands rounded as on the GPU; TF32 as fp32); OpenCL and
             numpy accept every mode and compute in fp32 / float64.
    model:   a BodyModel (or a path or name `load_model` takes), or several models of
             one topology (same vertex count, faces, joints, parents and pose width) as
             a list or a dict name -> model: frames of all of them go through one launch,
             `forward(..., model=idx)` choosing each body's; betas (and expression) are
             as wide as the widest model's (a narrower model's missing components are zero).
    context: a smplgpu.backends.Context to run on (backend and device then come from it);
             by default the one of (backend, device), shared by every engine, fit and
             sampler of the process on that device. `engine.context` is the one used.
    Model data is uploaded once, at construction.
    An engine is safe to call from several threads: its context's lock is held for the
    whole of each call (workspace lookup and eviction, staging, launches, graph capture
    or replay, the copy back; for `submit`'s result, until it is ready), so the calls
    of every engine on one device run one after another.
    """

    def __init__(self, model, backend: str = "auto", device: str | None = None,
                 precision: str = "fp32", *, context=None):
        self._models = ModelStack.of(model)
        # one model: that BodyModel; several: the stack, which has the shared topology
        # (n_verts, n_joints, n_betas, n_expressions, parents, faces, joint_names)
        self.model = self._models.models[0] if len(self._models) == 1 else self._models
        if not isinstance(backend, str):
            raise TypeError(f"backend must be a string, got {type(backend).__name__}")
        if precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
        self.precision = precision
        if context is not None:
            if backend not in ("auto", context.backend) or device not in (None, context.device):
                raise ValueError(f"backend and device must be left out with context={context!r}, got "
                                 f"backend={backend!r}, device={device!r}")
            self._start(context)
        elif backend != "auto" or device is not None:
            self._start(device_context(backend, device))
        else:
            errors = []
            for name, kind in auto_candidates("engine"):  # the next candidate if one cannot start
                try:
                    self._start(auto_context(name, kind))
                    break
                except (ImportError, RuntimeError, ValueError) as e:
                    errors.append(f"{name}: {e}")
            else:
                raise RuntimeError("no backend could start: " + "; ".join(errors))

    def _start(self, context) -> None:
        self.context = context
        # a batch's buffers (workspaces, staging, graphs, streaming slots) are reused call
        # after call, and Warp's CPU tile arena is one per device: one call at a time
        self._lock = context.lock
        self._backend = context.feature("engine")(self._models, context, self.precision)

    @property
    def models(self) -> dict:
        """The engine's models by name, in index order (`forward`'s `model` indexes them)."""
        return dict(zip(self._models.names, self._models.models))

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
        """The blend kernel's tile: Warp (rows, columns, K chunk, threads) of the GEMM
        per block (SMPLGPU_WARP_TILE sets it); OpenCL (vertices, bodies) per work-item
        tile; None for numpy."""
        return self._backend.tile

    @property
    def workspaces(self) -> tuple:
        """Keys (smplgpu.backends.WorkspaceKey) of the per-call device buffers held now,
        least recently used first; at most smplgpu.backends.WORKSPACE_LIMIT."""
        held = getattr(self._backend, "workspaces", None)
        return () if held is None else held.keys()

    def forward(self, pose, betas=None, trans=None, *, model=None, vertex_dtype="float32",
                check_inputs=True, out=None, expression=None) -> ForwardOutput:
        """Pose a batch of B bodies.

        pose:  B×3K axis-angle (radians), B×K×3, or B×K×3×3 rotation matrices; for a
               model loaded with flat_hand_mean=False, axis-angle relative to its
               mean hand pose (as smplx's)
        betas: B×n per body or n shared by all, n <= model.n_betas shape components;
               missing components (and None) mean zeros. Wider is a ValueError, also
               on SMPL-X, whose expression components are not betas: pass them as
               `expression`
        trans: B×3 root translation in metres, or None
        expression: B×e per body or e shared, e <= model.n_expressions (SMPL-X's
               expression components); None means zeros. NumPy or torch, as `pose`
        model: which of the engine's models poses each body: an index or name, one
               for all or (B,) (a host array: it orders the launch); None with one model
        All inputs come from one array library: NumPy (outputs are NumPy), torch
        (outputs are torch on the same device) or the backend's own device arrays
        (Warp, PyOpenCL; outputs are the same kind, without host copies).
        vertex_dtype: "float32" or "float16", as the skinning kernel writes them.
        check_inputs: False skips the NaN/Inf check (for callers who vouch for their
               data; on device arrays the check costs a reduction and a 4-byte read-back).
        out:   a ForwardOutput of arrays of the inputs' library to write into (shapes
               and dtypes as returned); returned itself. Without it every call returns
               new arrays; with the same inputs and `out` again, a CUDA engine replays
               a captured graph instead of launching from Python.
        Returns vertices B×N×3, joints B×K×3 (translated), transforms B×K×3×4
        (skinning transforms [R | t] with the rest pose removed, before `trans`).
        """
        with self._lock:
            inputs = self._inputs(pose, betas, trans, model, check_inputs, expression)
            return self._run(inputs, True, vertex_dtype, check_inputs, out)

    def forward_kinematics(self, pose, betas=None, trans=None, *, model=None, check_inputs=True,
                           out=None, expression=None) -> ForwardOutput:
        """Like `forward` without skinning: joints and transforms only (vertices None);
        for joint-only datasets, at a small fraction of the cost."""
        with self._lock:
            inputs = self._inputs(pose, betas, trans, model, check_inputs, expression)
            return self._run(inputs, False, "float32", check_inputs, out)

    def submit(self, pose, betas=None, trans=None, vertex_dtype="float32", *, model=None,
               expression=None):
        """Start `forward` without waiting for it; NumPy in, NumPy out, vertices as
        `vertex_dtype` ("float32" or "float16", written so by the kernel). Returns an
        object whose `result()` gives the ForwardOutput. On CUDA, batches go through
        pinned staging buffers on separate copy and compute streams, so the copies of
        one batch overlap the kernels of the next (two batches in flight at most);
        elsewhere the work is done at once. `model` and `expression` as for `forward`."""
        with self._lock:
            inputs = self._inputs(pose, betas, trans, model, True, expression)
            if inputs.kind != "numpy":
                raise TypeError(f"submit takes NumPy inputs, got {inputs.kind} arrays: use forward")
            dtype = _vertex_dtype(vertex_dtype)
            if hasattr(self._backend, "submit"):
                return _Locked(self._backend.submit(inputs, dtype), self._lock)
            return Ready(self._run(inputs, True, dtype, False, None))

    def _inputs(self, pose, betas, trans, model, check_finite, expression=None):
        """The checked inputs as the backends take them: one coefficient vector (betas,
        or the stack's shape then expression columns) and the pose as it is skinned
        (any mean hand pose added)."""
        m = self._models
        width = m.n_betas
        for name, x, limit in (("betas", betas, m.n_betas), ("expression", expression, m.n_expressions)):
            given = _width(x)
            if given is not None and given > limit:
                raise ValueError(width_message(name, given, m.n_betas, m.n_expressions))
        if expression is not None:
            betas, width = self._coefficients(pose, betas, expression, check_finite), m.n_coefficients
        inputs = check_forward_inputs(pose, betas, trans, m.n_joints, width, check_finite=check_finite)
        # one model: its index is checked and dropped, so its kernels run as they always have
        if len(m) > 1 or model is not None:
            index = m.model_index(model, inputs.batch)
            inputs.model_index = index if len(m) > 1 else None
        if m.pose_mean is not None:
            inputs.pose = self._relative_pose(inputs)
        return inputs

    def _coefficients(self, pose, betas, expression, check_finite):
        """betas and expression (of pose's array library) as the kernels' one vector:
        betas in the shape columns (zeros after them), expression in the expression
        columns from n_betas on; (C,) when both are shared, else B×C."""
        m = self._models
        shaped = check_forward_inputs(pose, betas, None, m.n_joints, m.n_betas, check_finite=check_finite)
        kind = array_kind(expression)
        if kind != shaped.kind:
            raise TypeError(f"expression is a {kind} array but pose is {shaped.kind}: pass all inputs "
                            "from one array library")
        expression = _expression(expression, shaped.batch, kind, check_finite)
        shared = expression.ndim == 1 and (shaped.betas is None or shaped.shared_betas)
        shape = (m.n_coefficients,) if shared else (shaped.batch, m.n_coefficients)
        return _join_columns(kind, shape, [(0, shaped.betas), (m.n_betas, expression)], like=expression)

    def _relative_pose(self, inputs):
        """inputs.pose plus each body's model's mean hand pose (flat_hand_mean=False)."""
        if inputs.pose_is_matrix:
            raise ValueError(MATRIX_POSE_MEAN)
        if inputs.kind not in ("numpy", "torch"):
            raise TypeError(f"pose must be a NumPy or torch array for a model with flat_hand_mean=False "
                            f"(its mean hand pose is added on the way in), got {inputs.kind}")
        means = self._models.pose_mean
        mean = means[0] if inputs.model_index is None else means[inputs.model_index]
        mean = mean.reshape(mean.shape[:-1] + tuple(inputs.pose.shape[1:]))
        if inputs.kind == "torch":
            import torch
            mean = torch.as_tensor(mean, device=inputs.pose.device)
        return inputs.pose + mean

    def _run(self, inputs, skin, vertex_dtype, check_inputs, out) -> ForwardOutput:
        m = self._models
        vertex_dtype = _vertex_dtype(vertex_dtype)
        if check_inputs and inputs.kind not in ("numpy", "torch"):  # those were checked on the way in
            named = {n: getattr(inputs, n) for n in ("pose", "betas", "trans")
                     if getattr(inputs, n) is not None}
            bad = self._backend.nonfinite(named)
            if bad:
                raise ValueError(nonfinite_message(bad[0]))
        if out is not None:
            _check_out(out, inputs, m, skin, vertex_dtype)
        if inputs.kind == "numpy":
            return self._run_host(inputs, skin, vertex_dtype, out)
        result = self._backend.forward(inputs, skin=skin, vertex_dtype=vertex_dtype, out=out)
        if out is not None:
            return out
        wrap = lambda a: self._backend.wrap_output(a, inputs.kind)  # noqa: E731
        return ForwardOutput(vertices=wrap(result.vertices) if skin else None,
                             joints=wrap(result.joints), transforms=wrap(result.transforms))

    def _run_host(self, inputs, skin, vertex_dtype, out) -> ForwardOutput:
        """NumPy in and out; a batch larger than the device's free memory holds goes
        through in parts, each copied into one host output, instead of running out of memory."""
        fits = getattr(self._backend, "max_batch", None)
        part = fits(inputs, skin, vertex_dtype) if fits else inputs.batch
        if part >= inputs.batch:
            return self._run_part(inputs, skin, vertex_dtype, out)
        # the buffers held for earlier shapes count as free for this one: dropped first,
        # then every part runs in one workspace (the last padded to the part's size)
        held = getattr(self._backend, "workspaces", None)
        if held is not None:
            held.clear()
        part = min(fits(inputs, skin, vertex_dtype), inputs.batch)
        m, b = self.model, inputs.batch
        if out is None:
            out = ForwardOutput(np.empty((b, m.n_verts, 3), vertex_dtype) if skin else None,
                                np.empty((b, m.n_joints, 3), np.float32),
                                np.empty((b, m.n_joints, 3, 4), np.float32))
        for lo in range(0, b, part):
            rows = slice(lo, min(lo + part, b))
            n = rows.stop - lo
            cut = lambda a: None if a is None else _padded(a[rows], part)  # noqa: E731
            piece = dataclasses.replace(
                inputs, pose=cut(inputs.pose), batch=part, trans=cut(inputs.trans),
                betas=inputs.betas if inputs.betas is None or inputs.shared_betas else cut(inputs.betas),
                model_index=cut(inputs.model_index))
            done = self._run_part(piece, skin, vertex_dtype, None)
            if skin:
                out.vertices[rows] = done.vertices[:n]
            out.joints[rows], out.transforms[rows] = done.joints[:n], done.transforms[:n]
        return out

    def _run_part(self, inputs, skin, vertex_dtype, out) -> ForwardOutput:
        result = self._backend.forward(inputs, skin=skin, vertex_dtype=vertex_dtype)
        into = out or ForwardOutput(None, None, None)
        host = ForwardOutput(
            vertices=self._backend.to_numpy(result.vertices, into.vertices) if skin else None,
            joints=self._backend.to_numpy(result.joints, into.joints),
            transforms=self._backend.to_numpy(result.transforms, into.transforms))
        return host if out is None else out

    def __repr__(self):
        models = self.model if len(self._models) == 1 else list(self._models.names)
        return f"Engine({models!r}, backend={self.backend!r}, device={self.device!r})"


class _Locked:
    """A submitted batch whose `result()` waits for it under the engine's lock: its
    slot's buffers are reused by a later submit, which must not run meanwhile."""

    def __init__(self, pending, lock):
        self._pending, self._lock = pending, lock

    def result(self):
        with self._lock:
            return self._pending.result()


def _width(x):
    """The last size of an array-like (its components); None when it tells none (the
    checks that follow name what is wrong)."""
    if x is None:
        return None
    try:
        shape = tuple(x.shape) if hasattr(x, "shape") else np.shape(x)
    except ValueError:  # a ragged list
        return None
    return int(shape[-1]) if shape else None


def _expression(x, batch, kind, check_finite):
    """`expression` checked: a floating B×e or e array (device arrays: float32), on the
    host finite within betas' bound (the backend checks device arrays with the
    coefficients); NumPy comes back float32."""
    if kind == "numpy":
        x = np.asarray(x)
    elif kind == "torch":
        check_no_grad("expression", x)
    dtype = str(x.dtype).replace("torch.", "").split(".")[-1].strip("<>'")
    if not (dtype.startswith(("float", "bfloat")) if kind in ("numpy", "torch") else dtype == "float32"):
        raise TypeError(f"expression must have a floating dtype (float32 is native; on a device, float32), "
                        f"got {dtype}")
    shape = tuple(x.shape)
    if not (len(shape) == 1 or (len(shape) == 2 and shape[0] == batch)):
        raise ValueError(f"expression must be ({batch}, e) or (e,), got shape {shape}")
    bad = False
    if kind == "numpy":
        x = np.ascontiguousarray(x, np.float32)
        bad = check_finite and out_of_range("betas", x)
    elif kind == "torch":
        x = x.float()
        bad = check_finite and not bool((x.abs() <= VALUE_LIMITS["betas"]).all())
    if bad:
        raise ValueError(f"expression holds NaN or Inf as float32, or values beyond ±{VALUE_LIMITS['betas']:g}")
    return x


def _join_columns(kind, shape, parts, like):
    """A new float32 array of `shape` ((C,) or B×C) of `like`'s library and device,
    zero but for each (first column, array) of `parts` (None: nothing) copied in from
    that column on. Device arrays are joined by copies on the device: both parts of
    one form (shared or per body), each row contiguous."""
    if kind == "numpy":
        out = np.zeros(shape, np.float32)
    elif kind == "torch":
        import torch
        out = torch.zeros(shape, dtype=torch.float32, device=like.device)
    elif kind == "warp":
        import warp as wp
        out = wp.zeros(shape, dtype=wp.float32, device=like.device)
    else:
        import pyopencl.array as cla
        out = cla.zeros(like.queue, shape, np.float32)
    for start, part in parts:
        if part is None:
            continue
        width = part.shape[-1]
        if kind in ("numpy", "torch"):
            out[..., start:start + width] = part  # a shared part broadcasts to every body
        elif part.ndim != len(shape):
            raise TypeError(f"betas and expression as {kind} arrays must both be shared (n,) or both per "
                            f"body ({shape[0]}, n), got shapes {tuple(part.shape)} and {shape}")
        elif kind == "warp":
            import warp as wp
            wp.copy(out[:, start:start + width] if len(shape) == 2 else out, part,
                    dest_offset=0 if len(shape) == 2 else start, count=0 if len(shape) == 2 else width)
        else:
            _copy_columns_opencl(out, start, part)
    return out


def _copy_columns_opencl(out, start, part):
    """pyopencl array `part` (n or B×n, rows contiguous, a view too) into columns
    start.. of float32 `out` (C or B×C), by one (rectangular) copy on the device."""
    import pyopencl as cl
    item = np.dtype(np.float32).itemsize
    if part.strides[-1] != item:
        raise TypeError(f"betas and expression as pyopencl arrays must have contiguous rows, got strides "
                        f"{part.strides}")
    width = part.shape[-1] * item
    if out.ndim == 1:
        cl.enqueue_copy(out.queue, out.data, part.base_data, src_offset=part.offset, dst_offset=start * item,
                        byte_count=width)
    else:
        cl.enqueue_copy(out.queue, out.data, part.base_data, src_origin=(part.offset, 0),
                        dst_origin=(start * item, 0), region=(width, part.shape[0]),
                        src_pitches=(part.strides[0],), dst_pitches=(out.strides[0],))


def _padded(a, rows):
    """`a` with zero rows appended up to `rows` (itself when that long): the last part of
    a split batch runs in the workspace of the others."""
    if len(a) == rows:
        return a
    return np.concatenate([a, np.zeros((rows - len(a),) + a.shape[1:], a.dtype)])


def _vertex_dtype(value) -> str:
    try:
        name = np.dtype(value).name
    except TypeError:
        name = None
    if name not in VERTEX_DTYPES:
        raise ValueError(f"vertex_dtype must be one of {VERTEX_DTYPES}, got {value!r}")
    return name


def _check_out(out, inputs, model, skin, vertex_dtype) -> None:
    """`out` must hold arrays of the inputs' library with the output shapes and dtypes."""
    from .core.inputs import array_kind
    b, n, k = inputs.batch, model.n_verts, model.n_joints
    want = {"vertices": ((b, n, 3), vertex_dtype) if skin else None,
            "joints": ((b, k, 3), "float32"), "transforms": ((b, k, 3, 4), "float32")}
    for name, spec in want.items():
        x = getattr(out, name, None)
        if spec is None:
            if x is not None:
                raise ValueError(f"out.vertices must be None for forward_kinematics, got {type(x).__name__}")
            continue
        if x is None:
            raise TypeError(f"out.{name} must be an array, got None")
        if array_kind(x) != inputs.kind:
            raise TypeError(f"out.{name} is a {array_kind(x)} array but the inputs are {inputs.kind}")
        shape, dtype = spec
        got_dtype = str(getattr(x, "dtype", "")).replace("torch.", "").split(".")[-1].strip("<>'")
        got_shape = _scalar_shape(x)
        if got_shape != shape or dtype not in got_dtype:
            raise ValueError(f"out.{name} must be {shape} {dtype}, got {got_shape} {got_dtype}")
        if isinstance(x, np.ndarray) and not (x.flags.c_contiguous and x.flags.writeable):
            raise ValueError(f"out.{name} must be a writeable C-contiguous NumPy array "
                             f"(got {'a read-only' if not x.flags.writeable else 'a strided'} one)")


def _scalar_shape(x) -> tuple:
    """Shape counting vector/matrix elements (Warp vec3 arrays B×N are B×N×3)."""
    inner = tuple(getattr(getattr(x, "dtype", None), "_shape_", ()))
    return tuple(x.shape) + inner
