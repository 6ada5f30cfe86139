"""OpenCL backend through PyOpenCL: any OpenCL 1.2 device; PoCL gives the CPU's cores."""
from __future__ import annotations

import dataclasses
import weakref

import numpy as np
import pyopencl as cl
import pyopencl.array as cla

from ..core.inputs import out_of_range
from ..core.model_stack import body_tiles, tile_capacity
from ..core.outputs import ForwardOutput
from . import WORKSPACE_LIMIT, WorkspaceKey, Workspaces
from .mesh_blocks import BLOCK, block_influences, skinning_blocks
from .opencl_device import device_type

# Skinning tile: VERTEX_TILE vertices (3·16 floats, three float16 vectors) by BODY_TILE
# bodies held in registers (12 float16 accumulators: AVX-512 has 32 registers).
VERTEX_TILE = 16
BODY_TILE = 4
# A CPU launch's bodies at most: 256 SMPL bodies' vertices are 21 MB; batches of 1024 in
# four launches ran about 1.3x faster than in one (bench/RESULTS.md)
CPU_RUN_BODIES = 256


def planar_rows(rows, ids):
    """M×R×N×3 per-vertex xyz rows as M×R×blocks×3×16: the vertices of `ids` (blocks×16),
    each block stored as 16 x, 16 y, 16 z (the skinning kernel's lanes)."""
    return rows[:, :, ids].transpose(0, 1, 2, 4, 3)


def item_runs(tile_model, per_item) -> np.ndarray:
    """Each work-item run's first slot, then the end (int32): runs of at most `per_item`
    slots (a multiple of BODY_TILE) over the tiles of `tile_model` (BodyTiles), none
    crossing from one model's tiles to the next model's."""
    used = len(tile_model) - int(np.count_nonzero(tile_model < 0))
    changes = np.flatnonzero(np.diff(tile_model[:used])) + 1
    bounds = np.concatenate([[0], changes, [used]]) * BODY_TILE
    starts = [np.arange(lo, hi, per_item) for lo, hi in zip(bounds[:-1], bounds[1:])]
    return np.append(np.concatenate(starts), bounds[-1]).astype(np.int32)


