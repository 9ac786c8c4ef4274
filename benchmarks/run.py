"""The benchmark driver: named rows of one table, one process each, one JSON record per row.

A row is a script and its arguments (`--list` prints them all):
  train:*  benchmarks/train_throughput.py, the real jitted train step (step.Trainer)
  torch:*  benchmarks/torch_reference.py, the same shapes in PyTorch + transformers
  infer:*  benchmarks/inference_latency.py, the policy at batch 1 or 32 (rows of one config share
           one process and one params init: each row then costs only its compile)
  aot:*    the deviceless compile for a GPU target (benchmarks/gpu_aot.py; the gpu-aot extra)
Each record (`OUT/<row>.json`, and all of them in `OUT/results.json`, rewritten after every
row so a call cut short keeps what finished) holds the card, the software versions, the date,
the git commit, the exact command, the status, the headline numbers and the script's whole
result. Children's output goes to `OUT/log.txt`; a table with ours / reference ratios is
printed last.

  python benchmarks/run.py --list
  python benchmarks/run.py --rows=train --out=/tmp/bench [--batch=64] [--deadline=560]
  python benchmarks/run.py --rows=infer --out=/tmp/bench
  python benchmarks/run.py --rows=aot --out=/tmp/bench          # no GPU needed
  python benchmarks/run.py --rows=infer:debug --iters=3 --out=/tmp/bench   # CPU, under a minute
  python benchmarks/run.py --rows=train:defaults --row "remat_dots=train:--config.model.remat=dots"

`--rows` takes row names and the presets train, infer, aot, aot_lora, cpu. `--row LABEL=KIND:ARGS` adds a
row of your own: KIND is a script key (train, torch, infer, aot_train, aot_infer) and ARGS are
added to that script's base arguments (`KIND!:` leaves the base out). In ARGS, `NAME=value`
sets an environment variable of that process and `NAME+=value` appends to it (XLA_FLAGS).
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.metadata
import json
import os
import platform
import re
import shlex
import subprocess
import sys
import tempfile
import threading
import time

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(HERE)
sys.path.insert(0, REPO)
sys.path.insert(0, HERE)
import gpu_aot  # noqa: E402  (benchmarks/; imports no JAX)
from damvla_jax import fileio  # noqa: E402  (imports no JAX)

SCRIPTS = {"train": "benchmarks/train_throughput.py", "torch": "benchmarks/torch_reference.py",
           "infer": "benchmarks/inference_latency.py", "aot_train": "benchmarks/train_throughput.py",
           "aot_infer": "benchmarks/inference_aot.py"}
# The 7B-width train step: the bridge config with 8 of LLaMA-2-7B's 32 layers (a whole 7B
# train state does not fit one card without sharding).
TRAIN = "--config=bridge --config.model.llm.depth=8 --batch {batch} --steps {steps} --warmup {warmup}"
# Without the card there is no autotuning, and this jaxlib's Triton GEMM rewriter then fails:
# the deviceless rows put every GEMM on cuBLAS.
NO_TRITON = "XLA_FLAGS+=--xla_gpu_enable_triton_gemm=false"
BASE = {"train": TRAIN, "torch": TRAIN,
        "infer": "--configs=bridge --batch-sizes=1 --iters={iters} --policy-only",
        "aot_train": "--config=bridge --config.model.llm.depth=8 --batch {batch} " + NO_TRITON,
        "aot_infer": "--config=bridge " + NO_TRITON}


@dataclasses.dataclass(frozen=True)
class Row:
  kind: str  # a key of SCRIPTS
  args: str = ""  # added to BASE[kind] unless base is False; {batch} {steps} {warmup} {iters}
  what: str = ""
  base: bool = True
  batch: int | None = None  # this row's {batch}, whatever --batch says

  def argv(self, values: dict) -> tuple[list[str], list[tuple[str, str, str]]]:
    """(the script's arguments, the environment settings (name, "=" or "+=", value))."""
    text = (BASE[self.kind] + " " if self.base else "") + self.args
    if self.batch is not None:
      values = dict(values, batch=self.batch)
    env, args = [], []
    for tok in shlex.split(text.format(**values)):
      m = ENV_RE.match(tok)
      if m:
        env.append(m.groups())
      else:
        args.append(tok)
    return args, env


ENV_RE = re.compile(r"^([A-Z_][A-Z0-9_]*)(\+?=)(.*)$")

ROWS = {
    "train:defaults": Row("train", what="the bridge config's train step as it is"),
    "torch:compile_regional": Row("torch", "--mode compile_regional",
                                  "PyTorch, each transformer block torch.compile'd, no checkpointing"),
    "torch:eager_ckpt": Row("torch", "--mode eager_ckpt",
                            "PyTorch eager, LLM layers checkpointed (CogACT's setting)"),
    "train:defaults_nocmdbuf": Row("train", "XLA_FLAGS+=--xla_gpu_enable_command_buffer=",
                                   "the defaults without CUDA graphs (each kernel launched)"),
    "torch:compile_regional_ckpt": Row("torch", "--mode compile_regional_ckpt",
                                       "torch.compile per block with the LLM layers checkpointed"),
    "train:rolled": Row("train", "--config.model.scan_unroll=false", "every layer scan kept rolled"),
    "train:mu_fp32": Row("train", "--config.optim.mu_dtype=",
                         "Adam's first moment in float32 (the paper's optimizer state)"),
    "train:dots": Row("train", "--config.model.remat=dots --config.model.scan_unroll=false "
                      "--config.model.llm.prune_last_layer=false --config.optim.mu_dtype=",
                      "remat dots, scans rolled, last LLM layer unpruned, float32 mu"),
    "train:debug": Row("train", "--config=debug --steps {steps} --warmup {warmup}",
                       "the debug config's train step (tiny; any backend)", base=False),
    "infer:defaults": Row("infer", what="the 7B policy at batch 1 as Policy runs it (bf16)"),
    "infer:fp8": Row("infer", "--quantize=fp8", "Policy(quantize='fp8'): FP8 LLM GEMMs"),
    "infer:xla": Row("infer", "--config.model.attention=xla", "XLA attention instead of cuDNN's"),
    "infer:cublaslt": Row("infer", "--compiler-option=xla_gpu_enable_cublaslt=true",
                          "GEMMs through cuBLASLt (bias / GELU epilogues)"),
    "infer:exhaustive": Row("infer", "--compiler-option=xla_gpu_exhaustive_tiling_search=true",
                            "the Triton GEMM autotuner tries every tile (a longer compile)"),
    "infer:batch32": Row("infer", "--batch-sizes=32 --gripper-share=0.5",
                         "the 7B policy at batch 32, 16 examples routed to each head"),
    "infer:debug": Row("infer", "--configs=debug --batch-sizes=1 --iters={iters} --policy-only",
                       "the debug config's policy (tiny; any backend)", base=False),
    "aot:train_h100": Row("aot_train", "--gpu-target=h100", "the defaults' train step compiled for an H100"),
    "aot:train_h200_b64": Row("aot_train", "--gpu-target=h200", "the same at batch 64 for an H200 "
                              "(an H100 cannot hold it)", batch=64),
    "aot:infer_h100": Row("aot_infer", "--gpu-target=h100", "the policy's program in one piece for an H100"),
    "aot:infer_fp8_h100": Row("aot_infer", "--gpu-target=h100 --quantize=fp8", "the same with FP8 LLM GEMMs"),
    "aot:lora_h100": Row("aot_train", "--config=finetune_lora --config.model.llm.depth=8 --batch 8 "
                         "--gpu-target=h100 " + NO_TRITON, "the finetune_lora train step (8 of 32 LLM "
                         "layers, as it runs: unrolled) at batch 8 for an H100", base=False),
    "aot:lora_h100_d4": Row("aot_train", "--config=finetune_lora --config.model.llm.depth=4 --batch 8 "
                            "--gpu-target=h100 " + NO_TRITON, "the same with 4 LLM layers (with "
                            "aot:lora_h100, the cost of one layer)", base=False),
    "aot:lora_h100_rolled": Row("aot_train", "--config=finetune_lora --config.model.scan_unroll=false "
                                "--batch 8 --gpu-target=h100 " + NO_TRITON, "the whole 32-layer "
                                "finetune_lora step at batch 8, its scans rolled, for an H100",
                                base=False),
}
# In order of value: a 10-minute device call fits the first few rows of train or infer.
PRESETS = {
    "train": ["train:defaults", "torch:compile_regional", "torch:eager_ckpt",
              "train:defaults_nocmdbuf", "torch:compile_regional_ckpt", "train:rolled",
              "train:mu_fp32", "train:dots"],
    "infer": ["infer:defaults", "infer:fp8", "infer:batch32", "infer:xla", "infer:cublaslt",
              "infer:exhaustive"],
    "aot": ["aot:train_h100", "aot:infer_h100", "aot:infer_fp8_h100", "aot:train_h200_b64"],
    "aot_lora": ["aot:lora_h100", "aot:lora_h100_d4", "aot:lora_h100_rolled"],
    "cpu": ["train:debug", "infer:debug"],
}


def select(names: str, custom: list[str]) -> list[tuple[str, Row]]:
  out = []
  for name in (n.strip() for n in names.split(",") if n.strip()):
    for n in PRESETS.get(name, [name]):
      if n not in ROWS:
        raise SystemExit(f"--rows: no row {n!r}; rows: {', '.join(ROWS)}; presets: {', '.join(PRESETS)}")
      out.append((n, ROWS[n]))
  for spec in custom:
    label, _, rest = spec.partition("=")
    kind, sep, args = rest.partition(":")
    if not label or not sep or kind.rstrip("!") not in SCRIPTS:
      raise SystemExit(f"--row {spec!r}: expected LABEL=KIND:ARGS with KIND one of {', '.join(SCRIPTS)}")
    out.append((label, Row(kind.rstrip("!"), args, "--row", base=not kind.endswith("!"))))
  return out


# ----------------------------------------------------------------------------------------
# What the record says about the machine.
# ----------------------------------------------------------------------------------------
def card() -> dict:
  """The machine's accelerator (nvidia-smi), or its CPU."""
  try:
    out = subprocess.run(["nvidia-smi", "--query-gpu=name,memory.total,driver_version,clocks.max.sm,"
                          "power.limit", "--format=csv,noheader,nounits"],
                         capture_output=True, text=True, timeout=60)
    gpus = [l.split(", ") for l in out.stdout.strip().splitlines() if l.strip()] if out.returncode == 0 else []
  except (OSError, subprocess.SubprocessError):
    gpus = []
  if gpus:
    name, mem, driver, clock, power = (gpus[0] + [""] * 5)[:5]
    return dict(kind="gpu", name=name, count=len(gpus), memory_mib=mem, driver=driver,
                max_sm_clock_mhz=clock, power_limit_w=power)
  model = platform.processor()
  try:
    with open("/proc/cpuinfo") as f:
      model = next((l.split(":", 1)[1].strip() for l in f if l.startswith("model name")), model)
  except OSError:
    pass
  return dict(kind="cpu", name=model, count=os.cpu_count())


def software() -> dict:
  out = {"python": platform.python_version()}
  for pkg in ("jax", "jaxlib", "jax-cuda12-plugin", "jax-cuda13-plugin", "flax", "optax",
              "orbax-checkpoint", "numpy", "torch", "transformers"):
    try:
      out[pkg] = importlib.metadata.version(pkg)
    except importlib.metadata.PackageNotFoundError:
      pass
  return out


def git_commit() -> str | None:
  try:
    head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True,
                          text=True, timeout=30)
    if head.returncode:
      return None
    dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=REPO,
                           capture_output=True, text=True, timeout=30).stdout.strip()
    return head.stdout.strip() + ("+changes" if dirty else "")
  except (OSError, subprocess.SubprocessError):
    return None


