"""The debug train step gives the same loss and gradients on every mesh layout (8 fake CPU devices)."""

import numpy as np
import pytest

import jax
import jax.numpy as jnp
import optax

from damvla_jax import batch as B, config as C, sharding, step

MESHES = [dict(data=2, fsdp=4, tensor=1), dict(data=8, fsdp=1, tensor=1), dict(data=2, fsdp=2, tensor=2)]


def _loss_and_grads(trainer, params, batch):
  fn = jax.jit(lambda p, b: trainer.loss_and_grads(p, b, jax.random.key(7)),
               in_shardings=(trainer.state_shardings.params, trainer.batch_sharding))
  with sharding.use_mesh(trainer.mesh):
    metrics, grads = fn(params, trainer.put_batch(batch))
  jax.block_until_ready(grads)
  return jax.device_get(metrics), jax.device_get(grads)


@pytest.fixture(scope="module")
def reference():
  assert jax.device_count() == 8, "tests/conftest.py sets 8 fake CPU devices"
  cfg = C.load_config("debug")
  trainer = step.Trainer(cfg, sharding.make_mesh(dict(data=1, fsdp=1, tensor=1), jax.devices()[:1]))
  state = trainer.init(jax.random.key(0))
  params = jax.device_get(state.params)
  batch = B.fake_batch(cfg, seed=11)
  return cfg, params, batch, _loss_and_grads(trainer, params, batch)


@pytest.mark.slow
@pytest.mark.parametrize("shape", MESHES, ids=lambda s: "x".join(f"{k}{v}" for k, v in s.items()))
def test_same_loss_and_grads_on_every_mesh(reference, shape):
  cfg, params, batch, (ref_metrics, ref_grads) = reference
  trainer = step.Trainer(cfg, sharding.make_mesh(shape))
  sharded = jax.device_put(params, trainer.state_shardings.params)
  # Parameters really are sharded where the rules say so.
  kernel = sharded["llm"]["layers"]["layers"]["block"]["mlp"]["up"]["dense"]["kernel"]
  assert kernel.sharding.spec == jax.sharding.PartitionSpec(None, "fsdp", "tensor")
  metrics, grads = _loss_and_grads(trainer, sharded, batch)
  for k in ("loss", "loss_move", "loss_mani", "loss_class", "router_acc"):
    np.testing.assert_allclose(metrics[k], ref_metrics[k], rtol=2e-5, atol=1e-6, err_msg=k)
  # Gradients: relative error of the whole tree and of each leaf.
  diff = optax.tree.norm(jax.tree.map(lambda a, b: a - b, grads, ref_grads))
  assert float(diff) <= 1e-4 * float(optax.tree.norm(ref_grads))
  for path, g, r in zip(jax.tree_util.tree_leaves_with_path(grads), jax.tree.leaves(grads), jax.tree.leaves(ref_grads)):
    np.testing.assert_allclose(g, r, rtol=1e-3, atol=1e-5, err_msg=jax.tree_util.keystr(path[0]))


@pytest.mark.slow
def test_train_step_on_mesh_matches_single_device(reference):
  """Two full optimizer steps (donated state) agree between (data=2, fsdp=4) and one device."""
  cfg, params, batch, _ = reference
  losses = {}
  for name, shape, devices in (("one", dict(data=1, fsdp=1, tensor=1), jax.devices()[:1]),
                               ("mesh", dict(data=2, fsdp=4, tensor=1), None)):
    trainer = step.Trainer(cfg, sharding.make_mesh(shape, devices))
    state = trainer.init_from_params(jax.device_put(params, trainer.state_shardings.params))
    b = trainer.put_batch(batch)
    out = []
    for _ in range(2):
      state, m = trainer.train_step(state, b)
      out.append(float(m["loss"]))  # wait on every step (ENV-NOTES trap 1)
    losses[name] = out
  np.testing.assert_allclose(losses["mesh"], losses["one"], rtol=1e-4)


