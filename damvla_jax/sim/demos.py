"""Scripted-expert demonstrations of the tabletop suite as an RLDS dataset in the Bridge
layout (SPEC §2): the embedded default dataset the README's main command trains on.

The expert runs batched on the physics backend `backend` picks (`sim.rollout.resolve_backend`:
"auto" is C MuJoCo, `sim.mujoco_rollout`, when JAX runs on the CPU and MJX on accelerators).
Both draw the same layouts for the same seed and render the images with the same JAX
renderer; their physics differ slightly (docs/sim.md, "Backends"). recording.json notes the
backend a split was recorded on.

`record_dataset(out_root, ...)` writes `out_root/mjx_widowx/1.0.0/` (one record per episode:
`steps/observation/{image_0, state}`, `steps/action`, `steps/language_instruction`, RLDS flags,
`episode_metadata`), atomically through `damvla_jax.data.rlds_writer`. `ensure_dataset` records
it once when it is missing. The CLI is `python -m data_pipelines.record_mjx_demos`.

Beside the RLDS files: `recording.json` (the settings it was recorded with, checked before an
existing dataset is reused) and `privileged-<split>.npz`, the simulator's state at every step
of every episode in the split's order (object and target poses, task id), for the
privileged-state policy that calibrates the suite (damvla_jax.research.state_policy).

With `noise` > 0 the expert's executed translation is perturbed (DART) and the dataset's action
is the expert's clean label for the state it was in. Episodes the expert did not finish within
`max_steps` are re-drawn with new layouts, and their count is reported.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path
from typing import Iterator

import numpy as np

DATASET_NAME = "mjx_widowx"
DATASET_VERSION = "1.0.0"
RECORDING_FILE = "recording.json"
MAX_STEPS = 60  # a recorded episode's step limit (the slowest scripted layouts take ~50)
PRIVILEGED_KEYS = ("state", "obj_pos", "obj_yaw", "target_pos", "task_id")


def record_episodes(episodes_per_task: int, image_size: int = 64, *, tasks: str = "all",
                    seed: int = 0, max_steps: int = MAX_STEPS, batch_size: int | None = None,
                    noise: float = 0.0, expert_max_step: float | None = None, verbose: bool = True,
                    counts: dict | None = None, privileged: list | None = None,
                    backend: str = "auto") -> Iterator[dict]:
  """Yields Bridge-layout episode dicts (numpy) of the scripted expert, `episodes_per_task`
  successful ones per task. All tasks run together in one rollout batch, on the physics
  backend `backend` ("auto": C MuJoCo on a CPU host, else MJX; "mujoco"; "mjx"). `counts`, if
  given, receives the rollouts run, the episodes kept and the failed (re-drawn) ones;
  `privileged`, if given, one dict of per-step simulator state per episode yielded."""
  import jax
  import jax.numpy as jnp
  from damvla_jax.sim import experts, rollout, tasks as tasks_lib

  ids = tasks_lib.task_ids(tasks)
  policy = experts.ScriptedExpert(noise=noise, **({} if expert_max_step is None
                                                   else {"max_step": float(expert_max_step)}))
  n_total = episodes_per_task * len(ids)
  bs = int(batch_size or n_total)
  fn = rollout.make_rollout_fn(policy, image_size=image_size, max_steps=max_steps, record=True,
                               backend=backend)
  need = {k: episodes_per_task for k in ids}
  key = jax.random.key(seed)
  count = 0
  counts = {} if counts is None else counts
  counts.update(envs=0, kept=0, failed=0, regrasps=0)
  for attempt in range(20):
    if not any(need.values()):
      break
    todo = [k for k in ids for _ in range(need[k])]
    todo = (todo * (bs // max(len(todo), 1) + 1))[:bs] if len(todo) < bs else todo[:bs]
    t0 = time.time()
    res = fn(jnp.asarray(todo, jnp.int32), jax.random.fold_in(key, attempt))
    res = jax.tree.map(np.asarray, res)
    ok = res["metrics"]["success"].astype(bool)
    counts["envs"] += len(todo)
    counts["failed"] += int((~ok).sum())
    counts["regrasps"] += int(res["policy_state"]["regrasps"].sum())
    if verbose:
      print(f"[record] rollout of {len(todo)} envs x {max_steps} steps: {time.time() - t0:.1f}s "
            f"(success {ok.mean():.3f}; {int((~ok).sum())} failed or unfinished, re-drawn)",
            file=sys.stderr)
    for ep in episodes_from_result(res, todo, need, tag=f"{seed}/{attempt}", first_id=count,
                                   privileged=privileged):
      count += 1
      counts["kept"] += 1
      yield ep
  if any(need.values()):
    raise RuntimeError(f"record_mjx_demos: the scripted expert failed too often; missing {need}")


def episodes_from_result(res: dict, todo: list[int], need: dict[int, int] | None = None, *,
                         tag: str = "0", first_id: int = 0,
                         privileged: list | None = None) -> Iterator[dict]:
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
    if privileged is not None:
      privileged.append({key: np.asarray(res["obs"][key][:length, i]) for key in PRIVILEGED_KEYS})
    yield _episode(res, i, length, task, f"mjx://{task.name}/{tag}/{i}", count)
    count += 1


def _episode(res: dict, i: int, length: int, task, file_path: str, episode_id: int) -> dict:
  obs = res["obs"]
  t = length
  actions = res["label"] if "label" in res else res["action"]  # DART: the clean labels
  reward = np.zeros(t, np.float32)
  reward[-1] = 1.0
  last = np.arange(t) == t - 1
  return {
      "steps": {
          "observation": {"image_0": obs["image"][:t, i], "state": obs["state"][:t, i].astype(np.float32)},
          "action": actions[:t, i].astype(np.float32),
          "language_instruction": [task.instruction] * t,
          "is_first": np.arange(t) == 0, "is_last": last, "is_terminal": last,
          "reward": reward, "discount": np.ones(t, np.float32),
      },
      "episode_metadata": {"file_path": file_path, "episode_id": np.int32(episode_id),
                           "has_image_0": True, "has_image_1": False, "has_image_2": False,
                           "has_image_3": False, "has_language": True},
  }


def write_privileged(path: Path, split: str, privileged: list[dict]) -> Path:
  """`privileged-<split>.npz`: every episode's per-step simulator state, concatenated in the
  split's episode order, with `episode_lengths`."""
  from damvla_jax import fileio
  arrays = {k: np.concatenate([e[k] for e in privileged]) for k in PRIVILEGED_KEYS}
  arrays["episode_lengths"] = np.asarray([len(e["task_id"]) for e in privileged], np.int32)
  out = Path(path) / f"privileged-{split}.npz"
  fileio.atomic_write_npz(out, arrays)
  return out


