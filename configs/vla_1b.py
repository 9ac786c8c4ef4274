"""A ~1.5B-parameter model for single-GPU work: DINOv2-B-reg + SigLIP-B + 1B LLaMA + 2 x DiT-S.

The train step is lowered as bridge's (docs/training.md, "Speed on one GPU"): remat
`dots_attention_norms`, every layer scan unrolled, Adam's first moment in bf16."""

from damvla_jax import config as cfg


def get_config():
  c = cfg.base_config()
  c.name = "vla_1b"
  c.batch_size = 32
  c.model.dino = cfg.vit_dinov2_reg("B")
  c.model.siglip = cfg.vit_siglip("B")
  c.model.projector_hidden = (4096, 2048)
  c.model.llm = cfg.llama("1B")
  c.model.head = cfg.dit("S")
  c.model.remat = "dots_attention_norms"
  c.model.scan_unroll = True
  c.optim.mu_dtype = "bfloat16"
  c.data.name = "bridge"
  return c