@pytest.mark.slow
def test_fast_settings_give_the_reference_loss_and_grads_on_a_mesh(reference):
  """The bridge config's train-step settings (docs/training.md: bf16 with the automatic kernel
  shadow, remat dots_attention_norms, every scan unrolled, bf16 first moments), sharded over
  (data=2, fsdp=4): the loss and gradients, through the kernels the optimizer state holds, are
  the float32 single-device reference's to bf16 precision."""
  _, params, batch, (ref_metrics, ref_grads) = reference
  bridge = C.load_config("bridge")
  fast = ["--config.model.dtype=bfloat16", f"--config.model.remat={bridge.model.remat}",
          f"--config.model.scan_unroll={bridge.model.scan_unroll}",
          f"--config.optim.mu_dtype={bridge.optim.mu_dtype}"]
  t = step.Trainer(C.load_config("debug", fast), sharding.make_mesh(MESHES[0]))
  state = t.init_from_params(jax.device_put(params, t.state_shardings.params))
  fn = jax.jit(lambda p, k, b: t.loss_and_grads(p, b, jax.random.key(7), k))
  with sharding.use_mesh(t.mesh):
    metrics, grads = jax.device_get(fn(state.params, state.opt_state.kernels, t.put_batch(batch)))
  np.testing.assert_allclose(metrics["loss"], ref_metrics["loss"], rtol=1e-4)  # measured 1e-7
  diff = optax.tree.norm(jax.tree.map(lambda a, b: a - b, grads, ref_grads))
  assert float(diff) <= 2e-2 * float(optax.tree.norm(ref_grads)), float(diff)  # measured 0.5%


def test_unrolled_config_inits_the_same_params_through_a_rolled_program(reference):
  """With every scan unrolled (model.scan_unroll), Trainer.init runs the rolled model: the same
  params as the scanned config, bit for bit, from a program that keeps its layer loops (an
  unrolled init cost ~6.5 of a 9.6-minute GPU compile of the 7B train step)."""
  cfg, params, _, _ = reference
  unrolled = C.load_config("debug", ["--config.model.scan_unroll=true"])
  trainer = step.Trainer(unrolled, sharding.make_mesh(dict(data=1, fsdp=1, tensor=1), jax.devices()[:1]))
  assert step.rolled_config(cfg) is cfg
  assert not trainer.init_model.layout.scan_unroll and trainer.model.layout.scan_unroll
  got = jax.device_get(trainer.init(jax.random.key(0)).params)
  assert jax.tree.structure(got) == jax.tree.structure(params)
  for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(params)):
    np.testing.assert_array_equal(a, b)
  rolled = step.Trainer(cfg, trainer.mesh)
  whiles = lambda f, *a: f.lower(*a).as_text().count("stablehlo.while")
  key, spec = jax.random.key(0), B.batch_spec(cfg)
  assert whiles(trainer.init, key) == whiles(rolled.init, key)
  assert whiles(trainer.train_step, trainer.abstract_state, spec) < whiles(
      rolled.train_step, rolled.abstract_state, spec)


def test_make_mesh_errors():
  with pytest.raises(ValueError, match="needs 6 devices"):
    sharding.make_mesh(dict(data=2, fsdp=3, tensor=1))
  with pytest.raises(ValueError, match="at most one axis"):
    sharding.make_mesh(dict(data=-1, fsdp=-1, tensor=1))
  assert sharding.make_mesh(dict(data=2, fsdp=-1, tensor=1)).shape["fsdp"] == 4


def test_random_shift_translates_each_image_within_pad():
  rng = np.random.default_rng(0)
  imgs = np.zeros((16, 20, 20, 3), np.uint8)
  imgs[:, 10, 10] = 255  # one bright pixel, away from the edges
  imgs[:, :, :, 1] = rng.integers(0, 255, (16, 20, 20))  # channel 1: texture to match
  key = jax.random.key(3)
  assert np.array_equal(np.asarray(B.random_shift(jnp.asarray(imgs), key, 0)), imgs)
  # on the 8-device mesh, batch sharded over data: same result as on one device
  mesh = sharding.make_mesh(dict(data=8, fsdp=1, tensor=1))
  sharded = jax.device_put(imgs, jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("data")))
  out = np.asarray(jax.jit(B.random_shift, static_argnums=2)(sharded, key, 3))
  assert np.array_equal(out, np.asarray(B.random_shift(jnp.asarray(imgs), key, 3)))
  assert out.shape == imgs.shape
  shifts = []
  for i in range(16):
    (y,), (x,) = np.nonzero(out[i, :, :, 0] == 255)
    dy, dx = 10 - y, 10 - x
    assert abs(dy) <= 3 and abs(dx) <= 3
    # the whole image moved by the same offset (the texture channel agrees)
    assert np.array_equal(out[i, 3:17, 3:17, 1], imgs[i, 3 + dy:17 + dy, 3 + dx:17 + dx, 1])
    shifts.append((dy, dx))
  assert len(set(shifts)) > 4  # each image draws its own offset
  assert not np.array_equal(out, np.asarray(B.random_shift(jnp.asarray(imgs), jax.random.key(4), 3)))
