"""Pictures of posed meshes: a z-buffer rasterizer in Warp kernels (CPU or GPU),
contact sheets (PNG) and animations (GIF)."""
from __future__ import annotations

import numpy as np

from .backends.warp_device import init_warp

BODY_COLOUR = np.array([0.56, 0.70, 0.86])
BACKGROUND = np.array([1.0, 1.0, 1.0])


def look_at(azimuth_deg=25.0, elevation_deg=10.0):
    """Rotation world -> camera for a camera on a circle around +Z (the body's front)."""
    az, el = np.radians(azimuth_deg), np.radians(elevation_deg)
    forward = -np.array([np.sin(az) * np.cos(el), np.sin(el), np.cos(az) * np.cos(el)])  # camera looks along
    right = np.cross(forward, [0.0, 1.0, 0.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    return np.stack([right, up, -forward])  # camera looks down its -Z


def render(vertices, faces, size=256, azimuth=25.0, elevation=10.0, center=None, extent=None,
           device=None):
    """Shaded images of n meshes: vertices n×V×3 (metres, Y up), faces F×3.
    Each image frames its own mesh unless `center` (n×3 or 3) and `extent` (metres of
    the square view) are given. Returns n×size×size×3 uint8."""
    import warp as wp

    from .kernels import warp_raster
    verts = np.asarray(vertices, dtype=np.float64)
    if verts.ndim == 2:
        verts = verts[None]
    n = len(verts)
    rot = look_at(azimuth, elevation)
    if center is None:
        center = 0.5 * (verts.min(axis=1) + verts.max(axis=1))
    center = np.broadcast_to(np.asarray(center, dtype=np.float64), (n, 3))
    cam = np.einsum("ij,nvj->nvi", rot, verts - center[:, None])
    if extent is None:
        extent = 1.1 * max(np.ptp(cam[..., 0], axis=1).max(), np.ptp(cam[..., 1], axis=1).max())
    scale = size / extent  # orthographic: metres to pixels
    screen = np.stack([cam[..., 0] * scale + size / 2, size / 2 - cam[..., 1] * scale, -cam[..., 2]], axis=-1)
    init_warp()
    device = device or ("cuda:0" if wp.get_cuda_device_count() else "cpu")
    depth = wp.full((n, size, size), np.inf, dtype=float, device=device)
    shade = wp.zeros((n, size, size), dtype=float, device=device)
    args = [wp.array(screen.astype(np.float32), dtype=wp.vec3, device=device),
            wp.array(cam.astype(np.float32), dtype=wp.vec3, device=device),
            wp.array(np.asarray(faces, np.int32), dtype=wp.vec3i, device=device),
            wp.vec3(*(np.array([0.3, 0.5, 1.0]) / np.linalg.norm([0.3, 0.5, 1.0]))), depth, shade]
    for pass_index in (0, 1):
        wp.launch(warp_raster.rasterize, dim=(n, len(faces)), inputs=args + [pass_index], device=device)
    lit = shade.numpy()[..., None]
    image = np.where(lit > 0, lit * BODY_COLOUR, BACKGROUND)
    return (np.clip(image, 0, 1) * 255).astype(np.uint8)


def contact_sheet(images, columns):
    """n×H×W×3 images tiled row by row (white where the grid is not full)."""
    n, h, w, _ = images.shape
    rows = -(-n // columns)
    sheet = np.full((rows * h, columns * w, 3), 255, np.uint8)
    for k, img in enumerate(images):
        r, c = divmod(k, columns)
        sheet[r * h:(r + 1) * h, c * w:(c + 1) * w] = img
    return sheet


def write_png(image, f):
    from PIL import Image
    Image.fromarray(image).save(f, format="PNG")


def write_gif(frames, f, fps=15.0):
    from PIL import Image
    images = [Image.fromarray(frame) for frame in frames]
    images[0].save(f, format="GIF", save_all=True, append_images=images[1:], loop=0,
                   duration=int(round(1000 / fps)))
