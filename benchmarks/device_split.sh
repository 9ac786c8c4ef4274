#!/usr/bin/env bash
# Issue 7, one device call (up to 10 min; on an H100 each row takes ~80-110 s). Every run logs
# its stages to stderr and rewrites its --out file after each row, so a cut-off call still says
# where its time went. Rows, in order (docs/benchmarks.md, session 8):
#  1. the policy at batch 1, profiled, with the router program (towers + LLM layers 1-2, what
#     the router reads) and the whole VLM (every LLM layer) timed and profiled: the device-time
#     split of towers / LLM / head, measured instead of subtracted;
#  2. the policy with cuDNN attention (the LLM's ~60 us of XLA attention per layer);
#  3. the policy with large GEMMs kept on cuBLAS (the LLM's down projection is a Triton fusion);
#  4. Policy(text_buckets=(32,)): the 24-token prompt in a 32-token text field instead of 48
#     (290 LLM positions instead of 306; the same chunks, tested on CPU);
#  5. model.scan_unroll: stacked params (115 program arguments instead of 1,454), every scan
#     unrolled, against ~2.3-2.7 ms of host argument handling. Its GPU compile has never
#     finished within 180 s, so it runs last.
#   OUT=/tmp/out bash benchmarks/device_split.sh
set -u
OUT=${OUT:-/tmp/device_split}
mkdir -p "$OUT"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv 2>/dev/null
I="python3 benchmarks/inference_latency.py --configs=bridge --batch-sizes=1 --iters=20"
show() { grep -v '^{' | tail -"${1:-10}"; }
timeout 200 $I --unroll=on --out="$OUT/inf_profile.json" --profile=/tmp/prof 2>&1 | show 12
timeout 150 $I --unroll=on --config.model.attention=cudnn --out="$OUT/inf_cudnn.json" 2>&1 | show
timeout 150 env XLA_FLAGS=--xla_gpu_enable_triton_gemm=false $I --unroll=on \
  --out="$OUT/inf_no_triton_gemm.json" 2>&1 | show
timeout 150 $I --unroll=on --text-buckets=32 --out="$OUT/inf_text32.json" 2>&1 | show
timeout 200 $I --unroll=off --config.model.scan_unroll=true --config.model.diffusion.ddim_unroll=true \
  --out="$OUT/inf_scan_unroll.json" 2>&1 | show
