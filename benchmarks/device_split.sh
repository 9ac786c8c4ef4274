#!/usr/bin/env bash
# Issue 7, one device call (up to 10 min on an H100; each row lands in $OUT as its run ends,
# so a cut-off call still returns the rows before it): where the 7B policy's device time
# goes, and the levers session 7's profile points at (docs/benchmarks.md, session 7).
#  1. the policy at batch 1 profiled, and the VLM + router program alone profiled
#     (profile_vlm: the difference is the head inside the policy);
#  2. the policy with cuDNN attention (the LLM's ~60 us of XLA attention per layer);
#  3. the policy with large GEMMs kept on cuBLAS (the LLM's down projection is a Triton
#     fusion at ~450 TFLOP/s);
#  4. the head's DDIM loop alone profiled, fp32 weights (as the policy keeps its heads);
#  5. model.scan_unroll: stacked params (115 program arguments instead of 1,454), every scan
#     unrolled: the host's ~2.7 ms of argument handling. Its first try printed nothing within
#     180 s, so it runs last.
#   OUT=/tmp/out bash benchmarks/device_split.sh
set -u
OUT=${OUT:-/tmp/device_split}
mkdir -p "$OUT"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv 2>/dev/null
I="python3 benchmarks/inference_latency.py --configs=bridge --batch-sizes=1 --iters=20"
timeout 190 $I --unroll=on --out="$OUT/inf_profile.json" --profile=/tmp/prof 2>&1 | tail -3
timeout 120 $I --unroll=on --config.model.attention=cudnn --out="$OUT/inf_cudnn.json" 2>&1 | tail -3
timeout 120 env XLA_FLAGS=--xla_gpu_enable_triton_gemm=false $I --unroll=on \
  --out="$OUT/inf_no_triton_gemm.json" 2>&1 | tail -3
timeout 95 python3 benchmarks/head_latency.py --configs=bridge --unroll=on --iters=20 \
  --param-dtypes=float32 --profile=/tmp/prof_head --out="$OUT/head_profile.json" 2>&1 | grep -v "^{"
timeout 200 $I --unroll=off --config.model.scan_unroll=true --config.model.diffusion.ddim_unroll=true \
  --out="$OUT/inf_scan_unroll.json" --profile=/tmp/prof_su 2>&1 | tail -3
