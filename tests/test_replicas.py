"""config.replicas: R independent runs in one program. Replica r must be the run of seed + r
(its init, its diffusion noise and its updates, on the same batches), the checkpoint must hold
all of them, and a policy must load any one. Trained for real on the debug model, one device."""

import numpy as np
import pytest

import jax

from damvla_jax import batch as batch_lib
from damvla_jax import checkpoints, config as config_lib, sharding, step as step_lib
from damvla_jax import train as train_lib


def _trainer(*extra):
  config = config_lib.load_config("debug", ["--config.batch_size=2", "--config.optim.ema_decay=0.5",
                                            "--config.optim.lr=1e-3"] + list(extra))
  return step_lib.Trainer(config, sharding.make_mesh(config.mesh, jax.devices()[:1]))


def _flat(tree):
  return {step_lib.path_str(p): np.asarray(x) for p, x in jax.tree_util.tree_leaves_with_path(tree)}


pytestmark = pytest.mark.slow  # three debug-model train programs; a train() run


def test_each_replica_is_the_run_of_its_seed():
  together = _trainer("--config.replicas=2", "--config.seed=3")
  alone = [_trainer(f"--config.seed={s}") for s in (3, 4)]
  state = together.init(step_lib.seed_keys(together.config))
  states = [t.init(step_lib.seed_keys(t.config)) for t in alone]
  for r, single in enumerate(states):  # the same initial params, bit for bit
    got = _flat(step_lib.replica(state.params, r))
    for k, v in _flat(single.params).items():
      np.testing.assert_array_equal(got[k], v, err_msg=k)
  first = sorted(k for k in _flat(states[0].params) if k.endswith("kernel"))[0]
  assert not np.array_equal(*[_flat(s.params)[first] for s in states])
  for t in range(2):
    batch = batch_lib.fake_batch(together.config, seed=t)
    state, metrics = together.train_step(state, together.put_batch(batch))
    outs = [a.train_step(s, a.put_batch(batch)) for a, s in zip(alone, states)]
    states = [o[0] for o in outs]
    for r, (_, m) in enumerate(outs):
      np.testing.assert_allclose(float(metrics[f"loss_r{r}"]), float(m["loss"]), rtol=1e-5)
    np.testing.assert_allclose(float(metrics["loss"]), np.mean([float(o[1]["loss"]) for o in outs]),
                               rtol=1e-5)
  for r, single in enumerate(states):  # two updates later: the same params and EMA
    for tree in ("params", "ema"):
      got = _flat(step_lib.replica(getattr(state, tree), r))
      for k, v in _flat(getattr(single, tree)).items():
        np.testing.assert_allclose(got[k], v, rtol=1e-4, atol=1e-5, err_msg=f"{tree} {k}")


def test_a_replicated_checkpoint_serves_each_replica(tmp_path):
  """train() with replicas=2 on the synthetic data over the 8-device mesh; the checkpoint's
  params item holds both runs' EMAs, load_inference_params and Policy.from_checkpoint pick one,
  and a replica past the last is an error naming the count."""
  config = config_lib.load_config("debug", [
      "--config.data.name=synthetic", "--config.replicas=2", "--config.num_steps=2",
      "--config.checkpoint_every=2", "--config.batch_size=8", "--config.optim.ema_decay=0.5"])
  wd = str(tmp_path / "wd")
  last = train_lib.train(config, wd)
  assert last["step"] == 2 and {"loss_r0", "loss_r1"} <= set(last)
  assert checkpoints.stored_replicas(wd) == 2
  p0, p1 = (_flat(checkpoints.load_inference_params(wd, replica=r)) for r in (0, 1))
  assert set(p0) == set(p1) and any(not np.array_equal(p0[k], p1[k]) for k in p0)
  embed = [k for k in p0 if k.endswith("embedding")][0]
  assert p0[embed].ndim == 2  # one run's shapes
  with pytest.raises(ValueError, match="replica 2 asked for, but the checkpoint holds 2 runs"):
    checkpoints.load_inference_params(wd, replica=2)
  from damvla_jax.inference import policy as policy_lib
  pol = policy_lib.Policy.from_checkpoint(wd, replica=1)
  np.testing.assert_array_equal(_flat(pol.params)[embed], p1[embed])
  image = np.random.default_rng(0).integers(0, 255, (1, 64, 64, 3), dtype=np.uint8)
  n = config.data.max_text_len  # the synthetic data has no tokenizer: token ids directly
  mask = np.arange(n)[None] < 6
  out = pol.act_tokens(image, np.where(mask, 5, 0).astype(np.int32), mask)
  assert out["actions"].shape == (1, config.model.horizon, config.model.action_dim)
  assert np.isfinite(out["actions"]).all()
