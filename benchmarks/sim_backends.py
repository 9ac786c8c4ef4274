"""Sim backends compared: episodes per minute of the scripted expert in the
tabletop suite on C MuJoCo (`sim.mujoco_rollout`) and on MJX (`sim.rollout`), in one run on
whatever JAX sees (made for CPU hosts, where `backend="auto"` picks C MuJoCo).

  python -m benchmarks.sim_backends --envs 4 --steps 120 --sizes 0,64,224 --out sim_backends.json

For each backend and image size (0 = no rendering, the physics-only rollout that scripted or
privileged-state evaluations use): one short rollout compiles what the backend needs
(compile_s: its wall time), then one full rollout of --envs envs x --steps control steps is
timed: episodes_per_min = envs * 60 / its wall time. Each row also has the success rate, the
1-minute load average when it finished (other jobs on the machine slow both backends) and,
for C MuJoCo, the seconds spent in mj_step (physics_s). Prints a table; --out writes the rows
and the machine as JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

if "xla_cpu_enable_concurrency_optimized_scheduler" not in os.environ.get("XLA_FLAGS", ""):
  # ENV-NOTES: batched Cholesky in MJX deadlocks XLA:CPU's concurrency-optimised scheduler
  os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") +
                             " --xla_cpu_enable_concurrency_optimized_scheduler=false").strip()

import numpy as np

import jax
import jax.numpy as jnp


def bench(backend: str, n: int, image_size: int, steps: int, seed: int = 0) -> dict:
  from damvla_jax.sim import experts, rollout
  fn = rollout.make_rollout_fn(experts.ScriptedExpert(), image_size=max(image_size, 8),
                               max_steps=steps, render_images=image_size > 0, backend=backend)
  tid = jnp.arange(n, dtype=jnp.int32) % 4
  t0 = time.perf_counter()
  jax.block_until_ready(fn(tid, jax.random.key(seed), max_steps=1)["metrics"])
  compile_s = time.perf_counter() - t0
  timings: dict = {}
  t0 = time.perf_counter()
  res = fn(tid, jax.random.key(seed + 1), timings=timings)
  success = float(np.asarray(res["metrics"]["success"]).mean())
  wall = time.perf_counter() - t0
  row = {"backend": backend, "envs": n, "image_size": image_size, "steps": steps,
         "episodes_per_min": n * 60.0 / wall, "episode_s": wall, "compile_s": compile_s,
         "success": success, "load_avg": os.getloadavg()[0]}
  if "physics_s" in timings:
    row["physics_s"] = timings["physics_s"]
  return row


def table(rows: list[dict]) -> str:
  sizes = sorted({r["image_size"] for r in rows})
  backends = list(dict.fromkeys(r["backend"] for r in rows))
  head = "| backend | " + " | ".join("no images" if s == 0 else f"{s} px" for s in sizes) + " |"
  lines = [head, "|---" * (len(sizes) + 1) + "|"]
  for b in backends:
    cells = []
    for s in sizes:
      r = [x for x in rows if x["backend"] == b and x["image_size"] == s]
      cells.append(f"{r[0]['episodes_per_min']:.1f}" if r else "-")
    lines.append(f"| {b} | " + " | ".join(cells) + " |")
  return "\n".join(lines)


def main(argv=None) -> list[dict]:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--envs", type=int, default=4, help="parallel envs (episodes per rollout)")
  p.add_argument("--steps", type=int, default=120, help="control steps per episode (SIMPLER: 120)")
  p.add_argument("--sizes", default="0,64,224", help="image sizes; 0 = no rendering")
  p.add_argument("--backends", default="mujoco,mjx", help="comma list of mujoco, mjx")
  p.add_argument("--out", default=None, help="write the rows and the machine as JSON here")
  a = p.parse_args(argv)
  dev = jax.devices()[0]
  meta = {"device": f"{dev.platform}:{getattr(dev, 'device_kind', '')}", "jax": jax.__version__,
          "cpus": os.cpu_count(), "python": platform.python_version(),
          "date": time.strftime("%Y-%m-%d"), "load_avg": os.getloadavg()[0],
          "command": "python -m benchmarks.sim_backends " + " ".join(sys.argv[1:] if argv is None else argv)}
  import mujoco
  meta["mujoco"] = mujoco.__version__
  print(json.dumps(meta), file=sys.stderr)
  rows = []
  for backend in [b for b in a.backends.split(",") if b]:
    for size in [int(s) for s in a.sizes.split(",") if s]:
      row = bench(backend, a.envs, size, a.steps)
      rows.append(row)
      print(json.dumps(row), file=sys.stderr, flush=True)
  meta["load_avg_end"] = os.getloadavg()[0]
  print(f"episodes/min of the scripted expert, {a.envs} envs x {a.steps} steps "
        f"({meta['device']}, {meta['cpus']} CPUs, load average {meta['load_avg']:.1f})")
  print(table(rows))
  if a.out:
    os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
    with open(a.out, "w") as f:
      json.dump({"meta": meta, "rows": rows}, f, indent=1)
  return rows


if __name__ == "__main__":
  main()
