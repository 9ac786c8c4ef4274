"""Analytic model FLOPs of one DAM-VLA train step, for MFU.

Counts the matrix products the model must do (2 * m * n * k each), the standard way MFU is
reported (PaLM appendix B; MaxText `calculate_tflops_training_per_device`):

  vision/dino, vision/siglip  patch embedding + the blocks that run (up to the feature layer)
  projector                   fused GELU MLP on the 256 fused patch tokens
  llm                         q/k/v/o + SwiGLU per layer, plus attention's quadratic term
                              (QK^T and AV: 4 * T * T * heads * head_dim; causal counts half,
                              the part a flash kernel computes), over [BOS, f_vis, text, rea, cog];
                              with llm.prune_last_layer the last layer's q/o, attention and MLP
                              run on the 2 latent rows only (its k/v on all T)
  router                      Linear(D -> 1)
  head/<name>                 each DiT head on B * repeated_steps noisy chunks (tokens:
                              condition + visual tokens + horizon), condition / time / input /
                              output projections included
A train step is 3x the forward (backward = 2x forward). Rematerialisation is *not* counted
(model FLOPs, not hardware FLOPs), nor are norms, softmax, embeddings lookups or the optimiser.

`jaxpr_matmul_flops` sums dot_general FLOPs of a traced function: an independent check of the
analytic count (used by tests/test_flops.py and printed by benchmarks/train_throughput.py).
"""

from __future__ import annotations

from typing import Any, Callable

import jax
from jax.extend import core as jcore

from damvla_jax.model.vision import tower_blocks


def block_flops(tokens: int, width: int, heads: int, kv_heads: int, mlp_dim: int, mlp: str,
                causal: bool, causal_full: bool = False,
                query_rows: int | None = None) -> dict[str, float]:
  """Forward FLOPs of one transformer block on one sequence of `tokens` tokens.

  Returns dict(proj=q/k/v/o, mlp=MLP, attn=QK^T + AV). `causal_full` counts the masked half
  too (what an unfused XLA attention computes; used to match a traced jaxpr exactly).
  query_rows: a block that computes only that many rows past its keys and values (Stack's
  out_rows): q/o, the MLP and attention's queries on those rows, k/v on all `tokens`. Those
  rows attend to (almost) every key, so nothing is halved for causal.
  """
  hd = width // heads
  rows = tokens if query_rows is None else query_rows
  proj = 2 * width * hd * (2 * heads * rows + 2 * kv_heads * tokens)
  n_mlp = 3 if mlp == "swiglu" else 2
  mlp_f = 2 * rows * width * mlp_dim * n_mlp
  attn = 4 * rows * tokens * heads * hd
  if causal and not causal_full and query_rows is None:
    attn = attn / 2
  return dict(proj=float(proj), mlp=float(mlp_f), attn=float(attn))


def _sum_block(tokens, depth, **kw) -> float:
  return depth * sum(block_flops(tokens, **kw).values())


