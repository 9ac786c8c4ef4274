"""The simulation study (docs/results.md): a small DAM-VLA trained on the MJX demonstrations on
one GPU, then evaluated on the four tasks; `python -m damvla_jax.research.study --config=sim_study`
runs the variants and seeds, resuming from its results file across calls.

Differences from `sim` (the CPU-sized README job):
- 224 px renders in 14 px patches (16 x 16 tokens per tower), as the real towers see Bridge;
  the demonstrations are rendered at the model's size, so training and evaluation see the same
  images, and decoded once into memory (data.in_memory).
- 192 demonstrations per task with DART noise (5 mm per step on the executed translation, clean
  labels) and the expert's re-grasps.
- Wider towers / LLM / heads, bf16, an EMA of the params (what is evaluated).
- The study pretrains the towers on the sim's renders first (--pretrain-vision, the stand-in
  for pretrained DINOv2 / SigLIP weights: damvla_jax.research.vision_pretrain) and starts from them
  through --config.init_from, the path real weights take.
"""

from damvla_jax import config as cfg


def get_config():
  c = cfg.get_config("sim")
  c.unlock()
  c.name = "sim_study"
  c.num_steps = 6000
  c.batch_size = 256
  c.log_every = 500
  c.checkpoint_every = 1000
  c.keep_checkpoints = 1
  c.eval_episodes = 128
  c.eval_max_steps = 120  # SIMPLER WidowX episode length

  m = c.model
  m.image_size = 224
  m.dino.update(width=128, depth=4, heads=4, mlp_dim=512, patch_size=14)
  m.siglip.update(width=128, depth=4, heads=4, mlp_dim=512, patch_size=14)
  m.projector_hidden = (512, 256)
  m.llm.update(vocab_size=1024, width=256, depth=4, heads=4, kv_heads=2, mlp_dim=688)
  m.head.update(width=128, depth=4, heads=4)
  m.diffusion.repeated_steps = 4
  m.dtype = "bfloat16"
  m.remat = "none"

  d = c.data
  d.data_dir = "~/.cache/damvla_jax/datasets/sim_study_v2"
  d.mjx_episodes_per_task = 192
  d.mjx_image_size = 224
  d.mjx_record_batch = 512
  d.mjx_dart_noise = 0.005
  d.in_memory = True
  d.augment = False  # fixed camera and lighting in the sim: no crop-resize or colour jitter
  d.shift_pad = 12  # but DrQ's random shift (+-12 px, on device): position generalisation

  c.optim.lr = 5e-4
  c.optim.warmup_steps = 300
  c.optim.decay = "cosine"
  c.optim.ema_decay = 0.999
  return c
