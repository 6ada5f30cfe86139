#!/usr/bin/env bash
# One device-tool session: the skinning kernel's precision modes, the tile-GEMM design
# probe, small-batch latency with each kernel's time, Nsight Compute on the shipped kernel,
# the tests on CUDA, then the forward benchmark against the PyTorch peers. Writes JSON
# and logs under $OUT. Expects Warp under /tmp/site and the helpers of bench/gpu_prep.sh
# in .device/py (smplx, tqdm, trimesh, pytest) and .device/kc (Warp kernel cache, sm_90).
# Each step has its own time limit, so one failing step leaves the others' results. Only
# CUDA tests run there: the staged Warp has no CPU compiler (its Warp-CPU tests cannot build).
set -u
export PYTHONPATH=/tmp/site:$PWD:$PWD/.device/py PYTHONUNBUFFERED=1
export WARP_CACHE_PATH=/tmp/kcache
OUT=${OUT:-/tmp/out}
ln -sfn ../kernels smplgpu/kernels  # the installed layout, without pip on the device
if [ -f .device/kc/kcache.tar.xz ]; then  # again on a warm machine: the kernels may be newer
  mkdir -p /tmp/kcache && tar -C /tmp/kcache -xJf .device/kc/kcache.tar.xz
fi
quiet() { grep -v '^   \|^Warp\|^Module'; }  # Warp's banner, not the profiles' two-space rows
nvidia-smi --query-gpu=name,memory.total,clocks.max.sm,driver_version --format=csv | tee "$OUT/gpu.txt"
date -u +%FT%TZ | tee -a "$OUT/gpu.txt"
part=${1:-kernels}  # kernels | short | min | one | close12 | scale1 | fit | fitbench | jobs | house | train | peers: a call each, each under the 600 s a call may run
if [ "$part" = kernels ]; then
timeout 60 python bench/skin_tiles.py --only 128,64,32,128 --batch 16384 --json "$OUT/skin_tiles.json" 2>&1 | quiet | tail -8
timeout 80 python bench/latency.py --calls 500 --json "$OUT/latency.json" 2>&1 | quiet | grep -v "^kernel memcpy\|^kernel memset" | tail -30
timeout 60 python bench/first_batch.py --shipped-only --json "$OUT/first_batch.json" 2>&1 | tail -2
timeout 90 python -m pytest -q -p no:cacheprovider tests/test_backends.py tests/test_engine_api.py \
  tests/test_engine_exact.py tests/test_engine_modes.py tests/test_smplx_peer.py tests/test_mixed_models.py tests/test_aot.py \
  tests/test_synth_sampling.py -k "cuda and not tile_setting" 2>&1 | tail -4 | tee "$OUT/tests.txt"
timeout 200 python bench/forward.py --backend warp --batch 1,4096,16384 --precision fp32,bf16 \
  --vertex-dtype float32,float16 --min-time 0.2 --json "$OUT/forward.json" --plot "$OUT/forward.png" 2>&1 \
  | grep -v '^bench' | tail -12
elif [ "$part" = short ]; then  # what a few minutes of device time allow: CUDA tests, modes, the fit
timeout 70 python -m pytest -q -x -p no:cacheprovider tests/test_mixed_models.py tests/test_engine_modes.py \
  tests/test_default_body.py tests/test_synth_sampling.py tests/test_fit.py -k "cuda" 2>&1 | tail -4 | tee "$OUT/tests.txt"
timeout 30 python bench/first_batch.py --shipped-only --json "$OUT/first_batch.json" 2>&1 | tail -1
timeout 45 python bench/skin_tiles.py --only 128,64,32,128 --batch 8192 --model-size smplx --vertex-dtype float32 \
  --json "$OUT/skin_tiles_smplx.json" 2>&1 | quiet | tail -4
timeout 120 python bench/fit.py --backend warp --device cuda --batch 4096 --iterations 1 2 4 \
  --smplfitter-iterations 1 --repeat 1 --json "$OUT/fit_gpu.json" 2>&1 | quiet | tail -8
elif [ "$part" = min ]; then  # the least that tells: the merged kernels on CUDA, the fit against smplfitter
timeout 80 python -m pytest -q -p no:cacheprovider tests/test_mixed_models.py tests/test_engine_modes.py \
  tests/test_backends.py tests/test_synth_sampling.py tests/test_fit.py -k "cuda" 2>&1 | tail -4 | tee "$OUT/tests.txt"
timeout 100 python bench/fit.py --backend warp --device cuda --batch 4096 --iterations 1 2 \
  --smplfitter-iterations 1 --repeat 1 --json "$OUT/fit_gpu.json" 2>&1 | quiet | tail -8
