"""Host cost of calling a jitted program, per argument (issue 7: the host time before the 7B
policy's graph launch, docs/benchmarks.md sessions 10-12).

The program does almost nothing (one leaf + 1), so a call's time is jit dispatch: flattening
the params pytree, checking each leaf's device / sharding / dtype, and handing every buffer to
PjRt. Leaves are small and kept as program parameters (`keep_unused=True`), so the argument
count is what varies. The counts are the 7B policy's layouts: 1,454 (unrolled, separate q/k/v),
1,098 (fused q/k/v), 470 (packed: inference.layout.PackedParams), 115 (stacked params).

  python benchmarks/dispatch_overhead.py                    # this machine's default backend
  python benchmarks/dispatch_overhead.py --counts 1,100,1000 --calls 2000 --json out.json

Prints, per count, the median and p10 microseconds per call and the fitted cost per argument
(least squares over the counts).
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from inference_latency import call_times  # noqa: E402  (benchmarks/)


def nested_params(n: int, leaf_size: int = 16, group: int = 12) -> dict:
  """n float32[leaf_size] leaves in a two-level dict ({layer_i: {p_j: leaf}}), like a params tree."""
  tree, i = {}, 0
  while i < n:
    layer = {}
    for j in range(min(group, n - i)):
      layer[f"p_{j}"] = jnp.full((leaf_size,), float(i + j), jnp.float32)
    tree[f"layers_{len(tree)}"] = layer
    i += len(layer)
  return tree


def first_leaf_plus_one(params, x):
  return jax.tree.leaves(params)[0][0] + x


def measure(counts, calls: int) -> list[dict]:
  fn = jax.jit(first_leaf_plus_one, keep_unused=True)
  x = jnp.float32(1.0)
  rows = []
  for n in counts:
    params = nested_params(n)
    got = float(fn(params, x))
    if got != 1.0:  # the program really reads the first leaf (0.0) and adds x
      raise AssertionError(f"{n} leaves: expected 1.0, got {got}")
    call_times(lambda i: fn(params, x), 20)  # warm-up
    t = np.asarray(call_times(lambda i: fn(params, x), calls))
    rows.append(dict(args=n + 1, median_us=float(np.median(t) * 1e6),
                     p10_us=float(np.percentile(t, 10) * 1e6), calls=calls))
  return rows


def per_arg_fit(rows) -> tuple[float, float]:
  """(us per argument, us fixed) of a least-squares line through (args, median_us)."""
  a = np.array([r["args"] for r in rows], float)
  y = np.array([r["median_us"] for r in rows], float)
  slope, icpt = np.polyfit(a, y, 1)
  return float(slope), float(icpt)


def main(argv=None) -> None:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--counts", default="1,115,470,1098,1454", help="leaf counts, comma separated")
  p.add_argument("--calls", type=int, default=1000, help="timed calls per count")
  p.add_argument("--json", default=None, help="write the rows and the fit here")
  a = p.parse_args(argv)
  counts = [int(c) for c in a.counts.split(",")]
  rows = measure(counts, a.calls)
  slope, icpt = per_arg_fit(rows)
  dev = jax.devices()[0]
  print(f"backend {jax.default_backend()} ({dev.device_kind}), jax {jax.__version__}")
  print(f"{'args':>6} {'median us':>10} {'p10 us':>8}")
  for r in rows:
    print(f"{r['args']:>6} {r['median_us']:>10.1f} {r['p10_us']:>8.1f}")
  print(f"fit: {slope:.3f} us per argument + {icpt:.1f} us")
  if a.json:
    with open(a.json, "w") as f:
      json.dump(dict(backend=jax.default_backend(), device_kind=dev.device_kind,
                     jax=jax.__version__, rows=rows, us_per_arg=slope, fixed_us=icpt), f, indent=1)


if __name__ == "__main__":
  main()
