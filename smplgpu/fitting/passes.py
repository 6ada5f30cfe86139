"""The per-vertex passes of `smplgpu.fit`, one class per backend. The host loop's
passes (numpy, opencl) share one protocol:

    Pass.model_data(prep, context)        what the pass reads of the model on the
                                          context's device, made once per Fitter
    Pass(prep, data, target, weights, context)
                                          prep: fitting's model data for the M fitted
                                          vertices; data: model_data's; target B×M×3,
                                          weights B×M: every frame
    name                                  the backend's name
    frame_bytes                           host memory one frame of a chunk costs
    part_moments(sl, feats)               Kabsch moments of frames `sl`
    residual(sl, feats, transforms, trans, with_q) -> Residual

`feats` are the frames' blend-shape coefficients (b×(P+S)); the small per-frame
systems built from what the passes return are normal_equations.py's (float64 NumPy)
and are solved by solve.py. WarpPass is the device-resident loop's (device_loop.py):
the same passes on device arrays, its results left on the device.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..backends.warp_upload import upload

# Host memory one frame costs in a chunk: the NumPy-side per-vertex temporaries of the
# host passes (float64, about 16 per coordinate).
HOST_BYTES_PER_COORDINATE = 8 * 16


@dataclass
class Residual:
    """One chunk's per-vertex pass (b frames): E b×K×3×4 Σ_i w_ik ρ_i x̂_iᵀ (ρ_i =
    ω_i (v_i - y_i)); sum_rho b×3; q b×P Σ_i P_iᵀ B_iᵀ ρ_i (None unless asked; B_i the
    blended rotation); shape_grad b×S Σ_i S_iᵀ B_iᵀ ρ_i; dist_sum, dist_max b: Σ and
    max of |v_i - y_i|."""

    E: np.ndarray
    sum_rho: np.ndarray
    q: np.ndarray | None
    shape_grad: np.ndarray
    dist_sum: np.ndarray
    dist_max: np.ndarray


def transposed_product(dirs, dirs_t, n_pose, local, with_q):
    """local (b×3M) times the blend shapes' transpose: all rows (with_q) or the shape
    rows only, each in the operand order that OpenBLAS runs fast (the other order of
    these long, thin products measured 10-40× slower)."""
    return (dirs @ local.T).T if with_q else local @ dirs_t[:, n_pose:]


class NumpyPass:
    """The per-vertex passes in float64 NumPy: the specification of the kernels."""

    name = "numpy"

    @staticmethod
    def model_data(prep, context):
        return None  # it reads prep's float64 arrays as they are

    def __init__(self, prep, data, target, weights, context):
        self.prep, self.target, self.weights = prep, target, weights
        self.frame_bytes = prep.n_verts * 3 * HOST_BYTES_PER_COORDINATE

    def rest(self, feats):
        """Rest meshes b×M×3 with the blend shapes of `feats` (b×(P+S))."""
        prep = self.prep
        return (feats @ prep.blend_dirs).reshape(len(feats), -1, 3) + prep.v_template

    def part_moments(self, sl, feats):
        """Kabsch moments per part: (b×K×3×4 Σ_i c_ik ω_i y_i x̂_iᵀ, b×K×4 Σ_i c_ik ω_i x̂_i)
        with c the part weights."""
        # vertex-major views (M×b×…), so that every sum over the vertices is one GEMM
        # (NumPy's broadcast matmul over the frames ran 20× slower)
        x = self.rest(feats).transpose(1, 0, 2)
        m, b = x.shape[:2]
        w = self.weights[sl].T
        xh = np.empty((m, b, 4))
        xh[..., :3] = x * w[..., None]
        xh[..., 3] = w
        yx = self.target[sl].transpose(1, 0, 2)[..., :, None] * xh[..., None, :]  # M×b×3×4, contiguous
        parts_t = self.prep.parts_t
        moments = (parts_t @ yx.reshape(m, -1)).reshape(-1, b, 3, 4).transpose(1, 0, 2, 3)
        return moments, (parts_t @ xh.reshape(m, -1)).reshape(-1, b, 4).transpose(1, 0, 2)

    def residual(self, sl, feats, transforms, trans, with_q) -> Residual:
        prep = self.prep
        x = self.rest(feats).transpose(1, 0, 2)  # M×b×3, vertex-major as part_moments
        m, b = x.shape[:2]
        k = prep.n_joints
        flat = transforms.transpose(1, 0, 2, 3).reshape(k, -1)
        blend = (prep.weights @ flat).reshape(m, b, 3, 4)  # M×b×3×4
        rb = blend[..., :3]
        # B_i x_i + t_i + trans - y_i, the 3×3 products written out (NumPy's batched
        # matmul of tiny matrices is slow)
        diff = (rb[..., 0] * x[..., 0, None] + rb[..., 1] * x[..., 1, None] + rb[..., 2] * x[..., 2, None]
                + blend[..., 3] + trans[None] - self.target[sl].transpose(1, 0, 2))
        dist = np.sqrt(np.einsum("mbc,mbc->mb", diff, diff))
        rho = diff * self.weights[sl].T[..., None]
        # Σ_i w_ik ρ_i x̂_iᵀ as two GEMMs: the x columns, then the 1 column (Σ w ρ)
        rx = (prep.weights_t @ (rho[..., :, None] * x[..., None, :]).reshape(m, -1)).reshape(k, b, 3, 3)
        r = (prep.weights_t @ rho.reshape(m, -1)).reshape(k, b, 3, 1)
        e = np.concatenate([rx, r], axis=-1).transpose(1, 0, 2, 3)
        local = np.einsum("mbcd,mbc->bmd", rb, rho).reshape(b, -1)  # B_iᵀ ρ_i, frame-major
        n_pose = prep.blend_dirs.shape[0] - prep.n_betas
        grad = transposed_product(prep.blend_dirs, prep.blend_dirs_t, n_pose, local, with_q)
        return Residual(E=e, sum_rho=rho.sum(axis=0),
                        q=grad[:, :n_pose] if with_q else None, shape_grad=grad[:, -prep.n_betas:],
                        dist_sum=dist.sum(axis=0), dist_max=dist.max(axis=0))


def csr(dense):
    """M×K weights as rows per joint: (start K+1, vertex, coefficient) of the non-zeros."""
    vertex, joint = np.nonzero(dense.T)[::-1]
    order = np.lexsort((vertex, joint))
    vertex, joint = vertex[order], joint[order]
    start = np.searchsorted(joint, np.arange(dense.shape[1] + 1))
    return start, vertex, dense[vertex, joint]


class Float32Pass:
    """A float32 pass whose blend-shape GEMMs run in float32 NumPy BLAS on the host
    (rest meshes in, the transposed product out): OpenCL's. Warp runs them on its device."""

    @staticmethod
    def float32_data(prep) -> dict:
        """36 MB of float32 copies (SMPL): the blend shapes, their transpose (the
        transposed product's operand) and the template."""
        dirs = prep.blend_dirs.astype(np.float32)
        return dict(dirs=dirs, dirs_t=np.ascontiguousarray(dirs.T),
                    template=prep.v_template.astype(np.float32).reshape(-1))

    def __init__(self, prep, data):
        self.prep = prep
        self.frame_bytes = prep.n_verts * 3 * HOST_BYTES_PER_COORDINATE
        self.dirs, self.dirs_t, self.template = (data[k] for k in ("dirs", "dirs_t", "template"))
        self.n_pose = prep.blend_dirs.shape[0] - prep.n_betas

    def rest(self, feats):
        return feats.astype(np.float32) @ self.dirs + self.template  # b×3M

    def finish(self, moments, partial, local, with_q) -> Residual:
        grad = transposed_product(self.dirs, self.dirs_t, self.n_pose, local.reshape(len(local), -1), with_q)
        return float32_residual(moments, partial, grad, self.n_pose, self.prep.n_betas, with_q)