# ----------------------------------------------------------------------------------------
# Running a process.
# ----------------------------------------------------------------------------------------
def resolve_env(settings: list[tuple[str, str, str]]) -> dict[str, str]:
  """A row's environment settings as values: `NAME+=v` appends v to this process's NAME."""
  env: dict[str, str] = {}
  for name, op, value in settings:
    env[name] = (env.get(name, os.environ.get(name, "")) + " " + value).strip() if op == "+=" else value
  return env


def command_text(argv: list[str], env: dict[str, str]) -> str:
  return " ".join(f"{k}={shlex.quote(v)}" for k, v in env.items()) + (" " if env else "") + shlex.join(argv)


def run_process(argv: list[str], env: dict[str, str], timeout: float, log) -> tuple[dict | None, int, float]:
  """Runs argv in the repository root; (its `RESULT {json}` line, exit code, seconds)."""
  log.write(f"\n\n######## {command_text(argv, env)}\n")
  log.flush()
  t0, found = time.time(), {}

  def pump(stream):  # a thread, so the timeout holds while the child prints nothing
    for line in stream:
      log.write(line)
      if line.startswith("RESULT "):
        found["result"] = json.loads(line[len("RESULT "):])
      elif line.startswith(("==", "step ", "compiled", "WILL NOT", "[inference_latency")):
        print("   " + line.rstrip()[:240], flush=True)

  try:
    proc = subprocess.Popen(argv, cwd=REPO, env={**os.environ, **env, "PYTHONUNBUFFERED": "1"},
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    reader = threading.Thread(target=pump, args=(proc.stdout,), daemon=True)
    reader.start()
    try:
      proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
      proc.kill()
      proc.wait()
    reader.join(timeout=10)
    rc = proc.returncode
  except OSError as e:
    found["result"], rc = dict(status="error", error=str(e)), -1
  log.flush()
  return found.get("result"), rc, time.time() - t0


def status_of(result: dict | None, rc: int, wall: float, timeout: float) -> str:
  if result is not None and result.get("status"):
    return str(result["status"])
  if rc == 0:
    return "ok" if result is not None else "no result"
  return "timeout" if wall >= timeout - 1 else f"died rc={rc}"


# ----------------------------------------------------------------------------------------
# Headline numbers of each kind of result.
# ----------------------------------------------------------------------------------------
def headline(kind: str, r: dict) -> dict:
  ms = lambda v: None if v is None else v * 1e3
  if kind in ("train", "torch"):
    return dict(step_ms=ms(r.get("step_s")), pipelined_ms=ms(r.get("step_s_pipelined")),
                samples_per_s=r.get("samples_per_s"),
                samples_per_s_pipelined=r.get("samples_per_s_pipelined"),
                mfu_own_peak=r.get("mfu"), peak_tflops=r.get("peak_tflops"),
                peak_mem_gib=r["peak_bytes"] / 2 ** 30 if r.get("peak_bytes") else None,
                compile_s=r.get("compile_s") or r.get("first_step_s"))
  if kind == "infer":
    keys = ("median_ms", "p99_ms", "min_ms", "same_inputs_median_ms", "e2e_median_ms",
            "chunks_per_s", "compile_s", "n_args", "first_program_args", "text_len", "quantize",
            "batch", "gripper_routes")
    out = {k: r.get(k) for k in keys}
    prof = r.get("profile")
    if prof:
      out.update(device_busy_ms=prof["busy_us"] / 1e3, device_span_ms=prof["span_us"] / 1e3,
                 kernels=prof.get("kernels"),
                 ms_by_category={c: v["us_per_call"] / 1e3 for c, v in prof.get("categories", {}).items()})
    return out
  if kind == "aot_train":
    launches = r.get("launches") or {}
    est = gpu_aot.roofline_ms(launches, **gpu_aot.H100_RATES) if launches else {}
    mem = r.get("memory_analysis") or {}
    return dict(compile_s=r.get("compile_s"), fits=r.get("fits"),
                total_gib=mem.get("total", 0) / 2 ** 30 if mem else None,
                temp_gib=mem.get("temp", 0) / 2 ** 30 if mem else None,
                kernels=launches.get("kernels"), gb_moved=launches.get("gb_total"),
                estimate_busy_ms=est.get("total"),
                estimate_mfu=(r["model_tflops_per_step"] / est["total"] * 1e3 / gpu_aot.H100_RATES["matmul_tflop_s"]
                              if est.get("total") and r.get("model_tflops_per_step") else None))
  if kind == "aot_infer":
    launches, mem = r.get("launches") or {}, r.get("memory") or {}
    return dict(kernels=launches.get("kernels"), gb_moved=launches.get("gb_total"),
                argument_gib=mem.get("argument", 0) / 2 ** 30, temp_gib=mem.get("temp", 0) / 2 ** 30,
                estimate_ms=(r.get("estimate_ms") or {}).get("total"))
  return {}


# ----------------------------------------------------------------------------------------
# Tables.
# ----------------------------------------------------------------------------------------
# Overrides that change how the same work is lowered, not the model or its input: a JAX and a
# torch row that differ only by these are compared.
NOT_SHAPE = ("--config.model.remat=", "--config.model.attention=", "--config.model.dtype=",
             "--config.model.scan_layers=", "--config.optim.mu_dtype=", "--config.model.scan_unroll=",
             "--config.model.llm.prune_last_layer=")


def shape_key(r: dict):
  return (r.get("config"), r.get("batch"),
          tuple(o for o in r.get("overrides", []) if not o.startswith(NOT_SHAPE)))


def fmt(v, f):
  width = int(re.match(r"\d*", f).group() or 0)
  return "-".rjust(width) if v is None else format(v, f)


def train_table(results: list[dict]) -> str:
  """Train rows (train_throughput / torch_reference results with `label` and `kind` jax / torch):
  MFU against the best bf16 matmul rate measured in the call, and ours / reference ratios."""
  peaks = [r["peak_tflops"] for r in results if r.get("peak_tflops")]
  best = max(peaks) if peaks else None
  lines = [f"{'row':<28} {'status':<9} {'step ms':>8} {'pipe ms':>7} {'samp/s':>7} {'tok/s':>8} "
           f"{'TFLOP/s':>7} {'MFU%':>5} {'pMFU%':>5} {'peak':>5} {'memGiB':>6} {'comp s':>6}"]
  for r in results:
    mfu = r["achieved_tflops"] / best * 100 if best and r.get("achieved_tflops") else None
    pipe = r.get("step_s_pipelined")
    pmfu = (r["model_tflops_per_step"] / pipe / best * 100
            if best and pipe and r.get("model_tflops_per_step") else None)
    lines.append(
        f"{r['label'][:28]:<28} {str(r.get('status'))[:9]:<9} "
        f"{fmt(r.get('step_s') and r['step_s'] * 1e3, '8.1f')} {fmt(pipe and pipe * 1e3, '7.1f')} "
        f"{fmt(r.get('samples_per_s'), '7.1f')} {fmt(r.get('tokens_per_s'), '8.0f')} "
        f"{fmt(r.get('achieved_tflops'), '7.1f')} {fmt(mfu, '5.1f')} {fmt(pmfu, '5.1f')} "
        f"{fmt(r.get('peak_tflops'), '5.0f')} {fmt(r.get('peak_bytes') and r['peak_bytes'] / 2 ** 30, '6.1f')} "
        f"{fmt(r.get('compile_s') or r.get('first_step_s'), '6.1f')}")
  lines.append(f"MFU% = model TFLOP/s over the best bf16 matmul rate measured in this call "
               f"({fmt(best, '.1f')} TFLOP/s); 'peak' is each row's own. 'step ms' waits for every "
               f"step; 'pipe ms' / pMFU% issue the same steps back to back, as train.py does.")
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


def summary_table(records: list[dict]) -> str:
  train = [dict(rec["result"] or {}, label=rec["row"], status=rec["status"],
                kind="torch" if rec["kind"] == "torch" else "jax")
           for rec in records if rec["kind"] in ("train", "torch")]
  parts = [train_table(train)] if train else []
  for rec in records:
    if rec["kind"] not in ("train", "torch"):
      h = rec["headline"]
      nums = ", ".join(f"{k} {v:.2f}" if isinstance(v, float) else f"{k} {v}"
                       for k, v in h.items() if v is not None and not isinstance(v, dict))
      parts.append(f"{rec['row']:<28} {rec['status']:<9} {nums}")
  return "\n".join(parts)


# ----------------------------------------------------------------------------------------
# The driver.
# ----------------------------------------------------------------------------------------
def plan(rows: list[tuple[str, Row]], values: dict) -> list[list[tuple[str, Row]]]:
  """Rows -> processes. An infer row on the base arguments with nothing of its own starts a
  process that later base infer rows join as inference_latency --variant rows (one init)."""
  shares = lambda r: r.kind == "infer" and r.base and not r.argv(values)[1]  # no env of its own
  procs: list[list[tuple[str, Row]]] = []
  for name, row in rows:
    lead = procs[-1][0][1] if procs else None
    if shares(row) and lead is not None and shares(lead) and not lead.args:
      procs[-1].append((name, row))
    else:
      procs.append([(name, row)])
  return procs


def process_argv(group: list[tuple[str, Row]], values: dict, out_dir: str, profile: bool):
  """(argv, env as given, inference_latency's --out file or None) of one process."""
  name, row = group[0]
  args, env = row.argv(values)
  inf_out = None
  prof_dir = os.path.join(tempfile.gettempdir(), "damvla_profile", safe(name))
  if row.kind == "infer":
    inf_out = os.path.join(out_dir, f"{safe(name)}.inference_latency.json")
    args += [f"--out={inf_out}"] + ([f"--profile={prof_dir}"] if profile else [])
    for vname, vrow in group[1:]:
      args.append(f"--variant={short(vname)}={vrow.args.format(**values)}")
  elif row.kind == "train" and profile:
    args.append(f"--profile={prof_dir}")
  if row.kind in ("train", "torch", "aot_train"):
    args += ["--label", name]
  return [sys.executable, SCRIPTS[row.kind], *args], env, inf_out


def safe(name: str) -> str:
  return re.sub(r"[^\w.-]+", "_", name)


def short(name: str) -> str:
  return name.split(":", 1)[-1]


def records_of(group, result, inf_out, status, base: dict) -> list[dict]:
  """One record per row of a process."""
  if group[0][1].kind != "infer":
    name, row = group[0]
    return [dict(base, row=name, kind=row.kind, what=row.what, status=status,
                 headline=headline(row.kind, result or {}), result=result)]
  rows = []
  if inf_out and os.path.exists(inf_out):
    with open(inf_out) as f:
      rows = json.load(f).get("rows", [])
  out = []
  for i, (name, row) in enumerate(group):
    label = "" if i == 0 else short(name)
    r = next((x for x in rows if x.get("label", "") == label), None)
    st = ("error" if "error" in r else "ok" if "median_ms" in r else status) if r else status
    out.append(dict(base, row=name, kind=row.kind, what=row.what, status=st,
                    variant_of=group[0][0] if i else None,
                    headline=headline("infer", r or {}), result=r))
  return out


def main(argv=None) -> list[dict]:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--rows", default="", help="comma-separated row names and presets")
  p.add_argument("--row", action="append", default=[], metavar="LABEL=KIND:ARGS",
                 help="a row of your own (repeatable)")
  p.add_argument("--out", default="", help="folder for the records, results.json and log.txt")
  p.add_argument("--batch", type=int, default=32, help="global batch of the 7B-width train rows")
  p.add_argument("--steps", type=int, default=20, help="timed train steps (the median is reported)")
  p.add_argument("--warmup", type=int, default=2, help="untimed train steps after compiling")
  p.add_argument("--iters", type=int, default=20, help="timed inference calls")
  p.add_argument("--timeout", type=float, default=420, help="seconds per row at most")
  p.add_argument("--deadline", type=float, default=0, help="start no row after this many seconds (0: none)")
  p.add_argument("--min-left", type=float, default=45, help="start no row with less time than this left")
  p.add_argument("--profile", action="store_true", help="trace the JAX train and inference rows "
                 "(benchmarks/profile_trace.py: kernel time by category lands in the record)")
  p.add_argument("--list", action="store_true", help="print the rows and presets, run nothing")
  p.add_argument("--dry-run", action="store_true", help="print each process's command, run nothing")
  a = p.parse_args(argv)
  if a.list:
    for name, row in ROWS.items():
      batch = f" (batch {row.batch})" if row.batch else ""
      print(f"{name:<30} {row.what}\n{'':<30} {row.kind}: {row.args or '(base arguments)'}{batch}")
    print("presets: " + "; ".join(f"{k} = {', '.join(v)}" for k, v in PRESETS.items()))
    return []
  rows = select(a.rows, a.row)
  if not rows:
    p.error("no rows: pass --rows (see --list) or --row")
  if not a.out and not a.dry_run:
    p.error("--out DIR is required")
  values = dict(batch=a.batch, steps=a.steps, warmup=a.warmup, iters=a.iters)
  procs = plan(rows, values)
  if a.dry_run:
    for group in procs:
      argv_, env, _ = process_argv(group, values, a.out or "OUT", a.profile)
      print(f"# {', '.join(n for n, _ in group)}\n{command_text(argv_, resolve_env(env))}")
    return []
  os.makedirs(a.out, exist_ok=True)
  machine = dict(card=card(), software=software(), git=git_commit(), python=sys.executable,
                 driver_command=shlex.join(["python", "benchmarks/run.py",
                                            *(sys.argv[1:] if argv is None else argv)]))
  print(f"# {machine['card']['name']} ({machine['card']['kind']}); " +
        ", ".join(f"{k} {v}" for k, v in machine["software"].items()), flush=True)
  records: list[dict] = []
  t0 = time.time()
  with open(os.path.join(a.out, "log.txt"), "a") as log:
    log.write(json.dumps(machine) + "\n")
    for group in procs:
      argv_, env, inf_out = process_argv(group, values, a.out, a.profile)
      env = resolve_env(env)
      base = dict(machine, date=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                  command=command_text(["python"] + argv_[1:], env))
      left = a.deadline - (time.time() - t0) if a.deadline else float("inf")
      timeout = min(a.timeout * len(group), left)
      print(f"-- {', '.join(n for n, _ in group)}: {base['command']}", flush=True)
      if left < a.min_left:
        new = [dict(base, row=n, kind=r.kind, what=r.what, status="skipped", headline={}, result=None)
               for n, r in group]
      else:
        if inf_out and os.path.exists(inf_out):  # a record of an earlier run in the same folder
          os.remove(inf_out)
        result, rc, wall = run_process(argv_, env, timeout, log)
        new = records_of(group, result, inf_out, status_of(result, rc, wall, timeout), base)
        for rec in new:
          rec["wall_s"] = wall
      for rec in new:
        records.append(rec)
        fileio.atomic_write_json(os.path.join(a.out, f"{safe(rec['row'])}.json"), rec, indent=1)
        print(f"   {rec['row']}: {rec['status']}", flush=True)
      fileio.atomic_write_json(os.path.join(a.out, "results.json"), records, indent=1)
    text = summary_table(records)
    log.write("\n" + text + "\n")
  print("\n" + text, flush=True)
  return records


if __name__ == "__main__":
  main()
