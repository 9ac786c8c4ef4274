"""The paper's model and recipe on BridgeData V2 (SPEC §1.8):
DINOv2-L/14-reg4 + SigLIP-So400m/14 + LLaMA-2-7B + 2 x DiT-B, AdamW 2e-5, batch 256.

The train step is lowered the fastest way measured (docs/training.md, "Speed on one GPU"):
remat `dots_attention_norms` and every layer scan unrolled; with bf16 compute the optimizer
state holds the bf16 layer kernels (automatic). Adam's first moment is bf16, a departure from
the paper's float32 optimizer state (docs/training.md)."""

from damvla_jax import config as cfg


def get_config():
  c = cfg.base_config()
  c.name = "bridge"
  c.num_steps = 135_000
  c.batch_size = 256
  c.checkpoint_every = 5000
  c.log_every = 50
  c.mesh.update(data=1, fsdp=-1, tensor=1)
  c.model.remat = "dots_attention_norms"
  c.model.scan_unroll = True
  c.optim.mu_dtype = "bfloat16"
  c.data.name = "bridge"
  c.data.data_dir = "~/tensorflow_datasets"
  c.data.shuffle_buffer = 100_000
  return c
