"""LoRA fine-tuning on one GPU: the paper's 7B model from converted / pre-trained weights, with
low-rank adapters (rank 32, alpha 16) on the LLM's q/k/v/o and gate/up/down projections, the
DiT heads, router, projector and the two latent tokens trained in full, everything else (both
vision towers, the LLM's base weights and embedding) frozen and held once in bf16.

  python -m damvla_jax.train --config=finetune_lora --workdir=DIR \
      --config.init_from=CONVERTED_OR_CHECKPOINT_DIR \
      --config.data.data_dir=~/my_rlds --config.data.name=<registered dataset or mixture>

The optimizer state covers only what trains (0.33 B parameters of 7.6 B), and checkpoints hold
only that plus the config, whose init_from names the base: keep that directory. A policy loads
the run directly (Policy.from_checkpoint merges the adapters into the base), or merge once:
  python -m damvla_jax.lora --checkpoint=DIR --out=MERGED_DIR
Adapt the towers too with e.g.
  --config.lora.targets='^(llm|vision/(dino|siglip))/.*/(attn/(q|k|v|o)|mlp/(gate|up|down))/dense/kernel$'
The full 32-layer model fits one 80 GB card at batch 8 (docs/performance.md, the deviceless
compile); lr 1e-4 is our choice (LoRA trains at a higher rate than full fine-tuning's 2e-5), not
the paper's.
"""

from damvla_jax import config as cfg


def get_config():
  c = cfg.get_config("finetune")  # the paper's 7B model, its data and checkpoint cadence
  c.unlock()
  c.name = "finetune_lora"
  c.batch_size = 8
  c.model.remat = "dots_attention_norms"
  c.model.scan_unroll = True
  c.lora.update(rank=32, alpha=16.0)
  c.optim.update(lr=1e-4, warmup_steps=100, mu_dtype="bfloat16")
  return c
