"""The transformer block shared by every tower: ViT (DINOv2, SigLIP), LLaMA, DiT.

One `Block` class with switches (norm type, MLP type, LayerScale, RoPE, causal, biases), and
one `Stack` that runs `depth` blocks, scanned over a `layers` axis with a rematerialisation
policy. Parameters carry logical axis names (see sharding.py).
"""

from __future__ import annotations

import contextlib
import functools
import logging
import math
from typing import Any, Callable

import jax
import jax.numpy as jnp
import flax.linen as nn
import optax
from jax.ad_checkpoint import checkpoint_name

from damvla_jax import sharding, tree_paths

Dtype = Any

default_kernel_init = nn.initializers.lecun_normal()


def _dtype(name: str | Dtype) -> Dtype:
  return jnp.dtype(name) if isinstance(name, str) else name


def partitioned(init: Callable, axes: tuple) -> Callable:
  return nn.with_logical_partitioning(init, axes)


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


class Dense(nn.Module):
  """DenseGeneral with logical partitioning. kernel: [*in_shape, *features].

  matmul "fp8" (inference): the params hold `kernel_fp8` [F, K] float8 and `kernel_scale` [F]
  instead of `kernel` (`quantize_fp8` converts trained params) and the product is one FP8 GEMM
  per call (`fp8_matmul`). Initialising an fp8 Dense gives those leaves' shapes (zeros): it is
  not trainable.
  """
  features: int | tuple[int, ...]
  axis: int | tuple[int, ...] = -1
  kernel_axes: tuple = ()
  use_bias: bool = True
  dtype: Dtype = jnp.float32
  kernel_init: Callable = default_kernel_init
  matmul: str = ""  # "" (dtype's dot) | "fp8"

  @nn.compact
  def __call__(self, x):
    features = (self.features,) if isinstance(self.features, int) else tuple(self.features)
    bias_axes = self.kernel_axes[-len(features):] if self.kernel_axes else ()
    if self.matmul == "fp8":
      return self._fp8(x, features, bias_axes)
    if self.matmul:
      raise ValueError(f"Dense matmul={self.matmul!r}; expected '' or 'fp8'")
    return nn.DenseGeneral(
        features=features, axis=self.axis, use_bias=self.use_bias, dtype=self.dtype,
        param_dtype=jnp.float32,
        kernel_init=partitioned(self.kernel_init, self.kernel_axes),
        bias_init=partitioned(nn.initializers.zeros_init(), bias_axes),
        name="dense")(x)

  def _fp8(self, x, features, bias_axes):
    axis = (self.axis,) if isinstance(self.axis, int) else tuple(self.axis)
    n_in = len(axis)
    if tuple(a % x.ndim for a in axis) != tuple(range(x.ndim - n_in, x.ndim)):
      raise ValueError(f"Dense matmul=fp8 contracts trailing axes only, got axis={self.axis}")
    k = math.prod(x.shape[x.ndim - n_in:])
    f = math.prod(features)
    ax = tuple(self.kernel_axes)
    # [F, K] named by the first named output axis (a fused projection's stacking axis is
    # unnamed) and the first input axis
    w_axes = (next((a for a in ax[n_in:] if a), None), ax[0]) if ax else ()
    # A trained kernel under this name means the params were not converted: fail clearly
    # rather than read zeros.
    if self.has_variable("params", "dense") and "kernel" in self.variables["params"]["dense"]:
      raise ValueError(f"{'/'.join(self.scope.path)}: model matmul=fp8 needs params converted by "
                       "damvla_jax.model.layers.quantize_fp8 (found a float kernel)")
    dense = _Fp8Params(k, f, w_axes, self.use_bias, bias_axes, features, name="dense")
    kernel_t, scale, bias = dense()
    y = fp8_matmul(x, kernel_t, scale, n_in, self.dtype).reshape(*x.shape[:x.ndim - n_in], *features)
    if bias is not None:
      y = y + bias.astype(self.dtype)
    return y


