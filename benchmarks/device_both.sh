#!/usr/bin/env bash
# Issues 7 and 8 in one device call (up to 10 min), for sessions where machines are scarce:
# the rows of device_split.sh and train_split.sh that test the newest levers, each against a
# same-call baseline. Part 1 (inference, batch 1, bridge 7B, unrolled, policy program only):
#  base      fused q/k/v in the heads, towers and LLM (the unrolled default since session 11);
#  staged_pack  Policy(staged=True, pack_args=True): four programs dispatched back to back,
#            the host preparing each while the device runs the one before;
#  fp8u_t46  the LLM's GEMMs in FP8 with the quantization kept out of the GEMM fusions
#            (model.llm.matmul=fp8_unfused) and a 46-token text field (304 positions);
#  pack      Policy(pack_args=True): 470 program arguments instead of 1,098 (last: it is
#            part of staged_pack).
# Before part 1, benchmarks/dispatch_overhead.py (~5 s): the host cost per program argument on
# the GPU client, which is what pack_args saves (0.4-0.55 us on the dev machine's CPU client).
# Part 2 (train step, 7B-shaped with 8 LLM layers, batch 32), with what is left of the call:
#  jax_dots, jax_dots_cast_once (model.cast_kernels_once). The unrolled step compiles too long
#  for what is left here: train_split.sh has it.
#   OUT=/tmp/out bash benchmarks/device_both.sh
set -u
OUT=${OUT:-/tmp/device_both}
TOTAL=${TOTAL:-575}
mkdir -p "$OUT"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv 2>/dev/null
timeout 60 python3 benchmarks/dispatch_overhead.py --json "$OUT/dispatch.json" 2>&1 | tail -8
timeout "${INF_LIMIT:-280}" python3 benchmarks/inference_latency.py --configs=bridge \
  --batch-sizes=1 --iters=20 --unroll=on --policy-only --out="$OUT/inf.json" \
  --variant "staged_pack=--policy-only --staged --pack-args" \
  --variant "fp8u_t46=--policy-only --config.model.llm.matmul=fp8_unfused --text-buckets=46" \
  --variant "pack=--policy-only --pack-args" \
  2>&1 | grep -v '^{' | tail -12
C="--config=bridge --config.model.llm.depth=8 --batch 32 --steps 20 --warmup 2"
python3 benchmarks/compare.py --log "$OUT/log.txt" --json "$OUT/results.json" \
  --deadline "$((TOTAL - SECONDS))" --timeout 200 --common "$C" \
  --run "jax_dots=jax:--config.model.remat=dots" \
  --run "jax_dots_cast_once=jax:--config.model.remat=dots --config.model.cast_kernels_once=true" \
  2>&1 | tail -12
