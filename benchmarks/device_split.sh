#!/usr/bin/env bash
# One device call (up to 10 min): the 7B policy at batch 1. One process initialises the params
# once and times every row with them (inference_latency --variant): each row then costs its
# compile (~40-60 s on an H100) instead of an init plus a compile. Every row logs its stages to
# stderr and lands in $OUT/inf.json as soon as it is timed, so a cut-off call keeps what finished.
# Every row runs the accelerator program (inference.layout.program_for: unrolled, staged, packed, the text
# field cut per call to a multiple of 16 LLM positions). Rows, in order:
#  base     the defaults, profiled (every row is). With BASE_ARGS= (empty) the router program
#           (towers + LLM layers 1-2) and the whole VLM (every LLM layer) are timed and
#           profiled too (~60-80 s more);
#  fp8      --quantize=fp8: the LLM's projections as FP8 GEMMs (gate/up and q/k/v fused at
#           load). On an H200 the staged, packed fp8 program with a 46-token field took
#           13.84 ms against 15.38 in bf16 (docs/benchmarks.md, session 24);
#  cublaslt GEMMs through cuBLASLt (xla_gpu_enable_cublaslt, off by default), whose epilogues
#           take a bias and tanh-GELU: one elementwise kernel fewer per DiT and SigLIP MLP;
#  xla      XLA attention instead of cuDNN's, for the same-process difference;
#  exhaustive  xla_gpu_exhaustive_tiling_search: the Triton GEMM autotuner tries every tile
#           and split-K config instead of its short list (a longer compile).
#   OUT=/tmp/out bash benchmarks/device_split.sh
set -u
OUT=${OUT:-/tmp/device_split}
mkdir -p "$OUT"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv 2>/dev/null
timeout "${LIMIT:-570}" python3 benchmarks/inference_latency.py --configs=bridge --batch-sizes=1 \
  --iters=20 --profile=/tmp/prof --out="$OUT/inf.json" ${BASE_ARGS---policy-only} \
  --variant "fp8=--policy-only --quantize=fp8" \
  --variant "cublaslt=--policy-only --compiler-option=xla_gpu_enable_cublaslt=true" \
  --variant "xla=--policy-only --config.model.attention=xla" \
  --variant "exhaustive=--policy-only --compiler-option=xla_gpu_exhaustive_tiling_search=true" \
  2>&1 | grep -v '^{' | tail -40
