"""A synthetic demonstration dataset the train command generates itself (`data.name = "synthetic"`).

Stand-in for the embedded MJX demonstration dataset until the simulation issue lands. It yields
`damvla_jax.batch` batches (numpy) with *learnable* structure, so the debug config shows the
loss falling in a couple of minutes on CPU:

  * `NUM_TASKS` fixed "tasks"; each is one smooth 7-D episode of `EPISODE_LEN` steps
    (6 arm dims = sums of sines, gripper = open/closed/open, SPEC §1.5 labels from it).
  * the prompt tokens name the task; the image is the task's colour with a bright bar whose
    column encodes the episode step, so the action chunk is a function of (image, prompt).
  * trajectory weights and router labels come from `weighting.trajectory_weights` on the
    gripper signal, exactly as the real pipeline computes them.

Every example is a pure function of (seed, step, global row), so a process of a multi-host
job makes only its own rows of the global batch (the same rows a 1-process run puts there),
and the iterator state is just {"step", "seed"}: checkpointable and bit-exact on resume.
"""

from __future__ import annotations

from typing import Iterator, Sequence

import numpy as np

from damvla_jax import batch as batch_lib
from damvla_jax import weighting

NUM_TASKS = 4
EPISODE_LEN = 32
_WORLD_SEED = 12345  # the tasks themselves never change with config.seed


def _task_episode(k: int, action_dim: int) -> np.ndarray:
  """float32[EPISODE_LEN, action_dim]: task k's demonstration, arm dims in [-1, 1], gripper 0/1."""
  rng = np.random.default_rng((_WORLD_SEED, k))
  t = np.arange(EPISODE_LEN, dtype=np.float64)[:, None] / EPISODE_LEN
  freq = rng.uniform(0.5, 2.0, size=(1, action_dim - 1))
  phase = rng.uniform(0, 2 * np.pi, size=(1, action_dim - 1))
  arm = 0.8 * np.sin(2 * np.pi * freq * t + phase)
  close_at = int(rng.integers(6, 14))
  open_at = int(rng.integers(18, 28))
  grip = np.ones((EPISODE_LEN, 1))
  grip[close_at:open_at] = 0.0  # 1 open, 0 closed (weighting.py's convention)
  return np.concatenate([arm, grip], axis=1).astype(np.float32)


def _task_prompt(k: int, length: int, vocab: int) -> np.ndarray:
  """int32[n]: BOS + task k's fixed prompt tokens (n = 3 + k, at most `length`)."""
  rng = np.random.default_rng((_WORLD_SEED, 100 + k))
  n = min(3 + k, length)
  toks = rng.integers(3, max(4, min(vocab, 32000)), size=n).astype(np.int32)
  toks[0] = 1
  return toks


_PALETTE = np.array([[200, 40, 40], [40, 180, 60], [50, 70, 210], [210, 190, 40],
                     [160, 60, 200], [40, 190, 190], [230, 120, 30], [120, 120, 120]], np.float32)


def make_examples(config, *, seed: int, step: int, rows: Sequence[int]) -> dict[str, np.ndarray]:
  """The examples at global rows `rows` of global batch number `step` (a batch.py dict)."""
  m, d = config.model, config.data
  s, h, a, L = m.image_size, m.horizon, m.action_dim, d.max_text_len
  w = config.weights
  episodes = [_task_episode(k, a) for k in range(NUM_TASKS)]
  traj = [weighting.trajectory_weights(e[:, -1], w.sigma_l, w.sigma_r) for e in episodes]
  prompts = [_task_prompt(k, L, m.llm.vocab_size) for k in range(NUM_TASKS)]
  b = len(rows)
  out = {k: np.zeros(v.shape, v.dtype) for k, v in batch_lib.batch_spec(config, b).items()}
  for i, row in enumerate(rows):
    rng = np.random.default_rng((int(seed), int(step), int(row)))
    k = int(rng.integers(NUM_TASKS))
    t = int(rng.integers(EPISODE_LEN))
    idx = np.arange(t, t + h)
    pad = idx >= EPISODE_LEN
    idx = np.minimum(idx, EPISODE_LEN - 1)
    out["actions"][i] = episodes[k][idx]
    out["action_pad"][i] = pad
    out["traj_weight"][i] = traj[k][idx]
    out["router_label"][i] = weighting.router_labels(traj[k][t])
    p = prompts[k]
    out["tokens"][i, :len(p)] = p
    out["token_mask"][i, :len(p)] = True
    img = np.broadcast_to(_PALETTE[k % len(_PALETTE)], (s, s, 3)).copy()
    col = int(round(t * (s - 4) / (EPISODE_LEN - 1)))
    img[:, col:col + 4] = 255.0
    img += rng.normal(0, 8.0, size=img.shape)
    out["image"][i] = np.clip(img, 0, 255).astype(np.uint8)
  return out


class SyntheticDataset(Iterator[dict]):
  """Deterministic, checkpointable iterator over this process's rows of each global batch.

  `rows`: the global batch rows this process produces (all of 0..batch_size-1 for one process).
  `get_state()` / `set_state()` mirror Grain's iterator protocol.
  """

  def __init__(self, config, *, rows: Sequence[int], seed: int):
    self.config, self.rows, self.seed = config, [int(r) for r in rows], int(seed)
    self.step = 0

  def __iter__(self):
    return self

  def __next__(self) -> dict[str, np.ndarray]:
    batch = make_examples(self.config, seed=self.seed, step=self.step, rows=self.rows)
    self.step += 1
    return batch

  def get_state(self) -> dict:
    return {"kind": "synthetic", "step": self.step, "seed": self.seed}

  def set_state(self, state: dict) -> None:
    if state.get("kind") != "synthetic" or int(state.get("seed", -1)) != self.seed:
      raise ValueError(f"data iterator state {state} was not written by a synthetic dataset "
                       f"with seed {self.seed}")
    self.step = int(state["step"])

  def statistics(self) -> dict:
    """Action statistics in the pipeline's format (already normalised: identity transform)."""
    acts = np.stack([_task_episode(k, self.config.model.action_dim) for k in range(NUM_TASKS)])
    acts = acts.reshape(-1, acts.shape[-1]).astype(np.float64)
    return {"synthetic": {"action": {
        "mean": acts.mean(0).tolist(), "std": acts.std(0).tolist(),
        "min": acts.min(0).tolist(), "max": acts.max(0).tolist(),
        "q01": np.quantile(acts, 0.01, axis=0).tolist(),
        "q99": np.quantile(acts, 0.99, axis=0).tolist()},
        "num_transitions": int(acts.shape[0]), "normalised": True}}
