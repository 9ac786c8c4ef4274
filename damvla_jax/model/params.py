"""The model's params without data: their shapes, a random init on a device, counts per module.

Every `jax.eval_shape` of the model's init is here (`abstract_params`, `abstract_llm_params`),
and so is the one init program (`model_init`) the train step, the policy and weight import
build on. Params are kept in the checkpoint layout: training's with every scan rolled
(`checkpoint_model`), the same param tree as any model.scan_unroll, from a small init program.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import flax.linen as nn

from damvla_jax.model import damvla, llm
from damvla_jax.model.layout import Layout


def checkpoint_model(config) -> damvla.DAMVLA:
  """The model in the checkpoint layout with every scan rolled (the same params as any
  model.scan_unroll; a small init program)."""
  return damvla.build_model(config, Layout(scan_layers=bool(config.model.scan_layers)))


def model_init(model: damvla.DAMVLA, config, *, boxed: bool = False) -> Callable:
  """rng -> `model`'s params from its init inputs (damvla.init_inputs, batch 1): plain arrays,
  or with boxed the nn.Partitioned leaves that carry their logical axes (sharding.py)."""
  def init(rng):
    params = model.init(rng, *damvla.init_inputs(config, 1))["params"]
    return params if boxed else nn.meta.unbox(params)
  return init


def abstract_params(config, layout: Layout | None = None, *, boxed: bool = False):
  """ShapeDtypeStructs of the params of `config`'s model (no memory): the checkpoint layout's,
  or `layout`'s. boxed: nn.Partitioned leaves (model_init)."""
  model = checkpoint_model(config) if layout is None else damvla.build_model(config, layout)
  return jax.eval_shape(model_init(model, config, boxed=boxed), jax.random.key(0))


def abstract_llm_params(model_cfg, layout: Layout | None = None, *, lm_head: bool = False):
  """ShapeDtypeStructs of the LLM's params alone (llm.make_llm), e.g. its fp8 layout's or
  with the LM head of LlamaForCausalLM (not part of DAM-VLA)."""
  lm = llm.make_llm(model_cfg, lm_head=lm_head, layout=layout)
  tokens = jnp.zeros((1, 2), jnp.int32)
  return jax.eval_shape(lambda r: nn.meta.unbox(lm.init(r, tokens)["params"]), jax.random.key(0))


def init_params(config, key: jax.Array, *, device=None, transform: Callable = lambda p: p):
  """Random params in the checkpoint layout, initialised directly on one device (jit with
  out_shardings: a 7B model never materialises on the host); `transform` (e.g. a cast) runs
  inside the same program."""
  init = model_init(checkpoint_model(config), config)
  dev = jax.sharding.SingleDeviceSharding(device or jax.local_devices()[0])
  return jax.jit(lambda r: transform(init(r)), out_shardings=dev)(key)


def param_counts(config) -> dict[str, int]:
  """Parameter counts per top-level module (each vision tower apart), from abstract_params."""
  shapes = abstract_params(config)
  size = lambda tree: int(sum(x.size for x in jax.tree.leaves(tree)))
  counts = {}
  for name, sub in shapes.items():
    if name == "vision":
      for tower, t in sub.items():
        counts[f"vision/{tower}"] = size(t)
    else:
      counts[name] = size(sub)
  counts["total"] = size(shapes)
  return counts
