"""The DiT block of §1.4 as four Pallas (Triton) kernels, for inference on a GPU.

At batch 1 the routed head runs 10 DDIM steps x 12 layers on 2 x ~18 tokens (the CFG pair).
Every GEMM is tiny, so XLA's program is launch bound: a dozen or more kernels per layer, each
a few microseconds, whatever their work. Here one layer is four launches:

  1. qkv = LN(x) W_qkv + b_qkv                                  (`_ln_dense_kernel`)
  2. x1  = x + sum_h softmax(q_h k_h^T / sqrt(d_h)) v_h W_o[h] + b_o   (`_attention_out_kernel`)
  3. u   = gelu_tanh(LN(x1) W_up + b_up)                         (`_ln_dense_kernel`)
  4. x2  = x1 + u W_down + b_down                                (`_dense_residual_kernel`)

Each kernel's grid is (row tiles, output-column tiles). A row tile holds whole sequences:
tokens are padded per sequence to a power of two (Triton's block sizes), and attention is
masked to the keys of the query's own sequence that are not padding. Kernel 2 recomputes the
(tiny) attention of all heads in every column tile and accumulates the output projection head
by head, so the attention output never goes to memory. LayerNorm and every accumulation are
float32; intermediates are stored in the compute dtype.

Same parameters as `layers.Block` (pre-LN without affine, tanh-GELU MLP, biases): `stack`
reads the `blocks` subtree of a DiT, fused or separate q / k / v, unrolled or scanned. Off a
GPU the kernels run in Pallas' interpreter (slow, exact), which is how the tests check them.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
import flax.linen as nn

_F32 = jnp.float32
_MIN_ROWS = 64  # rows per tile at least (Triton's dot wants >= 16; 64 fills a warp group)


def _pow2_at_least(n: int) -> int:
  return 1 << max(0, (n - 1).bit_length())


def _chunk(d: int, cap: int = 256) -> int:
  """The largest power of two <= cap that divides d (the K-loop chunk: loads must be powers of 2)."""
  c = 1
  while c * 2 <= cap and d % (c * 2) == 0:
    c *= 2
  return c


def check_supported(width: int, heads: int, mlp_dim: int) -> None:
  """Raise ValueError naming the field when these head sizes cannot run the kernels."""
  hd = width // heads
  if width % heads:
    raise ValueError(f"model.head.kernel=pallas: width {width} is not a multiple of heads {heads}")
  if hd < 16 or hd & (hd - 1):
    raise ValueError(f"model.head.kernel=pallas needs a power-of-two head_dim >= 16; "
                     f"width {width} / heads {heads} = {hd}")
  for name, n in (("width", width), ("mlp_dim", mlp_dim)):
    if _chunk(n) < 16:
      raise ValueError(f"model.head.kernel=pallas needs {name} ({n}) to be a multiple of 16")


def _layernorm_parts(x_ref, kc: int, eps: float):
  """Per-row mean and 1/std of a [rows, D] ref, in float32, reading it in kc-column chunks."""
  d = x_ref.shape[1]
  parts = range(d // kc)
  mean = sum(jnp.sum(x_ref[:, k * kc:(k + 1) * kc].astype(_F32), axis=1, keepdims=True)
             for k in parts) / d
  var = sum(jnp.sum(jnp.square(x_ref[:, k * kc:(k + 1) * kc].astype(_F32) - mean), axis=1,
                    keepdims=True) for k in parts) / d
  return mean, jax.lax.rsqrt(var + eps)


def _chunked_dot(x_ref, w_ref, kc: int, prologue=None):
  """sum over K chunks of prologue(x[:, chunk]) @ w[chunk, :], accumulated in float32 (K read
  kc columns at a time: Triton's loads must be powers of two)."""
  acc = jnp.zeros((x_ref.shape[0], w_ref.shape[1]), _F32)
  for k in range(x_ref.shape[1] // kc):
    xk = x_ref[:, k * kc:(k + 1) * kc]
    if prologue is not None:
      xk = prologue(xk)
    acc += jnp.dot(xk, w_ref[k * kc:(k + 1) * kc, :], preferred_element_type=_F32)
  return acc


def _ln_dense_kernel(x_ref, w_ref, b_ref, o_ref, *, kc: int, eps: float, gelu: bool):
  mean, inv = _layernorm_parts(x_ref, kc, eps)
  acc = _chunked_dot(x_ref, w_ref, kc, lambda xk: ((xk.astype(_F32) - mean) * inv).astype(w_ref.dtype))
  y = acc + b_ref[...].astype(_F32)[None, :]
  if gelu:
    y = jax.nn.gelu(y, approximate=True)
  o_ref[...] = y.astype(o_ref.dtype)


def _attention_out_kernel(qkv_ref, x_ref, wo_ref, bo_ref, o_ref, *, heads: int, seq_len: int,
                          seq_pad: int):
  rows = qkv_ref.shape[0]
  d = wo_ref.shape[0]
  hd = d // heads
  r = jax.lax.broadcasted_iota(jnp.int32, (rows, rows), 0)
  c = jax.lax.broadcasted_iota(jnp.int32, (rows, rows), 1)
  visible = (jax.lax.div(r, seq_pad) == jax.lax.div(c, seq_pad)) & (jax.lax.rem(c, seq_pad) < seq_len)
  scale = 1.0 / math.sqrt(hd)
  acc = jnp.zeros((rows, o_ref.shape[1]), _F32)
  for h in range(heads):
    q = qkv_ref[:, h * hd:(h + 1) * hd]
    k = qkv_ref[:, d + h * hd:d + (h + 1) * hd]
    v = qkv_ref[:, 2 * d + h * hd:2 * d + (h + 1) * hd]
    s = jnp.dot(q, k.T, preferred_element_type=_F32) * scale
    s = jnp.where(visible, s, -1e30)
    p = jnp.exp(s - jnp.max(s, axis=1, keepdims=True))
    p = p / jnp.sum(p, axis=1, keepdims=True)
    o = jnp.dot(p.astype(v.dtype), v, preferred_element_type=_F32)
    acc += jnp.dot(o.astype(wo_ref.dtype), wo_ref[h * hd:(h + 1) * hd, :], preferred_element_type=_F32)
  y = x_ref[...].astype(_F32) + acc + bo_ref[...].astype(_F32)[None, :]
  o_ref[...] = y.astype(o_ref.dtype)


def _dense_residual_kernel(u_ref, w_ref, b_ref, x_ref, o_ref, *, kc: int):
  acc = _chunked_dot(u_ref, w_ref, kc)
  y = x_ref[...].astype(_F32) + acc + b_ref[...].astype(_F32)[None, :]
  o_ref[...] = y.astype(o_ref.dtype)


def _call(kernel, out_cols: int, rows_tile: int, block_n: int, x, full_in, col_in, *,
          interpret: bool, num_warps: int):
  """pallas_call over (row tiles, column tiles of width block_n).

  full_in: [rows, K] operands read whole per row tile; col_in: (array, kind) with kind
  "w" ([K, N] weight, column tile), "b" ([N] bias, column tile) or "r" ([rows, N] residual,
  row and column tile). x fixes the output rows and dtype.
  """
  rows = x.shape[0]
  bn = _chunk(out_cols, block_n)  # a power of two dividing out_cols (3 x 32 = 96 -> 32)
  grid = (rows // rows_tile, out_cols // bn)
  specs, args = [], []
  for a in full_in:
    specs.append(pl.BlockSpec((rows_tile, a.shape[1]), lambda i, j: (i, 0)))
    args.append(a)
  for a, kind in col_in:
    if kind == "w":
      specs.append(pl.BlockSpec((a.shape[0], bn), lambda i, j: (0, j)))
    elif kind == "b":
      specs.append(pl.BlockSpec((bn,), lambda i, j: (j,)))
    else:
      specs.append(pl.BlockSpec((rows_tile, bn), lambda i, j: (i, j)))
    args.append(a)
  kwargs = {}
  if not interpret:
    from jax.experimental.pallas import triton as plgpu
    kwargs["compiler_params"] = plgpu.CompilerParams(num_warps=num_warps, num_stages=1)
  return pl.pallas_call(
      kernel, out_shape=jax.ShapeDtypeStruct((rows, out_cols), x.dtype), grid=grid,
      in_specs=specs, out_specs=pl.BlockSpec((rows_tile, bn), lambda i, j: (i, j)),
      interpret=interpret, **kwargs)(*args)


def layer_weights(p: dict, dtype) -> dict:
  """One Block's params -> the kernels' matrices: w_qkv [D, 3D] (q, k, v column blocks, heads
  major), w_o [D, D], w_up [D, F], w_down [F, D] and their biases, in the compute dtype."""
  a, m = p["attn"], p["mlp"]
  if "qkv" in a:
    kq = a["qkv"]["dense"]["kernel"]  # [D, 3, N, H]
    d = kq.shape[0]
    w_qkv, b_qkv = kq.reshape(d, -1), a["qkv"]["dense"]["bias"].reshape(-1)
  else:
    d = a["q"]["dense"]["kernel"].shape[0]
    w_qkv = jnp.concatenate([a[n]["dense"]["kernel"].reshape(d, -1) for n in "qkv"], axis=1)
    b_qkv = jnp.concatenate([a[n]["dense"]["bias"].reshape(-1) for n in "qkv"])
  if w_qkv.shape[1] != 3 * d:
    raise ValueError(f"model.head.kernel=pallas needs as many kv heads as heads; q/k/v project "
                     f"{d} -> {w_qkv.shape[1]} in all")
  o = a["o"]["dense"]
  w = dict(w_qkv=w_qkv, b_qkv=b_qkv, w_o=o["kernel"].reshape(d, d), b_o=o["bias"],
           w_up=m["up"]["dense"]["kernel"], b_up=m["up"]["dense"]["bias"],
           w_down=m["down"]["dense"]["kernel"], b_down=m["down"]["dense"]["bias"])
  return {k: v.astype(dtype) for k, v in w.items()}


def block(x, w: dict, *, heads: int, seq_len: int, seq_pad: int, eps: float = 1e-6,
          interpret: bool = False, block_n: int = 64, num_warps: int = 4):
  """One DiT layer. x: [rows, D] in the padded layout (rows = sequences x seq_pad); w from
  layer_weights. Returns the next [rows, D]."""
  d = x.shape[1]
  f = w["w_up"].shape[1]
  rows_tile = max(_MIN_ROWS, seq_pad)
  call = functools.partial(_call, rows_tile=rows_tile, block_n=block_n, interpret=interpret,
                           num_warps=num_warps)
  ln_dense = functools.partial(_ln_dense_kernel, kc=_chunk(d), eps=eps)
  qkv = call(functools.partial(ln_dense, gelu=False), 3 * d, x=x, full_in=[x],
             col_in=[(w["w_qkv"], "w"), (w["b_qkv"], "b")])
  attn = functools.partial(_attention_out_kernel, heads=heads, seq_len=seq_len, seq_pad=seq_pad)
  x1 = call(attn, d, x=x, full_in=[qkv], col_in=[(x, "r"), (w["w_o"], "w"), (w["b_o"], "b")])
  # qkv is the only full-row input of the attention kernel; x enters as the residual tile.
  u = call(functools.partial(ln_dense, gelu=True), f, x=x1, full_in=[x1],
           col_in=[(w["w_up"], "w"), (w["b_up"], "b")])
  return call(functools.partial(_dense_residual_kernel, kc=_chunk(f)), d, x=x1, full_in=[u],
              col_in=[(w["w_down"], "w"), (w["b_down"], "b"), (x1, "r")])


def pad_layout(x) -> tuple[jax.Array, int]:
  """[B, S, D] -> ([rows, D], seq_pad): each sequence padded with zeros to seq_pad (a power of
  two), and the batch to a whole number of row tiles."""
  b, s, d = x.shape
  seq_pad = _pow2_at_least(s)
  per_tile = max(1, _MIN_ROWS // seq_pad)
  bp = -(-b // per_tile) * per_tile
  x = jnp.pad(x, ((0, bp - b), (0, seq_pad - s), (0, 0)))
  return x.reshape(bp * seq_pad, d), seq_pad


def stack(blocks: dict, x, *, depth: int, heads: int, eps: float = 1e-6,
          interpret: bool | None = None, **kw):
  """A DiT's `blocks` params (Stack layout: layers_i unrolled, or `layers` scanned) applied to
  x [B, S, D] -> [B, S, D], as layers.Stack computes it (up to rounding)."""
  if interpret is None:
    interpret = jax.default_backend() != "gpu"
  blocks = nn.unbox(blocks)
  b, s, d = x.shape
  rows, seq_pad = pad_layout(x)
  run = functools.partial(block, heads=heads, seq_len=s, seq_pad=seq_pad, eps=eps,
                          interpret=interpret, **kw)
  if "layers" in blocks:  # scanned: params stacked on a leading layers axis
    stacked = jax.vmap(lambda p: layer_weights(p, x.dtype))(blocks["layers"]["block"])
    rows, _ = jax.lax.scan(lambda h, w: (run(h, w), None), rows, stacked)
  else:
    for i in range(depth):
      rows = run(rows, layer_weights(blocks[f"layers_{i}"]["block"], x.dtype))
  return rows.reshape(-1, seq_pad, d)[:b, :s]
