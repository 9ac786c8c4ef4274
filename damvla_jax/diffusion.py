"""Diffusion for the action heads (SPEC §1.4, §1.7): schedule, q_sample, DDIM with CFG.

Pure functions; the sampler is one `lax.scan`, so it jits into the caller's program.
"""

from __future__ import annotations

import math
from typing import Callable, NamedTuple

import numpy as np

import jax
import jax.numpy as jnp


class Schedule(NamedTuple):
  betas: jax.Array            # [T]
  alphas_cumprod: jax.Array   # [T]


def squaredcos_cap_v2(num_steps: int = 100, max_beta: float = 0.999) -> np.ndarray:
  """betas_i = min(1 - abar((i+1)/T) / abar(i/T), max_beta), abar(t) = cos^2((t+0.008)/1.008 pi/2)."""
  abar = lambda t: math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2
  return np.array([min(1 - abar((i + 1) / num_steps) / abar(i / num_steps), max_beta)
                   for i in range(num_steps)], np.float64)


def make_schedule(num_steps: int = 100, kind: str = "squaredcos_cap_v2") -> Schedule:
  if kind == "squaredcos_cap_v2":
    betas = squaredcos_cap_v2(num_steps)
  elif kind == "linear":
    betas = np.linspace(1e-4, 0.02, num_steps, dtype=np.float64)
  else:
    raise ValueError(f"model.diffusion.schedule={kind!r}; expected squaredcos_cap_v2 or linear")
  return Schedule(jnp.asarray(betas, jnp.float32), jnp.asarray(np.cumprod(1 - betas), jnp.float32))


def _bcast(v, x):
  return v.reshape(v.shape + (1,) * (x.ndim - v.ndim))


def q_sample(schedule: Schedule, x0: jax.Array, t: jax.Array, noise: jax.Array) -> jax.Array:
  """x_t = sqrt(abar_t) x0 + sqrt(1 - abar_t) eps.  t: int[...] broadcast over x0's trailing dims."""
  abar = schedule.alphas_cumprod[t]
  return _bcast(jnp.sqrt(abar), x0) * x0 + _bcast(jnp.sqrt(1 - abar), x0) * noise


def ddim_timesteps(train_steps: int = 100, sample_steps: int = 10) -> np.ndarray:
  """Evenly spaced, descending: 90, 80, ..., 0 for 100 / 10."""
  stride = train_steps // sample_steps
  return np.arange(0, train_steps, stride)[::-1].copy()


def ddim_sample(eps_fn: Callable[[jax.Array, jax.Array], jax.Array], schedule: Schedule,
                shape: tuple[int, ...], key: jax.Array, *, train_steps: int = 100,
                sample_steps: int = 10, clip_denoised: bool = False,
                x_init: jax.Array | None = None, unroll: bool = False) -> jax.Array:
  """Deterministic DDIM (eta = 0). eps_fn(x_t [B, ...], t int[B]) -> eps. Output clipped to [-1, 1].
  unroll: trace the steps as straight-line code (no device loop) instead of a lax.scan."""
  steps = jnp.asarray(ddim_timesteps(train_steps, sample_steps), jnp.int32)
  prev = jnp.concatenate([steps[1:], jnp.array([-1], jnp.int32)])
  abar_all = schedule.alphas_cumprod
  x = jax.random.normal(key, shape, jnp.float32) if x_init is None else x_init

  def body(x, ts):
    t, t_prev = ts
    abar = abar_all[t]
    abar_prev = jnp.where(t_prev >= 0, abar_all[jnp.maximum(t_prev, 0)], 1.0)
    eps = eps_fn(x, jnp.full((shape[0],), t, jnp.int32))
    x0 = (x - jnp.sqrt(1 - abar) * eps) / jnp.sqrt(abar)
    if clip_denoised:
      x0 = jnp.clip(x0, -1, 1)
    eps = (x - jnp.sqrt(abar) * x0) / jnp.sqrt(1 - abar)
    return jnp.sqrt(abar_prev) * x0 + jnp.sqrt(1 - abar_prev) * eps, None

  x, _ = jax.lax.scan(body, x, (steps, prev), unroll=bool(unroll))
  return jnp.clip(x, -1.0, 1.0)


def cfg_eps(eps_fn_cond_drop: Callable, scale: float) -> Callable:
  """Classifier-free guidance: eps_u + s (eps_c - eps_u), one batched call of cond + null."""
  def eps_fn(x, t):
    b = x.shape[0]
    drop = jnp.concatenate([jnp.zeros((b,), bool), jnp.ones((b,), bool)])
    eps = eps_fn_cond_drop(jnp.concatenate([x, x]), jnp.concatenate([t, t]), drop)
    eps_c, eps_u = eps[:b], eps[b:]
    return eps_u + scale * (eps_c - eps_u)
  return eps_fn
