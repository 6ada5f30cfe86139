#!/usr/bin/env bash
# Here, before a device-tool session: stage Warp (../shared/tools/device-warp-prep) and
# the pure-Python packages the device image lacks into .device/py (git-ignored).
# Then: call 1 carries .device/a; call 2 carries .device/b and .device/py and runs
# `bash .device/b/install.sh && bash bench/gpu_session.sh kernels`; call 3 carries
# .device/py (every call must name it) and runs `bash bench/gpu_session.sh pipeline`
# (see ../shared/DEVICE.md). hypothesis is left out: its compiled part is built for
# this machine's Python, not the device's; the GPU tests do not need it.
set -euo pipefail
cd "$(git rev-parse --show-toplevel)"
../shared/tools/device-warp-prep "$(python -c 'import warp; print(warp.__version__)')"
site=$(python -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')
rm -rf .device/py && mkdir -p .device/py
for pkg in smplx tqdm trimesh pytest _pytest pluggy iniconfig pygments py.py; do
  cp -r "$site/$pkg" .device/py/
done
find .device/py -name __pycache__ -prune -exec rm -rf {} +
du -sh .device/py
