"""MJX tabletop suite throughput: env steps/s, rendered frames/s and policy-in-the-loop
episodes per minute against the number of parallel envs. Runs on CPU or GPU (whatever JAX sees).

  python -m benchmarks.mjx_throughput --envs 4,16,64 --image-size 64 --steps 10
  python -m benchmarks.mjx_throughput --envs 256,1024,4096 --image-size 224   # on a GPU

Numbers:
  env_steps_per_s   5 Hz control steps (scene.SUBSTEPS physics steps each) per second, no rendering
  physics_steps_per_s  the same in physics steps
  frames_per_s      JAX-rendered camera frames per second at --image-size (geom poses from the envs)
  episodes_per_min  full evaluations: the policy in the loop (--policy scripted: the expert;
                    --policy debug: the debug DAM-VLA model with random weights, one routed
                    DDIM chunk per env per control step + the adaptive ensemble), rendering every
                    step, --episode-steps control steps per episode (120 = SIMPLER)
Each number excludes compilation (the first call) and is the best of --repeats timed calls.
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


def _best(fn, repeats: int) -> tuple[float, float]:
  t0 = time.perf_counter()
  jax.block_until_ready(fn())
  compile_s = time.perf_counter() - t0
  best = float("inf")
  for _ in range(repeats):
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    best = min(best, time.perf_counter() - t0)
  return best, compile_s


def make_policy(name: str, image_size: int):
  """The policy in the loop: the scripted expert, or a DAM-VLA model of config `name`."""
  from damvla_jax.sim import experts
  if name == "scripted":
    return experts.ScriptedExpert()
  import tempfile
  from damvla_jax import config as config_lib, tokenizer as tok_lib
  from damvla_jax.inference import policy as policy_lib
  from damvla_jax.sim import tasks
  cfg = config_lib.load_config(name)
  tok = tok_lib.Tokenizer.train_from_corpus(tasks.INSTRUCTIONS, 256,
                                            os.path.join(tempfile.mkdtemp(), "sim.model"))
  params = policy_lib.init_params(cfg, jax.random.key(0))
  return policy_lib.make_sim_policy(policy_lib.Policy(cfg, params, None, tok))


def bench(n: int, image_size: int, steps: int, episode_steps: int, repeats: int,
          skip_episodes: bool = False, policy: str = "scripted") -> dict:
  from damvla_jax.sim import render, rollout, scene
  model = scene.mjx_model()
  tid = jnp.arange(n, dtype=jnp.int32) % 4
  keys = jax.random.split(jax.random.key(0), n)
  envs = jax.jit(jax.vmap(lambda k, t: rollout.reset(model, k, t)))(keys, tid)
  act = jnp.zeros((n, 7), jnp.float32).at[:, 6].set(1.0)

  @jax.jit
  def run_steps(envs):
    def body(e, _):
      return jax.vmap(lambda e, a: rollout.step(model, e, a))(e, act), None
    return jax.lax.scan(body, envs, None, length=steps)[0].data.qpos

  t_step, c_step = _best(lambda: run_steps(envs), repeats)
  r = render.Renderer(image_size)

  @jax.jit
  def render_all(xpos, xmat):
    return jax.vmap(r.render)(xpos, xmat)

  t_render, c_render = _best(lambda: render_all(envs.data.geom_xpos, envs.data.geom_xmat), repeats)
  out = {"envs": n, "image_size": image_size,
         "env_steps_per_s": n * steps / t_step,
         "physics_steps_per_s": n * steps * scene.SUBSTEPS / t_step,
         "frames_per_s": n / t_render,
         "compile_s": {"steps": c_step, "render": c_render}}
  if not skip_episodes:
    fn = rollout.make_rollout_fn(make_policy(policy, image_size), image_size=image_size,
                                 max_steps=episode_steps)
    t_ep, c_ep = _best(lambda: fn(tid, jax.random.key(1))["metrics"]["success"], max(1, repeats - 1))
    res = fn(tid, jax.random.key(1))
    out.update(episodes_per_min=n * 60.0 / t_ep, episode_steps=episode_steps, policy=policy,
               success=float(np.asarray(res["metrics"]["success"]).mean()))
    out["compile_s"]["episode"] = c_ep
  return out


def main(argv=None) -> list[dict]:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--envs", default="4,16,64", help="comma list of parallel env counts")
  p.add_argument("--image-size", "--image_size", type=int, default=64)
  p.add_argument("--steps", type=int, default=10, help="control steps per timed env-step call")
  p.add_argument("--episode-steps", "--episode_steps", type=int, default=120)
  p.add_argument("--repeats", type=int, default=2)
  p.add_argument("--skip-episodes", action="store_true")
  p.add_argument("--policy", default="scripted", help="scripted | a config name (e.g. debug)")
  p.add_argument("--out", default=None, help="append JSON lines here")
  a = p.parse_args(argv)
  dev = jax.devices()[0]
  meta = {"device": f"{dev.platform}:{getattr(dev, 'device_kind', '')}", "jax": jax.__version__,
          "cpus": os.cpu_count(), "python": platform.python_version(),
          "date": time.strftime("%Y-%m-%d")}
  print(json.dumps(meta), file=sys.stderr)
  rows = []
  for n in [int(x) for x in a.envs.split(",") if x]:
    row = dict(meta, **bench(n, a.image_size, a.steps, a.episode_steps, a.repeats, a.skip_episodes, a.policy))
    rows.append(row)
    print(json.dumps(row), flush=True)
    if a.out:
      with open(a.out, "a") as f:
        f.write(json.dumps(row) + "\n")
  return rows


if __name__ == "__main__":
  main()
