"""Warp synth kernels: the sampling of smplgpu/synth_sampling.py from the counter-based
generator of smplgpu/counter_rng.py (32-bit hashes bit-identical to it), cameras, 2D
joints and the projected mesh's bounding box; the twins of kernels/synth.cl. A camera
is synth_sampling.CAMERA floats: focal, principal point (2), R row-major (9), t (3);
project_vertices takes synth_sampling.VCHUNK vertices a thread."""
from typing import Any

import warp as wp

from ..synth.counter_rng import DRAWS, GOLDEN, MIX
from ..synth.sampling import KERNEL_CONSTANTS, VCHUNK

wp.set_module_options({"enable_backward": False})

PI = wp.constant(3.14159265358979)
# as uint32 constants: through int they would be narrowed (and warned about) in C++
MIX_1, MIX_2, GOLDEN_U32 = (wp.constant(wp.uint32(v)) for v in (*MIX, GOLDEN))
# the draw layout and sampling constants as module constants (kernels read those)
DRAW_FRAME, DRAW_YAW, DRAW_X, DRAW_Z, DRAW_BETAS = (wp.constant(DRAWS[k]) for k in ("frame", "yaw", "x", "z", "betas"))
DRAW_FOCAL, DRAW_CX, DRAW_CY, DRAW_FILL, DRAW_AZIMUTH, DRAW_ELEVATION, DRAW_LOOK = (
    wp.constant(DRAWS[k]) for k in ("focal", "cx", "cy", "fill", "azimuth", "elevation", "look"))
FOCAL_LO, FOCAL_HI, CENTER_JITTER, FILL_LO, FILL_HI, ELEVATION_LO, ELEVATION_HI, LOOK_JITTER, FLESH, PLACEMENT = (
    wp.constant(float(KERNEL_CONSTANTS[k])) for k in (
        "FOCAL_LO", "FOCAL_HI", "CENTER_JITTER", "FILL_LO", "FILL_HI", "ELEVATION_LO", "ELEVATION_HI",
        "LOOK_JITTER", "FLESH", "PLACEMENT"))


@wp.func
def mix32(x: wp.uint32) -> wp.uint32:
    # lowbias32
    x = x ^ (x >> wp.uint32(16))
    x = x * MIX_1
    x = x ^ (x >> wp.uint32(15))
    x = x * MIX_2
    return x ^ (x >> wp.uint32(16))


@wp.func
def draw_bits(seed: wp.uint64, index: wp.uint64, draw: int) -> wp.uint32:
    low = wp.uint64(0xFFFFFFFF)
    h = mix32(wp.uint32(draw) + GOLDEN_U32)
    h = mix32(h ^ wp.uint32(index & low))
    h = mix32(h ^ wp.uint32(index >> wp.uint64(32)))
    h = mix32(h ^ wp.uint32(seed >> wp.uint64(32)))
    return mix32(h ^ wp.uint32(seed & low))


@wp.func
def uniform(seed: wp.uint64, index: wp.uint64, draw: int, lo: float, hi: float) -> float:
    return lo + (hi - lo) * (float(draw_bits(seed, index, draw) >> wp.uint32(8)) * (1.0 / 16777216.0))


@wp.func
def normal(seed: wp.uint64, index: wp.uint64, draw: int) -> float:
    # Box-Muller; u1 in (0, 1]
    u1 = (float(draw_bits(seed, index, draw) >> wp.uint32(8)) + 1.0) * (1.0 / 16777216.0)
    u2 = float(draw_bits(seed, index, draw + 1) >> wp.uint32(8)) * (1.0 / 16777216.0)
    return wp.sqrt(-2.0 * wp.log(u1)) * wp.cos(2.0 * PI * u2)