timeout 25 python bench/first_batch.py --shipped-only --json "$OUT/first_batch.json" 2>&1 | tail -1
timeout 60 python bench/latency.py --calls 300 --json "$OUT/latency.json" 2>&1 | quiet \
  | grep -v "^kernel memcpy\|^kernel memset" | tail -30
elif [ "$part" = one ]; then  # when one call is all the budget allows: the most wanted of the fit A/B, close12 and jobs
timeout 70 python -m pytest -q -p no:cacheprovider --tb=line tests/test_engine_modes.py tests/test_engine_api.py \
  tests/test_fit.py tests/test_backends.py -k "cuda or pool" 2>&1 | tail -6 | tee "$OUT/tests.txt"
timeout 50 python bench/fit.py --backend warp --device cuda --batch 4096 --iterations 1 4 --no-smplfitter \
  --repeat 2 --pool-release-threshold 0 --json "$OUT/fit_pool0.json" 2>&1 | quiet | tail -2
timeout 70 python bench/fit.py --backend warp --device cuda --batch 4096 --iterations 1 4 --no-smplfitter \
  --repeat 2 --profile --json "$OUT/fit_profile.json" 2>&1 | quiet | tail -32
timeout 60 python bench/skin_tiles.py --only 128,64,32,128 --batch 16384 --json "$OUT/skin_tiles.json" 2>&1 | quiet | tail -10
timeout 50 python bench/skin_tiles.py --only 128,64,32,128 --batch 8192 --model-size smplx \
  --json "$OUT/skin_tiles_smplx.json" 2>&1 | quiet | tail -10
timeout 50 python bench/synth.py --backend warp --count 5000000 --bbox-count 1000000 --writers 4 --profile \
  --json "$OUT/synth_h100_5m.json" 2>&1 | quiet | tail -20
timeout 100 python bench/stream.py --frames 500000 --backend warp --batch 4096 --writers 4 \
  --json "$OUT/stream_h100_f16.json" 2>&1 | quiet | tail -4
timeout 100 python bench/forward.py --backend warp --batch 1,16384 --precision fp32,bf16 \
  --vertex-dtype float32,float16 --min-time 0.1 --json "$OUT/forward.json" 2>&1 | grep -v '^bench' | tail -14
elif [ "$part" = close12 ]; then  # issue #12's remaining rows: every mode on CUDA, SMPL-X sizes, the peers
timeout 100 python -m pytest -q -p no:cacheprovider --tb=line tests/test_backends.py tests/test_engine_api.py \
  tests/test_engine_exact.py tests/test_engine_modes.py tests/test_smplx_peer.py tests/test_mixed_models.py tests/test_aot.py \
  -k "cuda and not tile_setting" 2>&1 | tail -6 | tee "$OUT/tests.txt"
timeout 70 python bench/skin_tiles.py --only 128,64,32,128 --batch 4096,16384 --json "$OUT/skin_tiles.json" 2>&1 | quiet | tail -18
timeout 70 python bench/skin_tiles.py --only 128,64,32,128 --batch 8192 --model-size smplx \
  --json "$OUT/skin_tiles_smplx.json" 2>&1 | quiet | tail -10
timeout 250 python bench/forward.py --backend warp --batch 1,256,4096,16384 --precision fp32,tf32,fp16,bf16 \
  --vertex-dtype float32,float16 --min-time 0.2 --json "$OUT/forward.json" --plot "$OUT/forward.png" 2>&1 \
  | grep -v '^bench' | tail -24
elif [ "$part" = scale1 ]; then  # issue #17's one-GPU baseline: local against --devices all, in RAM and on disk
df -h /dev/shm . | tail -2
synth() {  # synth DIR [extra args]: 10M samples, joints + joints2d + bbox, wall time
  local dir=$1; shift
  local t0; t0=$(date +%s.%N)
  timeout 150 python -m smplgpu synth -o "$dir" --count 10000000 --backend warp \
    --outputs joints joints2d bbox --writers 4 -q "$@" 2>&1 | quiet | tail -3
  echo "synth $dir $*: $(python -c "import time; print(round(time.time() - $t0, 1))") s wall"
}
synth /dev/shm/s-local && synth /dev/shm/s-devices --devices all
diff -r -q -x manifest.jsonl -x .smplgpu-locks /dev/shm/s-local /dev/shm/s-devices && echo "synth: --devices all byte-identical"
rm -rf /dev/shm/s-devices && synth "$PWD/s-disk" --devices all && rm -rf /dev/shm/s-local "$PWD/s-disk"
timeout 200 python bench/scale_out.py --frames 300000 --backend warp --batch 4096 --devices all --runs local,devices \
  --workdir /dev/shm/scale --json "$OUT/scale_out_h100_shm.json" 2>&1 | quiet | tail -4
