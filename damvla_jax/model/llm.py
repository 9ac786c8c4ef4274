"""§1.2 Language model: a LLaMA-2 decoder over [BOS, f_vis, prompt, <rea>, <cog>].

  f_rea: hidden state at the reasoning token after layer `reasoning_layer` (default 2).
  f_cog: hidden state at the cognition token after the last layer and the final RMSNorm.

Only those two rows of the last layer are read, so (llm.prune_last_layer, the default) that
layer computes only them past its keys and values: its q/o projections and MLP on 2 rows
instead of ~300 (stack.Stack out_rows). The latents are the same numbers either way.

Batches are right padded; each example's latents are gathered at its own positions, so
padding never reaches them (attention is causal and padding sits after the latents).
"""

from __future__ import annotations

from typing import Any

import jax.numpy as jnp
import flax.linen as nn

from damvla_jax import sharding
from damvla_jax.model.layers import Dense, Norm, _dtype, partitioned
from damvla_jax.model.layout import Layout
from damvla_jax.model.stack import Stack


def multimodal_sequence(text_embeds, token_mask, vis_embeds, rea_embed, cog_embed):
  """Builds [BOS, vis..., text[1:]..., <rea>, <cog>, pad...] and the latent positions.

  text_embeds: [B, L, D] (position 0 is BOS), token_mask: bool[B, L], vis_embeds: [B, V, D],
  rea_embed / cog_embed: [D].  Returns (seq [B, 1 + V + (L - 1) + 2, D], p_rea [B], p_cog [B]).
  """
  b, _, d = text_embeds.shape
  v = vis_embeds.shape[1]
  n_text = jnp.sum(token_mask.astype(jnp.int32), axis=1)  # includes BOS
  tail = jnp.zeros((b, 2, d), text_embeds.dtype)
  seq = jnp.concatenate([text_embeds[:, :1], vis_embeds.astype(text_embeds.dtype),
                         text_embeds[:, 1:], tail], axis=1)
  p_rea = v + n_text
  p_cog = p_rea + 1
  pos = jnp.arange(seq.shape[1])[None, :, None]
  seq = jnp.where(pos == p_rea[:, None, None], rea_embed.astype(seq.dtype), seq)
  seq = jnp.where(pos == p_cog[:, None, None], cog_embed.astype(seq.dtype), seq)
  return seq, p_rea, p_cog


