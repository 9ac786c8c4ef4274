"""Policy evaluation on the tabletop suite (the stand-in for SIMPLER's WidowX
visual-matching protocol, SPEC §3: 5 Hz, 120 steps, success judged at the final step).

  python -m damvla_jax.evaluate --policy=scripted --tasks=all --episodes=24 --out=eval.json
  python -m damvla_jax.evaluate --checkpoint=DIR --tasks=all --episodes=24 --out=eval.json

The episodes of all tasks run batched together, the policy jitted and vmapped over the envs,
on the physics backend `backend` picks (`sim.rollout.resolve_backend`): "auto" runs C MuJoCo
(`sim.mujoco_rollout`) when JAX runs on the CPU and MJX (`sim.rollout`) on accelerators; both
draw the same layouts for the same keys and render the same images. `evaluate()` is the
function the training loop calls for in-loop validation: it takes any policy object with

  policy.init(num_envs) -> state
  policy.step(state, obs, key) -> (state, action float32[N, 7] un-normalised, Bridge convention)

and returns {"tasks": {name: {"success", "episodes", "grasped", "on_target", "released",
"progress", "instruction", and the failure rates "close_attempted", "closed_on_nothing",
"dropped", "first_close_dist_mm" (median ee-object distance at the first close)}},
"average": mean success over tasks, "episodes": {name: [...] per episode, task by task}}.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from typing import Any, Sequence

import numpy as np

import jax
import jax.numpy as jnp

from damvla_jax import distributed, fileio, plots
from damvla_jax.sim import rollout as rollout_lib
from damvla_jax.sim import tasks as tasks_lib


RATES = ("success", "grasped", "on_target", "released", "on_target_ever", "progress",
         "close_attempted", "closed_on_nothing", "dropped")
EPISODE_KEYS = ("success", "grasped", "close_attempted", "closed_on_nothing", "dropped",
                "first_close_dist")  # kept per episode (the paired comparisons use "success")


def evaluate(policy: rollout_lib.Policy, tasks: str | Sequence[str] = "all", episodes: int = 24,
             key: jax.Array | int = 0, image_size: int = 224,
             max_steps: int = rollout_lib.MAX_STEPS, *, batch_size: int | None = None,
             video_dir: str | None = None, videos_per_task: int = 1,
             timings: dict | None = None, render_images: bool = True,
             backend: str = "auto") -> dict[str, Any]:
  """Runs `episodes` randomised episodes of each task with `policy` and returns success rates.

  Args:
    policy: any object with the init/step interface above, or an inference.policy.Policy.
    tasks: "all", a comma list or a list of task names (tasks_lib.TASK_NAMES).
    episodes: episodes per task (SIMPLER uses 24).
    key: PRNG key or int seed. Episode e of task k starts from the poses of
      fold_in(fold_in(key, k), e), whatever else is requested and however it is batched.
    image_size: rendered camera size S (the policy's obs["image"] is uint8[N, S, S, 3]).
    max_steps: control steps per episode (120 = SIMPLER WidowX).
    batch_size: envs per rollout call; the episodes of all tasks are batched together
      (default: all of them in one call). The last call is padded to the same size, so the env
      program compiles once.
    video_dir: if set, writes the first `videos_per_task` episodes of each task as GIF/MP4
      (MuJoCo's renderer when a GL backend works, else the in-loop JAX renderer) and, for a
      learned policy, <task>_router.svg: its router weight at each step of those episodes
      over the phase labels of the executed trajectory (plots.router_trace).
    timings: optional dict that collects the rollout's timing breakdown (sim.rollout).
    render_images: False for policies that read no image (the scripted expert, the
      privileged-state policy): physics only, several times faster.
    backend: "auto" (C MuJoCo on a CPU host, MJX elsewhere), "mujoco" or "mjx".
  """
  if isinstance(key, int):
    key = jax.random.key(key)
  policy = as_sim_policy(policy)
  ids = tasks_lib.task_ids(tasks)
  if episodes < 1:
    raise ValueError(f"evaluate: episodes must be >= 1, got {episodes}")
  jobs = [(k, e) for k in ids for e in range(episodes)]
  bs = len(jobs) if batch_size is None else int(batch_size)
  fn = rollout_lib.make_rollout_fn(policy, image_size=image_size, max_steps=max_steps,
                                   record=video_dir is not None, render_images=render_images,
                                   backend=backend)
  metrics: dict[str, list] = {}
  t0 = time.time()
  for b, start in enumerate(range(0, len(jobs), bs)):
    part = jobs[start:start + bs]
    n = len(part)
    part = part + [part[-1]] * (bs - n)  # fixed batch shape: one compile
    tid = jnp.asarray([k for k, _ in part], jnp.int32)
    rkeys = jnp.stack([jax.random.fold_in(jax.random.fold_in(key, k), e) for k, e in part])
    res = fn(tid, jax.random.fold_in(key, 1_000_003 + b), reset_key=rkeys, timings=timings)
    for name, v in res["metrics"].items():
      metrics.setdefault(name, []).append(np.asarray(v)[:n])
    if video_dir is not None:
      for k in ids:
        cols = [i for i, (kk, e) in enumerate(part[:n]) if kk == k and e < videos_per_task]
        if cols:
          _write_videos(video_dir, tasks_lib.TASKS[k].name, res, cols)
  m = {name: np.concatenate(v) for name, v in metrics.items()}
  task_of = np.asarray([k for k, _ in jobs])
  out: dict[str, Any] = {"tasks": {}}
  for k in ids:
    task, sel = tasks_lib.TASKS[k], task_of == k
    dist = m["first_close_dist"][sel]
    dist = dist[dist >= 0]
    out["tasks"][task.name] = {
        "instruction": task.instruction, "episodes": int(episodes),
        **{name: float(m[name][sel].mean()) for name in RATES},
        "first_close_dist_mm": float(1000 * np.median(dist)) if len(dist) else None}
  out["average"] = float(np.mean([v["success"] for v in out["tasks"].values()]))
  out["episodes"] = {name: (np.round(m[name], 4).tolist() if m[name].dtype.kind == "f"
                            else m[name].astype(int).tolist()) for name in EPISODE_KEYS}
  out["episode_task"] = [tasks_lib.TASKS[k].name for k in task_of]
  out["seconds"] = time.time() - t0
  out["image_size"], out["max_steps"] = int(image_size), int(max_steps)
  out["backend"] = rollout_lib.resolve_backend(backend)
  return out


def as_sim_policy(policy):
  """An inference.policy.Policy (params + stats + tokenizer, e.g. from train.py's in-loop
  validation) becomes its SimPolicy (the suite's instructions); other objects with init/step
  (pytrees, e.g. the scripted expert) pass through."""
  from damvla_jax.inference import policy as policy_lib
  if isinstance(policy, policy_lib.Policy):
    return policy.sim_policy()
  if hasattr(policy, "init") and hasattr(policy, "step"):
    return policy
  raise TypeError(f"evaluate: policy must have init(num_envs) and step(state, obs, key), or be a "
                  f"damvla_jax.inference.policy.Policy; got {type(policy).__name__}")


def _write_videos(video_dir: str, name: str, res: dict, cols: Sequence[int]) -> None:
  from damvla_jax.sim import render as render_lib
  os.makedirs(video_dir, exist_ok=True)
  obs = res["obs"]
  vr = render_lib.video_renderer(256, 256)
  for j, i in enumerate(cols):
    if vr is not None:
      frames = vr.frames(np.asarray(obs["qpos"][:, i]), np.asarray(obs["mocap_pos"][:, i]))
    else:
      frames = np.asarray(obs["image"][:, i])
    path = render_lib.write_video(os.path.join(video_dir, f"{name}_{j}.mp4"), frames)
    print(f"[evaluate] video {path}", file=sys.stderr)
  if "router_weight" in res:  # a learned policy: what its router chose along each rollout
    w, grip = np.asarray(res["router_weight"]), np.asarray(res["action"][..., -1])
    traces = [plots.router_trace(j, w[:, i], grip[:, i]) for j, i in enumerate(cols)]
    path = os.path.join(video_dir, f"{name}_router.svg")
    fileio.atomic_write(path, plots.router_traces_svg(traces, f"{name}: router weight "
                                                      f"along the rollout"))
    print(f"[evaluate] router plot {path}", file=sys.stderr)


def load_checkpoint_policy(checkpoint: str, *, step: int | None = None, replan_every: int = 1,
                           replica: int | None = None) -> tuple[rollout_lib.Policy, int]:
  """A learned policy from a checkpoint, through damvla_jax.inference.policy, and the image
  size it was trained at. Raises a clear error when that module is not importable."""
  try:
    from damvla_jax.inference import policy as policy_lib
  except ImportError as e:
    raise SystemExit(f"--checkpoint needs damvla_jax.inference.policy, which cannot be imported "
                     f"({e}); use --policy=scripted for now") from e
  pol = policy_lib.Policy.from_checkpoint(checkpoint, step=step, replica=replica)
  sim_policy = policy_lib.make_sim_policy(pol, tasks_lib.INSTRUCTIONS, replan_every=replan_every)
  return sim_policy, trained_image_size(pol.config)


def trained_image_size(config) -> int:
  """The camera size a checkpoint's policy saw in training: the recorded sim demonstrations'
  (data.mjx_image_size) for the embedded sim data, else the model's input size."""
  if config.data.name == "mjx_widowx":
    return int(config.data.mjx_image_size)
  return int(config.model.image_size)


def main(argv: Sequence[str] | None = None) -> dict:
  distributed.set_xla_flags()  # before anything starts JAX's backend
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--checkpoint", default=None, help="checkpoint directory of a trained policy")
  p.add_argument("--step", type=int, default=None, help="checkpoint step (default: latest)")
  p.add_argument("--replica", type=int, default=None,
                 help="of a checkpoint that trained several runs together (config.replicas), "
                      "the one to evaluate (default 0)")
  p.add_argument("--policy", default=None, choices=("scripted",), help="use the scripted expert")
  p.add_argument("--tasks", default="all", help=f"'all' or a comma list of {', '.join(tasks_lib.TASK_NAMES)}")
  p.add_argument("--episodes", type=int, default=24, help="episodes per task (SIMPLER: 24)")
  p.add_argument("--max-steps", "--max_steps", type=int, default=rollout_lib.MAX_STEPS)
  p.add_argument("--image-size", "--image_size", type=int, default=None,
                 help="camera size in px (default: the checkpoint's training images; 224 for "
                      "--policy=scripted)")
  p.add_argument("--batch-size", "--batch_size", type=int, default=None)
  p.add_argument("--replan-every", "--replan_every", type=int, default=1)
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--backend", default="auto", choices=rollout_lib.BACKENDS,
                 help="physics: auto = C MuJoCo when JAX runs on the CPU, else MJX")
  p.add_argument("--out", default=None, help="write the results JSON here")
  p.add_argument("--video-dir", "--video_dir", default=None, help="write rollout videos here")
  a = p.parse_args(argv)
  from damvla_jax import compile_cache
  compile_cache.enable()
  if (a.checkpoint is None) == (a.policy is None):
    p.error("give exactly one of --checkpoint=DIR or --policy=scripted")
  if a.policy == "scripted":
    from damvla_jax.sim.experts import ScriptedExpert
    policy, trained_size = ScriptedExpert(), 224
  else:
    policy, trained_size = load_checkpoint_policy(a.checkpoint, step=a.step,
                                                  replan_every=a.replan_every, replica=a.replica)
  image_size = a.image_size or trained_size
  res = evaluate(policy, a.tasks, a.episodes, a.seed, image_size, a.max_steps,
                 batch_size=a.batch_size, video_dir=a.video_dir, backend=a.backend)
  res["policy"] = a.policy or a.checkpoint
  text = json.dumps(res, indent=2)
  if a.out:
    os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
    with open(a.out, "w") as f:
      f.write(text + "\n")
  print(text)
  return res


if __name__ == "__main__":
  main()
