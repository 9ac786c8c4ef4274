"""Inference latency of the routed DAM-VLA policy (SPEC §1.7) with random weights.

Per config and batch size: compile time, median and p99 milliseconds per call of the one jitted
inference program (resize -> vision -> LLM -> router -> routed head's 10 DDIM steps with CFG ->
un-normalise), timed on device (inputs already on device, `block_until_ready`), plus at batch 1
the end-to-end time of `Policy.act_tokens` (host image in, numpy actions out). Throughput =
batch * 1000 / median ms (chunks per second). The batch's examples are the first B of one
pool, so every batch size sees the same images; `--gripper-share=S` gives the router a random
kernel and the bias that sends round(S * B) of the largest batch's examples to the gripper head
(the policy runs each head only on the examples routed to it, so the time depends on the
split; random params otherwise route every example to the gripper head). Each row records its
split (`gripper_routes`). "same in" times the call again with one key
buffer every time instead of a new one per call: on a GPU the two agree within noise (XLA does
not re-record its CUDA graph when an input buffer moves).

Params are initialised directly on the device (jit with out_shardings) and cast to bf16 in the
same program (heads and router stay fp32), so the 7B config never materialises on the host.
Imports neither damvla_jax.data nor grain / tfds; the prompt is random token ids.

  python benchmarks/inference_latency.py --configs=debug --iters=20                 # CPU check
  python benchmarks/inference_latency.py --configs=debug,vla_1b,bridge --batch-sizes=1,32
  python benchmarks/inference_latency.py --configs=bridge --batch-sizes=32 --gripper-share=0.5
  python benchmarks/inference_latency.py --configs=bridge --config.model.attention=cudnn
  python benchmarks/inference_latency.py --configs=bridge --vlm-only --profile=/tmp/prof

Progress (init, compiles, timings) goes to stderr with the seconds since start, and --out is
rewritten after every row, so a run cut off by a time limit still says where its time went and
keeps the rows it finished.
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import json
import os
import shlex
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from damvla_jax import config as config_lib  # noqa: E402
from damvla_jax import fileio  # noqa: E402
from damvla_jax.inference import policy as policy_lib, program as program_lib  # noqa: E402
from damvla_jax.model import damvla, params as params_lib  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import profile_trace  # noqa: E402  (benchmarks/)
from xla_options import compiler_options  # noqa: E402  (benchmarks/)

_T0 = time.perf_counter()


def log(msg: str) -> None:
  print(f"[inference_latency {time.perf_counter() - _T0:7.1f}s] {msg}", file=sys.stderr, flush=True)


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


def call_times(call, n: int) -> list[float]:
  """Seconds of each of n calls call(i), each waited for."""
  times = []
  for i in range(n):
    t0 = time.perf_counter()
    jax.block_until_ready(call(i))
    times.append(time.perf_counter() - t0)
  return times


def percentile_ms(times_s: list[float], q: float) -> float:
  return float(np.percentile(np.asarray(times_s) * 1e3, q))


def init(config, param_dtype: str | None):
  """Random params on the device, and the seconds it took."""
  t0 = time.perf_counter()
  params = policy_lib.init_params(config, jax.random.key(0), param_dtype=param_dtype)
  jax.block_until_ready(params)
  init_s = time.perf_counter() - t0
  log(f"{config.name}: params initialised on device in {init_s:.1f}s")
  return params, init_s


def routed_params(config, params, share: float, images, tokens, mask, **policy_kw):
  """(params whose router sends round(share * B) of these B examples to the gripper head, that
  count): the router kernel random, its bias between the two router logits around that rank
  (computed by a probe Policy of the same program layout, then dropped)."""
  p = jax.tree.map(lambda x: x, params)
  fc = p["router"]["fc"]["dense"]
  fc["kernel"] = jax.random.normal(jax.random.key(1), fc["kernel"].shape, fc["kernel"].dtype)
  probe = policy_lib.Policy(config, p, None, None, **policy_kw)
  logit_fn = jax.jit(lambda q, im, tok, m: probe.model.apply(
      {"params": probe._fn.model_params(q)}, program_lib.resize_images(im, probe.image_size), tok,
      m, method=damvla.DAMVLA.encode)["router_logit"])
  z = np.sort(np.asarray(logit_fn(probe.params, images, *probe.trim_tokens(tokens, mask)),
                         np.float64))[::-1]  # descending: the gripper head takes logit >= 0
  del probe
  b, k = len(z), int(round(share * len(z)))
  if not 0 <= k <= b:
    raise ValueError(f"--gripper-share={share}: expected a value in [0, 1]")
  if 0 < k < b and not z[k - 1] > z[k]:
    raise ValueError(f"--gripper-share={share}: examples {k - 1} and {k} tie on the router logit")
  bias = -(z[0] + 1.0) if k == 0 else -(z[-1] - 1.0) if k == b else -(z[k - 1] + z[k]) / 2
  fc["bias"] = jnp.full(fc["bias"].shape, bias, fc["bias"].dtype)
  return p, k


def bench_config(name: str, overrides: list[str], batch_sizes: list[int], iters: int, warmup: int,
                 param_dtype: str | None, image_hw: tuple[int, int] | None, profile_dir: str = "",
                 compiler_options: dict | None = None, vlm_only: bool = False,
                 on_row=None, params=None, label: str = "", policy_only: bool = False,
                 init_s: float = 0.0, quantize: str | None = None,
                 gripper_share: float | None = None) -> list[dict]:
  """Rows per batch size. `vlm_only`: the router and whole-VLM programs alone (the policy
  program is not compiled), timed and, with `profile_dir`, profiled. `on_row(row)` after each
  row. `params`: already initialised ones (a --variant run shares one init). `gripper_share`:
  see routed_params (None: the params' router as it is)."""
  config = config_lib.load_config(name, overrides)
  tag = f"{name}/{label}" if label else name
  if params is None:
    params, init_s = init(config, param_dtype)
  n_params = sum(int(x.size) for x in jax.tree.leaves(params))
  n_bytes = sum(int(x.size) * x.dtype.itemsize for x in jax.tree.leaves(params))
  s = int(config.model.image_size)
  h, w = image_hw or (s, s)
  # one pool of examples: batch b takes its first b, so every batch size sees the same ones
  pool_images = np.random.default_rng(0).integers(0, 256, (max(batch_sizes), h, w, 3), dtype=np.uint8)
  pool_prompt = random_prompt(config, max(batch_sizes))  # the full text field, as act_tokens takes it
  policy_kw = dict(compiler_options=compiler_options, quantize=quantize)
  if gripper_share is not None:
    params, k = routed_params(config, params, gripper_share, pool_images, *pool_prompt, **policy_kw)
    log(f"{tag}: router set to send {k} of {max(batch_sizes)} examples to the gripper head")
  pol = policy_lib.Policy(config, params, None, None, **policy_kw)
  del params
  dev = pol.device
  rows = []
  for b in batch_sizes:
    images_host = pool_images[:b]
    prompt = tuple(x[:b] for x in pool_prompt)
    tokens_host, mask_host = pol.trim_tokens(*prompt)  # and as act_tokens runs it
    images, tokens, mask = (jax.device_put(x, dev) for x in (images_host, tokens_host, mask_host))
    keys = [jax.device_put(jax.random.key_data(jax.random.split(jax.random.key(i), b)), dev)
            for i in range(warmup + iters)]  # raw key data: the same program act_tokens uses
    run = lambda k: pol._infer(pol.program_params, images, tokens, mask, k, pol.q01, pol.q99,
                               pol.identity)
    profiling = bool(profile_dir) and b == 1
    d = os.path.join(profile_dir, f"{name}_{label or 'base'}_b{b}")
    row = dict(config=name, label=label, overrides=list(overrides), batch=b,
               program=dataclasses.asdict(pol.program), quantize=pol.quantize,
               n_args=len(jax.tree.leaves(pol.program_params)),
               first_program_args=len(jax.tree.leaves(pol.program_params[0] if pol.program.staged
                                                      else pol.program_params)),
               vlm_only=vlm_only, params=n_params,
               param_gb=n_bytes / 1e9, param_dtype=param_dtype or "float32", image=f"{h}x{w}",
               text_len=int(tokens_host.shape[1]), init_s=init_s, iters=iters,
               gripper_share=gripper_share)
    if not vlm_only:
      row["compile_s"] = call_times(lambda i: run(keys[0]), 1)[0]
      row["gripper_routes"] = int(np.sum(np.asarray(run(keys[0])["head"]) == 1))
      log(f"{tag} b{b}: policy program compiled and run once in {row['compile_s']:.1f}s")
      call_times(lambda i: run(keys[1 + i]), warmup - 1)
      times = call_times(lambda i: run(keys[warmup + i]), iters)
      # The same call with one key buffer every time (head_latency's way): if this is much
      # faster, XLA re-records its command buffers (CUDA graphs) when an input buffer moves.
      same = call_times(lambda i: run(keys[0]), iters)
      row.update(median_ms=percentile_ms(times, 50), p99_ms=percentile_ms(times, 99),
                 same_inputs_median_ms=percentile_ms(same, 50), min_ms=percentile_ms(times, 0))
      row["chunks_per_s"] = b * 1000.0 / row["median_ms"]
      log(f"{tag} b{b}: policy median {row['median_ms']:.2f} ms")
      if on_row:  # written now, rewritten when the row ends: a call cut off while profiling keeps it
        on_row(row)
      # What the program computed for two keys (after all timing): rows run under other XLA
      # flags (command-buffer update modes) must agree with the default's, and the two differ.
      row["out_checksums"] = [float(np.asarray(jax.tree.leaves(run(k))[0], np.float64).sum())
                              for k in keys[1:3]]
      # where the whole program's device time goes: 5 (already compiled) fresh-key calls
      if profiling:
        row["profile"] = profile_trace.trace_calls(d, lambda i: run(keys[1 + i % (len(keys) - 1)]))
        log(f"{tag} b{b}: policy profiled")
    if (b == 1 or vlm_only) and not policy_only:
      # Two programs without the action head: the router's (vision + the LLM layers up to
      # f_rea, the second with dual latents: XLA drops the rest) and the whole VLM (every LLM
      # layer: f_cog, f_rea, f_cls, f_reg). The policy minus the VLM is the head's DDIM loop.
      vlm_jit = jax.jit(lambda p, im, tok, m: pol.model.apply(
          {"params": pol._fn.model_params(p)}, program_lib.resize_images(im, pol.image_size), tok, m,
          method=damvla.DAMVLA.encode), compiler_options=compiler_options or None)
      programs = {"router": lambda: pol.router_weight(images, tokens, mask),
                  "vlm": lambda: vlm_jit(pol.params, images, tokens, mask)}
      for what, fn in programs.items():
        row[f"{what}_compile_s"] = call_times(lambda i: fn(), 1)[0]
        row[f"{what}_ms"] = percentile_ms(call_times(lambda i: fn(), max(iters // 2, 3)), 50)
        log(f"{tag} b{b}: {what} program compiled in {row[what + '_compile_s']:.1f}s, "
            f"median {row[what + '_ms']:.2f} ms")
        if profiling:
          row[f"profile_{what}"] = profile_trace.trace_calls(f"{d}_{what}", lambda i: fn())
          log(f"{tag} b{b}: {what} program profiled")
    row["xla_flags"] = os.environ.get("XLA_FLAGS", "")
    row["compiler_options"] = dict(compiler_options or {})
    if b == 1 and not vlm_only:  # end to end through the numpy API: host image -> numpy actions
      e2e = call_times(lambda i: pol.act_tokens(images_host, *prompt), max(iters // 2, 3))
      row["e2e_median_ms"] = percentile_ms(e2e, 50)
    rows.append(row)
    print(json.dumps(row), flush=True)
    if on_row:
      on_row(row)
    del images, tokens, mask, keys
  del pol
  gc.collect()
  jax.clear_caches()
  return rows


def table(rows: list[dict]) -> str:
  head = (f"{'config':<16} {'staged':>6} {'batch':>5} {'params':>8} {'dtype':>8} {'compile s':>9} "
          f"{'median ms':>9} {'p99 ms':>8} {'same in':>7} {'e2e ms':>7} {'router ms':>9} "
          f"{'VLM ms':>7} {'chunks/s':>9} {'gripper':>7}")
  lines = [head, "-" * len(head)]
  nan = float("nan")
  ms = lambda r, k, w: f"{r[k]:>{w}.2f}" if r.get(k) is not None else f"{'-':>{w}}"
  for r in rows:
    compile_s = r.get("compile_s", r.get("vlm_compile_s", nan))  # a VLM-only row: the VLM's
    name = r["config"] + (f"/{r['label']}" if r.get("label") else "")
    lines.append(f"{name:<16} {str(r['program']['staged']):>6} {r['batch']:>5} {r['params'] / 1e9:>7.2f}B "
                 f"{r['param_dtype']:>8} {compile_s:>9.1f} {r.get('median_ms', nan):>9.2f} "
                 f"{r.get('p99_ms', nan):>8.2f} {r.get('same_inputs_median_ms', nan):>7.2f} "
                 f"{ms(r, 'e2e_median_ms', 7)} {ms(r, 'router_ms', 9)} {ms(r, 'vlm_ms', 7)} "
                 f"{r.get('chunks_per_s', nan):>9.1f} {r.get('gripper_routes', '-'):>7}")
  return "\n".join(lines)


def parser() -> argparse.ArgumentParser:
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
  p.add_argument("--quantize", default=None, choices=("fp8",),
                 help="Policy(quantize=): fp8 LLM GEMMs, the weights quantized at load")
  p.add_argument("--vlm-only", action="store_true",
                 help="time (and with --profile, profile) the router and whole-VLM programs "
                      "alone; the policy program is not compiled")
  p.add_argument("--gripper-share", type=float, default=None, metavar="S",
                 help="a random router sending round(S * B) of the largest batch's B examples to "
                      "the gripper head, the rest to the arm head (default: the params' router; "
                      "random params send every example to the gripper head)")
  p.add_argument("--policy-only", action="store_true", help="at batch 1, skip the router and "
                 "whole-VLM programs (their compiles and timings)")
  p.add_argument("--variant", action="append", default=[], metavar="LABEL=ARGS",
                 help="repeatable: after the main row, one row per variant with the same params "
                      "(one init for all): ARGS are this script's options and --config.* "
                      "overrides added to the command line's, e.g. 'xla=--config.model."
                      "attention=xla' or 'fp8=--quantize=fp8'. A variant may not change "
                      "the params' shapes")
  return p


def split_args(argv: list[str]) -> tuple[list[str], list[str]]:
  """(--config.* overrides, the rest)."""
  return [a for a in argv if a.startswith("--config.")], [a for a in argv if not a.startswith("--config.")]


def main(argv=None) -> list[dict]:
  argv = sys.argv[1:] if argv is None else list(argv)
  overrides, rest = split_args(argv)
  p = parser()
  a = p.parse_args(rest)
  variants = [("", overrides, a)]
  for spec in a.variant:
    label, sep, args = spec.partition("=")
    if not sep or not label:
      p.error(f"--variant {spec!r}: expected LABEL=ARGS")
    v_over, v_rest = split_args(shlex.split(args))
    variants.append((label, overrides + v_over, p.parse_args(rest + v_rest)))
  param_dtype = None if a.param_dtype in ("float32", "fp32", "none", "") else a.param_dtype
  image_hw = tuple(int(v) for v in a.image.lower().split("x")) if a.image else None
  dev = jax.devices()[0]
  print(f"# jax {jax.__version__} on {dev.platform}: {getattr(dev, 'device_kind', dev)}; "
        f"{time.strftime('%Y-%m-%d %H:%M:%S')}", flush=True)
  rows: list[dict] = []
  if a.out:  # make --out's folder now: writing the first row must not fail after its compile
    os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)

  def add(row: dict) -> None:  # rewrite --out after every row: a cut-off run keeps its rows
    if not any(r is row for r in rows):  # a row is added when timed, rewritten when complete
      rows.append(row)
    if a.out:
      fileio.atomic_write_json(a.out, dict(device=str(getattr(dev, "device_kind", dev)),
                                           jax=jax.__version__, date=time.strftime("%Y-%m-%d"),
                                           rows=rows), indent=2)

  for name in [c.strip() for c in a.configs.split(",") if c.strip()]:
    params, init_s = None, 0.0
    if len(variants) > 1:  # one init serves every variant (its time is in the first row)
      base = config_lib.load_config(name, overrides)
      params, init_s = init(base, param_dtype)
      shapes = jax.tree.map(lambda x: x.shape, params)
    for label, v_over, va in variants:
      if params is not None and v_over != overrides:  # only --config.* can change the shapes
        cfg = config_lib.load_config(name, v_over)
        if jax.tree.map(lambda x: x.shape, params_lib.abstract_params(cfg)) != shapes:
          raise SystemExit(f"--variant {label}: {' '.join(v_over)} changes the params' shapes; "
                           "run it as its own command")
      try:
        bench_config(name, v_over, [int(b) for b in va.batch_sizes.split(",")], va.iters,
                     max(va.warmup, 1), param_dtype, image_hw, va.profile,
                     compiler_options(va.compiler_option), vlm_only=va.vlm_only,
                     on_row=add, params=params, label=label,
                     policy_only=va.policy_only, init_s=0.0 if label else init_s,
                     quantize=va.quantize, gripper_share=va.gripper_share)
      except Exception as e:  # noqa: BLE001  (a failed variant must not lose the others)
        if not label:
          raise
        log(f"{name}/{label}: failed: {type(e).__name__}: {e}")
        add(dict(config=name, label=label, overrides=v_over, error=f"{type(e).__name__}: {e}"[:2000]))
    del params
    gc.collect()
  print()
  print(table([r for r in rows if "error" not in r]))
  return rows


if __name__ == "__main__":
  main()