class OpenCLBackend:
    name = "opencl"

    def __init__(self, models, context, precision="fp32"):
        # every precision mode computes in fp32 here: OpenCL has no portable tensor cores
        self._dev, self.ctx, self.device = context.cl_device, context.cl_context, context.device
        self.queue = self.native_device = context.queue
        # the stack: shared sizes, model data stacked model first (one model: its own bytes)
        self.models, self.tile = models, (VERTEX_TILE, BODY_TILE)
        self.device_info = {"name": self._dev.name.strip(), "type": device_type(self._dev),
                            "compute_units": self._dev.max_compute_units}
        # vertices in blocks of 16 that share few joints (model 0's: every model of the
        # stack has the topology, and the order only changes the speed), chunks of them
        ids, size = skinning_blocks(models.models[0])
        per_chunk = VERTEX_TILE // BLOCK
        self.n_chunks = -(-len(ids) // per_chunk)
        pad = self.n_chunks * per_chunk - len(ids)
        ids, size = np.pad(ids, ((0, pad), (0, 0))), np.pad(size, (0, pad))  # empty blocks
        npad = ids.size
        options = [f"-DK={models.n_joints}", f"-DN={models.n_verts}", f"-DNPAD={npad}",
                   f"-DP={models.n_pose_features}", f"-DS={models.n_coefficients}",  # shape + expression
                   f"-DVB={VERTEX_TILE}", f"-DBT={BODY_TILE}",
                   # a model without pose correctives (the free body) skips the pose blend
                   f"-DPOSE_BLEND={int(models.has_pose_blend)}",
                   f"-DMIXED={int(len(models) > 1)}", "-cl-mad-enable"]
        # CPUs: a work-item walks many bodies over cached columns; GPUs want many items.
        self._cpu = bool(self._dev.type & cl.device_type.CPU)
        self._max_alloc, self._memory = self._dev.max_mem_alloc_size, self._dev.global_mem_size  # read once
        # kernels of this backend's own (their arguments are set per launch)
        program = context.program("lbs.cl", options)
        self._fk, self._skin = cl.Kernel(program, "forward_kinematics"), cl.Kernel(program, "skin_vertices")
        # the models' arrays, uploaded once per context: engines of these models share them
        held = context.model_data(models.models, "opencl engine", lambda: self._upload_models(ids, size))
        self.v_template, self.shapedirs, self.posedirs = held["v_template"], held["shapedirs"], held["posedirs"]
        self.block_vertex, self.block_size = held["block_vertex"], held["block_size"]
        self.J_template, self.J_shapedirs, self.parents = held["J_template"], held["J_shapedirs"], held["parents"]
        self.block_start, self.block_joint, self.block_weight = (held[name] for name in (
            "block_start", "block_joint", "block_weight"))
        self._no_betas = cla.empty(self.queue, (1,), np.float32)  # a valid pointer, never read
        self._no_index = cla.empty(self.queue, (1,), np.int32)  # one model: never read
        self.workspaces = Workspaces(lambda key: _Workspace(self, key))
        self._copies = []  # host->device copies not known to have run (see _keep)

    def _upload_models(self, ids, size) -> dict:
        """The stacked model data in the skinning kernel's layout (vertex blocks `ids`)."""
        models = self.models
        up = lambda a, dtype=np.float32: cla.to_device(self.queue, np.ascontiguousarray(a, dtype=dtype))  # noqa: E731
        start, joint, weight = block_influences(np.stack([m.weights for m in models.models]), ids)
        return dict(v_template=up(planar_rows(models.v_template[:, None], ids)),  # M×1×blocks×3×16
                    shapedirs=up(planar_rows(models.shapedirs.transpose(0, 3, 1, 2), ids)),  # M×S×…
                    posedirs=up(planar_rows(models.posedirs.transpose(0, 3, 1, 2), ids)),  # M×P×…
                    block_vertex=up(ids, np.int32), block_size=up(size, np.int32), J_template=up(models.J_template),
                    J_shapedirs=up(models.J_shapedirs.transpose(0, 1, 3, 2)),  # M×K×S×3
                    parents=up(models.parents, np.int32), block_start=up(start, np.int32),
                    block_joint=up(joint, np.int32), block_weight=up(weight))

    def _device_array(self, name, x, ws):
        """Input `name` (NumPy or a PyOpenCL array of this context) as float32 device
        memory: NumPy is copied into the workspace's staging buffer."""
        if isinstance(x, np.ndarray):
            # not blocking (a wait costs a CPU device 50-80 µs); the queue runs it before the kernels
            self._keep(cl.enqueue_copy(self.queue, ws.staging[name].data, x, is_blocking=False))
            return ws.staging[name]
        x = self._own_array(name, x)
        if x.dtype != np.float32 or not x.flags.c_contiguous:
            x = x.astype(np.float32).copy() if x.flags.c_contiguous else cla.to_device(
                self.queue, np.ascontiguousarray(x.get(), dtype=np.float32))
        return x

    def _keep(self, copy):
        """Hold a copy's event: PyOpenCL's NannyEvent keeps the host array alive and waits
        for the copy when dropped, so dropping it at once would block. Events of copies
        that have run are let go here, the rest when to_numpy has waited for the queue."""
        done = cl.command_execution_status.COMPLETE
        self._copies = [e for e in self._copies if e.command_execution_status != done]
        self._copies.append(copy)

    def _own_array(self, name, x):
        if not isinstance(x, cla.Array):
            raise TypeError(f"{name}: the opencl backend takes NumPy or pyopencl arrays (or torch "
                            f"CPU tensors), got {type(x).__name__}")
        if x.context != self.ctx:
            raise ValueError(f"{name} belongs to another OpenCL context than the engine's "
                             "(make it with engine.native_device)")
        if not x.flags.c_contiguous or x.offset:  # the kernels index the buffer from its start
            raise ValueError(f"{name} must be a C-contiguous pyopencl array at offset 0 of its buffer "
                             f"(got strides {x.strides}, offset {x.offset}); pass a copy")
        return x

    def forward(self, inputs, skin=True, vertex_dtype="float32", out=None):
        b = inputs.batch
        # NumPy batches come in parts of max_batch (Engine); torch's buffers are this backend's own
        if inputs.kind != "numpy" and (out is None or inputs.kind == "torch"):
            fit = self.max_batch(inputs, skin, vertex_dtype)
            if b > fit:
                raise ValueError(
                    f"pose: a batch of {b} bodies needs more memory than one call on this OpenCL device "
                    f"may take (largest buffer {self._max_alloc / 2**30:.2f} GiB"
                    f"{'' if self._cpu else f', memory {self._memory / 2**30:.1f} GiB'}): at most {fit} "
                    "bodies a call with device arrays or torch tensors (NumPy inputs run in parts)")
        if inputs.kind == "torch":
            return self._forward_torch(inputs, skin, vertex_dtype, out)
        ws = self.workspaces.get(WorkspaceKey.of(inputs, skin, vertex_dtype, "fp32"))
        pose = self._device_array("pose", inputs.pose, ws)
        n_betas = ws.key.n_betas
        betas = self._no_betas if n_betas == 0 else self._device_array("betas", inputs.betas, ws)
        trans = ws.zero_trans if inputs.trans is None else self._device_array("trans", inputs.trans, ws)
        if out is not None:
            out = ForwardOutput(*(None if a is None else self._own_array(f"out.{name}", a)
                                  for name, a in zip(("vertices", "joints", "transforms"),
                                                     (out.vertices, out.joints, out.transforms))))
        elif not ws.key.host:
            out = ws.new_outputs()
        else:  # NumPy callers: a CPU device writes new host arrays, others reuse the workspace's
            out = ws.host_outputs() if self._cpu else ws.outputs
        shared = np.int32(ws.key.shared_betas)
        tables = dict.fromkeys(("model_index", "slot_body", "tile_model", "run_start"), self._no_index)
        slots = b
        per_item = self._bodies_per_item(b)
        runs = -(-b // per_item)
        if inputs.model_index is not None:
            tiles = body_tiles(inputs.model_index, len(self.models), BODY_TILE)
            slots = len(tiles.slot_body)
            per_item = self._bodies_per_item(slots)
            run_start = item_runs(tiles.tile_model, per_item)
            runs = len(run_start) - 1
            for name, host in (("model_index", inputs.model_index), ("slot_body", tiles.slot_body),
                               ("tile_model", tiles.tile_model), ("run_start", run_start)):
                self._keep(cl.enqueue_copy(self.queue, ws.tiles[name].data, host, is_blocking=False))
                tables[name] = ws.tiles[name]
        self._fk(self.queue, (b,), None, pose.data, np.int32(inputs.pose_is_matrix), betas.data,
                 np.int32(n_betas), shared, trans.data, self.J_template.data, self.J_shapedirs.data,
                 self.parents.data, tables["model_index"].data, out.transforms.data, out.joints.data,
                 ws.pose_feature.data, np.int32(b))
        step = self._runs_per_launch(per_item)
        for run0 in range(0, runs if skin else 0, step):  # a launch per CPU_RUN_BODIES on a CPU
            self._skin(self.queue, (self.n_chunks, min(runs - run0, step)), (1, 1), self.v_template.data,
                       self.shapedirs.data, self.posedirs.data, self.block_vertex.data,
                       self.block_size.data, self.block_start.data,
                       self.block_joint.data, self.block_weight.data, betas.data, np.int32(n_betas), shared,
                       ws.pose_feature.data, out.transforms.data, trans.data, out.vertices.data,
                       out.vertices.data, tables["slot_body"].data, tables["tile_model"].data,
                       tables["run_start"].data,
                       np.int32(vertex_dtype == "float16"), np.int32(per_item), np.int32(slots), np.int32(run0))
        for array in (out.vertices, out.joints, out.transforms):
            if getattr(array, "host_memory", None) is not None:
                # mapped now, waited for in to_numpy: one wait for all the outputs
                array.mapped = cl.enqueue_map_buffer(self.queue, array.data, cl.map_flags.READ, 0,
                                                     array.shape, array.dtype, is_blocking=False)
        return out

    def _forward_torch(self, inputs, skin, vertex_dtype, out):
        """torch CPU tensors through the NumPy path (staged inputs; on a CPU device the
        kernels write the host outputs in place); NumPy results, which wrap_output makes
        torch tensors, or `out`'s tensors written."""
        host = dataclasses.replace(inputs, kind="numpy", **{
            name: None if getattr(inputs, name) is None else _torch_host(name, getattr(inputs, name))
            for name in ("pose", "betas", "trans")})
        result = self.forward(host, skin, vertex_dtype)
        if out is None:
            return ForwardOutput(*(None if a is None else self.to_numpy(a)
                                   for a in (result.vertices, result.joints, result.transforms)))
        for name in ("vertices", "joints", "transforms"):
            if getattr(result, name) is not None:  # .numpy() views the tensor's memory, strided or not
                np.copyto(getattr(out, name).detach().numpy(), self.to_numpy(getattr(result, name)))
        return out

    def max_batch(self, inputs, skin, vertex_dtype):
        """The most bodies of NumPy input one call may run: every buffer within the
        device's largest allocation (CL_DEVICE_MAX_MEM_ALLOC_SIZE; beyond it buffers
        cannot be made) and, on a GPU, as many workspaces as are held within half the
        device's memory (OpenCL tells no free memory).
        The engine runs larger batches in parts of this size."""
        m = self.models
        n_betas = 0 if inputs.betas is None else inputs.betas.shape[-1]
        buffers = [4 * m.n_joints * 12, 4 * m.n_joints * 3, 4 * max(m.n_pose_features, 1),  # a body's
                   4 * (m.n_joints * (9 if inputs.pose_is_matrix else 3) + n_betas + 3)]
        if skin:
            buffers.append(m.n_verts * 3 * (2 if vertex_dtype == "float16" else 4))
        fit = self._max_alloc // max(buffers)
        if not self._cpu:  # device memory, shared by the workspaces held (their outputs too);
            # a CPU's outputs are the host memory the caller asked for
            fit = min(fit, int(0.5 * self._memory) // WORKSPACE_LIMIT // sum(buffers))
        return max(BODY_TILE, fit // BODY_TILE * BODY_TILE)

    def _runs_per_launch(self, per_item):
        # a CPU runtime may interleave a launch's runs; separate launches of about
        # CPU_RUN_BODIES bodies keep the outputs written at once to 21 MB (SMPL)
        return max(1, CPU_RUN_BODIES // per_item) if self._cpu else 1 << 30

    def _bodies_per_item(self, batch):
        if not self._cpu:
            return BODY_TILE
        # enough work-items for every core, each over as many bodies as possible, up to
        # CPU_RUN_BODIES (see _runs_per_launch)
        items_wanted = 8 * self.device_info["compute_units"]
        runs = max(1, -(-items_wanted // self.n_chunks))
        return max(BODY_TILE, min(CPU_RUN_BODIES, -(-batch // runs // BODY_TILE) * BODY_TILE))

    def to_numpy(self, array, into=None):
        written = getattr(array, "host_memory", None)  # the kernels wrote host memory itself
        if written is not None:
            # the map (enqueued after the kernels) orders their writes before the host
            # reads; on a CPU device it is the same memory, nothing is copied
            view, mapped = array.mapped
            mapped.wait()
            self._copies.clear()  # the queue ran them before the map
            view.base.release(self.queue)
            if into is None:
                return written
            np.copyto(into, written)
            return into
        # not array.get(): it files its copy event, which holds the host array, on the
        # (reused) device array, so a dozen old outputs would stay alive
        host = np.empty(array.shape, array.dtype) if into is None else into
        cl.enqueue_copy(self.queue, host, array.data, wait_for=array.events, is_blocking=True)
        self._copies.clear()  # the in-order queue ran them before this copy
        return host

    def nonfinite(self, named):
        # inputs are small (B×3K at most): checking them on the host is cheaper than a
        # kernel; after the cast to float32, as the kernels read them (1e300 is Inf)
        return [n for n, a in named.items() if out_of_range(n, self.to_numpy(self._own_array(n, a)))]

    def wrap_output(self, array, kind):
        if kind == "torch":  # _forward_torch's NumPy results, shared with the tensors
            import torch
            return torch.from_numpy(array)
        return array


def _torch_host(name, tensor) -> np.ndarray:
    """A torch CPU tensor's values as C-contiguous float32 NumPy (the tensor's own memory
    where it is that already); a tensor on another device is refused, naming it."""
    if tensor.device.type != "cpu":
        raise TypeError(f"{name} is a torch tensor on {tensor.device}, and the opencl backend takes "
                        f"torch tensors on the CPU only: pass {name}.cpu(), or use backend='warp' "
                        "for CUDA tensors")
    return np.ascontiguousarray(tensor.detach().float().numpy())


class _Workspace:
    """The device buffers of one call shape (a WorkspaceKey): staging for NumPy inputs,
    a zeroed trans when none is given, the pose features, the outputs when they are
    copied back to NumPy (device callers get new arrays), and with several models the
    model per body and the skinning tiles' tables."""

    def __init__(self, backend, key):
        b, k, q = key.batch, backend.models.n_joints, backend.queue
        self.key, self._backend = key, backend
        sizes = {"pose": b * k * (9 if key.pose_is_matrix else 3),
                 "betas": key.n_betas * (1 if key.shared_betas else b), "trans": 3 * b}
        given = {"pose": True, "betas": key.n_betas > 0, "trans": key.has_trans}
        self.staging = {name: cla.empty(q, (size,), np.float32) for name, size in sizes.items()
                        if key.host and given[name]}
        self.zero_trans = None if key.has_trans else cla.zeros(q, (b, 3), np.float32)
        self.pose_feature = cla.empty(q, (b, max(backend.models.n_pose_features, 1)), np.float32)
        n_models = len(backend.models)
        capacity = tile_capacity(b, n_models, BODY_TILE)  # any split among the models fits
        self.tiles = {} if n_models == 1 else {
            "model_index": cla.empty(q, (b,), np.int32), "slot_body": cla.empty(q, (capacity,), np.int32),
            "tile_model": cla.empty(q, (capacity // BODY_TILE,), np.int32),
            "run_start": cla.empty(q, (capacity // BODY_TILE + 1,), np.int32)}  # a run is a tile or more
        # NumPy callers' outputs, copied back each call; a CPU device writes new ones in place
        self.outputs = self.new_outputs() if key.host and not backend._cpu else None

    def new_outputs(self, array=cla.empty):
        m, b, q = self._backend.models, self.key.batch, self._backend.queue
        return ForwardOutput(
            vertices=array(q, (b, m.n_verts, 3), self.key.vertex_dtype) if self.key.skin else None,
            joints=array(q, (b, m.n_joints, 3), np.float32),
            transforms=array(q, (b, m.n_joints, 3, 4), np.float32))

    def host_outputs(self):
        """New NumPy outputs that a CPU device's kernels write in place: each a device
        array over the NumPy array's memory (`host_memory`), which to_numpy returns
        without a copy (21 MB at batch 256 of SMPL: 2-3 ms of a 22 ms call)."""
        def over_host(q, shape, dtype):
            host = np.empty(shape, dtype)
            # read and written: the chain reads the transforms it wrote, the skinning too
            buf = cl.Buffer(q.context, cl.mem_flags.READ_WRITE | cl.mem_flags.USE_HOST_PTR, hostbuf=host)
            array = cla.Array(q, shape, dtype, data=buf)
            array.host_memory = host
            # dropped before to_numpy waited for the kernels (an error on the way, a caller
            # of the backend alone): they finish before the host memory can be freed
            weakref.finalize(array, q.finish)
            return array
        return self.new_outputs(over_host)
