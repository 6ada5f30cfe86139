"""Warp backend: model data uploaded once per device; per-call buffers in workspaces
keyed by everything that shapes them; repeated calls on CUDA replay a captured graph."""
from __future__ import annotations

import logging
import os
import tarfile
import weakref

import numpy as np
import warp as wp

from ..core.inputs import VALUE_LIMITS
from ..core.model_stack import body_tiles, tile_capacity
from ..core.outputs import ForwardOutput
from ..kernels import warp_lbs
from . import Ready, WorkspaceKey, Workspaces, aot
from .warp_device import warp_device  # noqa: F401 (its old home: training.data_warp imports it from here)

CHECKED_INPUTS = ("pose", "betas", "trans")  # the input check's order of counts

log = logging.getLogger("smplgpu")

# graphs kept per workspace, one per set of caller arrays seen twice in a row
GRAPHS_PER_WORKSPACE = 2


class WarpBackend:
    name = "warp"

    def __init__(self, models, context, precision="fp32"):
        self._device = context.native
        self.device, self.native_device = self._device.alias, self._device
        self.device_info = {"name": self._device.name, "type": "cuda" if self._device.is_cuda else "cpu"}
        if self._device.is_cuda:
            self.device_info["arch"] = self._device.arch
            try:
                aot.install(self._device)  # the kernels shipped compiled for this arch, if any
            except (OSError, tarfile.TarError) as e:  # a read-only or full cache: compile as usual
                log.warning("smplgpu: the shipped kernels were not unpacked (%s); compiling them", e)
        self.models, self.precision = models, precision
        self.mixed = len(models) > 1
        # models without pose correctives (the free body) leave the pose blend out of the GEMM
        self.n_pose = models.n_pose_features if models.has_pose_blend else 0
        self._operand = warp_lbs.OPERAND_DTYPE[precision]
        self.skin_tile, self.block_dim = _skin_tile_setting()
        self.tile = (*self.skin_tile, self.block_dim)
        # the models' arrays, uploaded once per device: engines of these models share them
        held = context.model_data(models.models, "warp engine", self._upload_models)
        self.J_template, self.J_shapedirs, self.parents = held["J_template"], held["J_shapedirs"], held["parents"]
        self.v_template, self.skin_joints, self.skin_weights = (held[name] for name in (
            "v_template", "skin_joints", "skin_weights"))
        self.empty_rotations = wp.empty((0, 0), dtype=wp.mat33, device=self._device)
        self.empty_axis_angles = wp.empty((0, 0), dtype=wp.vec3, device=self._device)
        self.no_betas = wp.empty((1, 0), dtype=float, device=self._device)  # 1×0: Warp cannot slice N×0
        self._no_index = wp.empty(0, dtype=int, device=self._device)  # one model: no tables
        self._no_values = wp.empty(0, dtype=float, device=self._device)  # an input not given, to the check
        # the skinning GEMM's right operand per number of betas callers pass
        self._blends = Workspaces(self._build_blend)
        self.workspaces = Workspaces(lambda key: _Workspace(self, key))
        self._caller_views = _CallerViews()
        if self._device.is_cuda:  # for the input check's 4-byte read-back
            self._flags = wp.zeros(3, dtype=int, device=self._device)
            self._flags_host = wp.zeros(3, dtype=int, device="cpu", pinned=True)

    def _upload_models(self) -> dict:
        """The stacked model data, the model axis folded into the first (M·K, M·N)."""
        models, up = self.models, self._upload
        m, k, n = len(models), models.n_joints, models.n_verts
        return dict(J_template=up(models.J_template.reshape(m * k, 3), wp.vec3),
                    J_shapedirs=up(models.J_shapedirs.transpose(0, 1, 3, 2).reshape(m * k, -1, 3), wp.vec3),
                    parents=up(models.parents, int), v_template=up(models.v_template.reshape(m * n, 3), wp.vec3),
                    skin_joints=up(models.skin_joints.reshape(m * n, -1), int),
                    skin_weights=up(models.skin_weights.reshape(m * n, -1), float))

    def _upload(self, a, dtype):
        return wp.array(np.ascontiguousarray(a), dtype=dtype, device=self._device)

    def _zeros(self, shape, dtype):
        # zeroed, not empty: padding rows of features are never written, and garbage
        # there could be denormals, which cost the CPU a hundredfold
        return wp.zeros(shape, dtype=dtype, device=self._device)

    # -- inputs ---------------------------------------------------------------------

    def _device_array(self, name, x, ws):
        """Input `name` as a Warp array on this device, shaped and typed as workspace
        `ws` lays it out: NumPy is copied into the workspace's staging buffer; Warp,
        torch and DLPack arrays are viewed without copies when float32, contiguous and
        on this device."""
        if isinstance(x, np.ndarray):
            staging = ws.staging[name]
            staging.assign(x.reshape(_scalar_shape(staging)))
            return staging
        arr = self._on_device(name, x)
        if arr is x:  # the caller's own array: its view is remembered for the next call
            return self._caller_views.get(arr, *ws.layout[name])
        return _view(arr, *ws.layout[name])  # a converted copy or a new wrapper: the view owns it

    def _on_device(self, name, x, dtype=wp.float32):
        """`x` (Warp, torch or DLPack) as a contiguous Warp array of `dtype` on this device."""
        arr = self._as_warp(name, x)
        if arr.device != self._device:
            raise ValueError(f"{name} is on {arr.device} but the engine runs on {self.device}")
        if arr.dtype != dtype or not arr.is_contiguous:
            # rare path (float64 or strided Warp arrays): one conversion through the host
            with np.errstate(over="ignore"):  # overflow to Inf is what the input check reports
                arr = wp.array(arr.numpy().astype(wp.dtype_to_numpy(dtype)), device=self._device)
        return arr

    @staticmethod
    def _as_warp(name, x):
        if isinstance(x, wp.array):
            return x
        if type(x).__module__.split(".")[0] == "torch":
            return wp.from_torch(x.contiguous())
        try:
            return wp.from_dlpack(x)
        except Exception as e:  # noqa: BLE001 (libraries raise what they like)
            raise TypeError(f"{name}: cannot view a {type(x).__name__} as a Warp array ({e})") from None

    # -- the two kernels ------------------------------------------------------------

    def forward(self, inputs, skin=True, vertex_dtype="float32", out=None):
        ws = self.workspaces.get(WorkspaceKey.of(inputs, skin, vertex_dtype, self.precision))
        rot, aa = self.empty_rotations, self.empty_axis_angles
        if inputs.pose_is_matrix:
            rot = self._device_array("pose", inputs.pose, ws)
        else:
            aa = self._device_array("pose", inputs.pose, ws)
        betas = self.no_betas if inputs.betas is None else self._device_array("betas", inputs.betas, ws)
        trans = ws.zero_trans if inputs.trans is None else self._device_array("trans", inputs.trans, ws)
        if out is not None:
            out = ws.view_outputs(out)
        elif ws.key.host:
            out = ws.outputs
        else:
            out = ws.new_outputs()
        if self.mixed:  # tables in arrays, so a replayed graph reads this call's
            ws.fill_tiles(inputs.model_index)
        arrays = (rot, aa, betas, trans, out.transforms, out.joints, out.vertices)
        ws.replay_or_launch(arrays, lambda: self.launch(
            rot, aa, inputs.pose_is_matrix, betas, ws.key.shared_betas, trans, out.transforms,
            out.joints, ws.features, ws.joint_scratch, out.vertices, blend=ws.blend, offsets=ws.offsets,
            tiles=ws.tiles))
        return out

    def tile_tables(self, model_index, rows):
        """The kernels' tables (NumPy int32) for bodies of `model_index` over `rows`
        rows of features: model_index and feature_row per body, tile_model per row
        tile (see model_stack.BodyTiles)."""
        tiles = body_tiles(model_index, len(self.models), self.skin_tile[0], capacity=rows)
        return {"model_index": model_index, "feature_row": tiles.body_slot, "tile_model": tiles.tile_model}

    def table_sizes(self, batch, n_betas):
        """Lengths of tile_tables' arrays for a batch."""
        rows = self.features_shape(batch, n_betas)[0]
        return {"model_index": batch, "feature_row": batch, "tile_model": rows // self.skin_tile[0]}

    def max_batch(self, inputs, skin, vertex_dtype):
        """The most bodies of NumPy input one call may run on this CUDA device: half its
        free memory over a workspace's bytes a body (inputs staged, features, outputs),
        in whole body tiles; on the CPU, the whole batch (host memory is the outputs')."""
        if not self._device.is_cuda:
            return inputs.batch
        k, n = self.models.n_joints, self.models.n_verts
        n_betas = 0 if inputs.betas is None else inputs.betas.shape[-1]
        per_body = 4 * (k * (9 if inputs.pose_is_matrix else 3) + n_betas + 3)  # staged inputs
        per_body += k * (12 + 48 + 96) + self.feature_width(n_betas) * wp.types.type_size_in_bytes(self._operand)
        if skin:  # the blend's offsets, then the vertices
            per_body += 4 * self.blend_columns() + n * (6 if vertex_dtype == "float16" else 12)
        tile = self.skin_tile[0]
        return max(tile, int(0.5 * self._device.free_memory / per_body) // tile * tile)

    def small_batch_tile(self, batch):
        """The GEMM's tile for `batch` bodies: rows cut to SMALL_BATCH_ROWS for a small
        batch of one model in fp32 (features are padded to whole tiles of the full
        height, so the shorter tile reads within them); columns and K chunk as always,
        so the order of the sums, hence the bits, stay those of a full tile. Not in the
        tensor-core modes: there the shorter tile's MMAs summed in another order (fp16
        vertices differed in the last bits on an H100), and a body's bits would then
        depend on the size of the batch it came in."""
        rows, cols, k = self.skin_tile
        if not self.mixed and self.precision == "fp32" and batch <= warp_lbs.SMALL_BATCH_ROWS < rows:
            rows = warp_lbs.SMALL_BATCH_ROWS
        return rows, cols, k

    def feature_width(self, n_betas):
        return warp_lbs.blend_rows(self.n_pose, n_betas, self.skin_tile[2])

    def features_shape(self, batch, n_betas):
        """Rows padded to whole row tiles (the padding rows are never skinned), so every
        tile load of the GEMM is in bounds and vectorized; with several models, enough
        for each model's bodies to fill tiles of their own."""
        return tile_capacity(batch, len(self.models), self.skin_tile[0]), self.feature_width(n_betas)

    def blend_columns(self):
        """3N padded to whole column tiles."""
        return -(-3 * self.models.n_verts // self.skin_tile[1]) * self.skin_tile[1]

    def new_offsets(self, batch):
        """The GEMM's output, the blends' offsets of every body (fully written by it)."""
        return wp.empty((self.features_shape(batch, 0)[0], self.blend_columns()), dtype=float, device=self._device)

    def new_features(self, batch, n_betas):
        """The GEMM's left operand, in the operand type."""
        return self._zeros(self.features_shape(batch, n_betas), self._operand)

    def new_joint_scratch(self, batch):
        """Joint-major K×B: each joint's rotation and rest position (from the per-joint
        kernel to the chain), and the chain's world rotations and positions."""
        k = self.models.n_joints
        return tuple(wp.empty((k, batch), dtype=t, device=self._device)
                     for t in (wp.mat33, wp.vec3, wp.mat33, wp.vec3))

    def blend(self, n_betas):
        """F×C: posedirs (none without a pose blend), the first `n_betas` shapedirs,
        zero rows to F, in the operand type; built per number of betas callers pass, so
        unused components cost nothing. Rows are padded to whole vertex tiles: every
        tile load is in bounds and 16-byte aligned, so it is copied in vector loads."""
        return self._blends.get(n_betas)

    def _build_blend(self, n_betas):
        m = self.models
        width = self.feature_width(n_betas)
        rows = np.zeros((len(m), width, self.blend_columns()), np.float32)  # a model's F rows after another's
        p = self.n_pose
        n = 3 * m.n_verts
        if p:
            rows[:, :p, :n] = m.posedirs.reshape(len(m), n, p).transpose(0, 2, 1)
        rows[:, p:p + n_betas, :n] = m.shapedirs[..., :n_betas].reshape(len(m), n, n_betas).transpose(0, 2, 1)
        return self._upload(rows.reshape(len(m) * width, -1), self._operand)

    def launch(self, rot, aa, pose_is_matrix, betas, shared_betas, trans, transforms, joints,
                features, scratch, vertices, blend, offsets=None, tiles=None, stream=None):
        """The kernels on one batch, into the buffers given (a workspace's or a
        streaming slot's); vertices None: forward kinematics only; `tiles` (several
        models): the device tables {model_index, feature_row, tile_model}; `stream`:
        the CUDA stream to launch on (default: the device's)."""
        where = {"stream": stream} if stream is not None else {"device": self._device}
        b = trans.shape[0]
        local_R, rest, world_R, world_t = scratch
        no = self._no_index
        t = tiles or {"model_index": no, "feature_row": no, "tile_model": no}
        wp.launch(warp_lbs.joint_terms, dim=(self.models.n_joints, b), **where, inputs=[
            rot, aa, int(pose_is_matrix), betas, int(shared_betas), self.J_template,
            self.J_shapedirs, t["model_index"], t["feature_row"], self.n_pose, local_R, rest, features])
        wp.launch(warp_lbs.chain, dim=b, block_dim=warp_lbs.CHAIN_BLOCK_DIM, **where, inputs=[
            local_R, rest, self.parents, trans, world_R, world_t, transforms, joints])
        if vertices is not None:
            tile_rows, tile_cols, tile_k = self.small_batch_tile(b)
            # several models: a tile per row tile of features, those without bodies return at once
            rows = features.shape[0] if self.mixed else -(-b // tile_rows) * tile_rows
            grid = (rows // tile_rows, self.blend_columns() // tile_cols)
            kernel = warp_lbs.blend_kernel(tile_rows, tile_cols, tile_k, self.precision)
            wp.launch_tiled(kernel, dim=grid, block_dim=self.block_dim, **where,
                            inputs=[features[:rows], blend, t["tile_model"], offsets[:rows]])
            wp.launch(warp_lbs.skin, dim=(b, self.models.n_verts), **where, inputs=[
                offsets, self.v_template, self.skin_joints, self.skin_weights, transforms, trans,
                t["model_index"], t["feature_row"], vertices])

    # -- streaming: NumPy batches with copies overlapping kernels (CUDA) -------------

    def submit(self, inputs, vertex_dtype="float32"):
        """Start a NumPy batch; `result()` gives NumPy outputs, vertices as
        `vertex_dtype` ("float32" or "float16", written so by the skinning kernel). On
        CUDA, pinned staging buffers and three streams (upload, compute, download) let
        one batch's copies overlap another's kernels; two slots alternate, so two
        batches are in flight."""
        if self._device.is_cpu or inputs.pose_is_matrix or inputs.shared_betas:
            out = self.forward(inputs, vertex_dtype=vertex_dtype)
            return Ready(ForwardOutput(*(self.to_numpy(a) for a in (out.vertices, out.joints, out.transforms))))
        if not hasattr(self, "_slots"):  # upload, compute, download
            self.streams = [wp.Stream(self._device) for _ in range(3)]
            self._slots, self._turn = [_Slot(), _Slot()], 0
        slot = self._slots[self._turn]
        self._turn ^= 1
        slot.release()  # its previous batch is copied out before the buffers are reused
        return slot.start(self, inputs, vertex_dtype)

    # -- outputs --------------------------------------------------------------------

    def to_numpy(self, array, into=None):
        """A host copy of `array` (as scalars: B×N×3 etc.), or the copy written into
        the NumPy array `into`."""
        host = array.numpy().reshape(_scalar_shape(array))
        if into is None:
            return np.array(host, copy=True)  # a CPU array's numpy() is a view
        np.copyto(into, host)
        return into

    def nonfinite(self, named):
        """Names of the arrays holding NaN or Inf (after a cast to float32), of pose,
        betas and trans: one kernel for all, one read-back of three counts."""
        cuda = self._device.is_cuda
        flags = self._flags if cuda else wp.zeros(3, dtype=int, device=self._device)
        if cuda:
            flags.zero_()
        flat = {}
        for name in CHECKED_INPUTS:
            arr = self._on_device(name, named[name]) if named.get(name) is not None else None
            flat[name] = self._no_values if arr is None else _view(arr, (arr.size,), float)
        wp.launch(warp_lbs.count_nonfinite, dim=max(a.shape[0] for a in flat.values()), device=self._device,
                  inputs=[*flat.values(), wp.vec3(*(VALUE_LIMITS[n] for n in CHECKED_INPUTS)), flags])
        if cuda:
            wp.copy(self._flags_host, flags)
            wp.synchronize_stream(self._device.stream)
            counts = self._flags_host.numpy()
        else:
            counts = flags.numpy()
        return [name for name, c in zip(CHECKED_INPUTS, counts) if c]

    def wrap_output(self, array, kind):
        """Outputs as scalar Warp arrays (B×N×3 etc.), or torch tensors."""
        scalar = wp.float16 if array.dtype == wp.vec3h else wp.float32
        flat = _view(array, _scalar_shape(array), scalar)
        return wp.to_torch(flat) if kind == "torch" else flat


def _skin_tile_setting():
    """(rows, columns, K chunk) of the blend GEMM's tiles and threads per block: the
    tuned default, or SMPLGPU_WARP_TILE="rows,columns,k,threads" for another card
    (bench/skin_tiles.py)."""
    value = os.environ.get("SMPLGPU_WARP_TILE")
    if not value:
        return warp_lbs.SKIN_TILE, warp_lbs.SKIN_BLOCK_DIM
    try:
        *tile, threads = (int(x) for x in value.split(","))
        if len(tile) != 3 or min(*tile, threads) <= 0 or threads % 32:
            raise ValueError
    except ValueError:
        raise ValueError(f"SMPLGPU_WARP_TILE must be four positive integers 'rows,columns,k,threads' "
                         f"(threads a multiple of 32), got {value!r}") from None
    return tuple(tile), threads


def _scalar_shape(arr):
    return tuple(arr.shape) + tuple(getattr(arr.dtype, "_shape_", ()))


def _view(arr, shape, dtype):
    """A view of contiguous float32 memory as `shape` of `dtype` (no copy); the view
    keeps `arr` alive because it borrows its memory."""
    view = wp.array(ptr=arr.ptr, shape=shape, dtype=dtype, device=arr.device)
    view._owner = arr
    return view


class _CallerViews:
    """Views of the caller's arrays for one call, remembered per array object: a Warp
    array costs several microseconds to build, and callers on the latency path pass the
    same arrays again and again. An entry holds its array only weakly (the view does not
    own it), and is used only while that very object is alive at the same address."""

    LIMIT = 32

    def __init__(self):
        self._held = {}

    def get(self, arr, shape, dtype):
        key = (id(arr), shape, dtype)
        entry = self._held.get(key)
        if entry is not None and entry[0]() is arr and entry[1] == arr.ptr:
            return entry[2]
        if len(self._held) >= self.LIMIT:
            self._held.clear()
        view = wp.array(ptr=arr.ptr, shape=shape, dtype=dtype, device=arr.device)
        try:
            self._held[key] = (weakref.ref(arr), arr.ptr, view)
        except TypeError:  # an object without weak references: a view that owns it, not kept
            view._owner = arr
        return view


class _Workspace:
    """The device buffers of one call shape (a WorkspaceKey): staging for NumPy inputs,
    a zeroed trans when none is given, the skinning GEMM's feature rows, the outputs
    when they are copied back to NumPy (device callers get new arrays or pass their
    own), and on CUDA the graphs captured for repeated calls."""

    def __init__(self, backend, key):
        b, k = key.batch, backend.models.n_joints
        self.key, self._backend = key, backend
        self.layout = {"pose": ((b, k), wp.mat33 if key.pose_is_matrix else wp.vec3),
                       "betas": ((1 if key.shared_betas else b, key.n_betas), float),
                       "trans": ((b,), wp.vec3)}
        given = {"pose": True, "betas": key.n_betas > 0, "trans": key.has_trans}
        self.staging = {name: backend._zeros(*self.layout[name]) for name in self.layout
                        if key.host and given[name]}
        self.zero_trans = None if key.has_trans else backend._zeros(b, wp.vec3)
        self.features = backend.new_features(b, key.n_betas)
        self.joint_scratch = backend.new_joint_scratch(b)
        self.offsets = backend.new_offsets(b) if key.skin else None
        self.tiles = None if not backend.mixed else {
            name: backend._zeros(size, int) for name, size in backend.table_sizes(b, key.n_betas).items()}
        # held here too: a graph holds its address, which must outlive the blend LRU
        self.blend = backend.blend(key.n_betas)
        self.outputs = self.new_outputs() if key.host else None
        self._graphs = Workspaces(None, limit=GRAPHS_PER_WORKSPACE)
        self._seen = None

    def fill_tiles(self, model_index):
        """The tile tables for this call's model per body (NumPy)."""
        tables = self._backend.tile_tables(model_index, self.features.shape[0])
        for name, host in tables.items():
            self.tiles[name].assign(host)

    def _vertex_type(self):
        return wp.vec3h if self.key.vertex_dtype == "float16" else wp.vec3

    def new_outputs(self):
        m, b, dev = self._backend.models, self.key.batch, self._backend._device
        return ForwardOutput(
            vertices=wp.empty((b, m.n_verts), dtype=self._vertex_type(), device=dev) if self.key.skin else None,
            joints=wp.empty((b, m.n_joints), dtype=wp.vec3, device=dev),
            transforms=wp.empty((b, m.n_joints), dtype=warp_lbs.mat34, device=dev))

    def view_outputs(self, out):
        """The caller's arrays (shapes and dtypes checked by the engine; Warp, torch or
        DLPack, contiguous, on this device) viewed as the kernels' types."""
        be, m, b = self._backend, self._backend.models, self.key.batch

        def view(name, x, shape, dtype):
            if x is None:
                return None
            if type(x).__module__.split(".")[0] == "torch" and not x.is_contiguous():
                # _as_warp would view a contiguous copy, which the kernels would fill instead
                raise ValueError(f"out.{name} must be contiguous on {be.device}, got a strided tensor")
            arr = be._as_warp(f"out.{name}", x)
            if arr.device != be._device or not arr.is_contiguous:
                raise ValueError(f"out.{name} must be contiguous on {be.device}, got "
                                 f"{'strided' if not arr.is_contiguous else 'an array'} on {arr.device}")
            return be._caller_views.get(arr, shape, dtype) if arr is x else _view(arr, shape, dtype)

        return ForwardOutput(vertices=view("vertices", out.vertices, (b, m.n_verts), self._vertex_type()),
                             joints=view("joints", out.joints, (b, m.n_joints), wp.vec3),
                             transforms=view("transforms", out.transforms, (b, m.n_joints), warp_lbs.mat34))

    def replay_or_launch(self, arrays, launch):
        """Launch, or replay the graph captured for these arrays: a graph is captured
        the second time in a row the same arrays come (their addresses are in it), so
        callers that pass new arrays every call never pay for a capture."""
        pointers = tuple(a.ptr for a in arrays if a is not None and a.ptr is not None)
        graph = self._graphs.find(pointers)
        if graph is None and pointers == self._seen:
            with wp.ScopedCapture(device=self._backend._device) as capture:
                launch()
            graph = self._graphs.put(pointers, capture.graph)
        if graph is None:
            launch()
        else:
            wp.capture_launch(graph)
        self._seen = pointers


class _Slot:
    """Device and pinned host buffers for one batch in flight, and its events."""

    def __init__(self):
        self.capacity, self.pending, self.n_betas, self.vertex_dtype = 0, None, None, None

    def _allocate(self, backend, capacity, n_betas, vertex_dtype):
        m, k, dev = backend.models, backend.models.n_joints, backend._device
        pinned = lambda shape, dtype: wp.empty(shape, dtype=dtype, device="cpu", pinned=True)  # noqa: E731
        self.capacity, self.n_betas, self.vertex_dtype = capacity, n_betas, vertex_dtype
        self.host_in = {"pose": pinned((capacity, k), wp.vec3), "trans": pinned(capacity, wp.vec3)}
        if n_betas:  # without betas the kernels read the backend's 1×0 array
            self.host_in["betas"] = pinned((capacity, n_betas), float)
        self.dev_in = {name: wp.empty(a.shape, dtype=a.dtype, device=dev) for name, a in self.host_in.items()}
        vertex_type = wp.vec3h if vertex_dtype == "float16" else wp.vec3
        self.dev_out = {"vertices": wp.empty((capacity, m.n_verts), dtype=vertex_type, device=dev),
                        "joints": wp.empty((capacity, k), dtype=wp.vec3, device=dev),
                        "transforms": wp.empty((capacity, k), dtype=warp_lbs.mat34, device=dev)}
        self.host_out = {name: pinned(a.shape, a.dtype) for name, a in self.dev_out.items()}
        self.features = backend.new_features(capacity, n_betas)
        self.joint_scratch = backend.new_joint_scratch(capacity)
        self.offsets = backend.new_offsets(capacity)
        self.blend = backend.blend(n_betas)
        sizes = backend.table_sizes(capacity, n_betas) if backend.mixed else {}
        self.host_tiles = {name: pinned(size, int) for name, size in sizes.items()}
        self.dev_tiles = {name: wp.empty(size, dtype=int, device=dev) for name, size in sizes.items()}

    def start(self, backend, inputs, vertex_dtype):
        b = inputs.batch
        n_betas = 0 if inputs.betas is None else inputs.betas.shape[1]
        if b > self.capacity or (n_betas, vertex_dtype) != (self.n_betas, self.vertex_dtype):
            self._allocate(backend, max(b, self.capacity), n_betas, vertex_dtype)
        upload, compute, download = backend.streams
        host = {name: a[:b] for name, a in self.host_in.items()}
        dev = {name: a[:b] for name, a in self.dev_in.items()}
        host["pose"].numpy()[:] = np.asarray(inputs.pose, np.float32).reshape(b, -1, 3)
        if n_betas:
            host["betas"].numpy()[:] = inputs.betas
        host["trans"].numpy()[:] = 0 if inputs.trans is None else inputs.trans
        for name, array in host.items():
            wp.copy(dev[name], array, stream=upload)
        rows = backend.features_shape(b, n_betas)[0]
        tiles = None
        if backend.mixed:  # the tile tables travel with the inputs
            tiles = {}
            for name, table in backend.tile_tables(inputs.model_index, rows).items():
                self.host_tiles[name].numpy()[:len(table)] = table
                tiles[name] = self.dev_tiles[name][:len(table)]
                wp.copy(tiles[name], self.host_tiles[name][:len(table)], stream=upload)
        compute.wait_event(upload.record_event())
        out = {name: a[:b] for name, a in self.dev_out.items()}
        betas = dev["betas"] if n_betas else backend.no_betas
        backend.launch(backend.empty_rotations, dev["pose"], False, betas, False, dev["trans"],
                        out["transforms"], out["joints"], self.features[:rows], self.joint_scratch,
                        out["vertices"], self.blend, self.offsets, tiles=tiles, stream=compute)
        download.wait_event(compute.record_event())
        for name, a in out.items():
            wp.copy(self.host_out[name][:b], a, stream=download)
        self.done = download.record_event()
        self.pending = _Pending(self, b)
        return self.pending

    def release(self):
        if self.pending is not None:
            self.pending.result()


class _Pending:
    def __init__(self, slot, batch):
        self.slot, self.batch, self.value = slot, batch, None

    def result(self):
        if self.value is None:
            wp.synchronize_event(self.slot.done)
            h, b = self.slot.host_out, self.batch
            self.value = ForwardOutput(*(_host_scalars(h[name])[:b].copy()
                                         for name in ("vertices", "joints", "transforms")))
            self.slot.pending = None
        return self.value


def _host_scalars(array):
    """A host Warp array's NumPy view as scalars (B×N×3 etc.)."""
    return array.numpy().reshape(_scalar_shape(array))
