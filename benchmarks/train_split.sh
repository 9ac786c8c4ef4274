#!/usr/bin/env bash
# One device call (up to 10 min): the 7B-shaped train step (8 LLM layers, batch $BATCH,
# default 32) with the bridge config's defaults and the PyTorch references, one process each,
# same card (compare.py). Rows, in order of value: ~6 fit in one call.
#  jax_defaults        the bridge config as it is: remat `dots_attention_norms`, the automatic
#                      bf16 kernel shadow, pruned last layer, every scan unrolled, Adam's first
#                      moment in bf16; profiled. Session 25 (H200, the same settings as
#                      overrides): 276.9 ms pipelined at batch 32 (59.9% MFU), 512.9 at
#                      BATCH=64 (63.3%, 1.09x torch.compile, 1.63x eager + ckpt); compiles in
#                      ~4-5 min on the card;
#  torch_compile_regional  (H200 only, TORCH_NOCKPT=1) torch.compile without checkpointing;
#  torch_eager_ckpt    CogACT's setting, the 1.5x target's reference (same call, same card);
#  jax_defaults_nocmdbuf  the first row with no CUDA graphs (command buffers off): no per-step
#                      graph update on the host, each kernel launched instead. Session 25,
#                      BATCH=64: 522.8 ms synced, 516.3 pipelined;
#  torch_compile_regional_ckpt  the torch.compile reference that fits an 80 GB card;
#  jax_rolled          every scan kept (model.scan_unroll=false; session 24: 304.7 / 344.1);
#  jax_mu_fp32         Adam's first moment in float32, the paper's optimizer state;
#  jax_dots            remat `dots`, no pruning: session 10's best (375.8 ms synced, 349.4
#                      busy on an H100).
#   OUT=/tmp/out [BATCH=64] bash benchmarks/train_split.sh
set -u
OUT=${OUT:-/tmp/train_split}
mkdir -p "$OUT"
C="--config=bridge --config.model.llm.depth=8 --batch ${BATCH:-32} --steps 20 --warmup 2"
EXTRA=()
if [ "${TORCH_NOCKPT:-0}" = 1 ]; then
  EXTRA=(--run "torch_compile_regional=torch:--mode compile_regional")
fi
python3 benchmarks/compare.py --env-check --log "$OUT/log.txt" --json "$OUT/results.json" \
  --deadline "${DEADLINE:-560}" --timeout 300 --common "$C" \
  --run "jax_defaults=jax:--profile=/tmp/tp" \
  "${EXTRA[@]}" \
  --run "torch_eager_ckpt=torch:--mode eager_ckpt" \
  --run "jax_defaults_nocmdbuf=jax:XLA_FLAGS+=--xla_gpu_enable_command_buffer=" \
  --run "torch_compile_regional_ckpt=torch:--mode compile_regional_ckpt" \
  --run "jax_rolled=jax:--config.model.scan_unroll=false" \
  --run "jax_mu_fp32=jax:--config.optim.mu_dtype=" \
  --run "jax_dots=jax:--config.model.remat=dots --config.model.scan_unroll=false --config.model.llm.prune_last_layer=false"
