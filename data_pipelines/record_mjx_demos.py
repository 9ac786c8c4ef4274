"""Record scripted-expert demonstrations in the MJX tabletop suite as an RLDS dataset in the
Bridge layout (SPEC §2; issue 6), so the data pipeline reads it exactly like bridge_dataset.

  python -m data_pipelines.record_mjx_demos --out DIR --episodes-per-task 8 --image-size 64

writes `DIR/mjx_widowx/1.0.0/` (features.json, dataset_info.json,
`mjx_widowx-train.tfrecord-00000-of-0000N`), one record per episode:

  steps/observation/image_0  uint8[T, S, S, 3] JPEG   the fixed third-person camera (JAX renderer)
  steps/observation/state    float32[T, 7]           ee xyz, ee roll/pitch/yaw, gripper opening [0, 1]
  steps/action               float32[T, 7]           ee delta xyz, delta rpy, gripper 1 = open / 0 = closed
  steps/language_instruction str                      SIMPLER's instruction for the task
  steps/is_first, is_last, is_terminal, reward (1 on the last step), discount
  episode_metadata/file_path "mjx://<task>/<seed>/<i>", episode_id, has_image_0 ...

Only successful episodes are kept (failed ones are re-drawn with new keys). Each episode ends
a couple of steps after the expert has released the object and retreated.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from typing import Iterator

import numpy as np

import damvla_jax.sim  # noqa: F401  (sets the XLA:CPU flag against the MJX Cholesky hang first)

DATASET_NAME = "mjx_widowx"
DATASET_VERSION = "1.0.0"


def record_episodes(episodes_per_task: int, image_size: int = 64, *, tasks: str = "all",
                    seed: int = 0, max_steps: int = 40, batch_size: int | None = None,
                    noise: float = 0.0, verbose: bool = True) -> Iterator[dict]:
  """Yields Bridge-layout episode dicts (numpy) of the scripted expert, `episodes_per_task`
  successful ones per task. All tasks run together in one vmapped rollout batch."""
  import jax
  import jax.numpy as jnp
  from damvla_jax.sim import experts, rollout, tasks as tasks_lib

  ids = tasks_lib.task_ids(tasks)
  policy = experts.ScriptedExpert(noise=noise)
  n_total = episodes_per_task * len(ids)
  bs = int(batch_size or n_total)
  fn = rollout.make_rollout_fn(policy, image_size=image_size, max_steps=max_steps, record=True)
  need = {k: episodes_per_task for k in ids}
  key = jax.random.key(seed)
  count = 0
  for attempt in range(20):
    if not any(need.values()):
      break
    todo = [k for k in ids for _ in range(need[k])]
    todo = (todo * (bs // max(len(todo), 1) + 1))[:bs] if len(todo) < bs else todo[:bs]
    t0 = time.time()
    res = fn(jnp.asarray(todo, jnp.int32), jax.random.fold_in(key, attempt))
    res = jax.tree.map(np.asarray, res)
    if verbose:
      print(f"[record] rollout of {len(todo)} envs x {max_steps} steps: {time.time() - t0:.1f}s "
            f"(success {res['metrics']['success'].mean():.3f})", file=sys.stderr)
    for ep in episodes_from_result(res, todo, need, tag=f"{seed}/{attempt}", first_id=count):
      count += 1
      yield ep
  if any(need.values()):
    raise RuntimeError(f"record_mjx_demos: the scripted expert failed too often; missing {need}")


def episodes_from_result(res: dict, todo: list[int], need: dict[int, int] | None = None, *,
                         tag: str = "0", first_id: int = 0) -> Iterator[dict]:
  """Bridge-layout episodes from a recorded rollout (`rollout(..., record=True)` as numpy) of
  the scripted expert: successful envs only, cut 2 steps after the expert is done. `need`
  (task -> count, decremented) caps how many are taken per task."""
  from damvla_jax.sim import tasks as tasks_lib
  max_steps = res["action"].shape[0]
  done_at = res["policy_state"]["done_at"]
  count = first_id
  for i, k in enumerate(todo):
    if not res["metrics"]["success"][i] or (need is not None and need.get(k, 0) <= 0):
      continue
    length = min(int(done_at[i]) + 2 if done_at[i] >= 0 else max_steps, max_steps)
    if need is not None:
      need[k] -= 1
    task = tasks_lib.TASKS[k]
    yield _episode(res, i, length, task, f"mjx://{task.name}/{tag}/{i}", count)
    count += 1


def _episode(res: dict, i: int, length: int, task, file_path: str, episode_id: int) -> dict:
  obs = res["obs"]
  t = length
  reward = np.zeros(t, np.float32)
  reward[-1] = 1.0
  last = np.arange(t) == t - 1
  return {
      "steps": {
          "observation": {"image_0": obs["image"][:t, i], "state": obs["state"][:t, i].astype(np.float32)},
          "action": res["action"][:t, i].astype(np.float32),
          "language_instruction": [task.instruction] * t,
          "is_first": np.arange(t) == 0, "is_last": last, "is_terminal": last,
          "reward": reward, "discount": np.ones(t, np.float32),
      },
      "episode_metadata": {"file_path": file_path, "episode_id": np.int32(episode_id),
                           "has_image_0": True, "has_image_1": False, "has_image_2": False,
                           "has_image_3": False, "has_language": True},
  }


def main(argv=None) -> str:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--out", required=True, help="root directory; writes OUT/mjx_widowx/1.0.0/")
  p.add_argument("--episodes-per-task", "--episodes_per_task", type=int, default=8)
  p.add_argument("--image-size", "--image_size", type=int, default=64)
  p.add_argument("--tasks", default="all")
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--max-steps", "--max_steps", type=int, default=40)
  p.add_argument("--batch-size", "--batch_size", type=int, default=None,
                 help="envs per rollout (default: all episodes at once)")
  p.add_argument("--noise", type=float, default=0.0, help="expert translation noise std (m)")
  p.add_argument("--split", default="train")
  p.add_argument("--name", default=DATASET_NAME)
  p.add_argument("--version", default=DATASET_VERSION)
  p.add_argument("--file-format", "--file_format", default="tfrecord", choices=("tfrecord", "array_record"))
  p.add_argument("--num-shards", "--num_shards", type=int, default=1)
  a = p.parse_args(argv)
  if a.episodes_per_task < 1:
    p.error("--episodes-per-task must be >= 1")
  from damvla_jax.data.rlds_writer import write_rlds_dataset
  t0 = time.time()
  eps = list(record_episodes(a.episodes_per_task, a.image_size, tasks=a.tasks, seed=a.seed,
                             max_steps=a.max_steps, batch_size=a.batch_size, noise=a.noise))
  path = write_rlds_dataset(a.out, a.name, eps, split=a.split, version=a.version,
                            features="bridge_dataset", image_size=(a.image_size, a.image_size),
                            file_format=a.file_format, num_shards=a.num_shards)
  steps = sum(len(e["steps"]["action"]) for e in eps)
  print(f"[record] wrote {len(eps)} episodes ({steps} steps) to {path} in {time.time() - t0:.1f}s",
        file=sys.stderr)
  return str(path)


if __name__ == "__main__":
  main()