def vit_flops(tower, model_cfg, batch: int) -> float:
  """One ViT tower: patch embedding + the blocks up to the feature layer."""
  n = (model_cfg.image_size // tower.patch_size) ** 2
  tokens = n + int(tower.cls_token) + tower.num_registers
  blocks = tower_blocks(tower.depth, model_cfg.vision_feature_layer)
  patch = 2 * n * (tower.patch_size ** 2 * 3) * tower.width
  body = _sum_block(tokens, blocks, width=tower.width, heads=tower.heads, kv_heads=tower.heads,
                    mlp_dim=tower.mlp_dim, mlp="gelu", causal=False)
  return batch * (patch + body)


def num_patches(model_cfg) -> int:
  return (model_cfg.image_size // model_cfg.dino.patch_size) ** 2


def llm_sequence_length(config) -> int:
  """[BOS, f_vis (256), prompt (max_text_len - 1), <rea>, <cog>] (model/llm.py)."""
  return num_patches(config.model) + config.data.max_text_len + 2


def projector_flops(model_cfg, batch: int) -> float:
  dims = [model_cfg.dino.width + model_cfg.siglip.width, *model_cfg.projector_hidden,
          model_cfg.llm.width]
  return batch * num_patches(model_cfg) * sum(2 * a * b for a, b in zip(dims[:-1], dims[1:]))


def llm_flops(config, batch: int, causal_full: bool = False) -> float:
  l = config.model.llm
  t = llm_sequence_length(config)
  kw = dict(width=l.width, heads=l.heads, kv_heads=l.kv_heads, mlp_dim=l.mlp_dim, mlp="swiglu",
            causal=True, causal_full=causal_full)
  if not l.prune_last_layer:
    return batch * _sum_block(t, l.depth, **kw)
  # The last layer computes the latents' two rows only (f_rea's and f_cog's: model/llm.py).
  return batch * (_sum_block(t, l.depth - 1, **kw) + _sum_block(t, 1, query_rows=2, **kw))


def dit_flops(model_cfg, num_vis_tokens: int, rows: int) -> float:
  """One DiT head on `rows` noisy chunks (batch x repeated_steps)."""
  h, m = model_cfg.head, model_cfg
  w = h.width
  tokens = 1 + num_vis_tokens + m.horizon
  cond = 2 * m.llm.width * w + 2 * 256 * w + 2 * w * w  # cond_proj, t_mlp1, t_mlp2
  inputs = 2 * num_vis_tokens * m.dino.width * w + 2 * m.horizon * m.action_dim * w
  out = 2 * tokens * w * m.action_dim
  body = _sum_block(tokens, h.depth, width=w, heads=h.heads, kv_heads=h.heads,
                    mlp_dim=h.mlp_ratio * w, mlp="gelu", causal=False)
  return rows * (cond + inputs + out + body)


def forward_flops(config, batch_size: int | None = None, causal_full: bool = False) -> dict[str, float]:
  """Forward FLOPs of the training forward pass (compute_loss), by component, plus 'total'."""
  b = config.batch_size if batch_size is None else batch_size
  m, ab = config.model, config.ablation
  out = {
      "vision/dino": vit_flops(m.dino, m, b),
      "vision/siglip": vit_flops(m.siglip, m, b),
      "projector": projector_flops(m, b),
      "llm": llm_flops(config, b, causal_full),
  }
  rows = b * m.diffusion.repeated_steps
  n_reg = m.dino.num_registers
  heads = {"arm": 1, "gripper": n_reg} if ab.dam else {"action": 1 + n_reg}
  if ab.dam:
    out["router"] = float(2 * b * m.llm.width)
  for name, n_vis in heads.items():
    out[f"head/{name}"] = dit_flops(m, n_vis if ab.vt else 0, rows)
  out["total"] = float(sum(out.values()))
  return out


def train_step_flops(config, batch_size: int | None = None) -> float:
  """Model FLOPs of one train step: forward + backward (2x forward)."""
  return 3.0 * forward_flops(config, batch_size)["total"]


def llm_tokens_per_step(config, batch_size: int | None = None) -> int:
  b = config.batch_size if batch_size is None else batch_size
  return b * llm_sequence_length(config)


# ----------------------------------------------------------------------------------------
# Independent check: dot_general FLOPs of a traced function.
# ----------------------------------------------------------------------------------------
def _dot_flops(eqn) -> float:
  lhs, _ = (v.aval for v in eqn.invars[:2])
  (contract_lhs, _), _ = eqn.params["dimension_numbers"]
  k = 1
  for d in contract_lhs:
    k *= lhs.shape[d]
  out = eqn.outvars[0].aval
  size = 1
  for s in out.shape:
    size *= s
  return 2.0 * size * k


def _jaxpr_flops(jaxpr) -> float:
  """FLOPs of the dot_generals in `jaxpr`: scan bodies times their length, each cond at its
  dearer branch."""
  total = 0.0
  for eqn in jaxpr.eqns:
    name = eqn.primitive.name
    if name == "dot_general":
      total += _dot_flops(eqn)
      continue
    if name == "while":
      raise ValueError("jaxpr_matmul_flops: a while loop has no static trip count")
    subs = [_jaxpr_flops(j) for j in jcore.jaxprs_in_params(eqn.params)]
    if not subs:
      continue
    if name == "cond":
      total += max(subs)  # one branch runs
    elif name == "scan":
      total += eqn.params["length"] * sum(subs)
    else:
      total += sum(subs)
  return total


def jaxpr_matmul_flops(fn: Callable, *args: Any) -> float:
  """Sum of 2*m*n*k over every dot_general `fn(*args)` traces to (scan bodies x length, each
  cond at its dearer branch: _jaxpr_flops).

  args may be abstract (jax.ShapeDtypeStruct). Fused kernels (cuDNN attention) are not dots
  and are not counted: trace with model.attention = "xla".
  """
  return _jaxpr_flops(jax.make_jaxpr(fn)(*args).jaxpr)
