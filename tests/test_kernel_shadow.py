"""model.kernel_shadow (issue 8): the optimizer state carries the bf16 layer kernels the next
forward reads, so the step has no separate cast pass. Trained for real on the debug model: the
same losses and params as model.cast_kernels_once bit for bit, a real orbax checkpoint of the
state, and the errors for a float32 model. Also optim.mu_dtype (bf16 first moments)."""

import collections
import re

import numpy as np
import optax
import pytest

import jax
import jax.numpy as jnp

from damvla_jax import batch as batch_lib
from damvla_jax import checkpoints, config as config_lib, sharding, step as step_lib
from damvla_jax.model import layers

BASE = ["--config.model.dtype=bfloat16", "--config.model.remat=dots_attention_norms", "--config.batch_size=2"]


def _trainer(*extra):  # one device: the step's numerics, not its partitioning (test_sharding)
  config = config_lib.load_config("debug", BASE + list(extra))
  return step_lib.Trainer(config, sharding.make_mesh(config.mesh, jax.devices()[:1]))


def _train(trainer, state, steps, seed=0):
  out = []
  for i in range(steps):
    batch = trainer.put_batch(batch_lib.fake_batch(trainer.config, seed=seed + i))
    state, metrics = trainer.train_step(state, batch)
    out.append({k: float(v) for k, v in metrics.items()})
  return state, out


def _equal(a, b):
  jax.tree.map(lambda x, y: np.testing.assert_array_equal(np.asarray(x), np.asarray(y)), a, b)


@pytest.fixture(scope="module")
def runs():
  once = _trainer("--config.model.cast_kernels_once=true")
  shadow = _trainer("--config.model.kernel_shadow=true")
  s_once, m_once = _train(once, once.init(jax.random.key(0)), 3)
  s_shadow, m_shadow = _train(shadow, shadow.init(jax.random.key(0)), 3)
  return once, shadow, s_once, m_once, s_shadow, m_shadow


def test_kernel_shadow_trains_bit_for_bit_like_cast_kernels_once(runs):
  _, shadow, s_once, m_once, s_shadow, m_shadow = runs
  assert m_once == m_shadow  # loss, every loss term, grad norm: every step
  _equal(s_once.params, s_shadow.params)
  assert isinstance(s_shadow.opt_state, step_lib.KernelShadowState)
  _equal(s_once.opt_state, s_shadow.opt_state.inner)  # Adam moments too
  # the shadow is the bf16 cast of the *current* params' stacked kernels, and only those
  kernels = s_shadow.opt_state.kernels
  cast = layers.cast_stacked_kernels(s_shadow.params, "bfloat16")
  flat_k = jax.tree_util.tree_flatten_with_path(
      kernels, is_leaf=lambda x: isinstance(x, optax.MaskedNode))[0]
  held = [(step_lib.path_str(p), x) for p, x in flat_k if not isinstance(x, optax.MaskedNode)]
  assert held and all(x.dtype == jnp.bfloat16 for _, x in held)
  assert all("layers" in p and p.endswith("kernel") for p, _ in held)
  n_cast = sum(x.dtype == jnp.bfloat16 for x in jax.tree.leaves(cast))
  assert len(held) == n_cast  # every stacked kernel, nothing else
  _equal(layers.with_stacked_kernels(s_shadow.params, kernels), cast)
  assert "llm/layers/layers/block/mlp/up/dense/kernel" in dict(held)
  assert "llm/embed/embedding" not in dict(held)
  # its logical sharding is its kernels'
  sh = shadow.state_shardings.opt_state.kernels["llm"]["layers"]["layers"]["block"]["mlp"]["up"]["dense"]["kernel"]
  assert sh == shadow.state_shardings.params["llm"]["layers"]["layers"]["block"]["mlp"]["up"]["dense"]["kernel"]


def test_kernel_shadow_state_checkpoints_and_resumes_exactly(runs, tmp_path):
  _, shadow, _, _, s_shadow, _ = runs
  ckpt = checkpoints.Checkpointer(str(tmp_path), keep=1)
  ckpt.save(3, s_shadow, data_state={"step": 3}, assets={})
  ckpt.wait()
  abstract = checkpoints.abstract_with_shardings(shadow.abstract_state, shadow.state_shardings)
  restored, data_state = checkpoints.Checkpointer(str(tmp_path), keep=1).restore(3, abstract)
  ckpt.close()
  assert data_state == {"step": 3}
  _equal(restored, s_shadow)
  # one more step from the restored state and from the live one: the same
  a, ma = _train(shadow, restored, 1, seed=10)
  b, mb = _train(shadow, jax.tree.map(jnp.copy, s_shadow), 1, seed=10)
  assert ma == mb
  _equal(a, b)