def load_privileged(path: str | os.PathLike, split: str) -> dict[str, np.ndarray]:
  f = Path(os.path.expanduser(str(path))) / f"privileged-{split}.npz"
  if not f.exists():
    raise FileNotFoundError(f"{f}: missing; the dataset was recorded without the simulator "
                            "state (re-record it with this version)")
  with np.load(f) as z:
    return {k: z[k] for k in z.files}



def record_dataset(out_root: str | os.PathLike, episodes_per_task: int = 8, image_size: int = 64, *,
                   tasks: str = "all", seed: int = 0, max_steps: int = MAX_STEPS,
                   batch_size: int | None = None, noise: float = 0.0,
                   expert_max_step: float | None = None, split: str = "train",
                   name: str = DATASET_NAME, version: str = DATASET_VERSION,
                   file_format: str = "tfrecord", backend: str = "auto") -> Path:
  """Records `episodes_per_task` successful expert episodes per task as split `split` on the
  physics backend `backend` (see `record_episodes`); returns the dataset dir."""
  from damvla_jax.sim import rollout
  from damvla_jax import fileio
  from damvla_jax.data.rlds_writer import write_rlds_dataset
  t0 = time.time()
  counts: dict = {}
  priv: list = []
  eps = list(record_episodes(episodes_per_task, image_size, tasks=tasks, seed=seed,
                             max_steps=max_steps, batch_size=batch_size, noise=noise,
                             expert_max_step=expert_max_step, counts=counts, privileged=priv,
                             backend=backend))
  path = Path(write_rlds_dataset(out_root, name, eps, split=split, version=version,
                                 features="bridge_dataset", image_size=(image_size, image_size),
                                 file_format=file_format))
  write_privileged(path, split, priv)
  rec = json.loads((path / RECORDING_FILE).read_text()) if (path / RECORDING_FILE).exists() else {}
  rec[split] = {"episodes_per_task": episodes_per_task, "image_size": image_size, "seed": seed,
                "max_steps": max_steps, "noise": noise, "tasks": tasks,
                "expert_max_step": expert_max_step, "backend": rollout.resolve_backend(backend),
                **counts}
  fileio.atomic_write_json(path / RECORDING_FILE, rec, indent=1, sort_keys=True)
  steps = sum(len(e["steps"]["action"]) for e in eps)
  print(f"[record] wrote {len(eps)} episodes ({steps} steps) to {path} in {time.time() - t0:.1f}s "
        f"({counts['failed']} of {counts['envs']} expert rollouts failed or ran past {max_steps} "
        f"steps and were re-drawn; {counts['regrasps']} re-grasps)", file=sys.stderr)
  return path


