"""Inference latency of the routed DAM-VLA policy (issue 7 §4, SPEC §1.7) with random weights.

Per config and batch size: compile time, median and p99 milliseconds per call of the one jitted
inference program (resize -> vision -> LLM -> router -> routed head's 10 DDIM steps with CFG ->
un-normalise), timed on device (inputs already on device, `block_until_ready`), plus at batch 1
the end-to-end time of `Policy.act_tokens` (host image in, numpy actions out). Throughput =
batch * 1000 / median ms (chunks per second). "same in" times the call again with one key
buffer every time instead of a new one per call (see docs/benchmarks.md, session 6).

Params are initialised directly on the device (jit with out_shardings) and cast to bf16 in the
same program (heads and router stay fp32), so the 7B config never materialises on the host.
Imports neither damvla_jax.data nor grain / tfds; the prompt is random token ids.

  python benchmarks/inference_latency.py --configs=debug --iters=20                 # CPU check
  python benchmarks/inference_latency.py --configs=debug,vla_1b,bridge --batch-sizes=1,32
  python benchmarks/inference_latency.py --configs=bridge --config.model.attention=cudnn
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from damvla_jax import config as config_lib  # noqa: E402
from damvla_jax import policy as policy_lib  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import profile_trace  # noqa: E402  (benchmarks/)


def random_prompt(config, batch: int, seed: int = 0, length: int = 24) -> tuple[np.ndarray, np.ndarray]:
  """int32[B, L] tokens (BOS + `length - 1` random ids, right padded) and bool[B, L] mask."""
  L = int(config.data.max_text_len)
  n = min(length, L)
  rng = np.random.default_rng(seed)
  tokens = np.zeros((batch, L), np.int32)
  tokens[:, :n] = rng.integers(3, min(int(config.model.llm.vocab_size), 32000), size=(batch, n))
  tokens[:, 0] = 1
  mask = np.zeros((batch, L), bool)
  mask[:, :n] = True
  return tokens, mask


def percentile_ms(times_s: list[float], q: float) -> float:
  return float(np.percentile(np.asarray(times_s) * 1e3, q))


def bench_config(name: str, overrides: list[str], batch_sizes: list[int], iters: int, warmup: int,
                 param_dtype: str | None, image_hw: tuple[int, int] | None,
                 unroll: bool | None = None, profile_dir: str = "",
                 compiler_options: dict | None = None) -> list[dict]:
  config = config_lib.load_config(name, overrides)
  t0 = time.perf_counter()
  params = policy_lib.init_params(config, jax.random.key(0), param_dtype=param_dtype)
  jax.block_until_ready(params)
  init_s = time.perf_counter() - t0
  n_params = sum(int(x.size) for x in jax.tree.leaves(params))
  n_bytes = sum(int(x.size) * x.dtype.itemsize for x in jax.tree.leaves(params))
  pol = policy_lib.Policy(config, params, None, None, unroll=unroll, compiler_options=compiler_options)
  del params
  s = int(config.model.image_size)
  h, w = image_hw or (s, s)
  dev = pol.device
  rows = []
  for b in batch_sizes:
    rng = np.random.default_rng(b)
    images_host = rng.integers(0, 256, (b, h, w, 3), dtype=np.uint8)
    tokens_host, mask_host = random_prompt(config, b)
    images, tokens, mask = (jax.device_put(x, dev) for x in (images_host, tokens_host, mask_host))
    keys = [jax.device_put(jax.random.key_data(jax.random.split(jax.random.key(i), b)), dev)
            for i in range(warmup + iters)]  # raw key data: the same program act_tokens uses
    run = lambda k: pol._infer(pol.params, images, tokens, mask, k, pol.q01, pol.q99, pol.identity)
    t0 = time.perf_counter()
    jax.block_until_ready(run(keys[0]))
    compile_s = time.perf_counter() - t0
    for k in keys[1:warmup]:
      jax.block_until_ready(run(k))
    times = []
    for k in keys[warmup:]:
      t0 = time.perf_counter()
      jax.block_until_ready(run(k))
      times.append(time.perf_counter() - t0)
    # The same call with one key buffer every time (head_latency's way): if this is much
    # faster, XLA re-records its command buffers (CUDA graphs) when an input buffer moves.
    same = []
    for _ in range(iters):
      t0 = time.perf_counter()
      jax.block_until_ready(run(keys[0]))
      same.append(time.perf_counter() - t0)
    # What the program computed for two keys (after all timing): rows run under other XLA flags
    # (command-buffer update modes) must agree with the default's, and the two must differ.
    checksums = [float(np.asarray(jax.tree.leaves(run(k))[0], np.float64).sum()) for k in keys[1:3]]
    profiling = bool(profile_dir) and b == 1
    d = os.path.join(profile_dir, f"{name}_b{b}_unroll{pol.unroll}")
    # where the whole program's device time goes: 5 (already compiled) fresh-key calls
    profile = profile_trace.trace_calls(d, lambda i: run(keys[1 + i])) if profiling else None
    enc = profile_vlm = None
    if b == 1:  # the VLM + router alone (no action head): what the DDIM loop adds on top
      vlm = lambda: jax.block_until_ready(pol.router_weight(images, tokens, mask))
      vlm()
      et = []
      for _ in range(max(iters // 2, 3)):
        t0 = time.perf_counter()
        vlm()
        et.append(time.perf_counter() - t0)
      enc = percentile_ms(et, 50)
      # its kernels are the policy's minus the head's
      profile_vlm = profile_trace.trace_calls(d + "_vlm", lambda i: vlm()) if profiling else None
    row = dict(config=name, batch=b, unroll=pol.unroll, encode_ms=enc, params=n_params, param_gb=n_bytes / 1e9,
               param_dtype=param_dtype or "float32", image=f"{h}x{w}", init_s=init_s, compile_s=compile_s,
               median_ms=percentile_ms(times, 50), p99_ms=percentile_ms(times, 99),
               same_inputs_median_ms=percentile_ms(same, 50),
               min_ms=percentile_ms(times, 0), iters=iters)
    row["out_checksums"] = checksums
    row["xla_flags"] = os.environ.get("XLA_FLAGS", "")
    row["compiler_options"] = dict(compiler_options or {})
    if profile is not None:
      row["profile"], row["profile_vlm"] = profile, profile_vlm
    row["chunks_per_s"] = b * 1000.0 / row["median_ms"]
    if b == 1:  # end to end through the numpy API: host image -> device -> numpy actions
      e2e = []
      for i in range(max(iters // 2, 3)):
        t0 = time.perf_counter()
        pol.act_tokens(images_host, tokens_host, mask_host)
        e2e.append(time.perf_counter() - t0)
      row["e2e_median_ms"] = percentile_ms(e2e, 50)
    rows.append(row)
    print(json.dumps(row), flush=True)
    del images, tokens, mask, keys
  del pol
  gc.collect()
  jax.clear_caches()
  return rows


def table(rows: list[dict]) -> str:
  head = (f"{'config':<8} {'unroll':>6} {'batch':>5} {'params':>8} {'dtype':>8} {'compile s':>9} "
          f"{'median ms':>9} {'p99 ms':>8} {'same in':>7} {'e2e ms':>7} {'VLM ms':>7} {'chunks/s':>9}")
  lines = [head, "-" * len(head)]
  for r in rows:
    e2e = f"{r['e2e_median_ms']:.2f}" if "e2e_median_ms" in r else "-"
    enc = f"{r['encode_ms']:.2f}" if r.get("encode_ms") is not None else "-"
    lines.append(f"{r['config']:<8} {str(r['unroll']):>6} {r['batch']:>5} {r['params'] / 1e9:>7.2f}B "
                 f"{r['param_dtype']:>8} {r['compile_s']:>9.1f} {r['median_ms']:>9.2f} {r['p99_ms']:>8.2f} "
                 f"{r.get('same_inputs_median_ms', float('nan')):>7.2f} "
                 f"{e2e:>7} {enc:>7} {r['chunks_per_s']:>9.1f}")
  return "\n".join(lines)


def main(argv=None) -> list[dict]:
  argv = sys.argv[1:] if argv is None else list(argv)
  overrides = [a for a in argv if a.startswith("--config.")]
  rest = [a for a in argv if not a.startswith("--config.")]
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--configs", default="debug,vla_1b,bridge")
  p.add_argument("--batch-sizes", default="1,32")
  p.add_argument("--iters", type=int, default=50)
  p.add_argument("--warmup", type=int, default=3)
  p.add_argument("--param-dtype", default="bfloat16", help="bfloat16 | float32")
  p.add_argument("--image", default="", help="input HxW (default: the model's size, no resize)")
  p.add_argument("--out", default="", help="also write the rows as JSON here")
  p.add_argument("--profile", default="", help="at batch 1, trace 5 calls under this directory "
                 "and add profile_trace's summary (kernels, busy / idle share, top kernels and "
                 "host events) to the row")
  p.add_argument("--compiler-option", action="append", default=[], metavar="NAME=VALUE",
                 help="an XLA option of the inference programs alone (Policy(compiler_options=)), "
                      "e.g. xla_gpu_command_buffer_update_mode=NEVER_UPDATE; repeatable")
  p.add_argument("--unroll", default="auto", choices=("auto", "on", "off", "both"),
                 help="inference program: unrolled stacks + DDIM (on), scanned (off), the "
                      "Policy default for the device (auto), or each in turn (both)")
  a = p.parse_args(rest)
  opts = dict(o.split("=", 1) for o in a.compiler_option)
  param_dtype = None if a.param_dtype in ("float32", "fp32", "none", "") else a.param_dtype
  image_hw = tuple(int(v) for v in a.image.lower().split("x")) if a.image else None
  dev = jax.devices()[0]
  print(f"# jax {jax.__version__} on {dev.platform}: {getattr(dev, 'device_kind', dev)}; "
        f"{time.strftime('%Y-%m-%d %H:%M:%S')}", flush=True)
  rows = []
  unrolls = {"auto": [None], "on": [True], "off": [False], "both": [False, True]}[a.unroll]
  for name in [c.strip() for c in a.configs.split(",") if c.strip()]:
    for u in unrolls:
      rows += bench_config(name, overrides, [int(b) for b in a.batch_sizes.split(",")], a.iters,
                           max(a.warmup, 1), param_dtype, image_hw, u, a.profile, opts)
  print()
  print(table(rows))
  if a.out:
    with open(a.out, "w") as f:
      json.dump(dict(device=str(getattr(dev, "device_kind", dev)), jax=jax.__version__, rows=rows), f, indent=2)
  return rows


if __name__ == "__main__":
  main()
