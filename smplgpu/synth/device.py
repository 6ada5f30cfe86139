"""The sampling, cameras and projection of `smplgpu synth` on an engine's device: one
small protocol per backend, found through the backends' registry (feature "synth").

A sampler is built as `Sampler(engine, seed, image_size)` and offers
    set_bank(pose F×3K, height F)          the frames samples draw from (uploaded once)
    sample(first, rows, n_betas)           -> pose n×3K, betas n×n_betas, trans n×3
    outputs(n, skin)                       -> a ForwardOutput for engine.forward's out=
                                              (or None: the engine makes new arrays)
    cameras(first, rows, joints)           -> cameras n×CAMERA, joints2d n×K×2, boxes n×4
    project_vertices(vertices, cameras, boxes, dtype)
                                           widens the (emptied) boxes by the projected
                                           mesh; -> vertices2d n×N×2 of `dtype`, or None
    to_numpy(array), boxes_to_numpy(boxes) host copies
and may offer
    mesh_boxes(betas, transforms, trans, cameras, boxes)
                                           the boxes from forward_kinematics' transforms
                                           without storing the meshes, when its
                                           `boxes_from_transforms` is true for the model
all in the engine's own arrays; `first` is the shard's first global sample index and
`rows` (int32, n) the shard rows of the batch. A camera is CAMERA float32s: focal,
principal point (2), R row-major (9), t (3)."""
from __future__ import annotations

import numpy as np

from ..backends.mesh_blocks import mesh_blocks
from ..core.outputs import ForwardOutput
from . import counter_rng
from . import sampling as synth_sampling
from .sampling import CAMERA, VCHUNK

# mesh_boxes: bodies a work-item (its groups' and blocks' data is read once for them; on
# the 2-core Xeon with PoCL 4 ran 7-11% faster than 1, 8 no faster than 4) and the most
# private memory its bounds may take a work-item (BODIES × groups × 256 bytes). PoCL keeps
# a work-item's private arrays for its whole work-group, so work-groups are of one item.
MESH_BODIES = 4
MESH_BOUND_BYTES = 64 * 1024


def split_cameras(cameras: np.ndarray) -> dict:
    """n×CAMERA to the stored fields: cam_focal n, cam_center n×2, cam_R n×3×3, cam_t n×3."""
    c = np.asarray(cameras, np.float32)
    return {"cam_focal": c[:, 0].copy(), "cam_center": c[:, 1:3].copy(),
            "cam_R": c[:, 3:12].reshape(-1, 3, 3).copy(), "cam_t": c[:, 12:15].copy()}


class NumpySampler:
    """The float64 specification (smplgpu.synth_sampling) on the host."""

    def __init__(self, engine, seed, image_size):
        self.seed, self.image_size = seed, image_size

    def set_bank(self, pose, height):
        self.bank = pose, height

    def sample(self, first, rows, n_betas):
        return synth_sampling.sample_bodies(self.seed, first + rows.astype(np.int64), *self.bank, n_betas)

    def outputs(self, n, skin):
        return None

    def cameras(self, first, rows, joints):
        joints = np.asarray(joints, np.float64)
        focal, center, cam_R, cam_t = synth_sampling.sample_cameras(
            self.seed, first + rows.astype(np.int64), joints, self.image_size)
        self._camera = focal, center, cam_R, cam_t  # float64, for projecting the mesh
        cameras = np.concatenate([focal[:, None], center, cam_R.reshape(-1, 9), cam_t], 1)
        boxes = np.tile([np.inf, np.inf, -np.inf, -np.inf], (len(rows), 1))
        return cameras, synth_sampling.project(joints, *self._camera), boxes

    def project_vertices(self, vertices, cameras, boxes, dtype):
        uv = synth_sampling.project(np.asarray(vertices, np.float64), *self._camera)
        boxes[:] = synth_sampling.bbox(uv)
        return None if dtype is None else uv.astype(np.float32).astype(dtype)

    def to_numpy(self, array):
        return np.asarray(array)

    boxes_to_numpy = to_numpy


class _DeviceBuffers:
    """Buffers reused by every batch of one shape (each batch is read back before the
    next is sampled), made by the subclass's `_empty(shape, dtype)`."""

    def _buffer(self, name, shape, dtype=np.float32):
        key = (name, shape, np.dtype(dtype))
        if key not in self._buffers:
            self._buffers[key] = self._empty(shape, np.dtype(dtype))
        return self._buffers[key]

    def outputs(self, n, skin):
        m = self.model
        return ForwardOutput(vertices=self._buffer("vertices", (n, m.n_verts, 3)) if skin else None,
                             joints=self._buffer("joints", (n, m.n_joints, 3)),
                             transforms=self._buffer("transforms", (n, m.n_joints, 3, 4)))


