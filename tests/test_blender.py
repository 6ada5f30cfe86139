"""Every cache format `smplgpu cache` writes, imported into Blender 4.2 as a user would
(bpy): USD by its importer; PC2 and MDD onto the `topology-*.obj` beside them through a
Mesh Cache modifier; per-frame OBJ and PLY by their importers. NPY has no Blender
importer and is not here. The input is a Z-up AMASS-style motion cached with
`--up source|y|z`; each import is evaluated at a frame and its world-space vertices
checked: the body's height along world Z (standing) or Y (lying), as the README's "Up
axis" advice says, and the points exactly the cache's after the importer's own
transform (the OBJ importer turns Y-up files +90° about X on the object, the USD
importer does so for a stage declaring upAxis Y, the PLY importer turns nothing)."""
import numpy as np
import pytest

from smplgpu.formats.readers import read_cache
from smplgpu.formats.writers import frame_name, topology_names
from smplgpu.jobs.cache import CacheSettings, run_cache

bpy = pytest.importorskip("bpy", reason="the Blender checks need bpy 4.2: pip install 'smplgpu[blender]' "
                          "(bpy wheels exist for Python 3.11 only)")

FRAMES, FRAME, FPS = 3, 2, 30.0  # the frame evaluated: neither the first nor the rest pose
IDENTITY = np.eye(3)
TURN_Y_UP_TO_Z_UP = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])  # +90° about X: (x, y, z) -> (x, -z, y)
# Blender 4.2's importers' defaults: OBJ forward -Z, up Y; PLY forward Y, up Z (nothing turned)
OBJ_AS_Z_UP = {"forward_axis": "Y", "up_axis": "Z"}  # the OBJ import options that turn nothing
# (format, --up) that stand up in Blender with the importers' defaults, on a Z-up input;
# the others lie with their height along world Y.
STANDS = {("usd", "source"), ("usd", "y"), ("usd", "z"), ("pc2", "y"), ("mdd", "y"), ("obj", "y"),
          ("ply", "source"), ("ply", "z")}
HEIGHT = (1.5, 1.9)  # metres: the free body is 1.68 m tall, its betas here move that by a few cm


def _zup_motion(rng, path):
    """An AMASS-style .npz (no up_axis entry: Z-up by AMASS's convention) of a standing
    body, arms lowered from the T-pose (so that its height is its largest extent), a
    random small pose on top, moving between frames."""
    pose = rng.normal(0, 0.05, (FRAMES, 72))
    pose[:, :3] += [np.pi / 2, 0, 0]  # the body model's Y-up to Z-up, as AMASS's roots hold it
    pose[:, 16 * 3 + 2] -= 1.2  # left shoulder down
    pose[:, 17 * 3 + 2] += 1.2  # right shoulder down
    np.savez(path, poses=pose, trans=rng.normal(0, 0.5, (FRAMES, 3)), betas=rng.normal(0, 0.3, 10),
             gender="neutral", mocap_framerate=FPS)


def _cache(tmp_path, rng, fmt, up):
    (tmp_path / "in").mkdir(parents=True)
    _zup_motion(rng, tmp_path / "in" / "walk.npz")
    out = tmp_path / "out"
    summary = run_cache([tmp_path / "in"], CacheSettings(outdir=str(out), format=fmt, up=up, backend="numpy",
                                                         progress=False))
    assert summary.ok, summary.report()
    return out


def _the_mesh():
    meshes = [o for o in bpy.context.scene.objects if o.type == "MESH"]
    assert len(meshes) == 1, [o.name for o in bpy.context.scene.objects]
    return meshes[0]


def _import(fmt, out, obj_options):
    """The cache at `out` into an empty scene, as the README says to; the cache's path."""
    bpy.ops.wm.read_factory_settings(use_empty=True)
    if fmt == "usd":
        path = out / "walk.usd"
        bpy.ops.wm.usd_import(filepath=str(path))
    elif fmt in ("pc2", "mdd"):
        path = out / f"walk.{fmt}"
        bpy.ops.wm.obj_import(filepath=str(out / topology_names("default")[0]), **obj_options)
        modifier = _the_mesh().modifiers.new("cache", "MESH_CACHE")
        modifier.cache_format = fmt.upper()
        modifier.filepath = str(path)
    else:  # one frame of the per-frame folder
        path = out / f"walk.{fmt}.d"
        getattr(bpy.ops.wm, f"{fmt}_import")(filepath=str(path / frame_name(FRAME, fmt)), **obj_options)
    return path


