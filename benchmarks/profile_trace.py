"""Where a jitted call's device time goes, from a `jax.profiler` trace.

    with profile_trace.capture(dir):           # jax.profiler.trace(..., create_perfetto_trace=True)
      for _ in range(n): jax.block_until_ready(fn())
    s = profile_trace.summarize(dir, calls=n)
    s = profile_trace.trace_calls(dir, lambda i: fn(), n)   # the same, in one call

`summarize` reads the Perfetto JSON the profiler writes and keeps the kernels: on a GPU the
events of the `/device:GPU:*` processes' stream threads (one event per kernel or memcpy), on a
CPU the XLA thunks of the runtime's worker threads. It returns, per call:

  kernels      kernels run
  busy_us      time at least one kernel was running (the union of their intervals)
  kernel_us    the sum of kernel durations
  span_us      first kernel start to last kernel end of each call, averaged
  idle_frac    1 - busy / span: the share of the device timeline with nothing running,
               i.e. launch gaps (large means launch bound, small means the kernels are slow)
  top          the kernels with the most total time: name, count per call, mean us, share
  top_kinds    the same, grouped by name without its numeric suffix (an unrolled program
               names each copy of a fusion `loop_add_fusion.12`, `loop_add_fusion.13`, ...)
  host_top     the host-side events (every non-device thread) with the most total time, per
               call: how the runtime spends the launch side (thunks, command buffers)
  categories   kernel time per call by kind, from the kernel's name: gemm (cuBLAS nvjet / xmma
               kernels and XLA's Triton gemm fusions), attention (cuDNN / flash kernels), data
               movement (copies, transposes, slices, pads, concatenations, memcpy / memset),
               collective (NCCL) and other (elementwise and reduction fusions)
  host_graph   per call, the host events whose names speak of CUDA graphs / command buffers
               (record, update, instantiate, launch): are graphs re-recorded on every call?

  python benchmarks/profile_trace.py DIR [--calls N]     # prints the summary as JSON
"""

from __future__ import annotations

import argparse
import contextlib
import glob
import gzip
import json
import os
import re
from collections import defaultdict

# Host-side bookkeeping events on the CPU runtime's threads (not kernels).
_CPU_SKIP = re.compile(r"::|^end: |^\$|Await|Listener")


def find_trace(log_dir: str) -> str:
  paths = sorted(glob.glob(os.path.join(log_dir, "**", "perfetto_trace.json.gz"), recursive=True))
  if not paths:
    raise FileNotFoundError(f"{log_dir}: no perfetto_trace.json.gz under it (was the trace "
                            "captured with create_perfetto_trace=True?)")
  return paths[-1]


@contextlib.contextmanager
def capture(log_dir: str):
  import jax
  with jax.profiler.trace(log_dir, create_perfetto_trace=True):
    yield


def trace_calls(log_dir: str, call, calls: int = 5) -> dict:
  """The summary of `calls` traced calls of call(i), each waited for (compile first: a compile
  inside the trace would be timed too)."""
  import jax
  with capture(log_dir):
    for i in range(calls):
      jax.block_until_ready(call(i))
  return summarize(log_dir, calls=calls)


def kernel_events(events: list[dict]) -> tuple[str, list[tuple[float, float, str]]]:
  """-> (platform 'gpu' | 'cpu', [(start_us, dur_us, name)]) of the device's kernels."""
  procs = {e["pid"]: e.get("args", {}).get("name", "") for e in events
           if e.get("ph") == "M" and e.get("name") == "process_name"}
  threads = {(e["pid"], e["tid"]): e.get("args", {}).get("name", "") for e in events
             if e.get("ph") == "M" and e.get("name") == "thread_name"}
  dev = {p for p, n in procs.items() if n.startswith("/device:GPU")}
  complete = [e for e in events if e.get("ph") == "X" and "dur" in e]
  if dev:
    streams = {k for k, n in threads.items() if k[0] in dev and n.lower().startswith("stream")}
    keep = [e for e in complete if e["pid"] in dev and (not streams or (e["pid"], e["tid"]) in streams)]
    platform = "gpu"
  else:
    workers = {k for k, n in threads.items() if n.startswith("tf_XLA")}
    keep = [e for e in complete if (e["pid"], e["tid"]) in workers and not _CPU_SKIP.search(e["name"])]
    platform = "cpu"
  return platform, sorted((float(e["ts"]), float(e["dur"]), e["name"]) for e in keep)


_GRAPH = re.compile(r"[Gg]raph|CommandBuffer|[Rr]ecord|[Ii]nstantiate")


