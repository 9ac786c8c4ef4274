#!/usr/bin/env bash
# Issue 7, one device call (up to 10 min). One process initialises the 7B params once and
# times every row with them (inference_latency --variant): each row then costs its compile
# (~40-60 s on an H100) instead of an init plus a compile. Every row logs its stages to stderr
# and lands in $OUT/inf.json as soon as it is timed, so a cut-off call keeps what finished.
# Rows, in the order of the --variant lines below (docs/benchmarks.md, sessions 10-11 and 24,
# for what each row measured; session 24, H200: base 17.62 ms, staged_pack_fp8_t46 13.84,
# staged_pack 15.38, fp8_t46 15.51, fp8u_t46 16.64, staged alone 22.37, so it is gone):
#  base     the policy at batch 1, unrolled (q/k/v fused in the heads, towers and LLM since
#           session 11), profiled (every row is). With BASE_ARGS= (empty) the router program
#           (towers + LLM layers 1-2) and the whole VLM (every LLM layer) are timed and
#           profiled too (~60-80 s more; session 10 has that split). cuDNN attention (the default since
#           session 10: 21.8 ms against XLA attention's 23.6);
#  staged_pack_fp8_t46  the fastest measured: staged + packed programs, fp8 LLM GEMMs (fused at
#           load) and a 46-token text field (issue 7's goal, 13.84 ms on the H200);
#  staged_pack  Policy(staged=True, pack_args=True): four programs dispatched back to back
#           (DINOv2; SigLIP + projector; LLM + router; the routed head), so the host prepares
#           each one's arguments while the device runs the one before, each packed;
#  fp8_t46  the LLM's projections as FP8 GEMMs (model.llm.matmul=fp8; gate/up and q/k/v fused
#           at load, so XLA's dot merger concatenates no fp8 weights per call) and a 46-token
#           text field (304 LLM positions, a multiple of 16: the FP8 GEMM needs no pad of its
#           input and slice of its output);
#  pack     Policy(pack_args=True): the 630 small leaves (biases, norms, layer scales) as two
#           buffers, 470 program arguments instead of 1,098 (the host prepares each one per
#           call: ~2.5 ms before the graph launch in session 10);
#  cublaslt GEMMs through cuBLASLt (xla_gpu_enable_cublaslt, off by default), whose epilogues
#           take a bias and tanh-GELU: one elementwise kernel fewer per DiT and SigLIP MLP;
#  fp8      fp8 with the 48-token field (session 10: GEMMs -1.7 ms, quantization +1.8 ms);
#  xla      XLA attention (the old default), for the same-process difference;
#  exhaustive  xla_gpu_exhaustive_tiling_search: the Triton GEMM autotuner tries every tile
#           and split-K config instead of its short list (a longer compile). It changes only
#           the GEMMs XLA gives Triton: in the LLM, the down projection (62 us a layer against
#           42.8 for gate, the same FLOPs, on cuBLAS). At batch 1 its M = 306 rows take three
#           128-row tiles (384 rows, 20% of them padding) and its N = 4096 columns 32: 96 tiles
#           for 132 SMs, under one wave. A 64-row tile or split-K may fill the card better.
#   OUT=/tmp/out bash benchmarks/device_split.sh
set -u
OUT=${OUT:-/tmp/device_split}
mkdir -p "$OUT"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv 2>/dev/null
timeout "${LIMIT:-570}" python3 benchmarks/inference_latency.py --configs=bridge --batch-sizes=1 \
  --iters=20 --unroll=on --profile=/tmp/prof --out="$OUT/inf.json" ${BASE_ARGS---policy-only} \
  --variant "staged_pack_fp8_t46=--policy-only --staged --pack-args --config.model.llm.matmul=fp8 --text-buckets=46" \
  --variant "staged_pack=--policy-only --staged --pack-args" \
  --variant "fp8_t46=--policy-only --config.model.llm.matmul=fp8 --text-buckets=46" \
  --variant "pack=--policy-only --pack-args" \
  --variant "cublaslt=--policy-only --compiler-option=xla_gpu_enable_cublaslt=true" \
  --variant "fp8=--policy-only --config.model.llm.matmul=fp8" \
  --variant "xla=--policy-only --config.model.attention=xla" \
  --variant "exhaustive=--policy-only --compiler-option=xla_gpu_exhaustive_tiling_search=true" \
  2>&1 | grep -v '^{' | tail -40