class OpenCLSampler(_DeviceBuffers):
    """kernels/synth.cl on the engine's OpenCL context and queue."""

    def __init__(self, engine, seed, image_size):
        import pyopencl as cl
        import pyopencl.array as cla
        self.cl, self.cla = cl, cla
        self.queue = engine.native_device
        self.seed, self.width, self.height = np.uint64(seed), np.float32(image_size[0]), np.float32(image_size[1])
        self.model = engine.model
        m = engine.model
        # the box of a mesh without storing it (mesh_blocks): for an engine of one model
        # without pose blend whose bounds fit a work-item
        b = None if m.has_pose_blend or len(engine.models) > 1 else mesh_blocks(m)
        per_body = 0 if b is None else 256 * len(b.group_first)
        self.blocks = b = None if b is None or per_body > MESH_BOUND_BYTES else b
        self.boxes_from_transforms = b is not None
        self._mesh_bodies = 1 if b is None else min(MESH_BODIES, MESH_BOUND_BYTES // per_body)
        options = [f"-DK={m.n_joints}", f"-DCAMERA={CAMERA}", f"-DVCHUNK={VCHUNK}", f"-DS={m.n_betas}",
                   f"-DJB={1 if b is None else b.joints.shape[1]}",
                   f"-DJG={1 if b is None else b.group_joints.shape[1]}",
                   f"-DNG={1 if b is None else len(b.group_first)}", f"-DBB={self._mesh_bodies}",
                   *counter_rng.opencl_options(),
                   *(f"-D{k}={float(v)!r}f" for k, v in synth_sampling.KERNEL_CONSTANTS.items())]
        prg = engine.context.program("synth.cl", options)
        self.kernels = {name: cl.Kernel(prg, name) for name in
                        ("sample_bodies", "place_cameras", "project_vertices", "hash_draws", "mesh_boxes")}
        if b is not None:
            self._blocks = [cla.to_device(self.queue, np.ascontiguousarray(a)) for a in
                            (b.template, b.shapes, b.weights, b.joints, b.count, b.group_first, b.group_blocks,
                             b.group_joints, b.group_count, b.group_dominant, b.rep, b.rep_shapes, b.rep_weights,
                             b.weight_range, b.radius)]
        self._buffers = {}
        self._half_dummy = cla.empty(self.queue, (1,), np.float16)  # a valid pointer, never written

    def _empty(self, shape, dtype):
        return self.cla.empty(self.queue, shape, dtype)

    def set_bank(self, pose, height):
        up = lambda a: self.cla.to_device(self.queue, np.ascontiguousarray(a, np.float32))  # noqa: E731
        self.bank = up(pose), up(height)

    def _rows(self, rows):
        buf = self._buffer("rows", (len(rows),), np.int32)
        self.cl.enqueue_copy(self.queue, buf.data, np.ascontiguousarray(rows, np.int32))
        return buf

    def sample(self, first, rows, n_betas):
        n, k = len(rows), self.model.n_joints
        pose, betas = self._buffer("pose", (n, 3 * k)), self._buffer("betas", (n, n_betas))
        trans = self._buffer("trans", (n, 3))
        self._rows_buf = self._rows(rows)
        self.kernels["sample_bodies"](self.queue, (n,), None, self.seed, np.uint64(first), self._rows_buf.data,
                                      np.int32(n), self.bank[0].data, self.bank[1].data,
                                      np.uint32(len(self.bank[1])), np.int32(n_betas), pose.data,
                                      betas.data, trans.data)
        return pose, betas, trans

    def cameras(self, first, rows, joints):
        n, k = len(rows), self.model.n_joints
        cameras, joints2d = self._buffer("cameras", (n, CAMERA)), self._buffer("joints2d", (n, k, 2))
        boxes = self._buffer("boxes", (n, 4), np.int32)
        self.kernels["place_cameras"](self.queue, (n,), None, self.seed, np.uint64(first), self._rows_buf.data,
                                      np.int32(n), joints.data, self.width, self.height, cameras.data,
                                      joints2d.data, boxes.data)
        return cameras, joints2d, boxes

    def project_vertices(self, vertices, cameras, boxes, dtype):
        n, n_verts = vertices.shape[:2]
        out = None if dtype is None else self._buffer("vertices2d", (n, n_verts, 2), dtype)
        store = 0 if dtype is None else 1 if np.dtype(dtype) == np.float32 else 2
        as_float = out.data if store == 1 else self._buffer("vertices2d_none", (1,)).data
        as_half = out.data if store == 2 else self._half_dummy.data
        self.kernels["project_vertices"](self.queue, (-(-n_verts // VCHUNK), n), None, vertices.data,
                                         np.int32(n_verts), cameras.data, boxes.data, as_float, as_half,
                                         np.int32(store), np.int32(n))
        return out

    def mesh_boxes(self, betas, transforms, trans, cameras, boxes):
        """The boxes of the projected meshes from forward_kinematics' transforms, without
        storing a vertex (mesh_blocks); None unless boxes_from_transforms (models with
        pose blend shapes, or too many vertices: use forward and project_vertices)."""
        if self.blocks is None:
            return None
        n = len(betas)
        self.kernels["mesh_boxes"](self.queue, (-(-n // self._mesh_bodies),), (1,), *(a.data for a in self._blocks),
                                   betas.data, transforms.data, trans.data, cameras.data, boxes.data, np.int32(n))
        return boxes

    def to_numpy(self, array):
        host = np.empty(array.shape, array.dtype)
        self.cl.enqueue_copy(self.queue, host, array.data, is_blocking=True)
        return host

    def boxes_to_numpy(self, boxes):
        # ordered ints back to floats (the map is its own inverse)
        i = self.to_numpy(boxes)
        return np.where(i >= 0, i, i ^ np.int32(0x7FFFFFFF)).astype(np.int32).view(np.float32)

    def hash_draws(self, index, first_draw, n_draws):
        """The generator's words for int64 `index` (n) and draws first_draw.. (n×n_draws)."""
        index = self.cla.to_device(self.queue, np.ascontiguousarray(index, np.uint64))
        out = self.cla.empty(self.queue, (len(index), n_draws), np.uint32)
        self.kernels["hash_draws"](self.queue, (len(index), n_draws), None, self.seed, index.data,
                                   np.uint32(first_draw), np.int32(n_draws), out.data, np.int32(len(index)))
        return self.to_numpy(out)


class WarpSampler(_DeviceBuffers):
    """kernels/warp_synth.py on the engine's Warp device (CUDA or CPU)."""

    def __init__(self, engine, seed, image_size):
        import warp as wp

        from ..kernels import warp_synth
        self.wp, self.k = wp, warp_synth
        self.device, self.model = engine.native_device, engine.model
        self.seed, self.image_size = seed, image_size
        self._buffers = {}
        # keyed by NumPy's dtypes themselves (np.dtype(wp.float32) is not float32 under NumPy 1.x)
        self._none2d = {np.dtype(n): wp.empty((0, 0, 0), dtype=t, device=self.device)
                        for n, t in ((np.float32, wp.float32), (np.float16, wp.float16))}

    def _empty(self, shape, dtype):
        return self.wp.empty(shape, dtype=self.wp.dtype_from_numpy(dtype), device=self.device)

    def _launch(self, kernel, dim, inputs):
        self.wp.launch(kernel, dim=dim, inputs=inputs, device=self.device)

    def set_bank(self, pose, height):
        up = lambda a: self.wp.array(np.ascontiguousarray(a, np.float32), device=self.device)  # noqa: E731
        self.bank = up(pose), up(height)

    def sample(self, first, rows, n_betas):
        n, k = len(rows), self.model.n_joints
        pose, betas = self._buffer("pose", (n, 3 * k)), self._buffer("betas", (n, n_betas))
        trans = self._buffer("trans", (n, 3))
        self._rows = self._buffer("rows", (n,), np.int32)
        self._rows.assign(np.ascontiguousarray(rows, np.int32))
        self._launch(self.k.sample_bodies, n, [self.seed, first, self._rows, *self.bank, pose, betas, trans])
        return pose, betas, trans

    def cameras(self, first, rows, joints):
        n, k = len(rows), self.model.n_joints
        cameras, joints2d = self._buffer("cameras", (n, CAMERA)), self._buffer("joints2d", (n, k, 2))
        boxes = self._buffer("boxes", (n, 4))
        self._launch(self.k.place_cameras, n, [self.seed, first, self._rows, joints, float(self.image_size[0]),
                                               float(self.image_size[1]), cameras, joints2d, boxes])
        return cameras, joints2d, boxes

    def project_vertices(self, vertices, cameras, boxes, dtype):
        n, n_verts = vertices.shape[:2]
        out = None if dtype is None else self._buffer("vertices2d", (n, n_verts, 2), dtype)
        into = self._none2d[np.dtype(dtype or np.float32)] if out is None else out
        self._launch(self.k.project_vertices, (-(-n_verts // VCHUNK), n), [vertices, cameras, boxes, into])
        return out

    def to_numpy(self, array):
        return np.array(array.numpy(), copy=True)  # a CPU array's numpy() is a view

    boxes_to_numpy = to_numpy

    def hash_draws(self, index, first_draw, n_draws):
        """The generator's words for int64 `index` (n) and draws first_draw.. (n×n_draws)."""
        index = self.wp.array(np.ascontiguousarray(index, np.uint64), dtype=self.wp.uint64, device=self.device)
        out = self.wp.empty((len(index), n_draws), dtype=self.wp.uint32, device=self.device)
        self._launch(self.k.hash_draws, (len(index), n_draws), [self.seed, index, first_draw, out])
        return out.numpy()


def sampler(engine, seed, image_size):
    """The sampler for `engine`'s backend (the registry's "synth" feature), on its device."""
    return engine.context.feature("synth")(engine, seed, image_size)
