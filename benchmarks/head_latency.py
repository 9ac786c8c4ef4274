"""Where the action head's time goes at inference: one DiT head's DDIM loop alone.

At batch 1 the routed head's 10 DDIM steps with CFG take ~4 ms of the 7B policy's device time on
an H100 (the towers and the LLM take the rest). The loop is launch bound (~1,900 kernels of
~2 us), although its weights (90M, fp32) take ~0.1 ms per step to read. This benchmark isolates
that loop, with random weights and random conditioning (f_cog, f_cls / f_reg), and reports per
program (scanned or unrolled, laid out as `inference.layout.inference_layout` derives them for the CPU and
the accelerator programs) and head param dtype:

  forward_ms   one DiT call on the CFG pair (batch 2B): the floor of one DDIM step
  ddim_ms      damvla.sample_head: 10 DDIM steps with CFG, the code inference runs
  ddim_fresh_key_ms  the same with a new key buffer every call (what a policy does)
  per_step_ms  ddim_ms / DDIM steps
  launches     kernels XLA launches per call, counted in the optimised HLO: one per
               top-level fusion / custom call (GEMM, attention) / other non-trivial op, while
               bodies times their known trip count, the largest branch of a conditional
  us_per_launch  ddim time / launches: ~2-5 us means launch bound, far more means slow kernels

  python benchmarks/head_latency.py --configs=debug --iters=5             # CPU check
  python benchmarks/head_latency.py --configs=bridge --unroll=both --param-dtypes=float32,bfloat16
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from damvla_jax import config as config_lib  # noqa: E402
from damvla_jax.inference import layout as layout_lib  # noqa: E402
from damvla_jax.model import damvla, params as params_lib, quant  # noqa: E402

import profile_trace  # noqa: E402  (benchmarks/)

# Ops that launch nothing (or are folded into their users) on XLA's GPU backend.
_FREE = {"parameter", "constant", "get-tuple-element", "tuple", "bitcast", "after-all",
         "partition-id", "replica-id", "opt-barrier", "add-dependency"}
_COMP = re.compile(r"^(ENTRY\s+)?%?([\w.\-]+)\s.*\{\s*$")
_INST = re.compile(r"^\s*(?:ROOT\s+)?%?[\w.\-]+\s*=\s*.*?\s([a-z][a-z0-9\-]*)\((.*)$")


def parse_hlo(text: str) -> tuple[str, dict[str, list[tuple[str, str]]]]:
  """Optimised HLO text -> (entry name, {computation: [(opcode, rest of line)]})."""
  comps: dict[str, list[tuple[str, str]]] = {}
  entry, cur = None, None
  for line in text.splitlines():
    if cur is None:
      m = _COMP.match(line)
      if m and "=" not in line.split("{")[0].split("(")[0]:
        cur = m.group(2)
        comps[cur] = []
        if m.group(1):
          entry = cur
      continue
    if line.strip() == "}":
      cur = None
      continue
    m = _INST.match(line)
    if m:
      comps[cur].append((m.group(1), m.group(2)))
  if entry is None:
    raise ValueError("no ENTRY computation in the HLO text")
  return entry, comps


def launch_kind(op: str, rest: str) -> str:
  """gemm (cuBLAS / Triton GEMM fusions), attention (cuDNN), fusion, or the opcode."""
  target = re.search(r'custom_call_target="([^"]+)"', rest)
  if op == "custom-call" and target:
    t = target.group(1).lower()
    if "gemm" in t or "matmul" in t:
      return "gemm"
    if "cudnn" in t or "fmha" in t or "attention" in t:
      return "attention"
    return "custom-call"
  if op == "fusion":
    if re.search(r"triton_gemm|__triton_nested_gemm|\"kind\":\"__(triton_)?gemm|__cublas", rest):
      return "gemm"
    return "fusion"
  return op


def launch_counts(text: str) -> dict[str, int]:
  """Kernel launches per execution of an optimised HLO module (see the module docstring), by
  kind (launch_kind), plus their "total"."""
  entry, comps = parse_hlo(text)
  ref = lambda rest, key: re.findall(key + r"=%?([\w.\-]+)", rest)
  memo: dict[str, dict[str, int]] = {}

  def add(acc, other, times=1):
    for k, v in other.items():
      acc[k] = acc.get(k, 0) + times * v

  def count(name: str) -> dict[str, int]:
    if name in memo:
      return memo[name]
    n: dict[str, int] = {}
    for op, rest in comps.get(name, []):
      if op in _FREE:
        continue
      if op == "while":
        trips = re.search(r'"known_trip_count":\{"n":"(\d+)"', rest)
        for c in ref(rest, "body") + ref(rest, "condition"):
          add(n, count(c), int(trips.group(1)) if trips else 1)
      elif op == "conditional":
        branches = re.search(r"branch_computations=\{([^}]*)\}", rest)
        names = ([b.strip().lstrip("%") for b in branches.group(1).split(",")] if branches else
                 ref(rest, "true_computation") + ref(rest, "false_computation"))
        add(n, {"conditional": 1})  # the predicate's round trip
        if names:
          add(n, max((count(b) for b in names), key=lambda c: sum(c.values())))
      elif op in ("call", "async-start"):
        called = ref(rest, "to_apply") + ref(rest, "calls")
        for c in called:
          add(n, count(c))
        if not called:
          add(n, {op: 1})
      elif op in ("async-done", "async-update"):
        continue
      else:  # fusion, custom-call (GEMM / attention), copy, transpose, sort, ...
        add(n, {launch_kind(op, rest): 1})
    memo[name] = n
    return n

  out = dict(sorted(count(entry).items()))
  out["total"] = sum(out.values())
  return out


def count_launches(text: str) -> int:
  """Kernel launches per execution of an optimised HLO module (see the module docstring)."""
  return launch_counts(text)["total"]


def _median_ms(fn, iters: int) -> float:
  times = []
  for _ in range(iters):
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    times.append(time.perf_counter() - t0)
  return float(np.median(times) * 1e3)


def bench_head(name: str, overrides: list[str], *, unroll: bool, param_dtype: str, batch: int,
               iters: int, head: str = damvla.ARM_HEAD, seed: int = 0, profile_dir: str = "",
               profile_calls: int = 5, dump_hlo: str = "") -> dict:
  base = config_lib.load_config(name, overrides)
  config = base
  layout = layout_lib.inference_layout(base, layout_lib.ACCELERATED if unroll else layout_lib.SCANNED)
  model = damvla.build_model(config, layout)
  m = config.model
  rng = np.random.default_rng(seed)
  n_reg = int(m.dino.num_registers)
  lat = {"f_cog": rng.standard_normal((batch, int(m.llm.width))).astype(np.float32),
         "f_cls": rng.standard_normal((batch, 1, int(m.dino.width))).astype(np.float32),
         "f_reg": rng.standard_normal((batch, n_reg, int(m.dino.width))).astype(np.float32)}
  lat = jax.device_put(lat)
  vis = damvla.head_visual_tokens(head, lat, config.ablation)
  x = jnp.zeros((2 * batch, int(m.horizon), int(m.action_dim)), jnp.float32)
  t = jnp.zeros((2 * batch,), jnp.int32)
  f2 = jnp.concatenate([lat["f_cog"]] * 2)
  v2 = None if vis is None else jnp.concatenate([vis] * 2)
  drop = jnp.arange(2 * batch) >= batch
  dtype = jnp.dtype(param_dtype)
  # Params in the training (scanned) layout, re-laid out for the unrolled program as Policy does,
  # so both programs run the same weights.
  init = lambda k: params_lib.checkpoint_model(base).init(k, head, x, t, f2, v2, drop,
                                                          method=damvla.DAMVLA.denoise)["params"]

  def random_params(k):
    # The zero-initialised leaves (the final projection) get small random values, so the
    # sampled chunk depends on every weight (a trained head's output does).
    tree = jax.tree.map(lambda p: p.unbox() if hasattr(p, "unbox") else p, init(k),
                        is_leaf=lambda p: hasattr(p, "unbox"))
    leaves, treedef = jax.tree.flatten(tree)
    ks = jax.random.split(jax.random.fold_in(k, 1), len(leaves))
    leaves = [jnp.where(jnp.all(p == 0), 0.02 * jax.random.normal(kk, p.shape, p.dtype), p).astype(dtype)
              for p, kk in zip(leaves, ks)]
    return jax.tree.unflatten(treedef, leaves)
  params = jax.jit(random_params)(jax.random.key(seed))
  if layout.fused_qkv:  # as Policy converts them (program_params)
    params = {k: quant.fuse_qkv(v) for k, v in params.items()}
  if base.model.scan_layers and not layout.scan_layers:
    params = layout_lib.unstack_layers(params)
  n_params = sum(int(p.size) for p in jax.tree.leaves(params))

  fwd = jax.jit(lambda p, x: model.apply({"params": p}, head, x, t, f2, v2, drop,
                                         method=damvla.DAMVLA.denoise))
  ddim = jax.jit(lambda p, lat, key: damvla.sample_head(model, p, head, lat, key, config))
  key = jax.random.key(seed + 1)
  t0 = time.perf_counter()
  fwd_c = fwd.lower(params, x).compile()
  ddim_c = ddim.lower(params, lat, key).compile()
  compile_s = time.perf_counter() - t0
  out = jax.block_until_ready(ddim_c(params, lat, key))
  for _ in range(2):  # warm-up
    jax.block_until_ready(fwd_c(params, x))
    jax.block_until_ready(ddim_c(params, lat, key))
  fwd_ms = _median_ms(lambda: fwd_c(params, x), iters)
  ddim_ms = _median_ms(lambda: ddim_c(params, lat, key), iters)
  # The same loop with a new key buffer per call, as a policy gets: if XLA's command buffers
  # (CUDA graphs) are re-recorded whenever an input buffer moves, this is the slower number.
  fresh = iter([jax.device_put(jax.random.key(seed + 2 + i)) for i in range(iters)])
  ddim_fresh_ms = _median_ms(lambda: ddim_c(params, lat, next(fresh)), iters)
  steps = int(m.diffusion.ddim_steps)
  ddim_hlo = ddim_c.as_text()
  if dump_hlo:
    with open(dump_hlo, "w") as f:
      f.write(ddim_hlo)
  kinds = launch_counts(ddim_hlo)
  launches = kinds["total"]
  profile = None
  if profile_dir:
    profile = profile_trace.trace_calls(profile_dir, lambda i: ddim_c(params, lat, key), profile_calls)
  return dict(config=name, head=head, unroll=unroll, param_dtype=param_dtype, batch=batch,
              compute_dtype=str(m.dtype), head_params=n_params, compile_s=compile_s,
              forward_ms=fwd_ms, ddim_ms=ddim_ms, ddim_fresh_key_ms=ddim_fresh_ms, ddim_steps=steps,
              per_step_ms=ddim_ms / steps,
              forward_launches=count_launches(fwd_c.as_text()), launches=launches,
              us_per_launch=1e3 * ddim_ms / max(launches, 1), iters=iters, launch_kinds=kinds,
              overrides=list(overrides), profile=profile,
              actions=np.asarray(out, np.float32))


def table(rows: list[dict]) -> str:
  head = (f"{'config':<8} {'unroll':>6} {'params':>8} {'batch':>5} {'compile s':>9} {'fwd ms':>7} "
          f"{'ddim ms':>8} {'fresh key':>9} {'ms/step':>8} {'launches':>8} {'us/launch':>9}")
  lines = [head, "-" * len(head)]
  for r in rows:
    lines.append(f"{r['config']:<8} {str(r['unroll']):>6} {r['param_dtype']:>8} {r['batch']:>5} "
                 f"{r['compile_s']:>9.1f} {r['forward_ms']:>7.3f} {r['ddim_ms']:>8.3f} "
                 f"{r['ddim_fresh_key_ms']:>9.3f} "
                 f"{r['per_step_ms']:>8.3f} {r['launches']:>8d} {r['us_per_launch']:>9.2f}")
  return "\n".join(lines)


def main(argv=None) -> list[dict]:
  argv = sys.argv[1:] if argv is None else list(argv)
  overrides = [a for a in argv if a.startswith("--config.")]
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--configs", default="bridge")
  p.add_argument("--unroll", default="both", choices=("on", "off", "both"))
  p.add_argument("--param-dtypes", default="float32,bfloat16",
                 help="head param dtypes (the policy keeps heads float32)")
  p.add_argument("--batch", type=int, default=1)
  p.add_argument("--iters", type=int, default=50)
  p.add_argument("--head", default=damvla.ARM_HEAD, choices=(damvla.ARM_HEAD, damvla.GRIPPER_HEAD))
  p.add_argument("--out", default="", help="also write the rows as JSON here")
  p.add_argument("--profile", default="", help="trace 5 DDIM calls per variant under this "
                 "directory and add profile_trace's kernel summary to each row")
  p.add_argument("--dump-hlo", default="", help="write each variant's optimised DDIM HLO here")
  args = p.parse_args([a for a in argv if not a.startswith("--config.")])
  dev = jax.devices()[0]
  print(f"# jax {jax.__version__} on {dev.platform}: {getattr(dev, 'device_kind', '')}; "
        f"{time.strftime('%Y-%m-%d %H:%M:%S')}", flush=True)
  unrolls = {"on": [True], "off": [False], "both": [False, True]}[args.unroll]
  rows = []
  for name in args.configs.split(","):
    for unroll in unrolls:
      for pd in args.param_dtypes.split(","):
        tag = f"{name}_{args.head}_{'unrolled' if unroll else 'scanned'}_{pd}"
        prof = os.path.join(args.profile, tag) if args.profile else ""
        hlo = os.path.join(args.dump_hlo, tag + ".hlo.txt") if args.dump_hlo else ""
        if hlo:
          os.makedirs(args.dump_hlo, exist_ok=True)
        r = bench_head(name, overrides, unroll=unroll, param_dtype=pd, batch=args.batch,
                       iters=args.iters, head=args.head, profile_dir=prof, dump_hlo=hlo)
        rows.append(r)
        print(json.dumps({k: v for k, v in r.items() if k != "actions"}), flush=True)
  print()
  print(table(rows))
  if args.out:
    with open(args.out, "w") as f:
      json.dump([{k: v for k, v in r.items() if k != "actions"} for r in rows], f, indent=1)
  return rows


if __name__ == "__main__":
  main()