rm -rf /dev/shm/scale
elif [ "$part" = fit ] || [ "$part" = fitbench ]; then  # issue #14: the fit's CUDA tests (fitbench: not), the upload, against smplfitter with the profile
[ "$part" = fit ] && timeout 120 python -m pytest -q -p no:cacheprovider tests/test_fit.py tests/test_warp_upload.py -k "cuda" 2>&1 \
  | tail -6 | tee "$OUT/tests_fit.txt"
timeout 60 python bench/upload.py --frames 4096 --threads 4 8 --json "$OUT/upload.json" 2>&1 | quiet | tail -8
timeout 300 python bench/fit.py --backend warp --device cuda --batch 4096 --iterations 0 1 2 4 \
  --smplfitter-iterations 1 3 --repeat 2 --profile --json "$OUT/fit_gpu.json" --plot "$OUT/fit_gpu.png" 2>&1 \
  | quiet | grep -v "^  host\|^  device" | tail -40
elif [ "$part" = jobs ]; then  # issue #13: the cache job against the disk, synth on the device
timeout 160 python bench/stream.py --frames 1000000 --backend warp --batch 4096 --writers 4 \
  --json "$OUT/stream_h100_f16.json" 2>&1 | quiet | tail -4
timeout 80 python bench/stream.py --frames 300000 --backend warp --batch 4096 --format pc2 --dtype float32 \
  --writers 4 --json "$OUT/stream_h100_pc2.json" 2>&1 | quiet | tail -4
timeout 100 python bench/synth.py --backend warp --count 5000000 --bbox-count 1000000 --writers 4 --profile \
  --json "$OUT/synth_h100.json" 2>&1 | quiet | tail -20
elif [ "$part" = house ]; then  # issue #29: the one-house refactor on CUDA (contexts, the engine lock, the Fitter), then speed against its earlier rows
timeout 200 python -m pytest -q -p no:cacheprovider --tb=short tests/test_backends.py tests/test_engine_api.py \
  tests/test_engine_exact.py tests/test_engine_modes.py tests/test_mixed_models.py tests/test_aot.py tests/test_synth_sampling.py \
  tests/test_fit.py tests/test_warp_upload.py tests/test_engine_threads.py tests/test_contexts.py \
  -k "cuda and not tile_setting" 2>&1 | tail -12 | tee "$OUT/tests_house.txt"
timeout 100 python bench/forward.py --backend warp --batch 1,16384 --precision fp32,bf16 --vertex-dtype float32 \
  --min-time 0.2 --json "$OUT/forward_house.json" 2>&1 | grep -v '^bench' | tail -10
timeout 120 python bench/fit.py --backend warp --device cuda --batch 4096 --iterations 1 2 --no-smplfitter \
  --repeat 2 --json "$OUT/fit_house.json" 2>&1 | quiet | tail -6
elif [ "$part" = peers ]; then  # issue #31 part 1: peers as their experts run them (compiled dynamic=False, CUDA graphs; smplfitter beta_regularizer 0, shape per sequence), three models
for model in synthetic smooth free; do
  PYTHONPATH=$PYTHONPATH:$PWD/tests timeout 110 python bench/fit.py --model "$model" --backend warp --device cuda \
    --batch 4096 --iterations 1 2 4 --smplfitter-iterations 1 3 6 10 --repeat 1 --json "$OUT/fit_peers_$model.json" \
    --plot-rates "$OUT/fit_peers_$model.png" 2>&1 | quiet | tail -12
done
timeout 240 python bench/forward.py --backend warp --batch 1,256,16384 --precision fp32,bf16 --vertex-dtype float32 \
  --min-time 0.2 --json "$OUT/forward_peers.json" --plot "$OUT/forward_peers.png" 2>&1 | grep -v '^bench' | tail -16
elif [ "$part" = train ]; then  # issue #15 at the paper's sizes, the model step's data term on the GPU
timeout 560 python bench/train.py --verts 6890 --subjects 40 --poses 45 --shapes 3800 --iterations 4 --lambda-p 2.5 --lambda-w 0.1 \
  --backend warp --device cuda --json "$OUT/train_h100.json" --pictures "$OUT/train_h100_pictures" 2>&1 \
  | quiet | tail -20
else
timeout 240 python bench/first_batch.py --json "$OUT/first_batch.json" 2>&1 | tail -3
timeout 240 python bench/forward.py --backend warp --batch 1,256,4096,16384 --precision fp32,tf32,fp16,bf16 \
  --vertex-dtype float32,float16 --min-time 0.2 --json "$OUT/forward.json" --plot "$OUT/forward.png" 2>&1 \
  | grep -v '^bench' | tail -20
fi