def host_events(events: list[dict]) -> list[tuple[float, str]]:
  """[(dur_us, name)] of the complete events outside the device's processes."""
  procs = {e["pid"]: e.get("args", {}).get("name", "") for e in events
           if e.get("ph") == "M" and e.get("name") == "process_name"}
  dev = {p for p, n in procs.items() if n.startswith("/device:")}
  return [(float(e["dur"]), e["name"]) for e in events
          if e.get("ph") == "X" and "dur" in e and e["pid"] not in dev]


def _union_us(spans: list[tuple[float, float]]) -> float:
  busy, end = 0.0, float("-inf")
  for s, d in sorted(spans):
    e = s + d
    if e <= end:
      continue
    busy += e - max(s, end)
    end = e
  return busy


def split_calls(kernels: list[tuple[float, float, str]], calls: int) -> list[list]:
  """Cut the kernel timeline into `calls` groups at its `calls - 1` largest gaps (the host's
  block_until_ready between calls)."""
  if calls <= 1 or len(kernels) < calls:
    return [kernels]
  gaps = sorted(range(1, len(kernels)),
                key=lambda i: kernels[i][0] - (kernels[i - 1][0] + kernels[i - 1][1]))[-(calls - 1):]
  cuts = [0] + sorted(gaps) + [len(kernels)]
  return [kernels[a:b] for a, b in zip(cuts, cuts[1:])]


# First match wins: a Triton gemm fusion that XLA named after a transpose is still a gemm.
CATEGORIES = (
    ("attention", re.compile(r"sdpa|flash|fmha|cudnn|attention", re.I)),
    ("gemm", re.compile(r"gemm|nvjet|xmma|cutlass|cublas|matmul|triton_dot|^dot|_dot", re.I)),
    ("collective", re.compile(r"nccl|all.?reduce|all.?gather|reduce.?scatter", re.I)),
    ("data movement", re.compile(r"copy|memcpy|memset|transpose|slice|concatenate|pad|dynamic.update", re.I)),
)


def category(name: str) -> str:
  return next((c for c, rx in CATEGORIES if rx.search(name)), "other")


def kernel_kind(name: str) -> str:
  return re.sub(r"([._]\d+)+$", "", name)


def _ranked(durations: dict[str, list[float]], n: int, total: float, top: int) -> list[dict]:
  ranked = sorted(durations.items(), key=lambda kv: -sum(kv[1]))[:top]
  return [dict(name=k, per_call=len(v) / n, mean_us=sum(v) / len(v), share=sum(v) / total)
          for k, v in ranked]


def summarize(log_dir: str, calls: int = 1, top: int = 25) -> dict:
  path = find_trace(log_dir)
  with gzip.open(path, "rt") as f:
    data = json.load(f)
  events = data["traceEvents"] if isinstance(data, dict) else data
  platform, kernels = kernel_events(events)
  if not kernels:
    raise ValueError(f"{path}: no device kernel events in the trace")
  groups = split_calls(kernels, calls)
  n = len(groups)
  busy = _union_us([(s, d) for s, d, _ in kernels])
  span = sum((g[-1][0] + g[-1][1]) - g[0][0] for g in groups) / n
  by_name: dict[str, list[float]] = defaultdict(list)
  by_kind: dict[str, list[float]] = defaultdict(list)
  for _, d, name in kernels:
    by_name[name].append(d)
    by_kind[kernel_kind(name)].append(d)
  total = sum(d for _, d, _ in kernels)
  by_cat: dict[str, float] = defaultdict(float)
  for _, d, name in kernels:
    by_cat[category(name)] += d
  categories = {c: dict(us_per_call=v / n, share=v / total)
                for c, v in sorted(by_cat.items(), key=lambda kv: -kv[1])}
  by_host: dict[str, list[float]] = defaultdict(list)
  for d, name in host_events(events):
    if name.startswith("$"):  # the Python tracer's frames, not the runtime
      continue
    by_host[kernel_kind(name)].append(d)
  host_total = sum(sum(v) for v in by_host.values()) or 1.0
  graph = {k: dict(per_call=len(v) / n, mean_us=sum(v) / len(v))
           for k, v in by_host.items() if _GRAPH.search(k)}
  return dict(
      platform=platform, trace=path, calls=n, kernels=len(kernels) / n, busy_us=busy / n,
      kernel_us=total / n, span_us=span, idle_frac=1.0 - (busy / n) / span if span > 0 else 0.0,
      categories=categories, top=_ranked(by_name, n, total, top),
      top_kinds=_ranked(by_kind, n, total, top),
      host_top=_ranked(by_host, n, host_total, 15), host_graph=graph)


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("log_dir")
  p.add_argument("--calls", type=int, default=1)
  p.add_argument("--top", type=int, default=25)
  a = p.parse_args(argv)
  print(json.dumps(summarize(a.log_dir, a.calls, a.top), indent=1))


if __name__ == "__main__":
  main()
