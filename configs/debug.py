"""Tiny widths: a sharded train step runs on CPU in seconds. Used by tests and the README."""

from damvla_jax import config as cfg


def get_config():
  c = cfg.base_config()
  c.name = "debug"
  c.batch_size = 8
  c.num_steps = 200
  c.log_every = 10
  c.checkpoint_every = 100
  m = c.model
  m.image_size = 56  # 4x4 patches of 14 px
  m.dino.update(width=32, depth=3, heads=2, mlp_dim=64)
  m.siglip.update(width=48, depth=3, heads=2, mlp_dim=96)
  m.projector_hidden = (96, 64)
  m.llm.update(vocab_size=1024, width=64, depth=3, heads=4, kv_heads=2, mlp_dim=160)
  m.head.update(width=32, depth=2, heads=2)
  m.diffusion.repeated_steps = 2
  m.dtype = "float32"
  m.remat = "none"
  c.data.max_text_len = 32
  c.data.shuffle_buffer = 256
  c.optim.lr = 1e-3
  return c
