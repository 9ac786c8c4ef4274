"""benchmarks/profile_trace.py: a real jax.profiler trace of a jitted call on this CPU, read
back into per-call kernel counts and busy / idle time."""

import os
import sys

import pytest

import jax
import jax.numpy as jnp

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "benchmarks"))
import head_latency as H  # noqa: E402
import profile_trace as T  # noqa: E402


def test_split_calls_cuts_at_the_largest_gaps():
  # three calls of two kernels each, 1 us apart within a call, 100+ us between calls
  k = [(0, 5, "a"), (6, 5, "b"), (120, 5, "a"), (126, 5, "b"), (300, 5, "a"), (306, 5, "b")]
  groups = T.split_calls(k, 3)
  assert [len(g) for g in groups] == [2, 2, 2] and groups[1][0][0] == 120
  assert T._union_us([(0, 5), (3, 5), (20, 1)]) == 9  # overlaps counted once
  assert T.kernel_kind("loop_add_fusion.12") == T.kernel_kind("loop_add_fusion_3") == "loop_add_fusion"
  # kernel names as GPU traces give them (cuBLAS, Triton gemm fusions, cuDNN, XLA fusions)
  names = {"nvjet_sm90_tst_256x104_64x4_2x1_v_bz_coopA_NNT": "gemm", "gemm_fusion_dot.12": "gemm",
           "sm90_xmma_gemm_bf16bf16_bf16f32": "gemm", "input_transpose_fusion.3": "data movement",
           "cudnn_generated_fort_native_sdpa_sm90_flash_fprop": "attention", "wrapped_slice.4":
           "data movement", "loop_add_fusion.7": "other", "input_reduce_fusion": "other",
           "ncclDevKernel_AllReduce_Sum_f32": "collective", "copy_fusion.2": "data movement"}
  assert {n: T.category(n) for n in names} == names


def test_summary_of_a_real_trace(tmp_path):
  f = jax.jit(lambda x, w: jnp.tanh(jnp.tanh(x @ w) @ w) * 2.0)
  x, w = jnp.ones((64, 128)), jnp.ones((128, 128)) / 128
  jax.block_until_ready(f(x, w))
  with T.capture(str(tmp_path)):
    for _ in range(4):
      jax.block_until_ready(f(x, w))
  s = T.summarize(str(tmp_path), calls=4)
  launches = H.launch_counts(f.lower(x, w).compile().as_text())
  assert s["platform"] == "cpu" and s["calls"] == 4
  assert s["kernels"] == launches["total"]  # what ran is what the HLO counter predicts
  assert 0 < s["busy_us"] <= s["kernel_us"] + 1e-6 and s["busy_us"] <= s["span_us"] + 1e-6
  assert 0 <= s["idle_frac"] < 1
  assert abs(sum(t["share"] for t in s["top_kinds"]) - 1) < 1e-6  # every kernel in some kind
  cats = s["categories"]
  assert abs(sum(c["share"] for c in cats.values()) - 1) < 1e-6
  assert abs(sum(c["us_per_call"] for c in cats.values()) - s["kernel_us"]) < 1e-3 * s["kernel_us"]
  # the runtime's side: one executable launch per call, no Python tracer frames among them
  host = {t["name"]: t for t in s["host_top"]}
  assert host and not any(n.startswith("$") for n in host)
  execs = [t for n, t in host.items() if "ExecuteHelper" in n]
  assert execs and all(t["per_call"] == 1 for t in execs)
  assert isinstance(s["host_graph"], dict)
  again = T.trace_calls(str(tmp_path / "again"), lambda i: f(x, w), calls=4)  # the one-call form
  assert again["calls"] == 4 and again["kernels"] == s["kernels"]
  with pytest.raises(FileNotFoundError, match="no perfetto_trace"):
    T.summarize(str(tmp_path / "empty"))
