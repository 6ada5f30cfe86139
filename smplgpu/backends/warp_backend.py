"""Warp backend: model data uploaded once per device; per-call buffers in workspaces
keyed by everything that shapes them."""
from __future__ import annotations

import os

import numpy as np
import warp as wp

from ..kernels import warp_lbs
from ..outputs import ForwardOutput
from . import Ready, WorkspaceKey, Workspaces


class WarpBackend:
    name = "warp"

    def __init__(self, model, device=None):
        wp.init()
        if device is None:
            device = "cuda:0" if wp.get_cuda_device_count() > 0 else "cpu"
        try:
            self._device = wp.get_device(device)
        except Exception as e:  # Warp raises RuntimeError/ValueError for unknown devices
            available = [d.alias for d in wp.get_devices()]
            raise ValueError(f"device {device!r} is not available to Warp ({e}); "
                             f"available: {available}") from None
        self.device, self.native_device = self._device.alias, self._device
        self.device_info = {"name": self._device.name, "type": "cuda" if self._device.is_cuda else "cpu"}
        if self._device.is_cuda:
            self.device_info["arch"] = self._device.arch
        self.model = model
        up = self._upload
        # the skinning GEMM's right operand per number of betas callers pass
        self._blends = Workspaces(self._build_blend)
        self.skin_tile, self.block_dim = _skin_tile_setting()
        self.tile = (*self.skin_tile, self.block_dim)
        self.J_template = up(model.J_template, wp.vec3)
        self.J_shapedirs = up(model.J_shapedirs.transpose(0, 2, 1), wp.vec3)
        self.parents = up(model.parents, int)
        self.skin_joints = up(model.skin_joints, int)
        self.skin_weights = up(model.skin_weights, float)
        self._empty_rot = wp.empty((0, 0), dtype=wp.mat33, device=self._device)
        self._empty_aa = wp.empty((0, 0), dtype=wp.vec3, device=self._device)
        self._no_betas = wp.empty((1, 0), dtype=float, device=self._device)  # 1×0: Warp cannot slice N×0
        self.workspaces = Workspaces(lambda key: _Workspace(self, key))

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
        arr = self._as_warp(name, x)
        if arr.device != self._device:
            raise ValueError(f"{name} is on {arr.device} but the engine runs on {self.device}")
        if arr.dtype != wp.float32 or not arr.is_contiguous:
            # rare path (float64 or strided Warp arrays): one conversion through the host
            arr = wp.array(arr.numpy().astype(np.float32), device=self._device)
        return _view(arr, *ws.layout[name])

    @staticmethod
    def _as_warp(name, x):
        if isinstance(x, wp.array):
            return x
        if type(x).__module__.split(".")[0] == "torch":
            return wp.from_torch(x.float().contiguous())
        try:
            return wp.from_dlpack(x)
        except Exception as e:
            raise TypeError(f"{name}: cannot view a {type(x).__name__} as a Warp array ({e})") from None

    # -- the two kernels ------------------------------------------------------------

    def forward(self, inputs, skin=True):
        ws = self.workspaces.get(WorkspaceKey.of(inputs, skin))
        rot, aa = self._empty_rot, self._empty_aa
        if inputs.pose_is_matrix:
            rot = self._device_array("pose", inputs.pose, ws)
        else:
            aa = self._device_array("pose", inputs.pose, ws)
        betas = self._no_betas if inputs.betas is None else self._device_array("betas", inputs.betas, ws)
        trans = ws.zero_trans if inputs.trans is None else self._device_array("trans", inputs.trans, ws)
        out = ws.outputs if ws.key.host else ws.new_outputs()
        self._launch(rot, aa, inputs.pose_is_matrix, betas, ws.key.shared_betas, trans,
                     out.transforms, out.joints, ws.features, out.vertices)
        return out

    def feature_width(self, n_betas):
        return warp_lbs.blend_rows(self.model.n_pose_features, n_betas, self.skin_tile[2])

    def features_shape(self, batch, n_betas):
        """Rows padded to whole body tiles (the padding rows' vertices are never
        written), so every tile load of the GEMM is in bounds and vectorized."""
        tile_bodies = self.skin_tile[0]
        return -(-batch // tile_bodies) * tile_bodies, self.feature_width(n_betas)

    def blend(self, n_betas):
        """F×3N: posedirs, the first `n_betas` shapedirs, v_template, zero rows to F;
        built per number of betas callers pass, so unused components cost nothing.
        Rows are padded to whole vertex tiles: every tile load is in bounds and 16-byte
        aligned, so it is copied in vector loads."""
        return self._blends.get(n_betas)

    def _build_blend(self, n_betas):
        m = self.model
        cols = 3 * self.skin_tile[1] * -(-m.n_verts // self.skin_tile[1])
        rows = np.zeros((self.feature_width(n_betas), cols), np.float32)
        p = m.n_pose_features
        n = 3 * m.n_verts
        rows[:p, :n] = m.posedirs.reshape(n, p).T
        rows[p:p + n_betas, :n] = m.shapedirs[:, :, :n_betas].reshape(n, n_betas).T
        rows[p + n_betas, :n] = m.v_template.reshape(-1)
        return self._upload(rows, float)

    def _launch(self, rot, aa, pose_is_matrix, betas, shared_betas, trans, transforms, joints,
                features, vertices, stream=None):
        """The two kernels on one batch; vertices None: forward kinematics only."""
        where = {"stream": stream} if stream is not None else {"device": self._device}
        wp.launch(warp_lbs.forward_kinematics, dim=trans.shape[0], **where, inputs=[
            rot, aa, int(pose_is_matrix), betas, int(shared_betas), trans, self.J_template,
            self.J_shapedirs, self.parents, transforms, joints, features])
        if vertices is not None:
            tile_bodies, tile_verts, _ = self.skin_tile
            grid = (-(-self.model.n_verts // tile_verts), -(-trans.shape[0] // tile_bodies))
            wp.launch_tiled(warp_lbs.skin_kernel(*self.skin_tile), dim=grid, block_dim=self.block_dim,
                            **where, inputs=[features, self.blend(betas.shape[1]), self.skin_joints,
                                             self.skin_weights, transforms, trans, vertices])

    # -- streaming: NumPy batches with copies overlapping kernels (CUDA) -------------

    def submit(self, inputs, vertex_dtype=np.float32):
        """Start a NumPy batch; `result()` gives NumPy outputs, vertices as
        `vertex_dtype` (float32 or float16). On CUDA, pinned staging buffers and three
        streams (upload, compute, download) let one batch's copies overlap another's
        kernels; two slots alternate, so two batches are in flight; float16 vertices
        are converted on the device, halving the bytes copied back."""
        if self._device.is_cpu or inputs.pose_is_matrix or inputs.shared_betas:
            out = self.forward(inputs)
            return Ready(ForwardOutput(self.to_numpy(out.vertices).astype(vertex_dtype, copy=False),
                                       self.to_numpy(out.joints), self.to_numpy(out.transforms)))
        if not hasattr(self, "_slots"):
            self._streams = [wp.Stream(self._device) for _ in range(3)]
            self._slots, self._turn = [_Slot(), _Slot()], 0
        slot = self._slots[self._turn]
        self._turn ^= 1
        slot.release()  # its previous batch is copied out before the buffers are reused
        return slot.start(self, inputs, np.dtype(vertex_dtype))

    # -- outputs --------------------------------------------------------------------

    def to_numpy(self, array):
        return np.array(array.numpy(), copy=True)  # a CPU array's numpy() is a view

    def nonfinite(self, named):
        """Names of the arrays holding NaN or Inf: one kernel each, one read-back for all."""
        counts = wp.zeros(len(named), dtype=int, device=self._device)
        for slot, (name, array) in enumerate(named.items()):
            arr = self._as_warp(name, array)
            if arr.dtype != wp.float32 or not arr.is_contiguous or arr.device != self._device:
                with np.errstate(over="ignore"):  # overflow to Inf is what is counted
                    arr = wp.array(arr.numpy().astype(np.float32), device=self._device)
            flat = _view(arr, (arr.size,), float)
            wp.launch(warp_lbs.count_nonfinite, dim=flat.size, inputs=[flat, counts, slot], device=self._device)
        return [name for name, c in zip(named, counts.numpy()) if c]

    def wrap_output(self, array, kind):
        """Outputs as scalar float32 Warp arrays (B×N×3 etc.), or torch tensors."""
        flat = _view(array, _scalar_shape(array), float)
        return wp.to_torch(flat) if kind == "torch" else flat


def _skin_tile_setting():
    """(bodies, vertices, K chunk) and threads per block: the tuned default, or
    SMPLGPU_WARP_TILE="bodies,vertices,k,threads" for another card (bench/skin_tiles.py)."""
    value = os.environ.get("SMPLGPU_WARP_TILE")
    if not value:
        return warp_lbs.SKIN_TILE, warp_lbs.SKIN_BLOCK_DIM
    try:
        *tile, threads = (int(x) for x in value.split(","))
        if len(tile) != 3 or min(*tile, threads) <= 0 or threads % 32:
            raise ValueError
    except ValueError:
        raise ValueError(f"SMPLGPU_WARP_TILE must be four positive integers 'bodies,vertices,k,threads' "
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


class _Workspace:
    """The device buffers of one call shape (a WorkspaceKey): staging for NumPy inputs,
    a zeroed trans when none is given, the skinning GEMM's feature rows, and the
    outputs when they are copied back to NumPy (device callers get new arrays)."""

    def __init__(self, backend, key):
        b, k = key.batch, backend.model.n_joints
        self.key, self._backend = key, backend
        self.layout = {"pose": ((b, k), wp.mat33 if key.pose_is_matrix else wp.vec3),
                       "betas": ((1 if key.shared_betas else b, key.n_betas), float),
                       "trans": ((b,), wp.vec3)}
        given = {"pose": True, "betas": key.n_betas > 0, "trans": key.has_trans}
        self.staging = {name: backend._zeros(*self.layout[name]) for name in self.layout
                        if key.host and given[name]}
        self.zero_trans = None if key.has_trans else backend._zeros(b, wp.vec3)
        self.features = backend._zeros(backend.features_shape(b, key.n_betas), float)
        self.outputs = self.new_outputs() if key.host else None

    def new_outputs(self):
        m, b, dev = self._backend.model, self.key.batch, self._backend._device
        return ForwardOutput(
            vertices=wp.empty((b, m.n_verts), dtype=wp.vec3, device=dev) if self.key.skin else None,
            joints=wp.empty((b, m.n_joints), dtype=wp.vec3, device=dev),
            transforms=wp.empty((b, m.n_joints), dtype=warp_lbs.mat34, device=dev))


class _Slot:
    """Device and pinned host buffers for one batch in flight, and its events."""

    def __init__(self):
        self.capacity, self.pending, self.n_betas, self.vertex_dtype = 0, None, None, None

    def _allocate(self, backend, capacity, n_betas, vertex_dtype):
        m, k, dev = backend.model, backend.model.n_joints, backend._device
        pinned = lambda shape, dtype: wp.empty(shape, dtype=dtype, device="cpu", pinned=True)
        self.capacity, self.n_betas, self.vertex_dtype = capacity, n_betas, vertex_dtype
        self.host_in = {"pose": pinned((capacity, k), wp.vec3), "trans": pinned(capacity, wp.vec3)}
        if n_betas:  # without betas the kernels read the backend's 1×0 array
            self.host_in["betas"] = pinned((capacity, n_betas), float)
        self.dev_in = {name: wp.empty(a.shape, dtype=a.dtype, device=dev) for name, a in self.host_in.items()}
        self.vertices32 = wp.empty((capacity, m.n_verts), dtype=wp.vec3, device=dev)
        # what is copied back: the kernel's output, or its float16 conversion on the device
        vertices_out = self.vertices32 if vertex_dtype == np.float32 else \
            wp.empty((capacity, 3 * m.n_verts), dtype=wp.float16, device=dev)
        self.dev_out = {"vertices": vertices_out,
                        "joints": wp.empty((capacity, k), dtype=wp.vec3, device=dev),
                        "transforms": wp.empty((capacity, k), dtype=warp_lbs.mat34, device=dev)}
        self.host_out = {name: pinned(a.shape, a.dtype) for name, a in self.dev_out.items()}
        self.features = wp.zeros(backend.features_shape(capacity, n_betas), dtype=float, device=dev)

    def start(self, backend, inputs, vertex_dtype):
        b = inputs.batch
        n_betas = 0 if inputs.betas is None else inputs.betas.shape[1]
        if b > self.capacity or (n_betas, vertex_dtype) != (self.n_betas, self.vertex_dtype):
            self._allocate(backend, max(b, self.capacity), n_betas, vertex_dtype)
        upload, compute, download = backend._streams
        host = {name: a[:b] for name, a in self.host_in.items()}
        dev = {name: a[:b] for name, a in self.dev_in.items()}
        host["pose"].numpy()[:] = np.asarray(inputs.pose, np.float32).reshape(b, -1, 3)
        if n_betas:
            host["betas"].numpy()[:] = inputs.betas
        host["trans"].numpy()[:] = 0 if inputs.trans is None else inputs.trans
        for name in host:
            wp.copy(dev[name], host[name], stream=upload)
        compute.wait_event(upload.record_event())
        out = {name: a[:b] for name, a in self.dev_out.items()}
        betas = dev["betas"] if n_betas else backend._no_betas
        features = self.features[:backend.features_shape(b, n_betas)[0]]
        vertices = self.vertices32[:b]
        backend._launch(backend._empty_rot, dev["pose"], False, betas, False, dev["trans"],
                        out["transforms"], out["joints"], features, vertices, stream=compute)
        if vertex_dtype == np.float16:
            n = out["vertices"].size
            wp.launch(warp_lbs.to_float16, dim=n, stream=compute,
                      inputs=[_view(vertices, (n,), float), _view(out["vertices"], (n,), wp.float16)])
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
            vertices = h["vertices"].numpy()[:b].reshape(b, -1, 3)
            self.value = ForwardOutput(vertices=vertices.copy(),
                                       joints=h["joints"].numpy()[:b].copy(),
                                       transforms=h["transforms"].numpy()[:b].copy())
            self.slot.pending = None
        return self.value
