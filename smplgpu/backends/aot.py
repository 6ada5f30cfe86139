"""Kernels compiled ahead of time and shipped in the package, so a user's first CUDA run
does not compile the cuBLASDx skinning kernels (about a minute a kernel).

A bundle holds Warp's kernel-cache entries (cubins and their metadata) of every module
the Warp backend launches with its shipped tile: forward kinematics and skinning, the
chain, and the blend GEMM in each precision mode (and fp32's small-batch tile), for one
CUDA architecture and one Warp version (`kernels/aot/warp-<version>-sm<arch>.tar.xz`).
On first use on a device of that architecture the entries are copied into Warp's kernel cache, where Warp finds them by
their content hash; a changed kernel, another Warp version or another architecture finds
nothing and compiles as usual.

    python -m smplgpu.backends.aot --arch 80,86,89,90     # rebuild the bundles (no GPU needed)
"""
from __future__ import annotations

import argparse
import io
import os
import sys
import tarfile
import tempfile
from pathlib import Path

ARCHS = (80, 86, 89, 90)
DISABLE_ENV = "SMPLGPU_NO_AOT"  # set: compile as if nothing were shipped (to measure it)


def aot_dir() -> Path:
    """kernels/aot, wherever the package's kernels are (installed or in the source tree)."""
    from .. import kernels
    return Path(kernels.__file__).resolve().parent / "aot"


def bundle_path(warp_version: str, arch: int) -> Path:
    return aot_dir() / f"warp-{warp_version}-sm{arch}.tar.xz"


def shipped_modules():
    """(Warp module, block_dim) of every module the backend launches with its shipped
    tile; block_dim is part of a tiled module's hash, so it is set as a launch sets it."""
    import warp as wp

    from ..kernels import warp_lbs
    from . import PRECISIONS
    modules = [(wp.get_module(warp_lbs.__name__), 256)]
    modules.append((warp_lbs.chain.module, warp_lbs.CHAIN_BLOCK_DIM))
    rows, cols, k = warp_lbs.SKIN_TILE
    for precision in PRECISIONS:
        kernel = warp_lbs.blend_kernel(rows, cols, k, precision)
        modules.append((kernel.module, warp_lbs.SKIN_BLOCK_DIM))
    small = warp_lbs.blend_kernel(warp_lbs.SMALL_BATCH_ROWS, cols, k, "fp32")  # small fp32 batches' tile
    modules.append((small.module, warp_lbs.SKIN_BLOCK_DIM))
    return modules


def install(device) -> int:
    """Copy the shipped entries for `device`'s architecture into Warp's kernel cache;
    returns how many were new. Each entry is unpacked beside the cache and renamed into
    it, so processes starting together never see half an entry."""
    import warp as wp
    if os.environ.get(DISABLE_ENV) or not device.is_cuda:
        return 0
    bundle = bundle_path(wp.__version__, device.arch)
    cache = Path(wp.config.kernel_cache_dir)
    if not bundle.exists() or (cache, bundle) in _INSTALLED:
        return 0
    with tarfile.open(bundle, "r:xz") as tar:
        members = [m for m in tar.getmembers() if _safe(m)]
    # what the cache lacks (a cleared cache lacks it all again): the entries are the check
    missing = [m for m in members if not (cache / m.name).exists()]
    added = 0
    if missing:
        cache.mkdir(parents=True, exist_ok=True)
        added = _unpack(bundle, missing, cache)
    _INSTALLED.add((cache, bundle))
    return added


_INSTALLED: set = set()  # (cache, bundle) checked in this process


def _unpack(bundle, members, cache) -> int:
    added = 0
    with tempfile.TemporaryDirectory(dir=cache, prefix=".smplgpu-aot-") as scratch:
        with tarfile.open(bundle, "r:xz") as tar:
            tar.extractall(scratch, members=[tar.getmember(m.name) for m in members])
        for entry in Path(scratch).iterdir():
            target = cache / entry.name
            if target.exists():
                continue
            try:
                entry.rename(target)
                added += 1
            except OSError:  # another process put it there first
                pass
    return added


def _safe(member: tarfile.TarInfo) -> bool:
    """Plain files and folders one level deep, no absolute paths or `..`."""
    parts = Path(member.name).parts
    return (member.isfile() or member.isdir()) and 1 <= len(parts) <= 2 and not os.path.isabs(member.name) \
        and ".." not in parts


def build(archs=ARCHS, cache: str | None = None) -> list[Path]:
    """Compile the shipped modules for each architecture (no GPU needed) and pack their
    cubins and metadata as one bundle an architecture. `cache`: a Warp kernel cache to
    compile into (what is already there is reused); by default a fresh one per arch."""
    import warp as wp

    from .warp_device import init_warp
    written = []
    for arch in archs:
        with tempfile.TemporaryDirectory() as scratch:
            wp.config.kernel_cache_dir = cache or scratch
            init_warp()
            folder = Path(wp.config.kernel_cache_dir)  # the first init adds Warp's version to it
            names = []
            for module, block_dim in shipped_modules():
                module.options["block_dim"] = block_dim
                wp.compile_aot_module(module, arch=arch, use_ptx=False)
                names.append(module.get_module_identifier(block_dim=block_dim))  # its cache folder
                print(f"sm{arch}: compiled {module.name}", flush=True)
            buffer = io.BytesIO()
            with tarfile.open(fileobj=buffer, mode="w:xz") as tar:
                for name in sorted(set(names)):
                    for f in sorted((folder / name).iterdir()):
                        if f.name.endswith((f".sm{arch}.cubin", ".meta")):
                            tar.add(f, arcname=f"{name}/{f.name}")
        target = bundle_path(wp.__version__, arch)
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = target.with_suffix(".part")
        tmp.write_bytes(buffer.getvalue())
        os.replace(tmp, target)
        written.append(target)
        print(f"wrote {target} ({target.stat().st_size / 1e6:.1f} MB)", flush=True)
    return written


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--arch", default=",".join(map(str, ARCHS)), help="comma-separated CUDA architectures")
    ap.add_argument("--cache", help="a Warp kernel cache to compile into and reuse (one arch at a time)")
    args = ap.parse_args(argv)
    build([int(a) for a in args.arch.split(",")], args.cache)
    return 0


if __name__ == "__main__":
    sys.exit(main())
