#!/usr/bin/env bash
# Issue 7, one device call (up to 10 min). One process initialises the 7B params once and
# times every row with them (inference_latency --variant): each row then costs its compile
# (~40 s on an H100) instead of an init plus a compile. Every row logs its stages to stderr
# and lands in $OUT/inf.json as it ends, so a cut-off call keeps what finished. Rows, in order
# (docs/benchmarks.md, session 9):
#  base     the policy at batch 1, unrolled, profiled, with the router program (towers + LLM
#           layers 1-2) and the whole VLM (every LLM layer) timed and profiled;
#  cudnn    cuDNN attention (the LLM's ~60 us of XLA attention per layer);
#  head_reduce  the heads' attention without GEMMs (model.head.attention=reduce: products and
#           sums XLA fuses, instead of 2 GEMMs + 4 transposes + softmax per layer, x 120 layers);
#  concurrent  the CUDA graph built from buffer dependencies (command_buffer_scheduling_mode
#           CONCURRENT, default LHS): independent kernels, such as the two vision towers'
#           ~5 us ones, may run side by side;
#  cublas   large GEMMs kept on cuBLAS (the LLM's down projection is a Triton fusion);
#  text32   a 32-token text field instead of 48 (290 LLM positions instead of 306);
#  all      cudnn + head_reduce + concurrent + cublas + text32;
#  stacked  Policy(stack_args=True): 115 program arguments instead of 1,454 (the host handles
#           each on every call), the layers sliced inside the program: are the slices read in
#           place or copied? Last, because its GPU compile took over 85 s in session 9 (the
#           unrolled layout's takes 42-66 s), as model.scan_unroll's did in session 7;
#  stacked_dynamic  stacked, each layer a dynamic slice at a run-time index: every layer's
#           fusions are one computation (one autotuning), if per-layer offsets are the slow part;
#  stacked_dsf  stacked, with XLA's dynamic-slice fusion (GEMMs read a slice at its offset).
#   OUT=/tmp/out bash benchmarks/device_split.sh
set -u
OUT=${OUT:-/tmp/device_split}
mkdir -p "$OUT"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv 2>/dev/null
timeout "${LIMIT:-570}" python3 benchmarks/inference_latency.py --configs=bridge --batch-sizes=1 \
  --iters=20 --unroll=on --profile=/tmp/prof --out="$OUT/inf.json" \
  --variant "cudnn=--config.model.attention=cudnn" \
  --variant "head_reduce=--policy-only --config.model.head.attention=reduce" \
  --variant "concurrent=--policy-only --compiler-option=xla_gpu_command_buffer_scheduling_mode=CONCURRENT" \
  --variant "cublas=--policy-only --compiler-option=xla_gpu_enable_triton_gemm=false" \
  --variant "text32=--policy-only --text-buckets=32" \
  --variant "all=--policy-only --config.model.attention=cudnn --config.model.head.attention=reduce --compiler-option=xla_gpu_enable_triton_gemm=false --compiler-option=xla_gpu_command_buffer_scheduling_mode=CONCURRENT --text-buckets=32" \
  --variant "stacked=--policy-only --stack-args" \
  --variant "stacked_dynamic=--policy-only --stack-args=dynamic" \
  --variant "stacked_dsf=--policy-only --stack-args --compiler-option=xla_gpu_enable_dynamic_slice_fusion=true" \
  2>&1 | grep -v '^{' | tail -40
