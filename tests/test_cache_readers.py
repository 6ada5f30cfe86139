"""Vertex caches written by smplgpu.formats.writers read back by smplgpu.formats.readers."""
import os

import numpy as np
import pytest

from smplgpu.formats import mdd, pc2
from smplgpu.formats.readers import read_cache
from smplgpu.formats.writers import FORMATS

N_VERTS, N_FRAMES, FPS = 40, 5, 24.0
FACES = np.array([[0, 1, 2], [2, 3, 4], [5, 6, 7]], dtype=np.int32)
# Formats with a frame rate of their own; the others give None.
HAS_FPS = {"mdd", "usd"}


def _frames(rng):
    return rng.normal(0, 0.5, (N_FRAMES, N_VERTS, 3)).astype(np.float32)


def _write(tmp_path, fmt, frames, dtype=np.float32, fps=FPS, up="y"):
    """Write as the cache job does (the writer fills the path it is given; the job's
    rename into place is not the reader's concern)."""
    path = os.path.join(tmp_path, "seq" + FORMATS[fmt].suffix)
    writer = FORMATS[fmt].open(path, len(frames), frames.shape[1], fps, FACES, dtype, up)
    writer.write(frames[:2])  # in two pieces, as the cache job appends
    writer.write(frames[2:])
    writer.finish()
    return path


@pytest.mark.parametrize("fmt", ["npy", "pc2", "mdd", "usd", "obj", "ply"])
def test_round_trip(tmp_path, rng, fmt):
    if fmt == "usd":
        pytest.importorskip("pxr")
    frames = _frames(rng)
    cache = read_cache(_write(tmp_path, fmt, frames), n_verts=N_VERTS)
    assert cache.vertices.dtype == np.float32 and cache.vertices.shape == frames.shape
    # OBJ/PLY text keeps fewer digits than float32 (trimesh writes 8 decimals)
    tol = 1e-7 if fmt in ("obj", "ply") else 0
    np.testing.assert_allclose(cache.vertices, frames, rtol=0, atol=tol)
    assert cache.fps == (FPS if fmt in HAS_FPS else None)


def usd_problems(path) -> list:
    """What USD's own checks find wrong with the file at `path`, as text: usd-core's
    UsdUtils.ComplianceChecker below 26 (26 removed it), its UsdValidation framework
    (every registered validator, errors and warnings) from 26 on."""
    from pxr import Usd
    if Usd.GetVersion() < (0, 26, 0):
        from pxr import UsdUtils
        checker = UsdUtils.ComplianceChecker()
        checker.CheckCompliance(str(path))
        return checker.GetErrors() + checker.GetFailedChecks() + checker.GetWarnings()
    from pxr import UsdValidation
    context = UsdValidation.ValidationContext(UsdValidation.ValidationRegistry().GetOrLoadAllValidators())
    problems = (UsdValidation.ValidationErrorType.Error, UsdValidation.ValidationErrorType.Warn)
    return [e.GetErrorAsString() for e in context.Validate(Usd.Stage.Open(str(path))) if e.GetType() in problems]


@pytest.mark.parametrize("up", ["y", "z"])
def test_usd_passes_usds_own_checks(tmp_path, rng, up):
    pytest.importorskip("pxr")
    from pxr import Usd
    path = _write(tmp_path, "usd", _frames(rng), up=up)
    assert usd_problems(path) == []
    # the checks look: the same file without the upAxis it declares fails them
    stage = Usd.Stage.Open(path)
    stage.ClearMetadata("upAxis")
    stage.Save()
    assert any("upAxis" in problem for problem in usd_problems(path)), usd_problems(path)


def test_npy_float16(tmp_path, rng):
    frames = _frames(rng)
    cache = read_cache(_write(tmp_path, "npy", frames, np.float16))
    assert cache.vertices.dtype == np.float32
    np.testing.assert_array_equal(cache.vertices, frames.astype(np.float16).astype(np.float32))


def test_mdd_fps_at_odd_rate(tmp_path, rng):
    path = _write(tmp_path, "mdd", _frames(rng), fps=29.97)
    assert read_cache(path).fps == pytest.approx(29.97, abs=1e-3)


def test_vertex_count_checked(tmp_path, rng):
    path = _write(tmp_path, "pc2", _frames(rng))
    with pytest.raises(ValueError, match=f"{N_VERTS} vertices per frame, the model has 41"):
        read_cache(path, n_verts=41)


@pytest.mark.parametrize("fmt", ["npy", "pc2", "mdd"])
def test_truncated_file_named(tmp_path, rng, fmt):
    path = _write(tmp_path, fmt, _frames(rng))
    with open(path, "r+b") as f:
        f.truncate(os.path.getsize(path) - 12)
    with pytest.raises(ValueError, match=rf"{path}: .*needs \d+ bytes, the file has"):
        read_cache(path)


HEADERS = {"pc2": pc2, "mdd": mdd}  # each binary format's one record of its header


def _rewrite_header(path, fmt, **fields):
    record = HEADERS[fmt]
    with open(path, "r+b") as f:
        values = dict(zip(record.FIELDS, record.HEADER.unpack(f.read(record.HEADER.size))))
        f.seek(0)
        f.write(record.HEADER.pack(*{**values, **fields}.values()))