def ensure_dataset(data_dir: str | os.PathLike, episodes_per_task: int = 8, image_size: int = 64,
                   split: str = "train", *, batch_size: int | None = None, noise: float = 0.0,
                   seed: int = 0, max_steps: int = MAX_STEPS,
                   expert_max_step: float | None = None) -> Path:
  """Split `split` of the embedded dataset under `data_dir`, recorded first if it is not there
  yet. An existing one recorded with other settings (episode count, image size, DART noise,
  seed, step limit, expert speed) is an error, never reused."""
  root = Path(os.path.expanduser(str(data_dir)))
  path = root / DATASET_NAME / DATASET_VERSION
  rec_file = path / RECORDING_FILE
  rec = json.loads(rec_file.read_text()) if rec_file.exists() else {}
  if not (path / "features.json").exists() or (rec and split not in rec):
    print(f"[record] {path} ({split}) not found: recording {episodes_per_task} scripted episodes "
          f"per task at {image_size} px (a few minutes on a laptop CPU, once)", file=sys.stderr)
    record_dataset(root, episodes_per_task, image_size, split=split, batch_size=batch_size,
                   noise=noise, seed=seed, max_steps=max_steps, expert_max_step=expert_max_step)
    return path
  want = {"noise": noise, "seed": seed, "max_steps": max_steps, "expert_max_step": expert_max_step}
  have = {k: rec[split].get(k, want[k]) for k in want} if rec else want  # (older: no record)
  if have != want:
    raise ValueError(f"{rec_file}: split {split!r} was recorded with {have}, but the config asks "
                     f"for {want}; point data.data_dir elsewhere or delete that directory to re-record")
  from damvla_jax.data import rlds, transforms
  from damvla_jax.sim import tasks as tasks_lib
  ds = rlds.open_rlds(root, DATASET_NAME, split, version=DATASET_VERSION)
  want_eps, want_shape = episodes_per_task * len(tasks_lib.TASKS), (image_size, image_size, 3)
  have_shape = tuple(ds.image_keys().get(transforms.get_spec(DATASET_NAME).image_key, ()))
  if ds.num_episodes != want_eps or have_shape != want_shape:
    raise ValueError(f"{path}: holds {ds.num_episodes} episodes of {list(have_shape)} images, but "
                     f"data.mjx_episodes_per_task={episodes_per_task} x {len(tasks_lib.TASKS)} tasks "
                     f"and data.mjx_image_size={image_size} ask for {want_eps} of {list(want_shape)}; "
                     f"point data.data_dir elsewhere or delete that directory to re-record")
  return path


def ensure_for_config(data_cfg, split: str | None = None) -> Path:
  """`ensure_dataset` with the config's data.mjx_* settings (split: default data.split)."""
  d = data_cfg
  return ensure_dataset(d.data_dir, d.mjx_episodes_per_task, d.mjx_image_size,
                        split=split or d.split, batch_size=d.mjx_record_batch or None,
                        noise=float(d.mjx_dart_noise), max_steps=int(d.mjx_max_steps),
                        expert_max_step=float(d.mjx_expert_max_step) or None)