def float32_residual(moments, partial, grad, n_pose, n_betas, with_q) -> Residual:
    """A float32 pass's results as a Residual: moments b×K×16 (E 12, then 4 unused),
    partial b×5 (Σρ, Σ|v - y|, max |v - y|), grad the transposed blend product, b×(P+S)
    (or b×S, the shape columns, unless with_q)."""
    b, k = moments.shape[:2]
    f64 = lambda a: a.astype(np.float64)  # noqa: E731
    return Residual(E=f64(moments[..., :12]).reshape(b, k, 3, 4), sum_rho=f64(partial[..., :3]),
                    q=f64(grad[:, :n_pose]) if with_q else None, shape_grad=f64(grad[:, -n_betas:]),
                    dist_sum=f64(partial[..., 3]), dist_max=f64(partial[..., 4]))


class OpenCLPass(Float32Pass):
    """The per-vertex passes in OpenCL C (kernels/fit.cl, float32) on any OpenCL device;
    the GEMMs on the host's BLAS (on PoCL the same cores)."""

    name = "opencl"
    VERTEX_BLOCK = 64  # vertices per work-item of fit_residual

    @classmethod
    def model_data(cls, prep, context) -> dict:
        """The float32 copies, fit.cl built for the model's sizes and the skinning
        tables, on the context's queue: built and uploaded once per Fitter, not per call."""
        import pyopencl.array as cla

        up = lambda a, dtype=np.float32: cla.to_device(context.queue, np.ascontiguousarray(a, dtype=dtype))  # noqa: E731
        rows = lambda w: tuple(up(a, d) for a, d in zip(csr(w), (np.int32, np.int32, np.float32)))  # noqa: E731
        options = [f"-DK={prep.n_joints}", f"-DM={prep.n_verts}", f"-DT={prep.skin_joints.shape[1]}",
                   f"-DVB={cls.VERTEX_BLOCK}", "-cl-mad-enable"]
        program = context.program("fit.cl", options)
        return dict(cls.float32_data(prep), program=program,
                    skin_joints=up(prep.skin_joints, np.int32), skin_weights=up(prep.skin_weights),
                    skin_csr=rows(prep.weights), part_csr=rows(prep.parts))

    def __init__(self, prep, data, target, weights, context):
        import pyopencl as cl
        import pyopencl.array as cla
        super().__init__(prep, data)
        self.cl, self.queue = cl, context.queue
        self._up = lambda a, dtype=np.float32: cla.to_device(  # noqa: E731
            self.queue, np.ascontiguousarray(a, dtype=dtype))
        # kernels of this pass's own (their arguments are set per launch)
        self._residual = cl.Kernel(data["program"], "fit_residual")
        self._moments = cl.Kernel(data["program"], "fit_moments")
        self.target, self.weights = self._up(target), self._up(weights)
        self.skin_joints, self.skin_weights = data["skin_joints"], data["skin_weights"]
        self.skin_csr, self.part_csr = data["skin_csr"], data["part_csr"]
        self.n_blocks = -(-prep.n_verts // self.VERTEX_BLOCK)
        self._cla, self._buffers = cla, {}

    def _chunk(self, b):
        if b not in self._buffers:
            m, k, e = self.prep.n_verts, self.prep.n_joints, lambda *s: self._cla.empty(self.queue, s, np.float32)  # noqa: E731
            self._buffers = {b: dict(rest=e(b, m, 3), rho=e(b, m, 3), local=e(b, m, 3),
                                     partial=e(b, self.n_blocks, 5), moments=e(b, k, 16))}
        return self._buffers[b]

    def _launch_moments(self, buf, vec, vec_first, scale, csr, first, b):
        self._moments(self.queue, (self.prep.n_joints, b), None, buf["rest"].data, vec.data,
                      self.weights.data, np.int32(scale), *(a.data for a in csr), buf["moments"].data,
                      np.int32(vec_first), np.int32(first), np.int32(b))

    def _get(self, a):
        host = np.empty(a.shape, a.dtype)
        self.cl.enqueue_copy(self.queue, host, a.data, is_blocking=True)
        return host

    def part_moments(self, sl, feats):
        b = len(feats)
        buf = self._chunk(b)
        self.cl.enqueue_copy(self.queue, buf["rest"].data, self.rest(feats))
        self._launch_moments(buf, self.target, sl.start, 1, self.part_csr, sl.start, b)
        mom = self._get(buf["moments"]).astype(np.float64)
        return mom[..., :12].reshape(b, -1, 3, 4), mom[..., 12:]

    def residual(self, sl, feats, transforms, trans, with_q) -> Residual:
        b = len(feats)
        buf = self._chunk(b)
        self.cl.enqueue_copy(self.queue, buf["rest"].data, self.rest(feats))
        g, t = self._up(transforms.reshape(b, -1)), self._up(trans)
        self._residual(self.queue, (self.n_blocks, b), None, buf["rest"].data, self.target.data,
                       self.weights.data, g.data, t.data, self.skin_joints.data, self.skin_weights.data,
                       buf["rho"].data, buf["local"].data, buf["partial"].data, np.int32(sl.start), np.int32(b))
        self._launch_moments(buf, buf["rho"], 0, 0, self.skin_csr, sl.start, b)
        partial = self._get(buf["partial"])
        partial = np.concatenate([partial[..., :4].sum(axis=1), partial[..., 4:].max(axis=1)], axis=1)
        return self.finish(self._get(buf["moments"]), partial, self._get(buf["local"]), with_q)


class WarpPass:
    """The per-vertex passes and both blend-shape GEMMs as Warp kernels
    (kernels/warp_fit.py, float32) on "cuda:N" or "cpu", device-resident (device_loop's
    loop): targets and vertex weights are uploaded once, the blend-shape features come
    from the parameters on the device, and the results (WarpResidual) stay there. One
    workspace, sized once per fit for its largest chunk, serves every chunk."""

    name = "warp"
    # (bodies, vertices, K chunk) of blend_rest, (bodies, columns, K chunk) of
    # blend_transposed, its splits of the vertex range (so batch 4096 fills an H100 in
    # a GEMM whose output is only B×(P+S)), threads per block, and threads per block of
    # fit_moments (a body's joint row: 130-1800 entries at SMPL's size). The CPU's few
    # bodies per tile keep a test's handful of frames from computing 64 padded ones.
    TILES = {"cuda": ((64, 32, 16), (64, 32, 32), 8, 128, 64), "cpu": ((8, 32, 16), (8, 32, 32), 1, 1, 1)}

    @classmethod
    def model_data(cls, prep, context) -> dict:
        """The model's arrays on the context's Warp device (their upload costs a fit call
        about 0.1 s on the CPU, as much as hundreds of frames' work)."""
        import warp as wp
        device = context.native
        m, n_feat = prep.n_verts, prep.blend_dirs.shape[0]
        rest_tile, turned_tile = cls.TILES["cuda" if device.is_cuda else "cpu"][:2]
        m_pad = -(-m // rest_tile[1]) * rest_tile[1]
        f_pad = -(-n_feat // turned_tile[1]) * turned_tile[1]
        up = lambda a, dtype: upload(np.asarray(a), dtype, device)  # noqa: E731
        rows = lambda w: tuple(up(a, t) for a, t in zip(csr(w), (int, int, float)))  # noqa: E731
        dirs = np.zeros((f_pad, 3 * m_pad), np.float32)
        dirs[:n_feat, :3 * m] = prep.blend_dirs
        return dict(dirs=up(dirs, float), dirs_t=up(dirs.T, float), template=up(prep.v_template, wp.vec3),
                    skin_joints=up(prep.skin_joints, int), skin_weights=up(prep.skin_weights, float),
                    skin_rows=rows(prep.weights), part_rows=rows(prep.parts))

    def __init__(self, prep, data, target, weights, context):
        import warp as wp

        from ..kernels import warp_fit
        self.device = context.native
        self.wp, self.kernels, self.prep = wp, warp_fit, prep
        self.rest_tile, self.turned_tile, self.splits, self.block_dim, self.moment_threads = self.TILES[
            "cuda" if self.device.is_cuda else "cpu"]
        m, n_feat = prep.n_verts, prep.blend_dirs.shape[0]
        self.n_feat, self.n_pose = n_feat, n_feat - prep.n_betas
        cols = self.turned_tile[1]
        self.m_pad = -(-m // self.rest_tile[1]) * self.rest_tile[1]
        self.f_pad = -(-n_feat // cols) * cols
        up = self._upload
        self.dirs, self.dirs_t, self.template = data["dirs"], data["dirs_t"], data["template"]
        self.skin_joints, self.skin_weights = data["skin_joints"], data["skin_weights"]
        self.skin_rows, self.part_rows = data["skin_rows"], data["part_rows"]
        self.target = up(target, wp.vec3)
        if weights.strides[0] == 0:  # one row for every frame: uploaded once, read with row stride 0
            self._weight_row = up(weights[0], float)
            self.weights = wp.array(ptr=self._weight_row.ptr, dtype=float, shape=weights.shape,
                                    strides=(0, 4), device=self.device)
        else:
            self.weights = up(weights, float)
        # device bytes of a frame's share of the workspace (float32 values)
        self.frame_bytes = 4 * (3 * m * 2 + 3 * self.m_pad + self.f_pad * (2 + self.splits)
                                + self.kernels.LANES * self.kernels.PARTIALS + 16 * prep.n_joints)
        self.buf = None

    def _upload(self, a, dtype):
        return upload(np.asarray(a), dtype, self.device)

    def targets_finite(self):
        """Whether every target is finite (a scan on the device; one value comes back)."""
        flag = self.wp.zeros(1, dtype=int, device=self.device)
        self._launch(self.kernels.count_nonfinite, self.target.shape, [self.target, flag])
        return int(flag.numpy()[0]) == 0

    def allocate(self, chunk):
        """The workspace for chunks of up to `chunk` frames; GEMM operands padded to whole
        body tiles, their padding columns zero (rows past a chunk's frames hold an earlier
        chunk's values, which only reach output rows no one reads)."""
        wp, m, k = self.wp, self.prep.n_verts, self.prep.n_joints
        rows = -(-chunk // self.rest_tile[0]) * self.rest_tile[0]
        z = lambda *shape, dtype=float: wp.zeros(shape, dtype=dtype, device=self.device)  # noqa: E731
        self.buf = dict(
            features=z(rows, self.f_pad), rest=z(chunk, m, dtype=wp.vec3), rho=z(chunk, m, dtype=wp.vec3),
            turned=z(rows, 3 * self.m_pad), partial=z(chunk, self.kernels.LANES, self.kernels.PARTIALS),
            sums=z(chunk, self.kernels.PARTIALS), moments=z(chunk, k, 16),
            splits=z(self.splits * rows, self.f_pad), grad=z(rows, self.f_pad))

    def _launch(self, kernel, dim, inputs):
        self.wp.launch(kernel, dim=dim, inputs=inputs, device=self.device)

    def _moments(self, b, rows, vec, scale_by_weight, vec_first, first):
        """fit_moments over `rows` (a _rows table) into buf["moments"] (b×K×16)."""
        self.wp.launch_tiled(self.kernels.fit_moments_kernel(self.moment_threads), device=self.device,
                             dim=(b, self.prep.n_joints), block_dim=self.moment_threads, inputs=[
                                 self.buf["rest"], vec, self.weights, scale_by_weight, *rows, vec_first, first,
                                 self.buf["moments"][:b]])

    def _body_tiles(self, b):
        return -(-b // self.rest_tile[0])

    def rest(self, first, b, rot, betas, feature_kernel):
        """Rest meshes of frames first..first+b into buf["rest"]: their features from
        rot (B×K×9) and betas (B×S) by `feature_kernel` (kernels/warp_fit_params.py),
        then the blend-shape GEMM."""
        buf = self.buf
        self._launch(feature_kernel, (b, self.n_feat), [rot, betas, first, buf["features"]])
        tile_bodies, tile_verts, tile_k = self.rest_tile
        self.wp.launch_tiled(self.kernels.blend_rest_kernel(*self.rest_tile), device=self.device,
                             dim=(self.m_pad // tile_verts, self._body_tiles(b)),
                             inputs=[buf["features"], self.dirs, self.template, buf["rest"][:b]],
                             block_dim=self.block_dim)

    def part_moments(self, first, b):
        """Kabsch moments per part of the rest meshes (b×K×16 on the device: Σ_i c_ik ω_i
        y_i x̂_iᵀ, 12 row-major, then Σ_i c_ik ω_i x̂_i, c the part weights)."""
        self._moments(b, self.part_rows, self.target, 1, first, first)
        return self.buf["moments"]

    def residual(self, first, b, transforms, trans, with_q, with_shape):
        """The residual pass of the rest meshes posed by transforms (b×K mat34) and trans
        (b vec3): a WarpResidual on the device; the transposed product's pose columns
        when with_q, its shape columns when with_shape (else neither)."""
        buf, kern = self.buf, self.kernels
        self._launch(kern.fit_residual, (b, kern.LANES), [
            buf["rest"], self.target, self.weights, transforms, trans, self.skin_joints,
            self.skin_weights, first, buf["rho"], buf["turned"], buf["partial"]])
        self._launch(kern.sum_partials, b, [buf["partial"], buf["sums"]])
        if with_q or with_shape:
            self._moments(b, self.skin_rows, buf["rho"], 0, 0, first)
            # every column with_q, else the tiles of the shape columns
            tile_bodies, cols, _ = self.turned_tile
            first_tile = 0 if with_q else self.n_pose // cols
            self.wp.launch_tiled(kern.blend_transposed_kernel(*self.turned_tile), device=self.device,
                                 dim=(self.f_pad // cols - first_tile, self._body_tiles(b), self.splits),
                                 inputs=[buf["turned"], self.dirs_t, first_tile, buf["splits"]],
                                 block_dim=self.block_dim)
            self._launch(kern.sum_splits, (b, self.f_pad - first_tile * cols),
                         [buf["splits"], first_tile * cols, buf["grad"]])
        return WarpResidual(moments=buf["moments"], sums=buf["sums"], grad=buf["grad"], n_pose=self.n_pose)


@dataclass
class WarpResidual:
    """A chunk's residual pass on the Warp device (float32, rows of its b frames first):
    moments b×K×16 (E, 12 row-major, then 4 unused), sums b×5 (Σρ, Σ|v - y|,
    max |v - y|), grad Bp×Fp the transposed blend product (pose columns 0..n_pose, then
    the shape columns)."""

    moments: object
    sums: object
    grad: object
    n_pose: int

