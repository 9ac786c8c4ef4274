"""benchmarks/compare.py: the table's MFU and ours / reference ratios, synced and pipelined
(issue 8)."""

import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "benchmarks"))
import compare  # noqa: E402

COMMON = dict(config="bridge", batch=32, overrides=["--config.model.llm.depth=8"], status="ok",
              tokens_per_s=1.0, model_tflops_per_step=100.0)


def _row(label, kind, step_s, pipelined, peak, **kw):
  return dict(COMMON, label=label, kind=kind, step_s=step_s, step_s_pipelined=pipelined,
              samples_per_s=32 / step_s, achieved_tflops=100.0 / step_s, peak_tflops=peak, **kw)


def test_table_gives_synced_and_pipelined_mfu_and_ratios():
  rows = [_row("jax_a", "jax", 0.4, 0.32, 800.0),
          _row("torch_b", "torch", 0.5, 0.4, 780.0),
          # a different shape: no ratio against it
          dict(_row("torch_c", "torch", 0.25, 0.25, 790.0), overrides=["--config.model.llm.depth=4"])]
  out = compare.table(rows).splitlines()
  jax_line = next(l for l in out if l.startswith("jax_a"))
  # MFU against the call's best matmul rate (800): 100 / 0.4 / 800 = 31.25%, pipelined 39.06%
  assert "31.2" in jax_line.split() and "39.1" in jax_line.split()
  assert "400.0" in jax_line.split() and "320.0" in jax_line.split()  # step ms, pipe ms
  assert "ours/ref jax_a: 1.25x torch_b" in out
  assert "ours/ref jax_a, pipelined: 1.25x torch_b" in out
  assert not any("torch_c" in l for l in out if l.startswith("ours/ref"))


def test_table_without_pipelined_reference_prints_only_the_synced_ratio():
  ref = _row("torch_b", "torch", 0.5, None, 780.0)
  out = compare.table([_row("jax_a", "jax", 0.4, 0.3, 800.0), ref]).splitlines()
  assert "ours/ref jax_a: 1.25x torch_b" in out
  assert not any("pipelined:" in l for l in out)
  assert any(l.startswith("torch_b") and " - " in l for l in out)  # no pipe ms, no pMFU
