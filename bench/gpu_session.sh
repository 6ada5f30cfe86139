#!/usr/bin/env bash
# One device-tool session: tests on CUDA, the forward benchmark against smplx, the
# body-tile variants of the skinning kernel, and the streaming and synth benchmarks.
# Writes JSON and logs under $OUT. Expects Warp under /tmp/site (../shared/DEVICE.md)
# and pure-Python helpers (smplx, tqdm, trimesh, pytest) in .device/py: bench/gpu_prep.sh.
set -u
export PYTHONPATH=/tmp/site:$PWD:$PWD/.device/py
OUT=${OUT:-/tmp/out}
ln -sfn ../kernels smplgpu/kernels  # the installed layout, without pip on the device
stage=${1:-kernels}  # kernels | pipeline (each fits one 10-minute call)
if [ "$stage" = pipeline ]; then
  timeout 250 python bench/stream.py --frames 300000 --backend warp --batch 4096 --json "$OUT/stream_gpu.json" 2>&1 | tail -2
  timeout 250 python bench/synth.py --count 1000000 --bbox-count 100000 --backend warp --json "$OUT/synth_gpu.json" 2>&1 | tail -2
  exit 0
fi
nvidia-smi --query-gpu=name,memory.total,clocks.max.sm --format=csv | tee "$OUT/gpu.txt"
timeout 150 python -m pytest -q -p no:cacheprovider -x tests/test_backends.py tests/test_engine_api.py \
  tests/test_smplx_peer.py 2>&1 | tail -5 | tee "$OUT/tests.txt"
timeout 200 python bench/forward.py --backend warp --json "$OUT/forward.json" 2>&1 | grep -v '^bench' | tail -12
for tile in 2 8; do
  rm -rf /tmp/variant && mkdir -p /tmp/variant && cp -r smplgpu kernels /tmp/variant/
  sed -i "s/BODY_TILE = wp.constant(4)/BODY_TILE = wp.constant($tile)/" /tmp/variant/kernels/warp_lbs.py
  ln -sfn /tmp/variant/kernels /tmp/variant/smplgpu/kernels
  (cd /tmp/variant && PYTHONPATH=/tmp/site:/tmp/variant:$OLDPWD/.device/py timeout 60 python \
     "$OLDPWD/bench/forward.py" --backend warp --no-smplx --batch 1024,16384 \
     --json "$OUT/forward_tile$tile.json" 2>&1 | tail -3)
done
