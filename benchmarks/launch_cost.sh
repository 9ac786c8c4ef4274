#!/usr/bin/env bash
# Issue 7, one device call (~5 min on an H100): why the head costs ~4.8 ms alone and ~14.5 ms
# inside the policy. In order of what it settles:
#  1. the 7B policy at batch 1 (cond), a new key buffer per call vs one key buffer reused
#     (median_ms vs same_inputs_median_ms), with a profile of 5 calls: kernels per call, the
#     device's idle share (launch gaps), and the host events that record / update / launch
#     command buffers (CUDA graphs);
#  2. the same with XLA's command buffers recorded once against remapped, fixed virtual
#     addresses (Policy(compiler_options=): xla_gpu_command_buffer_update_mode, the mode this jaxlib knows);
#     out_checksums must match row 1's;
#  3. the same with command buffers off: what launching every kernel alone costs;
#  4. the head loop alone, one key buffer vs a new one per call (head_latency).
# Each row's JSON lands in $OUT when its run ends.
#   OUT=/tmp/out bash benchmarks/launch_cost.sh
set -u
OUT=${OUT:-/tmp/launch_cost}
mkdir -p "$OUT"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv 2>/dev/null
MODE=$(python3 - <<'PY'
import glob, os, jaxlib
blob = b"".join(open(p, "rb").read() for p in glob.glob(os.path.join(os.path.dirname(jaxlib.__file__), "*.so")))
print(next((m for m in ("SKIP_PROFILED", "NEVER_UPDATE", "FULL_UPDATE_FREE") if m.encode() in blob), ""))
PY
)
echo "command buffer update mode picked: '${MODE}'"
I="python3 benchmarks/inference_latency.py --configs=bridge --batch-sizes=1 --iters=30"
timeout 200 $I --out="$OUT/inf_cond_profile.json" --profile=/tmp/prof 2>&1 | tail -3
[ -n "$MODE" ] && timeout 150 $I --compiler-option=xla_gpu_command_buffer_update_mode=$MODE \
  --out="$OUT/inf_cond_update_${MODE}.json" 2>&1 | tail -3
timeout 150 env XLA_FLAGS=--xla_gpu_enable_command_buffer= $I --iters=20 \
  --out="$OUT/inf_cond_nocmdbuf.json" 2>&1 | tail -3
timeout 120 python3 benchmarks/head_latency.py --configs=bridge --unroll=on --iters=30 \
  --param-dtypes=bfloat16 --out="$OUT/head_fresh_key.json" 2>&1 | grep -v "^{"
