#!/usr/bin/env bash
# Issue 7, one device call (~7 min on an H100), in order of what it settles:
#  1. the head loop alone with the same key buffer every call vs a new one per call
#     (head_latency's ddim_ms vs ddim_fresh_key_ms): are XLA's command buffers (CUDA graphs)
#     re-recorded when an input buffer moves?
#  2. the 7B policy at batch 1, routed_head=cond and =select, each also timed with one key
#     buffer for every call (same_inputs_median_ms);
#  3. cond with command buffers allowed inside conditionals.
# Each row's JSON lands in $OUT when its run ends.
#   OUT=/tmp/out bash benchmarks/routed_head_variants.sh
set -u
OUT=${OUT:-/tmp/routed_head_variants}
mkdir -p "$OUT"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv 2>/dev/null
timeout 120 python3 benchmarks/head_latency.py --configs=bridge --unroll=on --iters=50 \
  --param-dtypes=bfloat16 --out="$OUT/head_fresh_key.json" 2>&1 | grep -v "^{"
I="timeout 170 python3 benchmarks/inference_latency.py --configs=bridge --batch-sizes=1 --iters=30 --unroll=on"
$I --out="$OUT/inf_cond.json" --config.model.routed_head=cond 2>&1 | tail -3
$I --out="$OUT/inf_select.json" --config.model.routed_head=select 2>&1 | tail -3
XLA_FLAGS=--xla_gpu_enable_command_buffer=+CONDITIONAL $I --out="$OUT/inf_cond_cmdbuf.json" \
  --config.model.routed_head=cond 2>&1 | tail -3
