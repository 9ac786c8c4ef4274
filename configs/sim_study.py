"""The simulation study (issue 10; docs/results.md): a small DAM-VLA trained from scratch on
the MJX demonstrations on one GPU, then evaluated on the four tasks. One 10-minute GPU
command records the data and trains + evaluates the headline pair (full DAM-VLA and the
single-head baseline) for a seed or two; `python -m damvla_jax.study --config=sim_study`
resumes from its results file for the rest (docs/results.md).

Differences from `sim` (the CPU-sized README job): 128 demonstrations per task rendered at the
model's image size (112 px, so training and evaluation see the same renders), 7 px patches
(16 x 16 tokens per tower), wider towers / LLM / heads, bf16, frames decoded once into memory
(data.in_memory).

Patches: session 4 (docs/results.md) measured 7 px against the 14 px of sessions 2-3 (8 x 8
tokens, ~8 cm of table per patch) with everything else equal: average success rose from 6.4%
to 18.6% (DAM-VLA) and from 5.5% to 18.9% (single head). To rerun the 14 px study, add
--config.model.dino.patch_size=14 --config.model.siglip.patch_size=14.
"""

from damvla_jax import config as cfg


def get_config():
  c = cfg.get_config("sim")
  c.unlock()
  c.name = "sim_study"
  # 6000 x 256 = 1.5M samples, ~90 passes over the 16.8k frames (session 2 ran 3000 x 128,
  # 23 passes, and its loss was still falling: docs/results.md).
  c.num_steps = 6000
  c.batch_size = 256
  c.log_every = 500
  c.checkpoint_every = 6000
  c.keep_checkpoints = 1
  c.eval_episodes = 64
  c.eval_max_steps = 120  # SIMPLER WidowX episode length

  m = c.model
  m.image_size = 112
  m.dino.update(width=128, depth=4, heads=4, mlp_dim=512, patch_size=7)
  m.siglip.update(width=128, depth=4, heads=4, mlp_dim=512, patch_size=7)
  m.projector_hidden = (512, 256)
  m.llm.update(vocab_size=1024, width=256, depth=4, heads=4, kv_heads=2, mlp_dim=688)
  m.head.update(width=128, depth=4, heads=4)
  m.diffusion.repeated_steps = 4
  m.dtype = "bfloat16"
  m.remat = "none"

  d = c.data
  d.data_dir = "~/.cache/damvla_jax/datasets/sim_study"
  d.mjx_episodes_per_task = 128
  d.mjx_image_size = 112
  d.mjx_record_batch = 256
  d.in_memory = True
  d.augment = False  # fixed camera and lighting in the sim: no crop-resize or colour jitter
  d.shift_pad = 6  # but DrQ's random shift (+-6 px, on device): position generalisation

  c.optim.lr = 5e-4
  c.optim.warmup_steps = 300
  c.optim.decay = "cosine"
  return c