@pytest.mark.parametrize("fmt,field", [("pc2", "n_verts"), ("pc2", "n_frames"), ("mdd", "n_frames"),
                                       ("mdd", "n_verts")])
def test_header_lying_about_size(tmp_path, rng, fmt, field):
    """A header claiming 2^30 frames or vertices is refused before any allocation."""
    path = _write(tmp_path, fmt, _frames(rng))
    _rewrite_header(path, fmt, **{field: 1 << 30})
    with pytest.raises(ValueError, match="needs .* bytes, the file has"):
        read_cache(path)


@pytest.mark.parametrize("fmt", ["pc2", "mdd"])
def test_frame_count_read_from_the_header_the_writer_wrote(tmp_path, rng, fmt):
    path = _write(tmp_path, fmt, _frames(rng))
    assert FORMATS[fmt].count_frames(path) == N_FRAMES
    header = HEADERS[fmt].header(N_FRAMES, N_VERTS, *([FPS] if fmt == "mdd" else []))
    with open(path, "rb") as f:
        assert f.read(len(header)) == header
    with open(path, "r+b") as f:
        f.truncate(3)
    assert FORMATS[fmt].count_frames(path) == -1


def test_npy_header_lying_about_shape(tmp_path):
    path = os.path.join(tmp_path, "big.npy")
    with open(path, "wb") as f:
        np.lib.format.write_array_header_1_0(
            f, {"descr": "<f4", "fortran_order": False, "shape": (1 << 30, 6890, 3)})
        f.write(b"\0" * 64)
    with pytest.raises(ValueError, match="big.npy: a .* array needs"):
        read_cache(path)


def test_wrong_contents_refused(tmp_path):
    bad_npy = os.path.join(tmp_path, "ints.npy")
    np.save(bad_npy, np.zeros((2, 4, 3), dtype=np.int32))
    with pytest.raises(ValueError, match="float32 or float16"):
        read_cache(bad_npy)
    flat = os.path.join(tmp_path, "flat.npy")
    np.save(flat, np.zeros((2, 4), dtype=np.float32))
    with pytest.raises(ValueError, match="T×N×3"):
        read_cache(flat)
    not_pc2 = os.path.join(tmp_path, "x.pc2")
    with open(not_pc2, "wb") as f:
        f.write(b"\0" * 40)
    with pytest.raises(ValueError, match="not a PC2 file"):
        read_cache(not_pc2)
    with pytest.raises(ValueError, match="unknown vertex-cache extension '.abc'"):
        read_cache(os.path.join(tmp_path, "x.abc"))
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ValueError, match="no .obj or .ply frames"):
        read_cache(empty)


def test_npy_shape_whose_product_wraps_int64_named(tmp_path):
    """274177 × 67280421310721 × 3 is 3 mod 2^64: np.prod wrapped it to a 12-byte array."""
    path = os.path.join(tmp_path, "wrap.npy")
    with open(path, "wb") as f:
        np.lib.format.write_array_header_1_0(
            f, {"descr": "<f4", "fortran_order": False, "shape": (274177, 67280421310721, 3)})
        f.write(b"\0" * 12)
    with pytest.raises(ValueError, match="wrap.npy: a .* array needs"):
        read_cache(path)


def test_missing_or_irregular_cache_file_named(tmp_path):
    missing = os.path.join(tmp_path, "missing.pc2")
    with pytest.raises(FileNotFoundError, match="no such vertex-cache file") as e:
        read_cache(missing)
    assert e.value.filename == missing  # the CLI prints "PATH: reason", not the bare path
    fifo = os.path.join(tmp_path, "fifo.pc2")
    os.mkfifo(fifo)
    with pytest.raises(ValueError, match="fifo.pc2: not a regular file"):
        read_cache(fifo)


@pytest.mark.parametrize("fmt", ["obj", "ply"])
def test_frames_with_non_utf8_names_read(tmp_path, rng, fmt):
    """trimesh hashed the file's name as UTF-8: a good frame named b'\\xff...' was 'not a
    readable mesh (UnicodeEncodeError ...)'."""
    frames = _frames(rng)
    folder = _write(tmp_path, fmt, frames)
    first = sorted(os.listdir(folder))[0]
    os.rename(os.path.join(folder, first), os.path.join(folder, os.fsdecode(b"\xff" + os.fsencode(first))))
    cache = read_cache(folder, n_verts=N_VERTS)
    np.testing.assert_allclose(cache.vertices, np.roll(frames, -1, axis=0), rtol=0, atol=1e-7)


@pytest.mark.parametrize("special", ["/dev/zero", "fifo"])
def test_a_frame_that_is_not_a_regular_file_is_refused_unread(tmp_path, special):
    # /dev/zero would fill the memory, a FIFO hang the read: refused from its stat alone
    folder = tmp_path / "w.obj.d"
    folder.mkdir()
    (folder / "frame_000000.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    frame = folder / "frame_000001.obj"
    if special == "fifo":
        os.mkfifo(frame)
    else:
        frame.symlink_to(special)
    with pytest.raises(ValueError, match="frame_000001.obj is not a regular frame file"):
        read_cache(str(folder))
