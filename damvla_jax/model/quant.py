"""fp8 weights and fused projections: the param layouts the model's fp8 and fused Dense layers read.

  fp8_quantize / fp8_matmul  per-slice float8_e4m3fn scales; one FP8 GEMM per Dense call
  fp8_kernel / quantize_fp8  trained float kernels -> float8 [F, K] kernels and column scales
  fuse_projections           Dense layers that read one input -> one Dense (fuse_qkv, fuse_gate_up)

Inference converts trained params with these at load (damvla_jax.inference.layout); training
never does.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import flax.linen as nn

Dtype = Any

FP8 = jnp.float8_e4m3fn
FP8_MAX = float(jnp.finfo(FP8).max)  # 448


def fp8_quantize(x: jax.Array, axis: int | None = -1) -> tuple[jax.Array, jax.Array]:
  """x -> (q float8_e4m3fn, scale float32) with x ~ q * scale: one scale per slice along
  `axis` (None: one for the whole tensor), the slice's absolute maximum mapped to e4m3's
  largest finite value (448). scale keeps `axis` as a size-1 dimension."""
  amax = jnp.max(jnp.abs(x), axis=axis, keepdims=axis is not None).astype(jnp.float32)
  scale = jnp.maximum(amax, jnp.float32(1e-12)) / FP8_MAX
  q = jnp.clip(x.astype(jnp.float32) / scale, -FP8_MAX, FP8_MAX).astype(FP8)
  return q, scale


def fp8_matmul(x: jax.Array, kernel_t: jax.Array, kernel_scale: jax.Array, n_in: int,
               out_dtype: Dtype) -> jax.Array:
  """x [..., *in] @ a quantized kernel -> [..., F] in out_dtype.

  kernel_t: float8 [F, K] (the kernel flattened to [K, F], transposed); kernel_scale: float32
  [F], one per output column. The activation is quantized per row (token) on the fly, so one
  outlier token (LLaMA's BOS) does not flatten the others' precision. The product of the two
  float8 operands is one FP8 GEMM on Hopper / Ada GPUs (both operands K-major: XLA inserts no
  transpose), accumulated in float32 and written in bf16 (or float32); the row and column
  scales are applied to its output, an elementwise op XLA fuses into the consumer. Elsewhere
  XLA upcasts the operands: the same values."""
  lead = x.shape[:x.ndim - n_in]
  xq, x_scale = fp8_quantize(x.reshape(*lead, -1), axis=-1)  # [..., K], [..., 1]
  acc = jnp.float32 if jnp.dtype(out_dtype) == jnp.float32 else jnp.bfloat16
  y = jax.lax.dot_general(xq, kernel_t, (((xq.ndim - 1,), (1,)), ((), ())),
                          preferred_element_type=acc)
  return (y.astype(jnp.float32) * (x_scale * kernel_scale.astype(jnp.float32))).astype(out_dtype)


def fp8_kernel(kernel: jax.Array, n_lead: int, f: int) -> tuple[jax.Array, jax.Array]:
  """A Dense kernel [*lead, *in, *features] -> (float8 [*lead, F, K], float32 scale [*lead, F]):
  the layout and per-column scales `fp8_matmul` reads. n_lead: the stacked-layers axes (1
  under scan_layers, else 0); f: the product of the features."""
  lead = kernel.shape[:n_lead]
  w = jnp.swapaxes(kernel.reshape(*lead, -1, f), -1, -2)  # [*lead, F, K]
  q, scale = fp8_quantize(w, axis=-1)
  return q, scale[..., 0]


_fp8_kernel_jit = jax.jit(fp8_kernel, static_argnums=(1, 2))  # one program per kernel shape


def quantize_fp8(params, target):
  """Trained params -> the params of the same model with some Dense layers at matmul=fp8.

  target: the fp8 model's param tree (shapes suffice: `jax.eval_shape` of its init). Wherever
  it holds `kernel_fp8`, the trained `kernel` is converted by `fp8_kernel`; every other leaf is
  passed through (and must exist in `params`). Raises ValueError naming the path otherwise."""
  def walk(p, t, path):
    if not isinstance(t, dict):
      return p
    if not isinstance(p, dict):
      raise ValueError(f"quantize_fp8: {'/'.join(path)} is a leaf in params, a subtree in the target")
    if "kernel_fp8" in t:
      if "kernel" not in p:
        raise ValueError(f"quantize_fp8: {'/'.join(path)} has no 'kernel' to quantize "
                         f"(keys {sorted(p)})")
      shape = nn.meta.unbox(t["kernel_fp8"]).shape
      q, scale = _fp8_kernel_jit(p["kernel"], len(shape) - 2, shape[-2])
      if q.shape != tuple(shape):
        raise ValueError(f"quantize_fp8: {'/'.join(path)}/kernel {tuple(p['kernel'].shape)} does "
                         f"not flatten to the fp8 kernel's {tuple(shape)}")
      out = {"kernel_fp8": q, "kernel_scale": scale}
      if "bias" in t:
        out["bias"] = p["bias"]
      return out
    missing = sorted(set(t) - set(p))
    if missing:
      raise ValueError(f"quantize_fp8: params lack {missing} under '{'/'.join(path) or '<root>'}'")
    return {k: walk(p[k], t[k], path + (k,)) for k in t}
  return walk(params, target, ())


def fuse_projections(tree, names: tuple[str, ...], fused: str, n_out: int):
  """Params of Dense layers `names` that read the same input -> one Dense `fused` whose output
  has a new axis of len(names) before the n_out feature axes, wherever a subtree holds all of
  them (scanned stacks too: leading axes are kept). Float params: kernel [..., E, *out] ->
  [..., E, n, *out], bias [..., *out] -> [..., n, *out]. fp8 params (quantize_fp8's layout):
  kernel_fp8 [..., F, K] and kernel_scale [..., F] concatenated along F, which is what the
  fused fp8 Dense reads (its columns in the same order, each with its own scale), so nothing
  is requantized. Anything else is unchanged. Raises ValueError naming the subtree if the
  parts differ in shape."""
  if not isinstance(tree, dict):
    return tree
  if not all(isinstance(tree.get(n), dict) and "dense" in tree[n] for n in names):
    return {k: fuse_projections(v, names, fused, n_out) for k, v in tree.items()}
  parts = [tree[n]["dense"] for n in names]
  shapes = [{k: tuple(v.shape) for k, v in p.items()} for p in parts]
  if any(s != shapes[0] for s in shapes):
    raise ValueError(f"fuse_projections: {'/'.join(names)} differ in shape ({shapes}); "
                     f"only equal projections fuse into '{fused}'")
  def join(name):
    leaves = [p[name] for p in parts]
    if name == "kernel_fp8":
      return jnp.concatenate(leaves, axis=-2)
    if name == "kernel_scale":
      return jnp.concatenate(leaves, axis=-1)
    return jnp.stack(leaves, axis=-(n_out + 1))  # kernel / bias
  out = {k: fuse_projections(v, names, fused, n_out) for k, v in tree.items() if k not in names}
  out[fused] = {"dense": {name: join(name) for name in parts[0]}}
  return out


def fuse_qkv(tree):
  """Separate q / k / v projections -> the fused_qkv layout (Attention.fused_qkv: one
  [..., E, 3, N, H] kernel, float or fp8; fuse_projections). Grouped-query attention (k / v
  narrower than q) raises ValueError."""
  try:
    return fuse_projections(tree, ("q", "k", "v"), "qkv", 2)
  except ValueError as e:
    raise ValueError(f"fuse_qkv: q / k / v differ in shape: grouped-query attention ({e})") from None


def fuse_gate_up(tree):
  """A SwiGLU MLP's gate and up projections -> Mlp.fused_gate_up's layout (one [..., E, 2, F]
  kernel, float or fp8; fuse_projections)."""
  return fuse_projections(tree, ("gate", "up"), "gate_up", 1)