def _stacked_kernel_readers(trainer, state) -> dict[str, int]:
  """For each float32 stacked kernel of the params: how many instructions of the compiled step's
  entry computation read it (its HLO parameter, found by the op_name jax gives it)."""
  batch = trainer.put_batch(batch_lib.fake_batch(trainer.config, seed=0))
  text = trainer.train_step.lower(state, batch).compile().as_text()  # the cached executable
  lines = text[text.index("\nENTRY "):].splitlines()[1:]
  params = {}
  for line in lines:
    m = re.match(r"\s*(%[\w.\-]+) = f32\[[^\]]*\]\S* parameter\(\d+\).*op_name=\"(state\.params[^\"]*)\"", line)
    if m and "layers" in m.group(2) and m.group(2).endswith("[\\'kernel\\']"):
      params[m.group(1)] = m.group(2)
  readers = collections.Counter()
  for line in lines:
    if " = " in line:
      operands = set(re.findall(r"%[\w.\-]+", line.split(" = ", 1)[1]))
      readers.update(params[p] for p in params if p in operands)
  return {name: readers[name] for name in params.values()}


def test_kernel_shadow_reads_each_float32_kernel_once(runs):
  """The point of the shadow, checked in the optimized HLO: cast_kernels_once reads each float32
  stacked kernel twice (the cast pass, then the update); with the shadow only the update reads
  it, and the shadow's apply_updates and the step's are one computation (XLA's CSE), not two."""
  once, shadow, s_once, _, s_shadow, _ = runs
  n_kernels = sum(x.dtype == jnp.bfloat16 for x in jax.tree.leaves(
      layers.cast_stacked_kernels(s_once.params, "bfloat16")))
  r_once = _stacked_kernel_readers(once, s_once)
  r_shadow = _stacked_kernel_readers(shadow, s_shadow)
  assert len(r_once) == len(r_shadow) == n_kernels > 0
  assert set(r_once.values()) == {2}, r_once
  assert set(r_shadow.values()) == {1}, r_shadow


def test_kernel_shadow_needs_a_low_precision_model_dtype():
  config = config_lib.load_config("debug", ["--config.model.kernel_shadow=true"])  # float32
  with pytest.raises(ValueError, match="model.kernel_shadow.*float32"):
    step_lib.make_optimizer(config)


def test_mu_dtype_keeps_the_first_moment_in_bf16():
  config = config_lib.load_config("debug", ["--config.optim.mu_dtype=bfloat16",
                                            "--config.optim.warmup_steps=0"])
  tx = step_lib.make_optimizer(config)
  params = {"w": jnp.ones((4, 3)), "b": jnp.zeros(3)}
  state = tx.init(params)
  adam = [s for s in jax.tree.leaves(state, is_leaf=lambda x: isinstance(x, optax.ScaleByAdamState))
          if isinstance(s, optax.ScaleByAdamState)][0]
  assert all(x.dtype == jnp.bfloat16 for x in jax.tree.leaves(adam.mu))
  assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(adam.nu))
  grads = {"w": jnp.full((4, 3), 0.5), "b": jnp.full(3, -0.25)}
  updates, state = tx.update(grads, state, params)
  # Adam's first step is -lr * sign(g) whatever the clipping scale (up to eps)
  lr = float(step_lib.learning_rate(config)(0))
  assert lr > 0
  np.testing.assert_allclose(np.asarray(updates["w"]), -lr * np.ones((4, 3)), rtol=1e-3)
  np.testing.assert_allclose(np.asarray(updates["b"]), lr * np.ones(3), rtol=1e-3)


def test_mu_dtype_rejects_what_is_not_a_dtype():
  config = config_lib.load_config("debug", ["--config.optim.mu_dtype=bf17"])
  with pytest.raises(ValueError, match="config.optim.mu_dtype .*'bf17'"):
    step_lib.make_optimizer(config)
