"""The transformer block shared by every tower: ViT (DINOv2, SigLIP), LLaMA, DiT.

`Dense` (logical partitioning; an fp8 path for inference, quant.py), `Norm`, `rope`,
`Attention` (its back ends in attention.py), `Mlp`, and one `Block` class with switches (norm
type, MLP type, LayerScale, RoPE, causal, biases). stack.py runs `depth` of them. Parameters
carry logical axis names (see sharding.py).
"""

from __future__ import annotations

import functools
import math
from typing import Any, Callable

import jax
import jax.numpy as jnp
import flax.linen as nn
from jax.ad_checkpoint import checkpoint_name

from damvla_jax import sharding
from damvla_jax.model.attention import attention_op
from damvla_jax.model.quant import FP8, fp8_matmul

Dtype = Any

default_kernel_init = nn.initializers.lecun_normal()


def _dtype(name: str | Dtype) -> Dtype:
  return jnp.dtype(name) if isinstance(name, str) else name


def partitioned(init: Callable, axes: tuple) -> Callable:
  return nn.with_logical_partitioning(init, axes)


class Dense(nn.Module):
  """DenseGeneral with logical partitioning. kernel: [*in_shape, *features].

  matmul "fp8" (inference): the params hold `kernel_fp8` [F, K] float8 and `kernel_scale` [F]
  instead of `kernel` (`quant.quantize_fp8` converts trained params) and the product is one FP8
  GEMM per call (`quant.fp8_matmul`). Initialising an fp8 Dense gives those leaves' shapes
  (zeros): it is not trainable.
  """
  features: int | tuple[int, ...]
  axis: int | tuple[int, ...] = -1
  kernel_axes: tuple = ()
  use_bias: bool = True
  dtype: Dtype = jnp.float32
  kernel_init: Callable = default_kernel_init
  matmul: str = ""  # "" (dtype's dot) | "fp8"
  lora_rank: int = 0
  lora_alpha: float = 0.0

  @nn.compact
  def __call__(self, x):
    features = (self.features,) if isinstance(self.features, int) else tuple(self.features)
    bias_axes = self.kernel_axes[-len(features):] if self.kernel_axes else ()
    if self.matmul == "fp8":
      if self.lora_rank:
        raise ValueError("Dense: a LoRA adapter on an fp8 matmul (merge it first: lora.merge_lora)")
      return self._fp8(x, features, bias_axes)
    if self.matmul:
      raise ValueError(f"Dense matmul={self.matmul!r}; expected '' or 'fp8'")
    y = nn.DenseGeneral(
        features=features, axis=self.axis, use_bias=self.use_bias, dtype=self.dtype,
        param_dtype=jnp.float32,
        kernel_init=partitioned(self.kernel_init, self.kernel_axes),
        bias_init=partitioned(nn.initializers.zeros_init(), bias_axes),
        name="dense")(x)
    if not self.lora_rank:
      return y
    n_in = len(self.axis) if isinstance(self.axis, tuple) else 1
    in_axes = tuple(self.kernel_axes[:n_in]) if self.kernel_axes else (None,) * n_in
    out_axes = tuple(self.kernel_axes[n_in:]) if self.kernel_axes else (None,) * len(features)
    low = nn.DenseGeneral(
        features=self.lora_rank, axis=self.axis, use_bias=False, dtype=self.dtype,
        param_dtype=jnp.float32, kernel_init=partitioned(default_kernel_init, in_axes + (None,)),
        name="lora_a")(x)
    up = nn.DenseGeneral(
        features=features, axis=-1, use_bias=False, dtype=self.dtype, param_dtype=jnp.float32,
        kernel_init=partitioned(nn.initializers.zeros_init(), (None,) + out_axes),
        name="lora_b")(low)
    return y + jnp.asarray(self.lora_alpha / self.lora_rank, y.dtype) * up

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
                       "damvla_jax.model.quant.quantize_fp8 (found a float kernel)")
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



