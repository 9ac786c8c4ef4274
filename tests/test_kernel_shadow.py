"""The bf16 kernel shadow: with a low-precision model.dtype (the params are float32) the optimizer
state carries the layer kernels the next forward reads, so the step has no cast per layer or
separate cast pass. On the debug model: the gradients of casting in every layer bit for bit, the
same losses over three real steps; a real orbax checkpoint of the state; a state saved without the
shadow resumes with it; float32 models have none. Also optim.mu_dtype (bf16 first moments)."""

import collections
import re

import numpy as np
import optax
import pytest

import jax
import jax.numpy as jnp

from damvla_jax import batch as batch_lib
from damvla_jax import checkpoints, config as config_lib, sharding, step as step_lib

pytestmark = pytest.mark.slow  # several compiled train steps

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


def _train_casting_per_layer(trainer, state, steps, seed=0):
  """The same steps as trainer.train_step without the shadow: each layer casts its float32
  kernels where it uses them; Adam is the shadow's inner optimizer (step.adamw)."""
  tx = step_lib.adamw(trainer.config)

  @jax.jit
  def one(params, opt_state, batch, step):
    rng = jax.random.fold_in(jax.random.key(trainer.config.seed), step)
    metrics, grads = trainer.loss_and_grads(params, batch, rng)
    updates, opt_state = tx.update(grads, opt_state, params)
    metrics["grad_norm"] = optax.tree.norm(grads)
    metrics["lr"] = step_lib.learning_rate(trainer.config)(step)
    return optax.apply_updates(params, updates), opt_state, metrics

  params, opt_state, out = state.params, state.opt_state.inner, []
  for i in range(steps):
    batch = trainer.put_batch(batch_lib.fake_batch(trainer.config, seed=seed + i))
    params, opt_state, metrics = one(params, opt_state, batch, jnp.int32(i))
    out.append({k: float(v) for k, v in metrics.items()})
  return params, opt_state, out


@pytest.fixture(scope="module")
def runs():
  shadow = _trainer()
  assert step_lib.uses_kernel_shadow(shadow.config)
  init = shadow.init(jax.random.key(0))
  p_ref, o_ref, m_ref = _train_casting_per_layer(shadow, jax.tree.map(jnp.copy, init), 3)
  s_shadow, m_shadow = _train(shadow, init, 3)
  return shadow, (p_ref, o_ref, m_ref), s_shadow, m_shadow


def test_kernel_shadow_gives_the_gradients_of_casting_in_every_layer_bit_for_bit(runs):
  """Reading the shadow instead of casting each layer's float32 kernels: the same loss terms
  and the same float32 gradients, bit for bit (one program, with and without the kernels)."""
  shadow, _, _, _ = runs
  state = shadow.init(jax.random.key(1))
  batch = shadow.put_batch(batch_lib.fake_batch(shadow.config, seed=5))
  rng = jax.random.key(2)
  fn = jax.jit(lambda p, k: shadow.loss_and_grads(p, batch, rng, k))
  m_cast, g_cast = fn(state.params, None)
  m_shadow, g_shadow = fn(state.params, state.opt_state.kernels)
  assert {k: float(v) for k, v in m_cast.items()} == {k: float(v) for k, v in m_shadow.items()}
  _equal(g_cast, g_shadow)


def test_kernel_shadow_trains_like_casting_in_every_layer(runs):
  """Three real steps against a loop that casts in every layer with the same Adam: the same
  losses and grad norms every step; params and moments equal to float32 rounding (the two are
  different XLA programs)."""
  shadow, (p_ref, o_ref, m_ref), s_shadow, m_shadow = runs
  assert m_ref == m_shadow  # loss, every loss term, grad norm: every step
  close = lambda a, b: jax.tree.map(lambda x, y: np.testing.assert_allclose(
      np.asarray(x, np.float32), np.asarray(y, np.float32), rtol=1e-6, atol=1e-9), a, b)
  close(p_ref, s_shadow.params)
  assert isinstance(s_shadow.opt_state, step_lib.KernelShadowState)
  close(o_ref, s_shadow.opt_state.inner)  # Adam moments too
  # the shadow is the bf16 cast of the *current* params' stacked kernels, and only those
  kernels = s_shadow.opt_state.kernels
  flat_k = jax.tree_util.tree_flatten_with_path(
      kernels, is_leaf=lambda x: isinstance(x, optax.MaskedNode))[0]
  held = [(step_lib.path_str(p), x) for p, x in flat_k if not isinstance(x, optax.MaskedNode)]
  assert held and all(x.dtype == jnp.bfloat16 for _, x in held)
  assert all("layers" in p and p.endswith("kernel") for p, _ in held)
  params = dict(jax.tree_util.tree_flatten_with_path(s_shadow.params)[0])
  for path, x in jax.tree_util.tree_flatten_with_path(kernels, is_leaf=lambda x: isinstance(x, optax.MaskedNode))[0]:
    if not isinstance(x, optax.MaskedNode):
      np.testing.assert_array_equal(np.asarray(x), np.asarray(params[path].astype(jnp.bfloat16)))
  assert "llm/layers/layers/block/mlp/up/dense/kernel" in dict(held)
  assert "llm/layers/layers/block/norm1/scale" not in dict(held)  # norms stay
  assert "llm/embed/embedding" not in dict(held)  # outside the stacks
  assert "router/fc/dense/kernel" not in dict(held)
  # its logical sharding is its kernels'
  sh = shadow.state_shardings.opt_state.kernels["llm"]["layers"]["layers"]["block"]["mlp"]["up"]["dense"]["kernel"]
  assert sh == shadow.state_shardings.params["llm"]["layers"]["layers"]["block"]["mlp"]["up"]["dense"]["kernel"]