class Llama(nn.Module):
  """LLaMA-2 decoder: RMSNorm, RoPE, SwiGLU, optional grouped-query attention."""
  vocab_size: int
  width: int
  depth: int
  heads: int
  kv_heads: int
  mlp_dim: int
  rope_theta: float = 10000.0
  norm_eps: float = 1e-5
  reasoning_layer: int = 2
  lm_head: bool = False
  dtype: Any = jnp.float32
  scan: bool = True
  scan_unroll: bool = False
  remat: str = "none"
  attention: str = "xla"
  matmul: str = ""  # the decoder layers' projections: "" (dtype) | "fp8" (inference: layers.Dense)
  fused_qkv: bool = False  # one q/k/v projection per layer (needs kv_heads == heads)
  fused_gate_up: bool = False  # one gate/up projection per layer (layers.Mlp.fused_gate_up)
  prune_last_layer: bool = True  # latents(): the last layer computes only the latent rows
  adapters: Any = None  # the blocks' LoRA fields (Layout.adapters("llm")), or None

  def setup(self):
    self.embed = nn.Embed(self.vocab_size, self.width, dtype=self.dtype, param_dtype=jnp.float32,
                          embedding_init=partitioned(nn.initializers.normal(0.02), ("vocab", "embed")))
    block = dict(num_heads=self.heads, num_kv_heads=self.kv_heads, mlp_dim=self.mlp_dim,
                 norm="rmsnorm", norm_eps=self.norm_eps, mlp="swiglu", use_bias=False,
                 use_rope=True, rope_theta=self.rope_theta, causal=True,
                 attention=self.attention, matmul=self.matmul, fused_qkv=self.fused_qkv,
                 fused_gate_up=self.fused_gate_up, dtype=self.dtype, **(self.adapters or {}))
    self.layers = Stack(self.depth, block, scan=self.scan, remat=self.remat, scan_unroll=self.scan_unroll)
    self.final_norm = Norm("rmsnorm", eps=self.norm_eps, dtype=self.dtype)
    if self.lm_head:
      self.head = Dense(self.vocab_size, kernel_axes=("embed", "vocab"), use_bias=False, dtype=self.dtype)
    init = partitioned(nn.initializers.normal(0.02), ("embed",))
    self.reasoning_token = self.param("reasoning_token", init, (self.width,))
    self.cognition_token = self.param("cognition_token", init, (self.width,))

  def decode(self, embeds, collect_at=None, out_rows=None):
    """embeds [B, S, D] -> (final-normed hidden [B, S, D], per-layer hidden at collect_at [L, B, D]).

    out_rows (int [B, R]): the last layer computes only these rows; hidden is [B, R, D]."""
    b, s, _ = embeds.shape
    positions = jnp.broadcast_to(jnp.arange(s)[None], (b, s))
    x = sharding.constrain(embeds, ("batch", "length", "act_embed"))
    x, per_layer = self.layers(x, positions, collect_at, out_rows=out_rows)
    return self.final_norm(x), per_layer

  def __call__(self, tokens):
    """Plain LM forward (for weight-import checks): tokens [B, S] -> (hidden, logits or None)."""
    h, _ = self.decode(self.embed(tokens))
    return h, (self.head(h).astype(jnp.float32) if self.lm_head else None)

  def latents(self, vis_embeds, tokens, token_mask):
    """DAM-VLA forward: returns (f_rea [B, D], f_cog [B, D]) in float32."""
    if not 1 <= self.reasoning_layer <= self.depth:
      raise ValueError(f"llm.reasoning_layer={self.reasoning_layer} is outside 1..{self.depth}")
    seq, p_rea, p_cog = multimodal_sequence(self.embed(tokens), token_mask, vis_embeds,
                                            self.reasoning_token, self.cognition_token)
    if self.prune_last_layer:
      h, per_layer = self.decode(seq, collect_at=p_rea, out_rows=jnp.stack([p_rea, p_cog], axis=1))
      f_cog = h[:, 1]
    else:
      h, per_layer = self.decode(seq, collect_at=p_rea)
      f_cog = jnp.take_along_axis(h, p_cog[:, None, None], axis=1)[:, 0]
    f_rea = per_layer[self.reasoning_layer - 1]
    return f_rea.astype(jnp.float32), f_cog.astype(jnp.float32)


def fuses_qkv(model_cfg, layout: Layout) -> bool:
  """Whether the LLM runs one q/k/v projection per layer: Layout.fused_qkv, where the LLM has as
  many kv heads as heads (no grouped-query attention). fp8 too: quant.fuse_qkv joins the
  quantized kernels and their column scales."""
  l = model_cfg.llm
  return layout.fused_qkv and int(l.kv_heads) == int(l.heads)


def make_llm(model_cfg, lm_head: bool = False, layout: Layout | None = None) -> Llama:
  l, m, lay = model_cfg.llm, model_cfg, layout or Layout.of(model_cfg)
  return Llama(vocab_size=l.vocab_size, width=l.width, depth=l.depth, heads=l.heads,
               kv_heads=l.kv_heads, mlp_dim=l.mlp_dim, rope_theta=l.rope_theta,
               norm_eps=l.norm_eps, reasoning_layer=l.reasoning_layer, lm_head=lm_head,
               dtype=_dtype(m.dtype), scan=lay.scan_layers, remat=m.remat, attention=m.attention,
               scan_unroll=lay.scan_unroll, matmul=lay.llm_matmul, fused_qkv=fuses_qkv(m, lay),
               fused_gate_up=lay.fused_gate_up,
               prune_last_layer=bool(l.prune_last_layer), adapters=lay.adapters("llm") or None,
               name="llm")
