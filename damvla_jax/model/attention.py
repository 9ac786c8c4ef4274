"""Attention back ends: XLA's einsum-softmax-einsum, or cuDNN flash attention where it takes
the call.

`attention_op` is the one entry point (layers.Attention calls it); `platform` is what the model
is traced for (`target_platform` overrides it when compiling ahead of time for a GPU).
ATTENTION_FWD_PRIMITIVES names cuDNN's forward primitives for the remat policies (stack.py).
"""

from __future__ import annotations

import contextlib
import logging

import jax
import jax.numpy as jnp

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
