#!/usr/bin/env bash
# Issue 7, one device call (~5 min on an H100): why the head costs ~4.8 ms alone and ~14.5 ms
# inside the policy. In order of what it settles:
#  1. the head loop alone, one key buffer every call vs a new one per call (head_latency's
#     ddim_ms vs ddim_fresh_key_ms): are command buffers (CUDA graphs) re-recorded when an
#     input buffer moves?
#  2. the 7B policy at batch 1 (cond), fresh keys vs one key (same_inputs_median_ms), with a
#     profile of 5 calls: kernels per call, device idle share (launch gaps), and the host
#     events that record / update / launch command buffers;
#  3. the same policy with command buffers off: what launching every kernel alone costs.
# Each row's JSON lands in $OUT when its run ends.
#   OUT=/tmp/out bash benchmarks/launch_cost.sh
set -u
OUT=${OUT:-/tmp/launch_cost}
mkdir -p "$OUT"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv 2>/dev/null
timeout 150 python3 benchmarks/head_latency.py --configs=bridge --unroll=on --iters=30 \
  --param-dtypes=bfloat16 --out="$OUT/head_fresh_key.json" 2>&1 | grep -v "^{"
I="python3 benchmarks/inference_latency.py --configs=bridge --batch-sizes=1 --iters=30 --unroll=on"
timeout 200 $I --out="$OUT/inf_cond_profile.json" --profile=/tmp/prof 2>&1 | tail -3
timeout 150 env XLA_FLAGS=--xla_gpu_enable_command_buffer= $I --iters=20 \
  --out="$OUT/inf_cond_nocmdbuf.json" 2>&1 | tail -3