class _Fp8Params(nn.Module):
  """The leaves of an fp8 Dense, under the same `dense` scope as nn.DenseGeneral's."""
  k: int
  f: int
  kernel_axes: tuple
  use_bias: bool
  bias_axes: tuple
  features: tuple

  @nn.compact
  def __call__(self):
    zeros = nn.initializers.zeros_init()
    kernel_t = self.param("kernel_fp8", partitioned(zeros, self.kernel_axes), (self.f, self.k), FP8)
    scale = self.param("kernel_scale", partitioned(nn.initializers.ones_init(), self.kernel_axes[:1]),
                       (self.f,), jnp.float32)
    bias = (self.param("bias", partitioned(zeros, self.bias_axes), self.features, jnp.float32)
            if self.use_bias else None)
    return kernel_t, scale, bias


class Norm(nn.Module):
  """LayerNorm (affine or not) or RMSNorm, computed in float32. The per-token statistics (mean
  square + eps; mean and variance + eps) are named "norm_stat" for remat policies: they are what
  the norm's backward needs besides its input, so a policy that keeps them
  (dots_attention_norms: [..., 1] floats each) saves the backward one reduction per norm."""
  kind: str = "layernorm"  # layernorm | layernorm_noaffine | rmsnorm
  eps: float = 1e-6
  dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, x):
    d = x.shape[-1]
    xf = x.astype(jnp.float32)
    if self.kind == "rmsnorm":
      ms = checkpoint_name(jnp.mean(xf * xf, axis=-1, keepdims=True) + self.eps, "norm_stat")
      y = xf * jax.lax.rsqrt(ms)
      scale = self.param("scale", partitioned(nn.initializers.ones_init(), ("norm",)), (d,))
      return (y * scale).astype(self.dtype)
    mean = checkpoint_name(jnp.mean(xf, axis=-1, keepdims=True), "norm_stat")
    var = checkpoint_name(jnp.mean(jnp.square(xf - mean), axis=-1, keepdims=True) + self.eps,
                          "norm_stat")
    y = (xf - mean) * jax.lax.rsqrt(var)
    if self.kind == "layernorm":
      scale = self.param("scale", partitioned(nn.initializers.ones_init(), ("norm",)), (d,))
      bias = self.param("bias", partitioned(nn.initializers.zeros_init(), ("norm",)), (d,))
      y = y * scale + bias
    elif self.kind != "layernorm_noaffine":
      raise ValueError(f"unknown norm kind {self.kind!r}")
    return y.astype(self.dtype)