@wp.kernel
def sample_bodies(
    seed: wp.uint64, first: wp.uint64,  # first: the shard's first global sample index
    rows: wp.array(dtype=int),  # n rows of the shard
    bank_pose: wp.array2d(dtype=float),  # F×3K axis-angle
    bank_height: wp.array(dtype=float),  # F pelvis heights
    pose: wp.array2d(dtype=float),  # out n×3K
    betas: wp.array2d(dtype=float),  # out n×n_betas
    trans: wp.array2d(dtype=float),  # out n×3
):
    # thread per sample: a bank frame, its root turned by a random yaw about +Y (as
    # quaternions: no matrix log), placed on the ground; betas
    i = wp.tid()
    g = first + wp.uint64(rows[i])
    f = int(draw_bits(seed, g, DRAW_FRAME) % wp.uint32(bank_pose.shape[0]))
    for c in range(3, bank_pose.shape[1]):
        pose[i, c] = bank_pose[f, c]
    w = wp.vec3(bank_pose[f, 0], bank_pose[f, 1], bank_pose[f, 2])
    theta = wp.length(w)
    s = float(0.0)
    if theta < 1.0e-4:
        s = 0.5 - theta * theta / 48.0
    else:
        s = wp.sin(0.5 * theta) / theta
    qw = wp.cos(0.5 * theta)
    qv = s * w
    half_yaw = 0.5 * uniform(seed, g, DRAW_YAW, -PI, PI)
    up = wp.vec3(0.0, wp.sin(half_yaw), 0.0)
    rw = wp.cos(half_yaw) * qw - wp.dot(up, qv)
    rv = wp.cos(half_yaw) * qv + qw * up + wp.cross(up, qv)
    if rw < 0.0:  # the rotation angle in [0, π]
        rw = -rw
        rv = -rv
    length = wp.length(rv)
    scale = float(0.0)
    if length < 1.0e-6:
        scale = 2.0 / rw
    else:
        scale = 2.0 * wp.atan2(length, rw) / length
    for c in range(3):
        pose[i, c] = rv[c] * scale
    trans[i, 0] = uniform(seed, g, DRAW_X, -PLACEMENT, PLACEMENT)
    trans[i, 1] = bank_height[f]
    trans[i, 2] = uniform(seed, g, DRAW_Z, -PLACEMENT, PLACEMENT)
    for c in range(betas.shape[1]):
        betas[i, c] = normal(seed, g, DRAW_BETAS + 2 * c)


@wp.func
def project(cam: wp.array2d(dtype=float), i: int, p: wp.vec3) -> wp.vec2:
    x = cam[i, 3] * p[0] + cam[i, 4] * p[1] + cam[i, 5] * p[2] + cam[i, 12]
    y = cam[i, 6] * p[0] + cam[i, 7] * p[1] + cam[i, 8] * p[2] + cam[i, 13]
    z = cam[i, 9] * p[0] + cam[i, 10] * p[1] + cam[i, 11] * p[2] + cam[i, 14]
    inv = 1.0 / z
    return wp.vec2(cam[i, 0] * x * inv + cam[i, 1], cam[i, 0] * y * inv + cam[i, 2])


@wp.func
def point(a: wp.array3d(dtype=float), i: int, k: int) -> wp.vec3:
    return wp.vec3(a[i, k, 0], a[i, k, 1], a[i, k, 2])


