#!/usr/bin/env bash
# Issue 8, one device call (up to 10 min): the 7B-shaped train step (8 LLM layers, batch 32)
# in JAX variants and the PyTorch references, one process each, same card (compare.py).
# Rows, in order of value: ~5 fit in one call. "est" is the deviceless H100 estimate of busy
# time per step (benchmarks/gpu_aot.py, docs/benchmarks.md session 23; session 10 measured
# 349.4 ms busy for jax_dots, estimated 341.9), not a measurement:
#  jax_llm_unroll      remat `dots_attention_norms`, kernel shadow, pruned last layer (slice),
#                      the LLM's scan unrolled (model.llm.scan_unroll): est 298.9 ms, 56.5% MFU
#                      busy; compiles in ~2 min; profiled;
#  torch_compile_regional  (H200 only, TORCH_NOCKPT=1) torch.compile without checkpointing;
#  torch_eager_ckpt    CogACT's setting, the 1.5x target's reference (same call, same card);
#  jax_dan_shadow_prune the same as the first row with the LLM scanned: est 318.0 ms;
#  torch_compile_regional_ckpt  the torch.compile reference that fits an 80 GB card;
#  jax_llm_unroll_mubf16  the first row with Adam's first moment in bf16 (optim.mu_dtype,
#                      big_vision's option): 10.7 GB less optimizer traffic, est 295.3 ms
#                      (session 24);
#  jax_dots            remat `dots`, no pruning: session 10's best (375.8 ms synced, 349.4
#                      busy on an H100), to tie this call to it; est 341.9 ms;
#  jax_dan_shadow_prune_cond   llm.prune_tail=cond (one scan, a lax.cond in its last
#                      iteration): est 356.5 ms, its ~25 GB more copies per step;
#  jax_dan_shadow      no pruning: est 333.3 ms;
#  jax_dots_cast_once / jax_dan_cast_once  est 337.9 / 336.6 ms (sessions 10-18's levers);
#  jax_dan_shadow_prune_cmdbuf the cond row with loops and conditionals as CUDA-graph nodes
#                      (command buffer types +WHILE,+CONDITIONAL): no host sync per cond;
#  jax_scan_unroll     every scan unrolled (model.scan_unroll): est 280.4 ms (60.2% MFU busy),
#                      but a ~10 min compile on the dev CPU, so last.
# On an H200 (TORCH_NOCKPT=1) the torch.compile reference without checkpointing runs second.
#   OUT=/tmp/out bash benchmarks/train_split.sh
set -u
OUT=${OUT:-/tmp/train_split}
mkdir -p "$OUT"
C="--config=bridge --config.model.llm.depth=8 --batch 32 --steps 20 --warmup 2"
P="--config.model.llm.prune_last_layer=false"
S="--config.model.remat=dots_attention_norms --config.model.kernel_shadow=true"
EXTRA=()
if [ "${TORCH_NOCKPT:-0}" = 1 ]; then
  EXTRA=(--run "torch_compile_regional=torch:--mode compile_regional")
fi
python3 benchmarks/compare.py --env-check --log "$OUT/log.txt" --json "$OUT/results.json" \
  --deadline "${DEADLINE:-560}" --timeout 300 --common "$C" \
  --run "jax_llm_unroll=jax:$S --config.model.llm.scan_unroll=true --profile=/tmp/tp" \
  "${EXTRA[@]}" \
  --run "torch_eager_ckpt=torch:--mode eager_ckpt" \
  --run "jax_dan_shadow_prune=jax:$S" \
  --run "torch_compile_regional_ckpt=torch:--mode compile_regional_ckpt" \
  --run "jax_llm_unroll_mubf16=jax:$S --config.model.llm.scan_unroll=true --config.optim.mu_dtype=bfloat16" \
  --run "jax_dots=jax:--config.model.remat=dots $P" \
  --run "jax_dan_shadow_prune_cond=jax:$S --config.model.llm.prune_tail=cond" \
  --run "jax_dan_shadow=jax:$S $P" \
  --run "jax_dots_cast_once=jax:--config.model.remat=dots --config.model.cast_kernels_once=true $P" \
  --run "jax_dan_cast_once=jax:--config.model.remat=dots_attention_norms --config.model.cast_kernels_once=true $P" \
  --run "jax_dan_shadow_prune_cmdbuf=jax:$S --config.model.llm.prune_tail=cond XLA_FLAGS+=--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL" \
  --run "jax_scan_unroll=jax:$S --config.model.scan_unroll=true"
