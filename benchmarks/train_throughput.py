"""Train-step throughput and MFU on the local accelerator(s).

Runs the real jitted train step (`step.Trainer`, what train.py runs) on device-resident fake
batches and prints samples/s, LLM tokens/s, step time (median of the timed steps, each
waited on with block_until_ready), peak device memory, and MFU = analytic model FLOPs
(damvla_jax/flops.py) / step time / peak, the peak being this card's bf16 matmul rate
measured in the same run (8192^3, median of several) and printed alongside.

The step and the init are compiled ahead of time first (`.lower().compile()`) and the step's
memory_analysis() is printed, so a config that will not fit stops before anything runs.

  python benchmarks/train_throughput.py --config=bridge --config.model.llm.depth=8 \\
      --batch 32 --steps 20 --warmup 3 [--json out.json] [--aot-only] [--peak-tflops X]

`--gpu-target=h100` (or h200) compiles the step for that card on a machine without one
(benchmarks/gpu_aot.py: needs the gpu-aot extra) and prints the GPU compiler's memory_analysis
and what the program launches per step; nothing runs.

The last line printed is `RESULT {json}` (benchmarks/run.py reads it).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import statistics
import sys
import time

# Before JAX starts: let XLA's allocator take most of the card (the default is 75%).
os.environ.setdefault("XLA_PYTHON_CLIENT_MEM_FRACTION", "0.94")
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import gpu_aot  # noqa: E402  (benchmarks/; imports no JAX)
from xla_options import compiler_options  # noqa: E402  (benchmarks/)

if any(a.startswith("--gpu-target") for a in sys.argv[1:]):
  gpu_aot.setup_env()

import numpy as np  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from damvla_jax import batch as batch_lib  # noqa: E402
from damvla_jax import config as config_lib  # noqa: E402
from damvla_jax import flops as flops_lib  # noqa: E402
from damvla_jax import lora as lora_lib  # noqa: E402
from damvla_jax import losses, sharding, step as step_lib  # noqa: E402
from damvla_jax.model import attention  # noqa: E402

GIB = 1024 ** 3


def measure_matmul_tflops(n: int = 8192, reps: int = 10, trials: int = 7) -> float:
  """bf16 [n, n] @ [n, n] (f32 accumulation) on random data: median TFLOP/s over trials."""
  ka, kb = jax.random.split(jax.random.key(123))
  a = jax.random.normal(ka, (n, n), jnp.bfloat16)
  b = jax.random.normal(kb, (n, n), jnp.bfloat16)
  f = jax.jit(lambda x, y: x @ y)
  f(a, b).block_until_ready()
  rates = []
  for _ in range(trials):
    t0 = time.perf_counter()
    for _ in range(reps):
      out = f(a, b)
    out.block_until_ready()
    rates.append(2 * n ** 3 * reps / (time.perf_counter() - t0) / 1e12)
  return statistics.median(rates)


def memory_report(compiled) -> dict:
  ma = compiled.memory_analysis()
  if ma is None:
    return {}
  r = {k: int(getattr(ma, f"{k}_size_in_bytes", 0) or 0)
       for k in ("argument", "output", "alias", "temp", "generated_code")}
  r["total"] = r["argument"] + r["output"] - r["alias"] + r["temp"]
  return r


def device_memory() -> tuple[int | None, int | None]:
  """(peak bytes in use, bytes limit) of device 0, None where the backend does not say."""
  stats = jax.local_devices()[0].memory_stats() or {}
  return stats.get("peak_bytes_in_use"), stats.get("bytes_limit")


def parse(argv):
  name, overrides, rest = config_lib.split_argv(argv)
  p = argparse.ArgumentParser(prog="benchmarks/train_throughput.py", description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--batch", type=int, default=None, help="global batch (default: the config's)")
  p.add_argument("--steps", type=int, default=20, help="timed steps (median is reported)")
  p.add_argument("--warmup", type=int, default=3, help="untimed steps after compilation")
  p.add_argument("--peak-tflops", type=float, default=None,
                 help="use this peak instead of measuring the bf16 matmul rate")
  p.add_argument("--aot-only", action="store_true", help="compile, print memory, exit")
  p.add_argument("--force", action="store_true", help="run even if memory_analysis says it won't fit")
  p.add_argument("--gpu-target", default="", help="compile for this GPU without one (h100, h200: "
                 "benchmarks/gpu_targets/), print memory and launch counts, exit")
  p.add_argument("--compiler-option", action="append", default=[], metavar="NAME=VALUE",
                 help="an XLA option of the train step's compile alone (any DebugOptions field); "
                 "repeatable")
  p.add_argument("--hlo-out", default="", help="write the compiled step's optimized HLO here")
  p.add_argument("--json", default=None, help="also write the result here")
  p.add_argument("--label", default="", help="a name for this variant in the output")
  p.add_argument("--profile", default="", help="after timing, trace 3 steps under this directory "
                 "and add profile_trace's summary (kernel time by category: gemm, attention, "
                 "data movement, other; top kernels) to the result")
  args = p.parse_args(rest)
  if name is None:
    p.error(f"--config=NAME is required; available: {', '.join(config_lib.available_configs())}")
  return name, overrides, args


def run(name: str, overrides: list[str], args) -> dict:
  config = config_lib.load_config(name, overrides)
  if args.batch is not None:
    with config.unlocked():
      config.batch_size = args.batch
  b = config.batch_size
  xla_opts = compiler_options(args.compiler_option)
  devices = gpu_aot.devices(args.gpu_target) if args.gpu_target else jax.devices()
  dev = devices[0]
  device = (f"gpu-aot:{args.gpu_target}" if args.gpu_target
            else f"{dev.platform}:{getattr(dev, 'device_kind', '?')}")
  result = dict(label=args.label, config=name, overrides=overrides, batch=b,
                device=device, n_devices=len(devices),
                jax=jax.__version__, xla_flags=os.environ.get("XLA_FLAGS", ""),
                compiler_options=xla_opts,
                remat=config.model.remat, attention=config.model.attention, dtype=config.model.dtype)
  print(f"== {args.label or name} {' '.join(overrides)} batch={b} on {len(devices)}x "
        f"{result['device']} (jax {jax.__version__})", flush=True)

  # -- analytic FLOPs, checked against the traced forward's dot_generals -------------------
  fwd = flops_lib.forward_flops(config)
  step_flops = 3.0 * fwd["total"]
  tokens = flops_lib.llm_tokens_per_step(config)
  result.update(model_tflops_per_step=step_flops / 1e12, forward_tflops=fwd["total"] / 1e12,
                flops_by_component={k: v / 1e12 for k, v in fwd.items()}, llm_tokens_per_step=tokens)
  print("forward TFLOP by component: " + ", ".join(f"{k}={v / 1e12:.4g}" for k, v in fwd.items()))

  # -- mesh, trainer, AOT compile ----------------------------------------------------------
  mesh = sharding.make_mesh(config.mesh, devices)
  target = lambda: attention.target_platform("gpu") if args.gpu_target else contextlib.nullcontext()
  t0 = time.perf_counter()
  with target():
    trainer = step_lib.Trainer(config, mesh)
  n_params = step_lib.count_params(trainer.abstract_state.params)
  result["params"] = n_params
  if config.model.attention == "xla":
    xla_cfg = config
  else:
    xla_cfg = config_lib.load_config(name, overrides + ["--config.model.attention=xla"])
  model_x = step_lib.damvla.build_model(xla_cfg, lora_lib.train_layout(xla_cfg))
  spec = {k: jax.ShapeDtypeStruct(v.shape, v.dtype) for k, v in batch_lib.batch_spec(config).items()}
  whole = trainer.abstract_state.params  # a LoRA run's: the frozen base and what trains
  if trainer.lora:
    whole = lora_lib.combine(trainer.abstract_state.frozen, whole)
    result["frozen_params"] = step_lib.count_params(trainer.abstract_state.frozen)
  traced = flops_lib.jaxpr_matmul_flops(
      lambda p, bt: losses.compute_loss(model_x, p, bt, jax.random.key(0), xla_cfg)[0],
      whole, spec)
  causal_extra = flops_lib.forward_flops(config, causal_full=True)["total"] - fwd["total"]
  print(f"params {n_params / 1e9:.3f}B; traced forward dots {traced / 1e12:.3f} TFLOP vs analytic "
        f"{fwd['total'] / 1e12:.3f} (+{causal_extra / 1e12:.3f} masked causal half) "
        f"-> {'match' if abs(traced - fwd['total'] - causal_extra) < 1e-6 * traced else 'MISMATCH'}",
        flush=True)
  result["traced_forward_tflops"] = traced / 1e12

  with target():
    init_c = trainer.init.lower(jax.random.key(config.seed)).compile()
    step_c = trainer.train_step.lower(trainer.abstract_state, spec).compile(
        compiler_options=xla_opts or None)
  result["compile_s"] = time.perf_counter() - t0
  mem = memory_report(step_c)
  # On the card, XLA's allocator holds XLA_PYTHON_CLIENT_MEM_FRACTION of the memory.
  fraction = float(os.environ["XLA_PYTHON_CLIENT_MEM_FRACTION"])
  limit = (int(fraction * gpu_aot.device_memory_bytes(args.gpu_target)) if args.gpu_target
           else device_memory()[1])
  result["memory_analysis"] = mem
  result["bytes_limit"] = limit
  if mem:
    print("step memory_analysis: " + ", ".join(f"{k}={v / GIB:.2f}GiB" for k, v in mem.items())
          + (f"; device limit {limit / GIB:.2f}GiB" if limit else ""), flush=True)
  print(f"compiled in {result['compile_s']:.1f}s", flush=True)
  fits = not (mem and limit and mem["total"] > limit)
  result["fits"] = fits
  if not fits:
    print(f"WILL NOT FIT: needs {mem['total'] / GIB:.2f} GiB of {limit / GIB:.2f} GiB", flush=True)
    if not args.force:
      result["status"] = "oom_aot"
      return result
  hlo = step_c.as_text() if args.hlo_out or args.gpu_target else ""
  if args.hlo_out:
    with open(args.hlo_out, "w") as f:
      f.write(hlo)
  if args.gpu_target:
    result["launches"] = stats = gpu_aot.launch_stats(hlo)
    print(gpu_aot.format_stats(stats), flush=True)
    result["status"] = "gpu_aot"
    return result
  if args.aot_only:
    result["status"] = "aot_only"
    return result

  # -- peak -------------------------------------------------------------------------------
  if args.peak_tflops:
    peak = args.peak_tflops
  elif dev.platform == "gpu":
    peak = measure_matmul_tflops()
  else:
    peak = measure_matmul_tflops(n=1024, reps=3, trials=3)
  result["peak_tflops"] = peak
  print(f"peak bf16 matmul: {peak:.1f} TFLOP/s{' (given)' if args.peak_tflops else ' (measured, 8192^3)' if dev.platform == 'gpu' else ' (measured, 1024^3 CPU)'}",
        flush=True)

  # -- run --------------------------------------------------------------------------------
  state = init_c(jax.random.key(config.seed))
  batches = [trainer.put_batch(batch_lib.fake_batch(config, seed=s)) for s in range(2)]
  jax.block_until_ready((state, batches))
  t_first = time.perf_counter()
  state, metrics = step_c(state, batches[0])
  jax.block_until_ready(state)
  result["first_step_s"] = time.perf_counter() - t_first
  first_loss = float(metrics["loss"])
  for i in range(args.warmup):
    state, metrics = step_c(state, batches[i % 2])
  jax.block_until_ready(state)
  times = []
  for i in range(args.steps):
    t0 = time.perf_counter()
    state, metrics = step_c(state, batches[i % 2])
    jax.block_until_ready(state)
    times.append(time.perf_counter() - t0)
  # Pipelined: the same steps dispatched back to back, one wait at the end.
  t0 = time.perf_counter()
  for i in range(args.steps):
    state, metrics = step_c(state, batches[i % 2])
  jax.block_until_ready(state)
  pipelined = (time.perf_counter() - t0) / args.steps
  last_loss = float(metrics["loss"])
  peak_bytes, _ = device_memory()
  if args.profile:
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    import profile_trace  # benchmarks/

    def one_step(i):
      nonlocal state
      state, _ = step_c(state, batches[i % 2])
      return state

    result["profile"] = prof = profile_trace.trace_calls(args.profile, one_step, calls=3)
    print("profile per step: busy {:.1f} ms of {:.1f} ms span; ".format(
        prof["busy_us"] / 1e3, prof["span_us"] / 1e3) + ", ".join(
        f"{c} {v['us_per_call'] / 1e3:.1f} ms" for c, v in prof["categories"].items()), flush=True)

  med = statistics.median(times)
  result.update(
      status="ok", step_s=med, step_s_min=min(times), step_s_max=max(times),
      step_s_pipelined=pipelined, samples_per_s_pipelined=b / pipelined, samples_per_s=b / med,
      tokens_per_s=tokens / med,
      achieved_tflops=step_flops / med / 1e12, mfu=step_flops / med / (peak * 1e12),
      peak_bytes=peak_bytes, first_loss=first_loss, last_loss=last_loss,
      loss_finite=bool(np.isfinite(last_loss)))
  print(f"step {med * 1e3:.1f} ms (median of {args.steps}; min {min(times) * 1e3:.1f}, max "
        f"{max(times) * 1e3:.1f}; pipelined {pipelined * 1e3:.1f}) | {b / med:.1f} samples/s | "
        f"{tokens / med:,.0f} LLM tokens/s | {step_flops / med / 1e12:.1f} TFLOP/s = "
        f"{100 * result['mfu']:.1f}% MFU of {peak:.0f} | peak mem "
        f"{(peak_bytes or 0) / GIB:.2f} GiB | loss {first_loss:.4f} -> {last_loss:.4f}", flush=True)
  if not result["loss_finite"]:
    result["status"] = "nonfinite"
  return result


def main(argv=None):
  name, overrides, args = parse(sys.argv[1:] if argv is None else argv)
  try:
    result = run(name, overrides, args)
  except Exception as e:  # report, then fail: run.py records the error
    result = dict(label=args.label, config=name, overrides=overrides, status="error",
                  error=f"{type(e).__name__}: {str(e)[:2000]}")
    print(f"RESULT {json.dumps(result)}", flush=True)
    raise
  if args.json:
    with open(args.json, "w") as f:
      json.dump(result, f, indent=1)
  print(f"RESULT {json.dumps(result)}", flush=True)
  return result


if __name__ == "__main__":
  main()
