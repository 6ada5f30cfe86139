#!/usr/bin/env bash
# One device-tool session: tests on CUDA, the forward benchmark against smplx, and the
# body-tile variants of the skinning kernel. Writes JSON and logs under $OUT.
# Expects Warp under /tmp/site (../shared/DEVICE.md) and pure-Python helpers in .device/py.
set -u
export PYTHONPATH=/tmp/site:$PWD:$PWD/.device/py
OUT=${OUT:-/tmp/out}
ln -sfn ../kernels smplgpu/kernels  # the installed layout, without pip on the device
nvidia-smi --query-gpu=name,memory.total,clocks.max.sm --format=csv | tee "$OUT/gpu.txt"
python -m pytest -q -p no:cacheprovider tests 2>&1 | tail -15 | tee "$OUT/tests.txt"
python bench/forward.py --backend warp --json "$OUT/forward.json" 2>&1 | grep -v '^bench' | tail -12
for tile in 4 16; do
  rm -rf /tmp/variant && mkdir -p /tmp/variant && cp -r smplgpu kernels /tmp/variant/
  sed -i "s/BODY_TILE = wp.constant(8)/BODY_TILE = wp.constant($tile)/" /tmp/variant/kernels/warp_lbs.py
  ln -sfn /tmp/variant/kernels /tmp/variant/smplgpu/kernels
  (cd /tmp/variant && PYTHONPATH=/tmp/site:/tmp/variant:$PWD/.device/py python "$OLDPWD/bench/forward.py" \
     --backend warp --no-smplx --batch 1024,16384 --json "$OUT/forward_tile$tile.json" 2>&1 | tail -3)
done