def _evaluated(frame):
    """Object-space vertices (float32, as Blender holds them) of the scene's mesh
    evaluated at `frame`, and its world matrix (4×4)."""
    bpy.context.scene.frame_set(frame)
    evaluated = _the_mesh().evaluated_get(bpy.context.evaluated_depsgraph_get())
    mesh = evaluated.to_mesh()
    try:
        local = np.empty(3 * len(mesh.vertices), np.float32)
        mesh.vertices.foreach_get("co", local)
    finally:
        evaluated.to_mesh_clear()
    return local.reshape(-1, 3), np.array(evaluated.matrix_world)


def _height_axis(points):
    """The world axis ('X', 'Y' or 'Z') of the body's height, its largest extent,
    held to a body's height."""
    extent = points.max(0) - points.min(0)
    axis = int(np.argmax(extent))
    assert HEIGHT[0] < extent[axis] < HEIGHT[1], extent
    return "XYZ"[axis]


def _check(fmt, up, out, obj_options, turn, height_axis):
    path = _import(fmt, out, obj_options)
    local, world = _evaluated(FRAME)
    frame = read_cache(path).vertices[FRAME]
    if fmt == "obj":
        # decimal text: Blender parses it to float32 at once, read_cache (trimesh) through
        # float64, which may round a tie the other way: one ulp apart at most
        np.testing.assert_array_max_ulp(local, frame, maxulp=1)
    else:
        np.testing.assert_array_equal(local, frame)
    np.testing.assert_allclose(world[:3, :3], turn, rtol=0, atol=1e-6)  # float32 sin/cos of 90°
    np.testing.assert_array_equal(world[:3, 3], 0)
    points = local.astype(np.float64) @ world[:3, :3].T
    assert _height_axis(points) == height_axis, (fmt, up)


@pytest.mark.parametrize("up", ["source", "y", "z"])
@pytest.mark.parametrize("fmt", ["usd", "pc2", "mdd", "obj", "ply"])
def test_which_caches_stand_up_in_blender(tmp_path, rng, fmt, up):
    out = _cache(tmp_path, rng, fmt, up)
    # the OBJ importer turns every file; the USD importer a stage declaring Y (the input
    # is Z-up, so `source` declares Z); the PLY importer none
    turns = fmt in ("pc2", "mdd", "obj") or (fmt == "usd" and up == "y")
    _check(fmt, up, out, {}, TURN_Y_UP_TO_Z_UP if turns else IDENTITY, "Z" if (fmt, up) in STANDS else "Y")


@pytest.mark.parametrize("fmt", ["pc2", "mdd", "obj"])
def test_obj_imported_with_up_z_stands_z_up_caches(tmp_path, rng, fmt):
    """The README's other way for Z-up PC2/MDD and OBJ: import the OBJ with Forward Y, Up Z."""
    out = _cache(tmp_path, rng, fmt, "source")
    _check(fmt, "source", out, OBJ_AS_Z_UP, IDENTITY, "Z")


def test_the_frame_blender_shows_is_the_cache_frame_of_that_number(tmp_path, rng):
    """Scene frame f is cache frame f for USD (time code f) and for PC2/MDD (Mesh Cache's
    frame mode, start 0), while the scene keeps its own rate (Blender's 24 fps, not the
    cache's 30): what the README tells users to set."""
    for fmt in ("usd", "pc2", "mdd"):
        out = _cache(tmp_path / fmt, rng, fmt, "source")
        cache = read_cache(_import(fmt, out, {})).vertices
        for frame in range(FRAMES):
            np.testing.assert_array_equal(_evaluated(frame)[0], cache[frame], err_msg=f"{fmt} frame {frame}")
        assert bpy.context.scene.render.fps == 24 != FPS
