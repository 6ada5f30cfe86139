"""OpenCL backend through PyOpenCL: any OpenCL 1.2 device; PoCL gives the CPU's cores."""
from __future__ import annotations

import importlib.resources

import numpy as np
import pyopencl as cl
import pyopencl.array as cla

from ..reference import ForwardOutput

# Skinning tile: VERTEX_TILE vertices (3·16 floats, three float16 vectors) by BODY_TILE
# bodies held in registers (12 float16 accumulators: AVX-512 has 32 registers).
VERTEX_TILE = 16
BODY_TILE = 4
_programs = {}  # (context, options) -> (forward_kinematics, skin_vertices)


def _source():
    return importlib.resources.files("smplgpu.kernels").joinpath("lbs.cl").read_text()


def build_kernels(ctx, options):
    """Build lbs.cl once per context and options; keep the Kernel objects."""
    key = (ctx.int_ptr, tuple(options))
    if key not in _programs:
        try:
            prg = cl.Program(ctx, _source()).build(options=list(options))
        except cl.RuntimeError as e:
            path = importlib.resources.files("smplgpu.kernels").joinpath("lbs.cl")
            raise RuntimeError(f"building {path} with {' '.join(options)} failed:\n{e}") from e
        _programs[key] = (cl.Kernel(prg, "forward_kinematics"), cl.Kernel(prg, "skin_vertices"))
    return _programs[key]


def find_device(device):
    """'opencl:P:D' (platform, device index) or None (the first GPU, else the first device)."""
    try:
        platforms = cl.get_platforms()
    except cl.LogicError:
        platforms = []
    if not platforms:
        raise RuntimeError("no OpenCL platform found; for the CPU install PoCL with "
                           "`pip install 'pyopencl[pocl]'` (or the smplgpu[opencl] extra)")
    if device is None:
        devices = [(p, d) for p in platforms for d in p.get_devices()]
        gpus = [pd for pd in devices if pd[1].type & cl.device_type.GPU]
        return (gpus or devices)[0][1]
    parts = str(device).split(":")
    if len(parts) != 3 or parts[0] != "opencl" or not all(x.isdigit() for x in parts[1:]):
        raise ValueError(f"device for the opencl backend must be 'opencl:P:D' or None, got {device!r}")
    p, d = int(parts[1]), int(parts[2])
    if p >= len(platforms) or d >= len(platforms[p].get_devices()):
        listing = [f"opencl:{i}:{j} {dev.name}" for i, pl in enumerate(platforms)
                   for j, dev in enumerate(pl.get_devices())]
        raise ValueError(f"device {device!r} is not available; available: {listing}")
    return platforms[p].get_devices()[d]


