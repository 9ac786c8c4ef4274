#!/usr/bin/env bash
# Issue 8, one device call (up to 10 min): the 7B-shaped train step (8 LLM layers, batch
# $BATCH, default 32) in JAX variants and the PyTorch references, one process each, same card
# (compare.py). Rows, in order of value: ~6 fit in one call.
#  jax_unroll_mubf16   remat `dots_attention_norms`, kernel shadow, pruned last layer (slice),
#                      every scan unrolled (model.scan_unroll: towers, LLM, heads), Adam's first
#                      moment in bf16 (optim.mu_dtype): profiled. Session 25 (H200): 276.9 ms
#                      pipelined at batch 32 (59.9% MFU), 512.9 at BATCH=64 (63.3%, 1.09x
#                      torch.compile, 1.63x eager + ckpt); compiles in ~4-5 min on the card;
#  torch_compile_regional  (H200 only, TORCH_NOCKPT=1) torch.compile without checkpointing;
#  torch_eager_ckpt    CogACT's setting, the 1.5x target's reference (same call, same card);
#  jax_unroll_mubf16_nocmdbuf  the first row with no CUDA graphs (command buffers off): no
#                      per-step graph update on the host, each kernel launched instead.
#                      Session 25, BATCH=64: 522.8 ms synced, 516.3 pipelined;
#  torch_compile_regional_ckpt  the torch.compile reference that fits an 80 GB card;
#  jax_dan_shadow_prune every scan kept (session 24: 304.7 / 344.1);
#  jax_dots            remat `dots`, no pruning: session 10's best (375.8 ms synced, 349.4
#                      busy on an H100);
#  jax_dan_shadow      no pruning; jax_dots_cast_once / jax_dan_cast_once (sessions 10-18).
#   OUT=/tmp/out [BATCH=64] bash benchmarks/train_split.sh
set -u
OUT=${OUT:-/tmp/train_split}
mkdir -p "$OUT"
C="--config=bridge --config.model.llm.depth=8 --batch ${BATCH:-32} --steps 20 --warmup 2"
P="--config.model.llm.prune_last_layer=false"
S="--config.model.remat=dots_attention_norms --config.model.kernel_shadow=true"
A="--config.model.scan_unroll=true --config.optim.mu_dtype=bfloat16"
EXTRA=()
if [ "${TORCH_NOCKPT:-0}" = 1 ]; then
  EXTRA=(--run "torch_compile_regional=torch:--mode compile_regional")
fi
python3 benchmarks/compare.py --env-check --log "$OUT/log.txt" --json "$OUT/results.json" \
  --deadline "${DEADLINE:-560}" --timeout 300 --common "$C" \
  --run "jax_unroll_mubf16=jax:$S $A --profile=/tmp/tp" \
  "${EXTRA[@]}" \
  --run "torch_eager_ckpt=torch:--mode eager_ckpt" \
  --run "jax_unroll_mubf16_nocmdbuf=jax:$S $A XLA_FLAGS+=--xla_gpu_enable_command_buffer=" \
  --run "torch_compile_regional_ckpt=torch:--mode compile_regional_ckpt" \
  --run "jax_dan_shadow_prune=jax:$S" \
  --run "jax_dots=jax:--config.model.remat=dots $P" \
  --run "jax_dan_shadow=jax:$S $P" \
  --run "jax_dots_cast_once=jax:--config.model.remat=dots --config.model.cast_kernels_once=true $P" \
  --run "jax_dan_cast_once=jax:--config.model.remat=dots_attention_norms --config.model.cast_kernels_once=true $P"