@wp.kernel
def place_cameras(
    seed: wp.uint64, first: wp.uint64, rows: wp.array(dtype=int),
    joints: wp.array3d(dtype=float),  # n×K×3
    width: float, height: float,
    cameras: wp.array2d(dtype=float),  # out n×CAMERA
    joints2d: wp.array3d(dtype=float),  # out n×K×2
    boxes: wp.array2d(dtype=float),  # out n×4, emptied for project_vertices
):
    # thread per body: a camera that keeps it in view, its 2D joints, an empty box
    i = wp.tid()
    g = first + wp.uint64(rows[i])
    lo = point(joints, i, 0)
    hi = lo
    for k in range(1, joints.shape[1]):
        lo = wp.min(lo, point(joints, i, k))
        hi = wp.max(hi, point(joints, i, k))
    mid = 0.5 * (lo + hi)
    radius = float(0.0)
    for k in range(joints.shape[1]):
        radius = wp.max(radius, wp.length(point(joints, i, k) - mid))
    radius += FLESH
    focal = uniform(seed, g, DRAW_FOCAL, FOCAL_LO, FOCAL_HI) * wp.max(width, height)
    cx = width * (0.5 + uniform(seed, g, DRAW_CX, -CENTER_JITTER, CENTER_JITTER))
    cy = height * (0.5 + uniform(seed, g, DRAW_CY, -CENTER_JITTER, CENTER_JITTER))
    fill = uniform(seed, g, DRAW_FILL, FILL_LO, FILL_HI)
    distance = focal * radius / (0.5 * wp.min(width, height) * fill)
    azimuth = uniform(seed, g, DRAW_AZIMUTH, -PI, PI)
    elevation = uniform(seed, g, DRAW_ELEVATION, ELEVATION_LO, ELEVATION_HI)
    eye = mid + distance * wp.vec3(wp.sin(azimuth) * wp.cos(elevation), wp.sin(elevation),
                                   wp.cos(azimuth) * wp.cos(elevation))
    look = wp.vec3(normal(seed, g, DRAW_LOOK), normal(seed, g, DRAW_LOOK + 2),
                   normal(seed, g, DRAW_LOOK + 4))
    forward = wp.normalize(mid + LOOK_JITTER * look - eye)
    right = wp.normalize(wp.cross(forward, wp.vec3(0.0, 1.0, 0.0)))
    down = wp.cross(forward, right)
    cameras[i, 0] = focal
    cameras[i, 1] = cx
    cameras[i, 2] = cy
    for c in range(3):
        cameras[i, 3 + c] = right[c]
        cameras[i, 6 + c] = down[c]
        cameras[i, 9 + c] = forward[c]
    cameras[i, 12] = -wp.dot(right, eye)
    cameras[i, 13] = -wp.dot(down, eye)
    cameras[i, 14] = -wp.dot(forward, eye)
    for k in range(joints.shape[1]):
        uv = project(cameras, i, point(joints, i, k))
        joints2d[i, k, 0] = uv[0]
        joints2d[i, k, 1] = uv[1]
    boxes[i, 0] = wp.inf
    boxes[i, 1] = wp.inf
    boxes[i, 2] = -wp.inf
    boxes[i, 3] = -wp.inf


@wp.kernel
def project_vertices(
    vertices: wp.array3d(dtype=float),  # n×N×3
    cameras: wp.array2d(dtype=float),  # n×CAMERA
    boxes: wp.array2d(dtype=float),  # n×4, from place_cameras
    vertices2d: wp.array3d(dtype=Any),  # out n×N×2 float32 or float16, or 0×0×0: not stored
):
    # thread per (chunk of VCHUNK vertices, body): projects the chunk and widens the
    # body's box by the chunk's (min and max are exact: the atomics' order is not seen)
    chunk, i = wp.tid()
    v0 = chunk * VCHUNK
    v1 = wp.min(v0 + VCHUNK, vertices.shape[1])
    lo = wp.vec2(wp.inf, wp.inf)
    hi = wp.vec2(-wp.inf, -wp.inf)
    for v in range(v0, v1):
        uv = project(cameras, i, point(vertices, i, v))
        lo = wp.min(lo, uv)
        hi = wp.max(hi, uv)
        if vertices2d.shape[0] > 0:
            vertices2d[i, v, 0] = vertices2d.dtype(uv[0])
            vertices2d[i, v, 1] = vertices2d.dtype(uv[1])
    if v0 < v1:
        wp.atomic_min(boxes, i, 0, lo[0])
        wp.atomic_min(boxes, i, 1, lo[1])
        wp.atomic_max(boxes, i, 2, hi[0])
        wp.atomic_max(boxes, i, 3, hi[1])


for _dtype in (wp.float32, wp.float16):
    wp.overload(project_vertices, {"vertices2d": wp.array3d(dtype=_dtype)})


@wp.kernel
def hash_draws(seed: wp.uint64, index: wp.array(dtype=wp.uint64), first_draw: int,
               out: wp.array2d(dtype=wp.uint32)):
    # thread per (index, draw): the generator's raw words, for holding every backend
    # to smplgpu.counter_rng bit for bit
    i, d = wp.tid()
    out[i, d] = draw_bits(seed, index[i], first_draw + d)