class OpenCLBackend:
    name = "opencl"

    def __init__(self, model, device=None):
        self._dev = find_device(device)
        self.ctx = cl.Context([self._dev])
        self.queue = cl.CommandQueue(self.ctx)
        platforms = cl.get_platforms()
        pi = platforms.index(self._dev.platform)
        self.device = f"opencl:{pi}:{platforms[pi].get_devices().index(self._dev)}"
        self.model = model
        self.n_chunks = -(-model.n_verts // VERTEX_TILE)
        npad = self.n_chunks * VERTEX_TILE
        options = [f"-DK={model.n_joints}", f"-DN={model.n_verts}", f"-DNPAD={npad}",
                   f"-DP={model.n_pose_features}", f"-DT={model.n_influences}",
                   f"-DS={model.n_betas}", f"-DVB={VERTEX_TILE}", f"-DBT={BODY_TILE}",
                   "-cl-mad-enable"]
        # CPUs: a work-item walks many bodies over cached columns; GPUs want many items.
        self._cpu = bool(self._dev.type & cl.device_type.CPU)
        self._fk, self._skin = build_kernels(self.ctx, options)
        up = lambda a, dtype=np.float32: cla.to_device(self.queue, np.ascontiguousarray(a, dtype=dtype))  # noqa: E731
        rows = lambda a: np.pad(a.transpose(2, 0, 1), ((0, 0), (0, npad - a.shape[0]), (0, 0)))  # noqa: E731
        self.v_template = up(np.pad(model.v_template, ((0, npad - model.n_verts), (0, 0))))
        self.shapedirs = up(rows(model.shapedirs))  # S×NPAD×3
        self.posedirs = up(rows(model.posedirs))  # P×NPAD×3
        self.J_template = up(model.J_template)
        self.J_shapedirs = up(model.J_shapedirs.transpose(0, 2, 1))  # K×S×3
        self.parents = up(model.parents, np.int32)
        self.skin_joints = up(model.skin_joints, np.int32)
        self.skin_weights = up(model.skin_weights)
        self._buffers = {}

    def _buffer(self, name, shape):
        buf = self._buffers.get(name)
        if buf is None or buf.shape != shape:
            buf = self._buffers[name] = cla.empty(self.queue, shape, np.float32)
        return buf

    def _device_array(self, name, x, size):
        """`x` (NumPy or a PyOpenCL array of this context) as float32 device memory."""
        if isinstance(x, np.ndarray):
            buf = self._buffer(name, (max(size, 1),))
            if size:
                cl.enqueue_copy(self.queue, buf.data, np.ascontiguousarray(x, dtype=np.float32).ravel())
            return buf
        if not isinstance(x, cla.Array):
            raise TypeError(f"{name}: the opencl backend takes NumPy or pyopencl arrays, got "
                            f"{type(x).__name__}")
        if x.context != self.ctx:
            raise ValueError(f"{name} belongs to another OpenCL context than the engine's")
        if x.dtype != np.float32 or not x.flags.c_contiguous:
            x = x.astype(np.float32).copy() if x.flags.c_contiguous else cla.to_device(
                self.queue, np.ascontiguousarray(x.get(), dtype=np.float32))
        return x

    def forward(self, inputs, skin=True):
        m, b = self.model, inputs.batch
        k, n = m.n_joints, m.n_verts
        pose = self._device_array("pose", inputs.pose, b * k * (9 if inputs.pose_is_matrix else 3))
        n_betas = 0 if inputs.betas is None else inputs.betas.shape[-1]
        betas = self._buffer("no_betas", (1,)) if n_betas == 0 else self._device_array(
            "betas", inputs.betas, n_betas * (1 if inputs.shared_betas else b))
        if inputs.trans is None:
            trans = self._buffers.get(("zero_trans", b))
            if trans is None:
                trans = self._buffers[("zero_trans", b)] = cla.zeros(self.queue, (b, 3), np.float32)
        else:
            trans = self._device_array("trans", inputs.trans, b * 3)
        numpy_out = inputs.kind == "numpy"
        alloc = self._buffer if numpy_out else (lambda name, shape: cla.empty(self.queue, shape, np.float32))
        transforms = alloc("transforms", (b, k, 3, 4))
        joints = alloc("joints", (b, k, 3))
        pose_feature = self._buffer("pose_feature", (b, max(m.n_pose_features, 1)))
        shared = np.int32(inputs.shared_betas)
        self._fk(self.queue, (b,), None, pose.data, np.int32(inputs.pose_is_matrix), betas.data,
                 np.int32(n_betas), shared, trans.data, self.J_template.data, self.J_shapedirs.data,
                 self.parents.data, transforms.data, joints.data, pose_feature.data, np.int32(b))
        if not skin:
            return ForwardOutput(vertices=None, joints=joints, transforms=transforms)
        vertices = alloc("vertices", (b, n, 3))
        per_item = self._bodies_per_item(b)
        self._skin(self.queue, (self.n_chunks, -(-b // per_item)), (1, 1), self.v_template.data,
                   self.shapedirs.data, self.posedirs.data, self.skin_joints.data,
                   self.skin_weights.data, betas.data, np.int32(n_betas), shared,
                   pose_feature.data, transforms.data, trans.data, vertices.data,
                   np.int32(per_item), np.int32(b))
        return ForwardOutput(vertices=vertices, joints=joints, transforms=transforms)

    def _bodies_per_item(self, batch):
        if not self._cpu:
            return BODY_TILE
        # enough work-items for every core, each over as many bodies as possible
        items_wanted = 8 * self._dev.max_compute_units
        runs = max(1, -(-items_wanted // self.n_chunks))
        return max(BODY_TILE, -(-batch // runs // BODY_TILE) * BODY_TILE)

    def to_numpy(self, array):
        # not array.get(): it files its copy event, which holds the host array, on the
        # (reused) device array, so a dozen old outputs would stay alive
        host = np.empty(array.shape, array.dtype)
        cl.enqueue_copy(self.queue, host, array.data, wait_for=array.events, is_blocking=True)
        return host

    def nonfinite(self, named):
        # inputs are small (B×3K at most): checking them on the host is cheaper than a kernel
        return [n for n, a in named.items() if not np.all(np.isfinite(self.to_numpy(a)))]

    def wrap_output(self, array, kind):
        return array


