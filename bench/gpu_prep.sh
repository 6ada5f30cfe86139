#!/usr/bin/env bash
# Here, before a device-tool session: stage Warp (../shared/tools/device-warp-prep) and
# the pure-Python packages the device image lacks into .device/py (git-ignored).
# It also compiles the skinning kernels (every precision mode, both vertex types, the
# tile shapes bench/skin_tiles.py sweeps) for sm_90 into a Warp kernel cache, .device/kc
# (cuBLASDx compiles take minutes here, device time there).
# Then: call 1 carries .device/a; call 2 carries .device/b, .device/py and .device/kc and
# runs `bash .device/b/install.sh && bash bench/gpu_session.sh kernels`; call 3 carries
# .device/py and .device/kc (paths not carried are removed) and runs
# `bash bench/gpu_session.sh pipeline` (see ../shared/DEVICE.md). hypothesis is left
# out: its compiled part is built for this machine's Python, not the device's; the GPU
# tests do not need it.
set -euo pipefail
cd "$(git rev-parse --show-toplevel)"
mkdir -p "$(git rev-parse --git-dir)/info"  # device-warp-prep adds /.device/ to its exclude file
export PATH="$PWD/.venv/bin:$PATH"
../shared/tools/device-warp-prep "$(python -c 'import warp; print(warp.__version__)')"
site=$(python -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')
rm -rf .device/py && mkdir -p .device/py
for pkg in smplx smplfitter tqdm trimesh pytest _pytest pluggy iniconfig pygments py.py; do
  cp -r "$site/$pkg" .device/py/
done
find .device/py -name __pycache__ -prune -exec rm -rf {} +
du -sh .device/py
rm -rf .device/kcache .device/kc && mkdir -p .device/kc
python bench/skin_tiles.py --compile-only --arch 90 --cache .device/kcache | grep compiled
python -m smplgpu.backends.aot --arch 90 --cache .device/kcache | grep wrote  # the shipped sm_90 bundle, from the same entries
python bench/fit.py --compile-only --arch 90 --cache .device/kcache | grep compiled  # the fit's kernels

tar -C .device/kcache -cf - --exclude=lto "$(python -c 'import warp; print(warp.__version__)')" \
  | xz -T2 -6 > .device/kc/kcache.tar.xz
du -sh .device/kc
