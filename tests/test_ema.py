"""optim.ema_decay: the train state keeps an exponential moving average of the params, and the
checkpoint's params item (what policies and init_from read) is that average. Trained for real
on the debug model, one device."""

import numpy as np
import pytest

import jax
import jax.numpy as jnp

from damvla_jax import batch as batch_lib
from damvla_jax import checkpoints, config as config_lib, sharding, step as step_lib


def _trainer(*extra):
  config = config_lib.load_config("debug", ["--config.batch_size=2"] + list(extra))
  return step_lib.Trainer(config, sharding.make_mesh(config.mesh, jax.devices()[:1]))


def _flat(tree):
  return {step_lib.path_str(p): np.asarray(x) for p, x in jax.tree_util.tree_leaves_with_path(tree)}


@pytest.mark.slow
def test_ema_follows_its_recurrence_and_is_what_the_checkpoint_serves(tmp_path):
  trainer = _trainer("--config.optim.ema_decay=0.5")
  state = trainer.init(jax.random.key(0))
  for k, v in _flat(state.params).items():  # it starts at the initial params
    np.testing.assert_array_equal(_flat(state.ema)[k], v)
  expect = _flat(state.params)
  for t in range(3):
    state, _ = trainer.train_step(state, trainer.put_batch(batch_lib.fake_batch(trainer.config, seed=t)))
    d = min(0.5, (1 + t) / (10 + t))  # warmed up: 0.1, 0.18, 0.25
    p = _flat(state.params)
    expect = {k: d * expect[k] + (1 - d) * p[k] for k in p}
  got = _flat(state.ema)
  for k in expect:
    np.testing.assert_allclose(got[k], expect[k], rtol=1e-5, atol=1e-7)
  assert any(np.abs(got[k] - _flat(state.params)[k]).max() > 1e-6 for k in got)  # not a copy
  assert state.eval_params is state.ema
  ckpt = checkpoints.Checkpointer(str(tmp_path), keep=1)
  ckpt.save(3, state, data_state={"step": 3},
            assets=checkpoints.make_assets(trainer.config.to_dict(), None))  # as train.py does
  ckpt.close()
  served = _flat(checkpoints.load_inference_params(str(tmp_path)))
  for k in got:
    np.testing.assert_array_equal(served[k], got[k])
  # the full state (raw params and the EMA) restores for resuming
  abstract = checkpoints.abstract_with_shardings(trainer.abstract_state, trainer.state_shardings)
  restored, _ = checkpoints.Checkpointer(str(tmp_path), keep=1).restore(3, abstract)
  for k, v in _flat(restored.params).items():
    np.testing.assert_array_equal(v, _flat(state.params)[k])


def test_no_ema_by_default_and_bad_decay_is_refused():
  trainer = _trainer()
  state = trainer.init(jax.random.key(0))
  assert state.ema is None and state.eval_params is state.params
  with pytest.raises(ValueError, match=r"optim.ema_decay=1.0: expected a value in \[0, 1\)"):
    _trainer("--config.optim.ema_decay=1.0")
  d = step_lib.ema_decay(config_lib.load_config("debug", ["--config.optim.ema_decay=0.999"]),
                         jnp.asarray(10_000))
  assert float(d) == pytest.approx(0.999)
