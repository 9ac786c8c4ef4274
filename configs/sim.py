"""The README's main job: a small DAM-VLA trained from scratch on the embedded MJX
demonstration dataset (scripted WidowX episodes of damvla_jax.sim, Bridge layout), recorded
into data.data_dir on first use. CPU-sized; on a GPU raise batch_size / num_steps.

At the end the final policy runs eval_episodes episodes per task in the sim (eval/<step>.json,
one video per task in videos/, a summary on stderr); --config.eval_every=N also evaluates
every N steps.
"""

from damvla_jax import config as cfg


def get_config():
  c = cfg.get_config("debug")
  c.unlock()
  c.name = "sim"
  c.num_steps = 300
  c.batch_size = 16
  c.log_every = 25
  c.checkpoint_every = 100
  c.eval_every = 0
  c.eval_final = True  # the final policy in the sim: WORKDIR/eval/<step>.json and videos/
  c.eval_episodes = 4
  c.data.name = "mjx_widowx"
  c.data.data_dir = "~/.cache/damvla_jax/datasets"
  c.data.augment = True
  c.optim.lr = 3e-4
  return c