def rope(x: jax.Array, positions: jax.Array, theta: float) -> jax.Array:
  """Rotary embedding, LLaMA/HF layout (rotate_half). x: [B, S, N, D], positions: [B, S]."""
  d = x.shape[-1]
  freqs = 1.0 / (theta ** (jnp.arange(0, d, 2, dtype=jnp.float32) / d))  # [D/2]
  angles = positions.astype(jnp.float32)[..., None] * freqs  # [B, S, D/2]
  angles = jnp.concatenate([angles, angles], axis=-1)[:, :, None, :]  # [B, S, 1, D]
  cos, sin = jnp.cos(angles), jnp.sin(angles)
  xf = x.astype(jnp.float32)
  x1, x2 = xf[..., : d // 2], xf[..., d // 2:]
  rotated = jnp.concatenate([-x2, x1], axis=-1)
  return (xf * cos + rotated * sin).astype(x.dtype)


_CUDNN_FALLBACKS: set = set()
_TARGET_PLATFORM: list[str] = []


@contextlib.contextmanager
def target_platform(name: str):
  """Trace as if for `name` ("gpu") while JAX's default backend is another: for compiling
  ahead of time for a GPU on a machine without one (benchmarks/gpu_aot.py), where the
  lowering's devices come from a topology, not from jax.default_backend()."""
  _TARGET_PLATFORM.append(name)
  try:
    yield
  finally:
    _TARGET_PLATFORM.pop()


def platform() -> str:
  """The platform the model is traced for: jax.default_backend(), or `target_platform`'s."""
  return _TARGET_PLATFORM[-1] if _TARGET_PLATFORM else jax.default_backend()


def cudnn_unsupported(q, k, causal: bool = False) -> str | None:
  """Why cuDNN flash attention cannot take these operands (None: it can, as far as we know)."""
  if platform() != "gpu":
    return f"backend is {platform()}"
  if q.dtype not in (jnp.bfloat16, jnp.float16) or k.dtype != q.dtype:
    return f"dtype {q.dtype} (cuDNN needs bf16/fp16)"
  if q.shape[-1] % 8 or q.shape[-1] > 128:
    return f"head_dim {q.shape[-1]} (cuDNN needs a multiple of 8, <= 128)"
  if causal and q.shape[1] != k.shape[1] and (q.shape[1] % 2 or k.shape[1] % 2):
    return (f"odd-length causal cross-attention q {q.shape[1]} / kv {k.shape[1]} (only causal "
            "self-attention is padded)")
  return None


def even_length_attention(q, k, v, *, causal: bool, implementation: str):
  """dot_product_attention with odd sequence lengths padded to even ones, the same result.

  cuDNN's training rule rejects odd lengths (jax 0.11 checks `bias is not None` on its
  placeholder bias under grad, raised while differentiating, too late to fall back). So one
  zero token is appended to q / k / v where a length is odd, and the output is sliced back.
  - Without a causal mask, the pad key is masked by `key_value_seq_lengths` (cuDNN's padding
    mask).
  - Causal self-attention needs no mask: the pad comes after every real query.
  A pad query row's output is dropped, so it adds nothing to the gradients. DINOv2's 261
  tokens (1 + 4 registers + 256 patches) and the gripper head's 21 take cuDNN this way.
  """
  b, t, s = q.shape[0], q.shape[1], k.shape[1]
  pad = lambda x, n: jnp.pad(x, ((0, 0), (0, n), (0, 0), (0, 0))) if n else x
  nq, nk = t % 2, s % 2
  kv_len = jnp.full((b,), s, jnp.int32) if nk and not causal else None
  out = jax.nn.dot_product_attention(pad(q, nq), pad(k, nk), pad(v, nk), is_causal=causal,
                                     key_value_seq_lengths=kv_len, implementation=implementation)
  return out[:, :t]


def attention_op(q, k, v, *, causal: bool, implementation: str | None, mask=None):
  """[B, T, N, H] x [B, S, K, H] -> [B, T, N, H]; GQA when K < N. mask: bool [B, T, S], the
  keys each query may attend to (None: all); a masked call runs XLA's attention.

  implementation "cudnn" runs cuDNN
  flash attention where it supports the call (bf16/fp16 on
  a GPU; odd lengths padded by `even_length_attention`) and falls back to XLA's
  einsum-softmax-einsum per call otherwise (logged once per shape), so float32 and CPU runs
  are the XLA path, bit for bit.
  """
  if mask is not None:
    return jax.nn.dot_product_attention(q, k, v, mask=mask[:, None], is_causal=causal,
                                        implementation="xla")
  if implementation == "cudnn":
    reason = cudnn_unsupported(q, k, causal)
    if reason is None:
      try:
        return even_length_attention(q, k, v, causal=causal, implementation="cudnn")
      except (NotImplementedError, ValueError, RuntimeError) as e:  # raised while tracing
        reason = f"{type(e).__name__}: {e}"
    key = (q.shape, k.shape, str(q.dtype), causal)
    # Off a GPU, and for float32 calls, the XLA path is what cudnn means (the default config
    # runs unchanged on CPU): warn only about a GPU call cuDNN could not take.
    quiet = platform() != "gpu" or q.dtype == jnp.float32
    if key not in _CUDNN_FALLBACKS and not quiet:
      _CUDNN_FALLBACKS.add(key)
      logging.warning("attention=cudnn falls back to xla for q%s k%s %s causal=%s: %s",
                      q.shape, k.shape, q.dtype, causal, reason)
  elif implementation not in (None, "xla"):
    raise ValueError(f"model.attention={implementation!r}; expected 'xla' or 'cudnn'")
  return jax.nn.dot_product_attention(q, k, v, is_causal=causal, implementation="xla")


class Attention(nn.Module):
  num_heads: int
  num_kv_heads: int
  head_dim: int
  use_bias: bool = True
  use_rope: bool = False
  rope_theta: float = 10000.0
  causal: bool = False
  implementation: str = "xla"
  fused_qkv: bool = False  # one [embed, 3, heads, head_dim] projection (fuse_qkv's layout)
  matmul: str = ""  # Dense.matmul of the four projections
  dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, x, positions=None, rows=None):
    """x [B, S, D] -> [B, S, D], or [B, R, D] with `rows` (int [B, R]): only those rows' queries
    (keys and values still cover all S positions; causal means key j <= row)."""
    d = x.shape[-1]
    dense = functools.partial(Dense, use_bias=self.use_bias, dtype=self.dtype, matmul=self.matmul)
    take = lambda t: take_rows(t, rows)
    if self.fused_qkv:
      if self.num_kv_heads != self.num_heads:
        raise ValueError(f"fused_qkv needs as many kv heads as heads, got {self.num_kv_heads} "
                         f"and {self.num_heads}")
      qkv = dense((3, self.num_heads, self.head_dim), kernel_axes=("embed", None, "heads", "head_dim"),
                  name="qkv")(x)
      q, k, v = take(qkv[..., 0, :, :]), qkv[..., 1, :, :], qkv[..., 2, :, :]
    else:
      q = dense((self.num_heads, self.head_dim), kernel_axes=("embed", "heads", "head_dim"), name="q")(take(x))
      k = dense((self.num_kv_heads, self.head_dim), kernel_axes=("embed", "kv_heads", "head_dim"), name="k")(x)
      v = dense((self.num_kv_heads, self.head_dim), kernel_axes=("embed", "kv_heads", "head_dim"), name="v")(x)
    q, k, v = (checkpoint_name(t, "qkv") for t in (q, k, v))
    if self.use_rope:
      q, k = rope(q, take(positions), self.rope_theta), rope(k, positions, self.rope_theta)
    q = sharding.constrain(q, ("batch", "length", "act_heads", None))
    causal, mask = self.causal, None
    if rows is not None and causal:  # the row queries' causal mask, by row index, per example
      mask = jnp.arange(x.shape[1])[None, None, :] <= rows[:, :, None]
      causal = False
    out = attention_op(q, k, v, causal=causal, implementation=self.implementation, mask=mask)
    out = dense(d, axis=(-2, -1), kernel_axes=("heads", "head_dim", "embed"), name="o")(out)
    return checkpoint_name(out, "attn_out")


