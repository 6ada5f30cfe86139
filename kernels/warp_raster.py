"""Warp kernels for a small z-buffer rasterizer (pictures of meshes: demo, synth)."""
import warp as wp

wp.set_module_options({"enable_backward": False})


@wp.func
def edge(a: wp.vec3, b: wp.vec3, x: float, y: float) -> float:
    return (b[0] - a[0]) * (y - a[1]) - (b[1] - a[1]) * (x - a[0])


@wp.kernel
def rasterize(
    screen: wp.array2d(dtype=wp.vec3),  # n×V: pixel x, pixel y, depth
    camera: wp.array2d(dtype=wp.vec3),  # n×V: camera-space positions (for normals)
    faces: wp.array(dtype=wp.vec3i),  # F
    light: wp.vec3,  # unit, camera space
    depth: wp.array3d(dtype=float),  # n×H×W, starts at +inf
    shade: wp.array3d(dtype=float),  # n×H×W, out; written where the triangle is nearest
    pass_index: int,  # 0: depth only; 1: shade the nearest
):
    # thread per (image, triangle): walk the triangle's pixel bounding box
    i, f = wp.tid()
    tri = faces[f]
    a = screen[i, tri[0]]
    b = screen[i, tri[1]]
    c = screen[i, tri[2]]
    area = edge(a, b, c[0], c[1])
    if wp.abs(area) < 1.0e-9:
        return
    height = depth.shape[1]
    width = depth.shape[2]
    x0 = wp.max(int(wp.floor(wp.min(wp.min(a[0], b[0]), c[0]))), 0)
    x1 = wp.min(int(wp.ceil(wp.max(wp.max(a[0], b[0]), c[0]))), width - 1)
    y0 = wp.max(int(wp.floor(wp.min(wp.min(a[1], b[1]), c[1]))), 0)
    y1 = wp.min(int(wp.ceil(wp.max(wp.max(a[1], b[1]), c[1]))), height - 1)
    n = wp.normalize(wp.cross(camera[i, tri[1]] - camera[i, tri[0]], camera[i, tri[2]] - camera[i, tri[0]]))
    lit = 0.25 + 0.75 * wp.abs(wp.dot(n, light))  # two-sided Lambert plus ambient
    for y in range(y0, y1 + 1):
        for x in range(x0, x1 + 1):
            px = float(x) + 0.5
            py = float(y) + 0.5
            w0 = edge(b, c, px, py) / area
            w1 = edge(c, a, px, py) / area
            w2 = 1.0 - w0 - w1
            if w0 >= 0.0 and w1 >= 0.0 and w2 >= 0.0:
                z = w0 * a[2] + w1 * b[2] + w2 * c[2]
                if pass_index == 0:
                    wp.atomic_min(depth, i, y, x, z)
                elif z <= depth[i, y, x]:
                    shade[i, y, x] = lit
