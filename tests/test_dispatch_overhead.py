"""benchmarks/dispatch_overhead.py: the per-argument dispatch cost it reports (issue 7)."""

import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "benchmarks"))
import dispatch_overhead  # noqa: E402


def test_nested_params_has_the_asked_leaf_count_and_values():
  import jax
  tree = dispatch_overhead.nested_params(30, leaf_size=4, group=12)
  leaves = jax.tree.leaves(tree)
  assert len(leaves) == 30 and len(tree) == 3  # 12 + 12 + 6
  assert sorted(float(l[0]) for l in leaves) == [float(i) for i in range(30)]
  assert all(l.shape == (4,) for l in leaves)


def test_fit_recovers_a_known_line():
  rows = [dict(args=n, median_us=3.0 + 0.5 * n) for n in (2, 116, 471, 1099)]
  slope, icpt = dispatch_overhead.per_arg_fit(rows)
  np.testing.assert_allclose([slope, icpt], [0.5, 3.0], atol=1e-9)


def test_measure_times_every_count_and_more_arguments_cost_more():
  rows = dispatch_overhead.measure([1, 800], calls=60)
  assert [r["args"] for r in rows] == [2, 801]  # the leaves plus x
  assert all(0 < r["p10_us"] <= r["median_us"] for r in rows)
  assert rows[1]["median_us"] > rows[0]["median_us"]