class Attention(nn.Module):
  num_heads: int
  num_kv_heads: int
  head_dim: int
  use_bias: bool = True
  use_rope: bool = False
  rope_theta: float = 10000.0
  causal: bool = False
  implementation: str = "xla"
  fused_qkv: bool = False  # one [embed, 3, heads, head_dim] projection (quant.fuse_qkv's layout)
  matmul: str = ""  # Dense.matmul of the four projections
  lora: tuple[str, ...] = ()  # the projections ("q", "k", "v", "o") with a LoRA adapter
  lora_rank: int = 0
  lora_alpha: float = 0.0
  dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, x, positions=None, rows=None):
    """x [B, S, D] -> [B, S, D], or [B, R, D] with `rows` (int [B, R]): only those rows' queries
    (keys and values still cover all S positions; causal means key j <= row)."""
    d = x.shape[-1]
    dense = _dense_factory(self, self.lora)
    take = lambda t: take_rows(t, rows)
    if self.fused_qkv and self.lora:
      raise ValueError("Attention: LoRA adapters on a fused q/k/v projection (inference's layout)")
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


def _dense_factory(module, lora: tuple[str, ...]):
  """Dense(features, name=NAME, ...) with `module`'s bias, dtype and matmul, and a LoRA adapter
  of module.lora_rank where NAME is in `lora`."""
  def make(features, *, name, **kw):
    rank = module.lora_rank if name in lora else 0
    return Dense(features, use_bias=module.use_bias, dtype=module.dtype, matmul=module.matmul,
                 lora_rank=rank, lora_alpha=module.lora_alpha if rank else 0.0, name=name, **kw)
  return make


class Mlp(nn.Module):
  hidden: int
  kind: str = "gelu"  # gelu | gelu_tanh | swiglu
  use_bias: bool = True
  matmul: str = ""  # Dense.matmul of the projections
  fused_gate_up: bool = False  # swiglu: one [embed, 2, hidden] projection (quant.fuse_gate_up)
  lora: tuple[str, ...] = ()  # the projections ("gate", "up", "down") with a LoRA adapter
  lora_rank: int = 0
  lora_alpha: float = 0.0
  dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, x):
    d = x.shape[-1]
    dense = _dense_factory(self, self.lora)
    if self.fused_gate_up and self.lora:
      raise ValueError("Mlp: LoRA adapters on a fused gate/up projection (inference's layout)")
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
  # Projections with a LoRA adapter, "attn/q" ... "mlp/down" (Layout.adapters; train only)
  lora: tuple[str, ...] = ()
  lora_rank: int = 0
  lora_alpha: float = 0.0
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
                  fused_qkv=self.fused_qkv, matmul=self.matmul, dtype=self.dtype,
                  lora=_local(self.lora, "attn"), lora_rank=self.lora_rank,
                  lora_alpha=self.lora_alpha, name="attn")(
                      checkpoint_name(norm(name="norm1")(x), "norm_out"), positions, rows)
    x = take_rows(x, rows)
    if self.layerscale:
      h = h * self.param("ls1", partitioned(nn.initializers.ones_init(), ("norm",)), (d,)).astype(h.dtype)
    x = x + h
    h = Mlp(self.mlp_dim, kind=self.mlp, use_bias=self.use_bias, matmul=self.matmul,
            fused_gate_up=self.fused_gate_up, dtype=self.dtype, lora=_local(self.lora, "mlp"),
            lora_rank=self.lora_rank, lora_alpha=self.lora_alpha, name="mlp")(
                checkpoint_name(norm(name="norm2")(x), "norm_out"))
    if self.layerscale:
      h = h * self.param("ls2", partitioned(nn.initializers.ones_init(), ("norm",)), (d,)).astype(h.dtype)
    return x + h


def _local(names: tuple[str, ...], part: str) -> tuple[str, ...]:
  """("attn/q", "mlp/up", ...) -> the names under `part` ("attn": ("q",))."""
  return tuple(n.split("/", 1)[1] for n in names if n.startswith(part + "/"))


def take_rows(t, rows):
  """t [B, S, ...] -> [B, R, ...]: each example's rows `rows` (int [B, R]); t itself if None."""
  if rows is None:
    return t
  return jnp.take_along_axis(t, rows.reshape(rows.shape + (1,) * (t.ndim - 2)), axis=1)
