"""The analytic FLOP counter (damvla_jax/flops.py) against a hand count and the
dot_general FLOPs of the traced debug-config train forward / backward."""

import jax
import flax.linen as nn

from damvla_jax import batch as B, config as C, flops, losses
from damvla_jax.model import damvla


def test_hand_count_of_the_debug_dino_tower():
  cfg = C.get_config("debug")
  # 56 px / 14 = 16 patches, CLS + 4 registers -> 21 tokens; 3 blocks, features from block 2.
  b, n, t, d, f = 3, 16, 21, 32, 64
  patch = 2 * n * (14 * 14 * 3) * d
  per_block = 2 * t * 4 * d * d + 2 * t * 2 * d * f + 4 * t * t * d  # q k v o + mlp + QK^T, AV
  assert flops.vit_flops(cfg.model.dino, cfg.model, b) == b * (patch + 2 * per_block)


def test_hand_count_of_a_causal_gqa_llm_block():
  # LLaMA block, width 64, 4 heads of 16, 2 kv heads, SwiGLU 160, 10 tokens.
  got = flops.block_flops(10, width=64, heads=4, kv_heads=2, mlp_dim=160, mlp="swiglu", causal=True)
  assert got["proj"] == 2 * 10 * 64 * 16 * (4 + 2 + 2 + 4)
  assert got["mlp"] == 2 * 10 * 64 * 160 * 3
  assert got["attn"] == 4 * 10 * 10 * 4 * 16 / 2  # causal: the half a flash kernel computes
  full = flops.block_flops(10, width=64, heads=4, kv_heads=2, mlp_dim=160, mlp="swiglu",
                           causal=True, causal_full=True)
  assert full["attn"] == 2 * got["attn"]


def test_bridge_sequence_and_a_7b_layer():
  cfg = C.get_config("bridge")
  assert flops.llm_sequence_length(cfg) == 1 + 256 + 47 + 2
  # PaLM's 6N per token for one LLaMA-7B layer: 6 * (4 * 4096^2 + 3 * 4096 * 11008).
  per = flops.block_flops(1, width=4096, heads=32, kv_heads=32, mlp_dim=11008, mlp="swiglu", causal=True)
  assert 3 * (per["proj"] + per["mlp"]) == 6 * (4 * 4096 ** 2 + 3 * 4096 * 11008)


def _abstract_inputs(cfg, batch_size):
  model = damvla.build_model(cfg)
  params = jax.eval_shape(
      lambda r: nn.meta.unbox(model.init(r, *damvla.init_inputs(cfg, 1))["params"]), jax.random.key(0))
  batch = {k: jax.ShapeDtypeStruct(v.shape, v.dtype) for k, v in B.batch_spec(cfg, batch_size).items()}
  return model, params, batch


def test_analytic_forward_matches_the_traced_train_forward():
  """Every dot_general of compute_loss on the debug config (xla attention: causal masking
  computes the full square, hence causal_full) is what the counter says, to the FLOP."""
  cfg = C.load_config("debug", ["--config.model.attention=xla"])
  bsz = 4
  model, params, batch = _abstract_inputs(cfg, bsz)
  loss = lambda p, b: losses.compute_loss(model, p, b, jax.random.key(1), cfg)[0]
  traced = flops.jaxpr_matmul_flops(loss, params, batch)
  analytic = flops.forward_flops(cfg, bsz, causal_full=True)
  assert traced == analytic["total"], (traced, analytic)


def test_train_step_is_about_three_forwards_and_ablations_drop_a_head():
  cfg = C.load_config("debug", ["--config.model.attention=xla", "--config.model.remat=none"])
  bsz = 2
  model, params, batch = _abstract_inputs(cfg, bsz)
  grad = jax.grad(lambda p, b: losses.compute_loss(model, p, b, jax.random.key(1), cfg)[0])
  traced = flops.jaxpr_matmul_flops(grad, params, batch)
  fwd = flops.forward_flops(cfg, bsz, causal_full=True)["total"]
  # Backward skips the input gradients of the first layers (pixels, noisy actions, time
  # embedding), so it is a little under 2x forward.
  assert 2.85 * fwd < traced <= 3.0 * fwd, traced / fwd
  assert flops.train_step_flops(cfg, bsz) == 3 * flops.forward_flops(cfg, bsz)["total"]

  single = C.load_config("debug", ["--config.ablation.dam=false"])
  parts = flops.forward_flops(single, bsz)
  assert "head/action" in parts and "head/arm" not in parts and "router" not in parts


def test_remat_does_not_change_the_model_flops_but_adds_hardware_flops():
  cfg = C.load_config("debug", ["--config.model.attention=xla", "--config.model.remat=nothing_saveable"])
  bsz = 2
  model, params, batch = _abstract_inputs(cfg, bsz)
  grad = jax.grad(lambda p, b: losses.compute_loss(model, p, b, jax.random.key(1), cfg)[0])
  traced = flops.jaxpr_matmul_flops(grad, params, batch)
  fwd = flops.forward_flops(cfg, bsz, causal_full=True)["total"]
  assert traced > 3.0 * fwd  # the towers and the LLM run their forward twice


def test_a_pruned_block_counts_its_rows_queries_and_every_key():
  # llm.prune_last_layer: q/o and the MLP on 2 rows, k/v on all 10 tokens, 2 x 10 logits.
  got = flops.block_flops(10, width=64, heads=4, kv_heads=2, mlp_dim=160, mlp="swiglu",
                          causal=True, query_rows=2)
  assert got["proj"] == 2 * 64 * 16 * (4 * 2 + 2 * 10 + 2 * 10 + 4 * 2)
  assert got["mlp"] == 2 * 2 * 64 * 160 * 3
  assert got["attn"] == 4 * 2 * 10 * 4 * 16


def test_pruning_the_last_llm_layer_saves_what_the_counter_says():
  """The traced forward with and without llm.prune_last_layer matches the analytic count to
  the FLOP both ways; at the benchmark's 7B width and 8 layers the pruned step is ~7% lighter."""
  bsz = 2
  for prune in (True, False):
    cfg = C.load_config("debug", ["--config.model.attention=xla", f"--config.model.llm.prune_last_layer={prune}"])
    model, params, batch = _abstract_inputs(cfg, bsz)
    loss = lambda p, b: losses.compute_loss(model, p, b, jax.random.key(1), cfg)[0]
    assert flops.jaxpr_matmul_flops(loss, params, batch) == flops.forward_flops(cfg, bsz, causal_full=True)["total"]
  bench = lambda prune: C.load_config("bridge", ["--config.model.llm.depth=8",
                                                 f"--config.model.llm.prune_last_layer={prune}"])
  saved = 1 - flops.train_step_flops(bench(True), 32) / flops.train_step_flops(bench(False), 32)
  assert 0.06 < saved < 0.08, saved
