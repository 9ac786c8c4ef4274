"""A few hundred steps on a fixed synthetic batch drive the loss well down."""

import numpy as np
import pytest

import jax

from damvla_jax import batch as B, config as C, sharding, step

pytestmark = pytest.mark.slow  # 300 train steps


def test_loss_falls_on_a_fixed_batch():
  cfg = C.load_config("debug", ["--config.optim.lr=2e-3", "--config.model.diffusion.repeated_steps=4"])
  trainer = step.Trainer(cfg, sharding.make_mesh(dict(data=1, fsdp=1, tensor=1), jax.devices()[:1]))
  state = trainer.init(jax.random.key(0))
  batch = trainer.put_batch(B.fake_batch(cfg, seed=2))
  hist = []
  for i in range(300):
    state, m = trainer.train_step(state, batch)
    hist.append(jax.device_get(m))
  first = np.mean([h["loss"] for h in hist[:10]])
  last = np.mean([h["loss"] for h in hist[-20:]])
  print(f"loss {first:.3f} -> {last:.3f}")
  assert last < 0.35 * first
  assert np.mean([h["router_acc"] for h in hist[-20:]]) == 1.0
  assert np.mean([h["loss_class"] for h in hist[-20:]]) < 0.2
  assert int(state.step) == 300
