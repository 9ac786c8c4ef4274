"""model/fused_dit.py: the DiT block as four Pallas kernels (model.head.kernel=pallas).

On CPU the kernels run in Pallas' interpreter, which executes the same kernel bodies, so these
tests check their arithmetic against layers.Stack. The Triton lowering (the GPU path) runs on
this machine too: lowering for the cuda platform checks every load and store against
Triton's power-of-two block rule before any GPU sees the program.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from damvla_jax.model import dit, fused_dit, layers

BLOCK = dict(norm="layernorm_noaffine", norm_eps=1e-6, mlp="gelu_tanh", use_bias=True)


def _stack(width, heads, depth, scan, dtype=jnp.float32):
  return layers.Stack(depth, dict(BLOCK, num_heads=heads, mlp_dim=4 * width, dtype=dtype), scan=scan)


def _params(stack, x, seed=0):
  """Init params with every bias and weight perturbed (init's zero biases would hide a wrong
  bias slice)."""
  params = nn.meta.unbox(stack.init(jax.random.key(seed), x)["params"])
  leaves, tree = jax.tree.flatten(params)
  keys = jax.random.split(jax.random.key(seed + 1), len(leaves))
  return jax.tree.unflatten(tree, [p + 0.05 * jax.random.normal(k, p.shape) for p, k in zip(leaves, keys)])


@pytest.mark.parametrize("batch,seq,scan,width", [(2, 18, False, 64), (5, 21, True, 64),
                                                  (1, 40, False, 48)])
def test_kernels_equal_the_xla_block_stack(batch, seq, scan, width):
  """Interpreted kernels == layers.Stack in float32, for the CFG pair of the arm head (2 x 18:
  one row tile), an odd gripper-like length over several row tiles with padded sequences
  (5 x 21 -> 6 x 32 rows), a longer sequence (40 -> 64) at a width whose q/k/v columns (144)
  tile only by 16, unrolled and scanned layouts."""
  heads, depth = 4, 2
  x = jax.random.normal(jax.random.key(7), (batch, seq, width))
  stack = _stack(width, heads, depth, scan)
  params = _params(stack, x)
  ref, _ = stack.apply({"params": params}, x)
  out = fused_dit.stack(params, x, depth=depth, heads=heads)
  assert out.shape == ref.shape
  assert float(jnp.abs(ref).max()) > 1.0
  np.testing.assert_allclose(np.asarray(out), np.asarray(ref), atol=2e-5, rtol=1e-5)
  if not scan:  # fused q / k / v params (what Policy serves) are read as the same matrices
    fused = fused_dit.stack(layers.fuse_qkv(params), x, depth=depth, heads=heads)
    np.testing.assert_array_equal(np.asarray(fused), np.asarray(out))


def test_bf16_kernels_stay_close_to_the_bf16_xla_block():
  """In bf16 both paths round differently (the kernels keep float32 until each kernel's
  output); the gap stays at bf16 resolution over a layer pair."""
  width, heads, depth = 128, 4, 2
  x = jax.random.normal(jax.random.key(1), (2, 18, width)).astype(jnp.bfloat16)
  stack = _stack(width, heads, depth, scan=False, dtype=jnp.bfloat16)
  params = jax.tree.map(lambda p: p.astype(jnp.bfloat16), _params(stack, x))
  ref, _ = stack.apply({"params": params}, x)
  out = fused_dit.stack(params, x, depth=depth, heads=heads)
  assert out.dtype == jnp.bfloat16
  ref32, out32 = np.asarray(ref, np.float32), np.asarray(out, np.float32)
  rel = np.abs(out32 - ref32).max() / np.abs(ref32).max()
  assert rel < 2e-2, rel


@pytest.mark.parametrize("seq", [18, 21])
def test_dit_b_lowers_to_four_triton_kernels_per_layer(seq):
  """The GPU path at the bridge head's sizes (DiT-B: 768 wide, 12 heads, MLP 3072; 18 arm /
  21 gripper tokens, CFG pair) lowers for the cuda platform on this CPU machine: every load
  and store passes Triton's block rules, and a layer is four Triton custom calls."""
  width, heads, depth = 768, 12, 2
  x = jax.ShapeDtypeStruct((2, seq, width), jnp.bfloat16)
  stack = _stack(width, heads, depth, scan=False, dtype=jnp.bfloat16)
  abstract = jax.eval_shape(lambda: nn.meta.unbox(stack.init(jax.random.key(0), jnp.zeros(x.shape, x.dtype))["params"]))
  abstract = jax.tree.map(lambda p: jax.ShapeDtypeStruct(p.shape, jnp.bfloat16), abstract)
  fn = jax.jit(lambda p, h: fused_dit.stack(layers.fuse_qkv(p), h, depth=depth, heads=heads, interpret=False))
  text = fn.trace(abstract, x).lower(lowering_platforms=("cuda",)).as_text()
  assert text.count("__gpu$xla.gpu.triton") == 4 * depth


def test_unsupported_sizes_name_the_field():
  with pytest.raises(ValueError, match="head_dim"):
    fused_dit.check_supported(384, 4, 1536)  # DiT-S: head_dim 96
  with pytest.raises(ValueError, match="mlp_dim"):
    fused_dit.check_supported(64, 4, 72)
  fused_dit.check_supported(768, 12, 3072)
  with pytest.raises(ValueError, match="expected 'xla' or 'pallas'"):
    d = dit.DiT(width=32, depth=1, heads=2, kernel="triton")
    d.init(jax.random.key(0), jnp.zeros((1, 16, 7)), jnp.zeros((1,), jnp.int32), jnp.zeros((1, 8)))
