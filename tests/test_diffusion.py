"""Schedule, q_sample and the DDIM sampler (SPEC §1.4, §1.7)."""

import math

import numpy as np

import jax
import jax.numpy as jnp

from damvla_jax import diffusion


def test_squaredcos_cap_v2_matches_formula():
  betas = diffusion.squaredcos_cap_v2(100)
  abar = lambda t: math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2
  assert betas.shape == (100,)
  assert betas[0] == np.float64(1 - abar(0.01) / abar(0.0))
  assert betas[-1] == 0.999  # capped
  sched = diffusion.make_schedule(100)
  np.testing.assert_allclose(np.asarray(sched.alphas_cumprod), np.cumprod(1 - betas), rtol=1e-5)
  assert np.all(np.diff(np.asarray(sched.alphas_cumprod)) < 0)


def test_ddim_timesteps():
  np.testing.assert_array_equal(diffusion.ddim_timesteps(100, 10), [90, 80, 70, 60, 50, 40, 30, 20, 10, 0])


def test_q_sample():
  sched = diffusion.make_schedule(100)
  x0 = jnp.ones((2, 16, 7))
  noise = jnp.full((2, 16, 7), 2.0)
  t = jnp.array([0, 99])
  xt = diffusion.q_sample(sched, x0, t, noise)
  ab = np.asarray(sched.alphas_cumprod)
  np.testing.assert_allclose(xt[0], np.sqrt(ab[0]) + 2 * np.sqrt(1 - ab[0]), rtol=1e-5)
  np.testing.assert_allclose(xt[1], np.sqrt(ab[99]) + 2 * np.sqrt(1 - ab[99]), rtol=1e-5)


def test_ddim_recovers_target_with_exact_noise_predictor():
  sched = diffusion.make_schedule(100)
  target = jax.random.uniform(jax.random.key(1), (3, 16, 7), minval=-0.9, maxval=0.9)
  abar = sched.alphas_cumprod

  def exact_eps(x, t):  # the noise that maps `target` to x at step t
    a = abar[t][:, None, None]
    return (x - jnp.sqrt(a) * target) / jnp.sqrt(1 - a)

  out = jax.jit(lambda k: diffusion.ddim_sample(exact_eps, sched, target.shape, k))(jax.random.key(0))
  np.testing.assert_allclose(np.asarray(out), np.asarray(target), atol=1e-5)


def test_cfg_combines_conditional_and_null():
  calls = {}

  def eps(x, t, drop):
    calls["batch"] = x.shape[0]
    return jnp.where(drop[:, None, None], 1.0, 3.0) * jnp.ones_like(x)

  out = diffusion.cfg_eps(eps, 1.5)(jnp.zeros((2, 16, 7)), jnp.zeros((2,), jnp.int32))
  assert calls["batch"] == 4
  np.testing.assert_allclose(out, 1.0 + 1.5 * (3.0 - 1.0))
