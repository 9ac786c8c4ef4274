"""§1.3 Action router: w = sigmoid(Linear(f_rea)), optionally LayerNorm first.

w < 0.5 runs the arm-movement head, w >= 0.5 the gripper-manipulation head.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import flax.linen as nn

from damvla_jax.model.layers import Dense, Norm

ARM, GRIPPER = 0, 1


class Router(nn.Module):
  layernorm: bool = False

  @nn.compact
  def __call__(self, latent):  # [B, D] float32 -> logit [B]
    x = Norm("layernorm", eps=1e-6, name="norm")(latent) if self.layernorm else latent
    return Dense(1, kernel_axes=("embed", None), kernel_init=nn.initializers.zeros_init(),
                 name="fc")(x.astype(jnp.float32))[..., 0]


def route(router_logit: jax.Array) -> jax.Array:
  """Head index per example: ARM (0) when w < 0.5, GRIPPER (1) when w >= 0.5."""
  return (jax.nn.sigmoid(router_logit) >= 0.5).astype(jnp.int32)
