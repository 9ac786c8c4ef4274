"""Runs JAX and PyTorch throughput variants one process each, then prints ours / reference.

Each `--run LABEL=KIND:ARGS` is one process: KIND `jax` runs benchmarks/train_throughput.py,
`torch` runs benchmarks/torch_reference.py, both with `--common` ARGS in front (`jax!` and
`torch!` leave --common out). Tokens `NAME=value` in ARGS set environment variables
(`XLA_FLAGS+=--flag` appends). Processes run one after another, so each has the card alone;
full output goes to --log, results (after every run) to --json, and a table to stdout last.

  python benchmarks/compare.py --log log.txt --json results.json --deadline 560 \\
      --common "--config=bridge --config.model.llm.depth=8 --batch 32 --steps 20" \\
      --run "jax_base=jax:" --run "jax_dots=jax:--config.model.remat=dots" \\
      --run "torch_eager_ckpt=torch:--mode eager_ckpt" --run "torch_compile=torch:--mode compile"

Ratios are printed for pairs with the same config, batch and shape overrides (overrides of
model.remat / attention / dtype / scan_layers and env vars don't change the shape).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shlex
import subprocess
import sys
import threading
import time

from damvla_jax import fileio

HERE = os.path.dirname(os.path.abspath(__file__))
SCRIPTS = {"jax": os.path.join(HERE, "train_throughput.py"), "torch": os.path.join(HERE, "torch_reference.py")}
NOT_SHAPE = ("--config.model.remat=", "--config.model.attention=", "--config.model.dtype=",
             "--config.model.scan_layers=", "--config.optim.mu_dtype=",
             # how the same work is compiled (unrolled scans)
             "--config.model.scan_unroll=")
ENV_RE = re.compile(r"^([A-Z_][A-Z0-9_]*)(\+?=)(.*)$")


def parse_run(spec: str, common: list[str]):
  label, _, rest = spec.partition("=")
  kind, _, argtext = rest.partition(":")
  use_common = not kind.endswith("!")
  kind = kind.rstrip("!")
  if kind not in SCRIPTS:
    raise SystemExit(f"--run {spec!r}: kind must be jax, torch, jax! or torch!")
  env, args = {}, []
  for tok in (common if use_common else []) + shlex.split(argtext):
    m = ENV_RE.match(tok)
    if m:
      name, op, value = m.groups()
      env[name] = (env.get(name, os.environ.get(name, "")) + " " + value).strip() if op == "+=" else value
    else:
      args.append(tok)
  return label, kind, args, env


def shape_key(r: dict):
  return (r.get("config"), r.get("batch"),
          tuple(o for o in r.get("overrides", []) if not o.startswith(NOT_SHAPE)))


def run_one(label, kind, args, env, timeout, log):
  cmd = [sys.executable, "-u", SCRIPTS[kind], *args, "--label", label]
  full_env = {**os.environ, **env, "PYTHONUNBUFFERED": "1"}
  log.write(f"\n\n######## {label}: {' '.join(f'{k}={v!r}' for k, v in env.items())} {shlex.join(cmd)}\n")
  log.flush()
  print(f"-- {label} ({kind}) timeout {timeout:.0f}s", flush=True)
  t0 = time.time()
  found = {}

  def pump(stream):  # a thread, so the timeout holds even while the child prints nothing
    for line in stream:
      log.write(line)
      if line.startswith("RESULT "):
        found["result"] = json.loads(line[len("RESULT "):])
      elif line.startswith(("==", "step ", "peak", "compiled", "WILL NOT", "first step", "params")):
        print("   " + line.rstrip()[:300], flush=True)

  try:
    proc = subprocess.Popen(cmd, env=full_env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    reader = threading.Thread(target=pump, args=(proc.stdout,), daemon=True)
    reader.start()
    try:
      proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
      proc.kill()
      proc.wait()
    reader.join(timeout=10)
    rc = proc.returncode
  except Exception as e:  # noqa: BLE001
    rc, found["result"] = -1, dict(status="error", error=str(e))
  result = found.get("result")
  log.flush()
  if result is None:
    result = dict(status="timeout" if time.time() - t0 >= timeout - 1 else f"died rc={rc}")
  result.setdefault("label", label)
  result.update(kind=kind, wall_s=time.time() - t0, rc=rc, args=args, env=env)
  return result


def fmt(v, f):
  width = int(re.match(r"\d*", f).group() or 0)
  return "-".rjust(width) if v is None else format(v, f)


def table(results):
  peaks = [r["peak_tflops"] for r in results if r.get("peak_tflops")]
  jax_peak = max(peaks) if peaks else None  # the card's best measured bf16 matmul rate
  lines = [f"{'variant':<22} {'status':<9} {'step ms':>8} {'pipe ms':>7} {'samp/s':>7} {'tok/s':>8} "
           f"{'TFLOP/s':>7} {'MFU%':>5} {'pMFU%':>5} {'peak':>5} {'memGiB':>6} {'comp s':>6} {'wall s':>6}"]
  for r in results:
    mfu = (r["achieved_tflops"] / jax_peak * 100) if (jax_peak and r.get("achieved_tflops")) else None
    pipe = r.get("step_s_pipelined")
    pmfu = (r["model_tflops_per_step"] / pipe / jax_peak * 100
            if (jax_peak and pipe and r.get("model_tflops_per_step")) else None)
    lines.append(
        f"{r['label'][:22]:<22} {str(r.get('status'))[:9]:<9} {fmt(r.get('step_s') and r['step_s'] * 1e3, '8.1f')} "
        f"{fmt(pipe and pipe * 1e3, '7.1f')} "
        f"{fmt(r.get('samples_per_s'), '7.1f')} {fmt(r.get('tokens_per_s'), '8.0f')} "
        f"{fmt(r.get('achieved_tflops'), '7.1f')} {fmt(mfu, '5.1f')} {fmt(pmfu, '5.1f')} "
        f"{fmt(r.get('peak_tflops'), '5.0f')} "
        f"{fmt(r.get('peak_bytes') and r['peak_bytes'] / 2 ** 30, '6.1f')} "
        f"{fmt(r.get('compile_s') or r.get('first_step_s'), '6.1f')} {fmt(r.get('wall_s'), '6.0f')}")
  lines.append(f"MFU% = model TFLOP/s over the best bf16 matmul rate measured in this call "
               f"({fmt(jax_peak, '.1f')} TFLOP/s); 'peak' is each run's own measurement. 'step ms' "
               f"waits for every step; 'pipe ms' / pMFU% are the same steps issued back to back "
               f"(one wait at the end), as a training loop runs.")
  ok = [r for r in results if r.get("status") == "ok" and r.get("samples_per_s")]
  for j in (r for r in ok if r["kind"] == "jax"):
    refs = [t for t in ok if t["kind"] == "torch" and shape_key(t) == shape_key(j)]
    if refs:
      lines.append(f"ours/ref {j['label']}: " + ", ".join(
          f"{j['samples_per_s'] / t['samples_per_s']:.2f}x {t['label']}" for t in refs))
      piped = [t for t in refs if t.get("step_s_pipelined")]
      if j.get("step_s_pipelined") and piped:
        lines.append(f"ours/ref {j['label']}, pipelined: " + ", ".join(
            f"{t['step_s_pipelined'] / j['step_s_pipelined']:.2f}x {t['label']}" for t in piped))
  return "\n".join(lines)


def main():
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--common", default="", help="args put in front of every run's own")
  p.add_argument("--run", action="append", default=[], help="LABEL=KIND:ARGS (repeatable)")
  p.add_argument("--log", default="compare_log.txt")
  p.add_argument("--json", default="compare_results.json")
  p.add_argument("--timeout", type=float, default=300, help="seconds per run at most")
  p.add_argument("--deadline", type=float, default=1e9, help="stop starting runs after this many seconds")
  p.add_argument("--min-left", type=float, default=45, help="don't start a run with less time left")
  p.add_argument("--env-check", action="store_true", help="log nvidia-smi and versions first")
  a = p.parse_args()
  common = shlex.split(a.common)
  runs = [parse_run(s, common) for s in a.run]
  t0 = time.time()
  results = []
  for path in (a.log, a.json):  # now, not after the first run's minutes
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  with open(a.log, "a") as log:
    if a.env_check:
      for c in ("nvidia-smi --query-gpu=name,memory.total,clocks.sm,clocks.max.sm,power.limit,driver_version --format=csv",
                f"{sys.executable} -c 'import sys,jax,flax,optax,torch,transformers;"
                "print(sys.version.split()[0],jax.__version__,flax.__version__,optax.__version__,"
                "torch.__version__,transformers.__version__,jax.devices())'"):
        out = subprocess.run(c, shell=True, capture_output=True, text=True, timeout=120)
        log.write(f"$ {c}\n{out.stdout}{out.stderr}\n")
        print(out.stdout.strip()[-600:], out.stderr.strip()[-300:], flush=True)
    for label, kind, args, env in runs:
      left = a.deadline - (time.time() - t0)
      if left < a.min_left:
        results.append(dict(label=label, kind=kind, status="skipped", args=args, env=env))
        continue
      results.append(run_one(label, kind, args, env, min(a.timeout, left), log))
      fileio.atomic_write_json(a.json, results, indent=1)  # a cut-off call keeps its rows
    text = table(results)
    log.write("\n" + text + "\n")
  fileio.atomic_write_json(a.json, results, indent=1)
  print("\n" + text, flush=True)


if __name__ == "__main__":
  main()
