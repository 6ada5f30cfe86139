#!/usr/bin/env bash
# One device-tool session: the skinning kernel's tile shapes, tests on CUDA, the forward
# benchmark against smplx, then the streaming and synth benchmarks. Writes JSON and logs
# under $OUT. Expects Warp under /tmp/site and the helpers of bench/gpu_prep.sh in
# .device/py (smplx, tqdm, trimesh, pytest) and .device/kc (Warp kernel cache, sm_90).
set -u
export PYTHONPATH=/tmp/site:$PWD:$PWD/.device/py
export WARP_CACHE_PATH=/tmp/kcache
OUT=${OUT:-/tmp/out}
ln -sfn ../kernels smplgpu/kernels  # the installed layout, without pip on the device
if [ -f .device/kc/kcache.tar.xz ] && [ ! -d /tmp/kcache ]; then
  mkdir -p /tmp/kcache && tar -C /tmp/kcache -xJf .device/kc/kcache.tar.xz
fi
stage=${1:-kernels}  # kernels | pipeline (each fits one 10-minute call)
if [ "$stage" = pipeline ]; then
  [ -f /tmp/tile.txt ] && export "$(cat /tmp/tile.txt)"  # chosen by the kernels stage
  timeout 360 python bench/stream.py --frames 1000000 --backend warp --batch 4096 --json "$OUT/stream_gpu.json" 2>&1 | tail -4
  timeout 180 python bench/synth.py --count 1000000 --bbox-count 100000 --backend warp --json "$OUT/synth_gpu.json" 2>&1 | tail -3
  exit 0
fi
nvidia-smi --query-gpu=name,memory.total,clocks.max.sm,driver_version --format=csv | tee "$OUT/gpu.txt"
timeout 150 python bench/skin_tiles.py --json "$OUT/skin_tiles.json" 2>&1 | grep -v '^ \|^Warp\|^Module' | tail -16
# the rest runs with the fastest shape at the largest batch
SMPLGPU_WARP_TILE=$(python -c "import json; r = max(json.load(open('$OUT/skin_tiles.json')),
  key=lambda r: (r['batch'], r['bodies_per_s'])); print(','.join(map(str, [*r['tile'], r['block_dim']])))")
export SMPLGPU_WARP_TILE && echo "SMPLGPU_WARP_TILE=$SMPLGPU_WARP_TILE" | tee "$OUT/tile.txt" /tmp/tile.txt
timeout 150 python -m pytest -q -p no:cacheprovider tests/test_backends.py tests/test_engine_api.py \
  tests/test_smplx_peer.py -k cuda 2>&1 | tail -5 | tee "$OUT/tests.txt"
timeout 200 python bench/forward.py --backend warp --json "$OUT/forward.json" 2>&1 \
  | grep -v '^bench' | tail -8
