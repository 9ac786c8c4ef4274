"""§1.4 Dynamic action model: one CogACT-style DiT class, instantiated twice.

Tokens: [c, visual tokens..., 16 action tokens] + learned position embedding, where
  c = MLP(sinusoid(t)) + Linear(f_cog or the learned null vector)   (CFG, p = 0.1)
  visual tokens = Linear(f_cls) for the arm head, Linear(f_reg) for the gripper head.
Plain pre-LN blocks (no affine, eps 1e-6), full attention, tanh-GELU, qkv bias; a final
no-affine LayerNorm + zero-initialised Linear(H -> 7); condition outputs dropped.
"""

from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp
import flax.linen as nn

from damvla_jax.model.layers import Dense, Norm, _dtype, partitioned
from damvla_jax.model.layout import Layout
from damvla_jax.model.stack import Stack


def timestep_embedding(t: jax.Array, dim: int = 256, max_period: float = 10000.0) -> jax.Array:
  """Sinusoidal embedding in [cos, sin] order. t: [B] -> [B, dim] float32."""
  half = dim // 2
  freqs = jnp.exp(-math.log(max_period) * jnp.arange(half, dtype=jnp.float32) / half)
  args = t.astype(jnp.float32)[:, None] * freqs[None]
  emb = jnp.concatenate([jnp.cos(args), jnp.sin(args)], axis=-1)
  if dim % 2:
    emb = jnp.concatenate([emb, jnp.zeros_like(emb[:, :1])], axis=-1)
  return emb


class DiT(nn.Module):
  """Predicts the noise of a noisy action chunk.

  __call__(x_t [B, H, A], t int[B], f_cog [B, Dc], vis [B, V, Dv] | None, drop bool[B])
    -> eps [B, H, A] float32.
  `drop` replaces f_cog by the null vector (CFG).
  """
  width: int
  depth: int
  heads: int
  mlp_ratio: int = 4
  action_dim: int = 7
  horizon: int = 16
  num_vis_tokens: int = 0
  dtype: Any = jnp.float32
  scan: bool = True
  scan_unroll: bool = False
  remat: str = "none"
  attention: str = "xla"
  fused_qkv: bool = False

  @nn.compact
  def __call__(self, x_t, t, f_cog, vis=None, drop=None):
    dense = lambda f, name, **kw: Dense(f, kernel_axes=("act_in", "act_out"), dtype=self.dtype,
                                        name=name, **kw)
    null = self.param("null_cond", partitioned(nn.initializers.normal(0.02), (None,)), (f_cog.shape[-1],))
    if drop is not None:
      f_cog = jnp.where(drop[:, None], null[None].astype(f_cog.dtype), f_cog)
    z = dense(self.width, "cond_proj")(f_cog.astype(self.dtype))
    temb = timestep_embedding(t, 256)
    temb = dense(self.width, "t_mlp2")(nn.silu(dense(self.width, "t_mlp1")(temb.astype(self.dtype))))
    tokens = [(temb + z)[:, None]]
    if self.num_vis_tokens:
      if vis is None or vis.shape[1] != self.num_vis_tokens:
        raise ValueError(f"DiT expects {self.num_vis_tokens} visual tokens, got "
                         f"{None if vis is None else vis.shape}")
      tokens.append(dense(self.width, "vis_proj")(vis.astype(self.dtype)))
    tokens.append(dense(self.width, "action_proj")(x_t.astype(self.dtype)))
    x = jnp.concatenate(tokens, axis=1)
    pos = self.param("pos_embed", partitioned(nn.initializers.normal(0.02), (None, None, "act_out")),
                     (1, x.shape[1], self.width))
    x = x + pos.astype(self.dtype)
    block = dict(num_heads=self.heads, mlp_dim=self.mlp_ratio * self.width,
                 norm="layernorm_noaffine", norm_eps=1e-6, mlp="gelu_tanh", use_bias=True,
                 attention=self.attention, fused_qkv=self.fused_qkv, dtype=self.dtype)
    x, _ = Stack(self.depth, block, scan=self.scan, remat="none", scan_unroll=self.scan_unroll,
                 name="blocks")(x)
    x = Norm("layernorm_noaffine", eps=1e-6, dtype=self.dtype, name="final_norm")(x)
    out = dense(self.action_dim, "final_proj", kernel_init=nn.initializers.zeros_init())(x)
    return out[:, -self.horizon:].astype(jnp.float32)


def make_head(model_cfg, num_vis_tokens: int, name: str, layout: Layout | None = None) -> DiT:
  h, m, lay = model_cfg.head, model_cfg, layout or Layout.of(model_cfg)
  return DiT(width=h.width, depth=h.depth, heads=h.heads, mlp_ratio=h.mlp_ratio,
             action_dim=m.action_dim, horizon=m.horizon, num_vis_tokens=num_vis_tokens,
             dtype=_dtype(m.dtype), scan=lay.scan_layers, attention=m.attention,
             scan_unroll=lay.scan_unroll, fused_qkv=lay.fused_qkv, name=name)
