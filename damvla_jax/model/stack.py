"""`Stack`: `depth` Blocks scanned over a `layers` axis (or unrolled), with a named
rematerialisation policy (REMAT_POLICIES, model.remat) and the LLM's row tail (out_rows).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import flax.linen as nn

from damvla_jax.model.attention import ATTENTION_FWD_PRIMITIVES
from damvla_jax.model.layers import Block, take_rows

_save_norms = jax.checkpoint_policies.save_only_these_names("norm_out", "norm_stat")


def dots_attention_saveable(prim, *args, **params) -> bool:
  """`dots` (matmuls without batch dimensions) plus cuDNN attention's forward outputs.

  Under `dots` alone a custom-VJP attention is a primitive the policy does not save, so the
  rematerialised backward runs the flash-attention forward kernel a second time only to get the
  output and softmax statistics its backward kernel reads. Saving them costs one activation of
  the attention output (bf16) and one float32 [batch, heads, length] per layer."""
  return (prim.name in ATTENTION_FWD_PRIMITIVES
          or jax.checkpoint_policies.dots_with_no_batch_dims_saveable(prim, *args, **params))


def dots_attention_norms_saveable(prim, *args, **params) -> bool:
  """`dots_attention` plus the blocks' two pre-norm outputs ("norm_out", bf16) and every norm's
  per-token statistics ("norm_stat", [..., 1] float32). The weight gradients of q/k/v and of the
  MLP's input projections read the outputs, the norm's own backward reads the statistics; under
  `dots` each norm's float32 reduction over the residual stream is recomputed for them."""
  return dots_attention_saveable(prim, *args, **params) or _save_norms(prim, *args, **params)


REMAT_POLICIES = {
    "nothing_saveable": jax.checkpoint_policies.nothing_saveable,
    "dots": jax.checkpoint_policies.dots_with_no_batch_dims_saveable,
    "dots_attention": dots_attention_saveable,
    "dots_attention_norms": dots_attention_norms_saveable,
    "qkv_proj_out": jax.checkpoint_policies.save_only_these_names("qkv", "attn_out", "mlp_out"),
    "everything_saveable": jax.checkpoint_policies.everything_saveable,
}


def _gather_at(x, at, rows=None):
  """x [B, S, D] (or [B, R, D], the rows `rows` [B, R] of it) at positions `at` [B] -> [B, D]."""
  if rows is not None:
    at = jnp.argmax(rows == at[:, None], axis=1)
  return jnp.take_along_axis(x, at[:, None, None], axis=1)[:, 0]


class _ScanBody(nn.Module):
  """One scanned layer: applies the block and gathers its output at `collect_at`."""
  block: dict

  @nn.compact
  def __call__(self, x, positions, collect_at, rows=None):
    x = Block(**self.block, name="block")(x, positions, rows)
    return x, (None if collect_at is None else _gather_at(x, collect_at, rows))


class Stack(nn.Module):
  """`depth` Blocks, scanned (params stacked on a leading `layers` axis) or unrolled.

  Returns (x, per_layer) where per_layer[l] = output of layer l gathered at `collect_at`
  ([depth, B, D]) when `collect_at` ([B] positions) is given, else None.

  out_rows (int [B, R]): the last layer computes only these rows past its keys and values, and
  x comes back as [B, R, D] (the LLM's latents read two rows of its last layer: the rest of that
  layer is work nothing reads). collect_at must then be one of each example's out_rows.
  """
  depth: int
  block: dict
  scan: bool = True
  remat: str = "none"
  # With scan: unroll the scan fully (a straight-line program over the stacked params; the
  # train step's Layout.scan_unroll, model.scan_unroll).
  scan_unroll: bool = False

  @nn.compact
  def __call__(self, x, positions=None, collect_at=None, out_rows=None):
    body = _ScanBody
    policy = None
    if self.remat != "none":
      if self.remat not in REMAT_POLICIES:
        raise ValueError(f"model.remat={self.remat!r}; expected one of none, {', '.join(REMAT_POLICIES)}")
      policy = REMAT_POLICIES[self.remat]
      body = nn.remat(body, policy=policy, prevent_cse=not self.scan)
    if self.scan and out_rows is not None and not self.is_initializing():
      return self._scan_then_row_tail(x, positions, collect_at, out_rows, policy)
    if self.scan:
      def step(module, carry, _):
        y, g = module(carry, positions, collect_at)
        return y, g
      scanned = nn.scan(step, variable_axes={"params": 0}, split_rngs={"params": True},
                        length=self.depth, unroll=self.depth if self.scan_unroll else 1,
                        metadata_params={nn.PARTITION_NAME: "layers"})
      x, per_layer = scanned(body(self.block, name="layers"), x, None)
      x = take_rows(x, out_rows)  # init: every row was computed; the same rows come back
      return x, per_layer
    outs = []
    for i in range(self.depth):
      rows = out_rows if i == self.depth - 1 else None
      x, g = body(self.block, name=f"layers_{i}")(x, positions, collect_at, rows)
      outs.append(g)
    return x, (jnp.stack(outs) if collect_at is not None else None)

  def _scan_then_row_tail(self, x, positions, collect_at, out_rows, policy):
    """The scanned stack with out_rows: a lax.scan over the first depth - 1 slices of the stacked
    params, then the last layer on its own slice (rows `out_rows` only). The params keep the
    layout nn.scan made at init (`layers/block/...`, stacked), so nothing else sees a
    difference. The slices are copied out of the stacks and the two gradient pieces summed back
    into them every step; one scan over every layer with a lax.cond in its last iteration
    avoids that, but the GPU compiler copies a conditional's operands and results, which cost
    more (docs/design.md)."""
    stacked = self.variables["params"]["layers"]
    layer = self._layer_fn(positions, collect_at)
    if policy is not None:
      layer = jax.checkpoint(layer, policy=policy, prevent_cse=False)
    n = self.depth - 1
    per_layer = []
    if n:
      x, g = jax.lax.scan(lambda h, p: layer(p, h, None), x, jax.tree.map(lambda a: a[:n], stacked),
                          unroll=n if self.scan_unroll else 1)
      per_layer.append(g)
    x, g = layer(jax.tree.map(lambda a: a[n], stacked), x, out_rows)
    if collect_at is None:
      return x, None
    return x, jnp.concatenate(per_layer + [g[None]], axis=0)

  def _layer_fn(self, positions, collect_at):
    """One layer as a pure function (params slice p, x, rows) -> (x, gathered): the row tail
    runs the layers on slices of the stacks nn.scan made at init."""
    def apply(p, h, rows):
      return _ScanBody(self.block, parent=None).apply({"params": p}, h, positions, collect_at, rows)
    return apply