class Mlp(nn.Module):
  hidden: int
  kind: str = "gelu"  # gelu | gelu_tanh | swiglu
  use_bias: bool = True
  matmul: str = ""  # Dense.matmul of the projections
  fused_gate_up: bool = False  # swiglu: one [embed, 2, hidden] projection (fuse_gate_up's layout)
  dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, x):
    d = x.shape[-1]
    dense = functools.partial(Dense, use_bias=self.use_bias, dtype=self.dtype, matmul=self.matmul)
    if self.kind == "swiglu":
      if self.fused_gate_up:
        gu = dense((2, self.hidden), kernel_axes=("embed", None, "mlp"), name="gate_up")(x)
        gate, up = gu[..., 0, :], gu[..., 1, :]
      else:
        gate = dense(self.hidden, kernel_axes=("embed", "mlp"), name="gate")(x)
        up = dense(self.hidden, kernel_axes=("embed", "mlp"), name="up")(x)
      h = nn.silu(gate) * up
    else:
      h = dense(self.hidden, kernel_axes=("embed", "mlp"), name="up")(x)
      h = nn.gelu(h, approximate=(self.kind == "gelu_tanh"))
    h = sharding.constrain(h, ("batch", "length", "act_mlp"))
    out = dense(d, kernel_axes=("mlp", "embed"), name="down")(h)
    return checkpoint_name(out, "mlp_out")