def test_unrolled_layers_are_stacks_too():
  """With model.scan_layers=False the per-layer subtrees (layers_<i>) hold the shadowed kernels."""
  config = config_lib.load_config("debug", ["--config.model.dtype=bfloat16",
                                            "--config.model.scan_layers=false"])
  from damvla_jax.model import damvla
  import flax.linen as nn
  model = damvla.build_model(config)
  abstract = jax.eval_shape(lambda r: nn.meta.unbox(model.init(r, *damvla.init_inputs(config, 1))["params"]),
                            jax.random.key(0))
  shadow = jax.eval_shape(lambda q: step_lib.stacked_kernel_shadow(q, "bfloat16"), abstract)
  assert shadow["vision"]["dino"]["blocks"]["layers_1"]["block"]["attn"]["q"]["dense"]["kernel"].dtype == jnp.bfloat16
  assert shadow["llm"]["layers"]["layers_0"]["block"]["mlp"]["up"]["dense"]["kernel"].dtype == jnp.bfloat16
  assert isinstance(shadow["llm"]["layers"]["layers_0"]["block"]["norm1"]["scale"], optax.MaskedNode)
  assert isinstance(shadow["llm"]["embed"]["embedding"], optax.MaskedNode)


def test_kernel_shadow_state_checkpoints_and_resumes_exactly(runs, tmp_path):
  shadow, _, s_shadow, _ = runs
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


def test_a_state_saved_without_the_shadow_resumes_with_it(runs, tmp_path):
  """A bf16 run checkpointed before the shadow was automatic (its optimizer state is the inner
  one alone) resumes through train.restore_state with the shadow of its params: the state an
  uninterrupted shadowed run holds."""
  from damvla_jax import train
  shadow, _, s_shadow, _ = runs
  ckpt = checkpoints.Checkpointer(str(tmp_path), keep=1)
  ckpt.save(3, s_shadow.replace(opt_state=s_shadow.opt_state.inner), data_state={"step": 3}, assets={})
  ckpt.wait()
  abstract = checkpoints.abstract_with_shardings(shadow.abstract_state, shadow.state_shardings)
  restored, data_state = train.restore_state(checkpoints.Checkpointer(str(tmp_path), keep=1), 3,
                                             shadow, abstract)
  ckpt.close()
  assert data_state == {"step": 3}
  _equal(restored, s_shadow)


def test_kernel_shadow_reads_each_float32_kernel_once(runs):
  """The point of the shadow, checked in the optimized HLO: only the update reads each float32
  stacked kernel, and the shadow's apply_updates and the step's are one computation (XLA's CSE),
  not two."""
  shadow, _, s_shadow, _ = runs
  n_kernels = sum(not isinstance(x, optax.MaskedNode) for x in jax.tree.leaves(
      s_shadow.opt_state.kernels, is_leaf=lambda x: isinstance(x, optax.MaskedNode)))
  r_shadow = _stacked_kernel_readers(shadow, s_shadow)
  assert len(r_shadow) == n_kernels > 0
  assert set(r_shadow.values()) == {1}, r_shadow


def test_float32_models_have_no_shadow():
  config = config_lib.load_config("debug")  # float32
  assert not step_lib.uses_kernel_shadow(config)
  trainer = step_lib.Trainer(config, sharding.make_mesh(config.mesh, jax.devices()[:1]))
  assert not isinstance(trainer.abstract_state.opt_state, step_lib.KernelShadowState)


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
