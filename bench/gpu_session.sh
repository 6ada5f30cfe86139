#!/usr/bin/env bash
# One device-tool session: the skinning kernel's precision modes and tile shapes, small-
# batch latency, the tests on CUDA, then the forward benchmark against smplx. Writes JSON
# and logs under $OUT. Expects Warp under /tmp/site and the helpers of bench/gpu_prep.sh
# in .device/py (smplx, tqdm, trimesh, pytest) and .device/kc (Warp kernel cache, sm_90).
# Each step has its own time limit, so one failing step leaves the others' results.
set -u
export PYTHONPATH=/tmp/site:$PWD:$PWD/.device/py PYTHONUNBUFFERED=1
export WARP_CACHE_PATH=/tmp/kcache
OUT=${OUT:-/tmp/out}
ln -sfn ../kernels smplgpu/kernels  # the installed layout, without pip on the device
if [ -f .device/kc/kcache.tar.xz ] && [ ! -d /tmp/kcache ]; then
  mkdir -p /tmp/kcache && tar -C /tmp/kcache -xJf .device/kc/kcache.tar.xz
fi
quiet() { grep -v '^ \|^Warp\|^Module'; }
nvidia-smi --query-gpu=name,memory.total,clocks.max.sm,driver_version --format=csv | tee "$OUT/gpu.txt"
date -u +%FT%TZ | tee -a "$OUT/gpu.txt"
timeout 200 python bench/skin_tiles.py --only 64,32,16,128 --json "$OUT/skin_tiles.json" 2>&1 | quiet | tail -30
timeout 90 python bench/latency.py --json "$OUT/latency.json" 2>&1 | quiet | tail -12
timeout 150 python -m pytest -q -p no:cacheprovider tests/test_backends.py tests/test_engine_api.py \
  tests/test_engine_exact.py tests/test_engine_modes.py tests/test_smplx_peer.py \
  -k "cuda and not tile_setting" 2>&1 | tail -8 | tee "$OUT/tests.txt"
timeout 150 python bench/forward.py --backend warp --batch 1,256,4096,16384 --json "$OUT/forward.json" 2>&1 \
  | grep -v '^bench' | tail -6