class Block(nn.Module):
  """Pre-norm transformer block: x + ls1 * attn(norm1(x)); x + ls2 * mlp(norm2(x))."""
  num_heads: int
  mlp_dim: int
  num_kv_heads: int | None = None
  norm: str = "layernorm"
  norm_eps: float = 1e-6
  mlp: str = "gelu"
  use_bias: bool = True
  layerscale: bool = False
  use_rope: bool = False
  rope_theta: float = 10000.0
  causal: bool = False
  attention: str = "xla"
  fused_qkv: bool = False
  fused_gate_up: bool = False  # Mlp.fused_gate_up
  matmul: str = ""  # Dense.matmul of every projection ("fp8": inference only)
  dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, x, positions=None, rows=None):
    """x [B, S, D] -> [B, S, D]; with `rows` (int [B, R]) only those rows are computed past the
    keys and values (Attention), and [B, R, D] comes back."""
    d = x.shape[-1]
    x = sharding.constrain(x, ("batch", "length", "act_embed"))
    norm = functools.partial(Norm, kind=self.norm, eps=self.norm_eps, dtype=self.dtype)
    h = Attention(num_heads=self.num_heads, num_kv_heads=self.num_kv_heads or self.num_heads,
                  head_dim=d // self.num_heads, use_bias=self.use_bias, use_rope=self.use_rope,
                  rope_theta=self.rope_theta, causal=self.causal, implementation=self.attention,
                  fused_qkv=self.fused_qkv, matmul=self.matmul, dtype=self.dtype, name="attn")(
                      checkpoint_name(norm(name="norm1")(x), "norm_out"), positions, rows)
    x = take_rows(x, rows)
    if self.layerscale:
      h = h * self.param("ls1", partitioned(nn.initializers.ones_init(), ("norm",)), (d,)).astype(h.dtype)
    x = x + h
    h = Mlp(self.mlp_dim, kind=self.mlp, use_bias=self.use_bias, matmul=self.matmul,
            fused_gate_up=self.fused_gate_up, dtype=self.dtype, name="mlp")(
                checkpoint_name(norm(name="norm2")(x), "norm_out"))
    if self.layerscale:
      h = h * self.param("ls2", partitioned(nn.initializers.ones_init(), ("norm",)), (d,)).astype(h.dtype)
    return x + h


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


def _is_stacked_kernel(path) -> bool:
  """A `kernel` inside a layer stack: a `layers` subtree (scanned) or `layers_<i>` (unrolled).
  A trailing `.value` (flax's boxed Partitioned leaves, before unboxing) is skipped."""
  keys = tree_paths.path_keys(path)
  if keys and keys[-1] == "value" and not hasattr(path[-1], "key"):
    keys = keys[:-1]
  return bool(keys) and keys[-1] == "kernel" and any(
      k == "layers" or k.startswith("layers_") for k in keys[:-1])


def stacked_kernel_shadow(params, dtype):
  """Every float32 `kernel` inside a layer stack of `params` (a `layers` subtree, scanned, or
  `layers_<i>` with model.scan_layers=False) cast to `dtype`, in a tree of params' structure
  with `optax.MaskedNode()` at every other leaf (an empty pytree: it holds no memory and
  checkpoints as nothing). Boxed (nn.Partitioned) leaves stay boxed, so the shadow's logical
  sharding is its kernels'. The optimizer state keeps this for a low-precision model
  (step.kernel_shadow)."""
  dt = jnp.dtype(dtype)
  is_box = lambda x: isinstance(x, nn.meta.AxisMetadata)

  def pick(path, x):
    value = x.unbox() if is_box(x) else x
    if not (_is_stacked_kernel(path) and value.dtype == jnp.float32):
      return optax.MaskedNode()
    return x.replace_boxed(value.astype(dt)) if is_box(x) else value.astype(dt)
  return jax.tree_util.tree_map_with_path(pick, params, is_leaf=is_box)


def with_stacked_kernels(params, shadow):
  """`params` with each stacked kernel replaced by the shadow's (stacked_kernel_shadow)."""
  return jax.tree.map(lambda s, p: p if isinstance(s, optax.MaskedNode) else s, shadow, params,
                      is_leaf=lambda x: isinstance(x, optax.MaskedNode))


def _attention_fwd_primitives() -> frozenset[str]:
  """Names of the primitives that run cuDNN's fused attention forward in a training graph
  (their outputs: the attention output and the softmax statistics the backward reads)."""
  names = {"dot_product_attention_fwd", "dot_product_attention_fwd_wrapper"}  # jax 0.10-0.11
  try:  # the installed jax's own names, should they change
    from jax._src.cudnn import fused_attention_stablehlo as fa
    names |= {fa._dot_product_attention_fwd_p.name, fa._dot_product_attention_fwd_p_wrapper.name}
  except (ImportError, AttributeError):
    pass
  return frozenset(names)


ATTENTION_FWD_PRIMITIVES = _attention_fwd_primitives()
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


def take_rows(t, rows):
  """t [B, S, ...] -> [B, R, ...]: each example's rows `rows` (int [B, R]); t itself if None."""
  if rows is None:
    return t
  return jnp.take_along_axis(t, rows.reshape(rows.shape + (1,) * (t.ndim - 2)), axis=1)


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
