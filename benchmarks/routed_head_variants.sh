#!/usr/bin/env bash
# Issue 7, one device call (~6 min on an H100): the 7B policy at batch 1 with the routed head
# run as a lax.cond over the two heads' programs (routed_head=cond) or as one straight-line
# program on the routed head's weights (routed_head=select), and cond with XLA command buffers
# (CUDA graphs) allowed inside conditionals. Each row's JSON lands in $OUT when its run ends.
#   OUT=/tmp/out bash benchmarks/routed_head_variants.sh
set -u
OUT=${OUT:-/tmp/routed_head_variants}
mkdir -p "$OUT"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv 2>/dev/null
I="timeout 150 python3 benchmarks/inference_latency.py --configs=bridge --batch-sizes=1 --iters=30 --unroll=on"
S=--config.model.routed_head=select
$I --out="$OUT/inf_cond.json" --config.model.routed_head=cond 2>&1 | tail -3
$I --out="$OUT/inf_select.json" $S 2>&1 | tail -3
$I --out="$OUT/inf_select_fused.json" $S --config.model.head.fused_qkv=true 2>&1 | tail -3
XLA_FLAGS=--xla_gpu_enable_command_buffer=+CONDITIONAL $I --out="$OUT/inf_cond_cmdbuf.json" \
  --config.model.routed_head=cond 2>&1 | tail -3
