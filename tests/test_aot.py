"""Kernels shipped compiled ahead: the bundle unpacks into Warp's kernel cache whole,
once, refusing paths outside it, and a missing bundle or another arch changes nothing."""
import io
import shutil
import tarfile
from types import SimpleNamespace

import pytest

wp = pytest.importorskip("warp")
from smplgpu.backends import aot  # noqa: E402


def _bundle(path, members):
    with tarfile.open(path, "w:xz") as tar:
        for name, data in members.items():
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))


@pytest.fixture
def shipped(tmp_path, monkeypatch):
    """A bundle for a fake sm_42 device, and an empty kernel cache."""
    folder = tmp_path / "aot"
    folder.mkdir()
    monkeypatch.setattr(aot, "aot_dir", lambda: folder)
    monkeypatch.setattr(wp.config, "kernel_cache_dir", str(tmp_path / "cache"))
    monkeypatch.delenv(aot.DISABLE_ENV, raising=False)
    monkeypatch.setattr(aot, "_INSTALLED", set())
    return folder


def test_bundle_entries_land_in_the_kernel_cache_once(shipped, tmp_path):
    _bundle(aot.bundle_path(wp.__version__, 42), {
        "wp_mod_abc/wp_mod_abc.sm42.cubin": b"cubin", "wp_mod_abc/wp_mod_abc.meta": b"{}",
        "../escape.cubin": b"x", "/abs/escape.cubin": b"x", "a/b/c/deep.cubin": b"x"})
    device = SimpleNamespace(is_cuda=True, arch=42)
    assert aot.install(device) == 1
    cache = tmp_path / "cache"
    assert (cache / "wp_mod_abc" / "wp_mod_abc.sm42.cubin").read_bytes() == b"cubin"
    assert not (tmp_path / "escape.cubin").exists() and not (cache / "a").exists()
    assert sorted(p.name for p in cache.iterdir() if not p.name.startswith(".")) == ["wp_mod_abc"]
    assert aot.install(device) == 0  # checked once a process
    aot._INSTALLED.clear()  # a new process, after the cache was cleared
    shutil.rmtree(cache / "wp_mod_abc")
    assert aot.install(device) == 1


def test_other_arch_cpu_or_disabled_installs_nothing(shipped, tmp_path, monkeypatch):
    _bundle(aot.bundle_path(wp.__version__, 42), {"wp_m/wp_m.sm42.cubin": b"c"})
    assert aot.install(SimpleNamespace(is_cuda=True, arch=90)) == 0
    assert aot.install(SimpleNamespace(is_cuda=False, arch=None)) == 0
    monkeypatch.setenv(aot.DISABLE_ENV, "1")
    assert aot.install(SimpleNamespace(is_cuda=True, arch=42)) == 0
    assert not (tmp_path / "cache").exists()


def test_an_existing_cache_entry_is_kept(shipped, tmp_path):
    (tmp_path / "cache" / "wp_m").mkdir(parents=True)
    (tmp_path / "cache" / "wp_m" / "wp_m.sm42.cubin").write_bytes(b"compiled here")
    _bundle(aot.bundle_path(wp.__version__, 42), {"wp_m/wp_m.sm42.cubin": b"shipped"})
    assert aot.install(SimpleNamespace(is_cuda=True, arch=42)) == 0
    assert (tmp_path / "cache" / "wp_m" / "wp_m.sm42.cubin").read_bytes() == b"compiled here"


def test_shipped_bundles_match_the_kernels_of_this_tree():
    """Each shipped bundle holds exactly the modules this source compiles to, so a kernel
    edit without a rebuild (python -m smplgpu.aot) fails here, not on a user's GPU."""
    bundles = sorted(aot.aot_dir().glob(f"warp-{wp.__version__}-sm*.tar.xz"))
    if not bundles:
        pytest.skip("no bundles shipped for this Warp version")
    wp.init()
    want = {module.get_module_identifier(block_dim=block_dim) for module, block_dim in aot.shipped_modules()}
    for bundle in bundles:
        with tarfile.open(bundle) as tar:
            got = {name.split("/")[0] for name in tar.getnames()}
        assert got == want, f"{bundle.name} is stale: rebuild with python -m smplgpu.aot"


def test_an_unwritable_cache_leaves_the_engine_working(shipped, tmp_path, monkeypatch, caplog):
    """A cache that cannot take the bundle (read-only, full) costs a compile, never the engine."""
    def refuse(device):
        raise OSError(30, "Read-only file system")
    monkeypatch.setattr(aot, "install", refuse)
    from smplgpu.backends import warp_backend
    from smplgpu.backends.context import Context
    device = SimpleNamespace(is_cuda=True, arch=42, alias="cuda:0", name="fake", is_cpu=False)
    with pytest.raises(Exception) as raised:  # the fake device fails later, past the install
        warp_backend.WarpBackend(None, Context("warp", "cuda:0", device))
    assert "Read-only" not in str(raised.value)
    assert "shipped kernels were not unpacked" in caplog.text
