"""benchmarks/head_latency.py: its kernel-launch counter on known programs, and the head loop it
times (the inference code: scanned and unrolled agree). No timing is asserted here."""

import os
import sys

import numpy as np
import pytest

import jax
import jax.numpy as jnp

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "benchmarks"))
import head_latency as H  # noqa: E402


def _loop_hlo(n: int, unroll: bool) -> str:
  def g(x, w):
    return jax.lax.fori_loop(0, n, lambda i, x: jnp.tanh(x @ w) * 2.0 + i, x, unroll=unroll)
  return jax.jit(g).lower(jnp.ones((4, 8)), jnp.ones((8, 8))).compile().as_text()


def test_launch_count_grows_by_the_loop_body_per_iteration():
  for unroll in (False, True):
    c5, c10, c15 = (H.count_launches(_loop_hlo(n, unroll)) for n in (5, 10, 15))
    assert c10 - c5 == c15 - c10 > 0, (unroll, c5, c10, c15)
    per_iter = (c10 - c5) // 5
    assert (c10 - c5) % 5 == 0 and per_iter >= 2  # at least the dot and the elementwise tail
  # a while loop's body is counted once per (known) trip, not once
  entry, comps = H.parse_hlo(_loop_hlo(10, False))
  assert any(op == "while" for op, _ in comps[entry])


@pytest.mark.slow
def test_head_bench_scanned_and_unrolled_agree():
  rows = [H.bench_head("debug", [], unroll=u, param_dtype="float32", batch=1, iters=1) for u in (False, True)]
  a, b = rows[0]["actions"], rows[1]["actions"]
  assert a.shape == (1, 16, 7) and np.isfinite(a).all() and np.abs(a).max() <= 1.0
  np.testing.assert_allclose(a, b, atol=2e-5)  # the same chunk from both programs
  for r in rows:
    assert r["launches"] > r["forward_launches"] > 0 and r["head_params"] > 0
    assert r["per_step_ms"] * r["ddim_steps"] == r["ddim_ms"]
  bf16 = H.bench_head("debug", [], unroll=False, param_dtype="bfloat16", batch=1, iters=1)
  err = np.abs(bf16["actions"] - a).max()
  # rounded weights, same sampler: close, and not equal, so the chunk depends on the weights
  # (a zero output projection would give the same chunk for any weights)
  assert 0 < err < 0.1, err
