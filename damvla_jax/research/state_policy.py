"""The privileged-state policy: the simulation suite's ceiling (docs/results.md).

An MLP (3 x 256, GELU) reads the simulator's state instead of the image: end-effector pose and
gripper opening, the object's position and yaw (modulo its symmetry), the target's position,
the object's and the target's offsets from the end effector, and the task. It regresses the
same normalised action chunks the VLA is trained on (the same demonstrations, the same
`pipeline.episode_frames` labels), and runs in the rollout with the same adaptive ensemble
(`policy.SimPolicy`). Whatever it cannot do, no image policy trained on those demonstrations
is expected to do: its success calibrates the suite.

  run = train_state_policy(config, steps=3000)      # config: a sim config (data.name mjx_widowx)
  evaluate.evaluate(run.sim_policy(), "all", 128, seed, image_size, 120)
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import numpy as np

import jax
import jax.numpy as jnp
import flax.linen as nn
import optax

from damvla_jax.inference import actions as policy_lib

def state_features(obs: dict[str, jax.Array]) -> jax.Array:
  """Rollout observations (or the recorded privileged arrays) -> float32[N, 28]: ee xyz, sin of
  roll and pitch, cos/sin of yaw and of twice the yaw (the gripper is symmetric under a half
  turn), opening; object xyz, cos/sin of its yaw over its symmetry period; target xyz; the
  object's and the target's offsets from the ee; the task (one-hot)."""
  from damvla_jax.sim import tasks
  st = obs["state"]
  ee, rpy, grip = st[:, :3], st[:, 3:6], st[:, 6:7]
  tid = obs["task_id"].astype(jnp.int32)
  period = jnp.asarray([t.grasp_yaw_period for t in tasks.TASKS], jnp.float32)[tid]
  a = 2 * jnp.pi * obs["obj_yaw"] / period
  obj, tgt = obs["obj_pos"], obs["target_pos"]
  yaw = rpy[:, 2]
  return jnp.concatenate([
      ee, jnp.sin(rpy[:, :2]), jnp.stack([jnp.cos(yaw), jnp.sin(yaw), jnp.cos(2 * yaw), jnp.sin(2 * yaw)], -1),
      grip, obj, jnp.stack([jnp.cos(a), jnp.sin(a)], -1), tgt, obj - ee, tgt - ee,
      jax.nn.one_hot(tid, len(tasks.TASKS))], -1).astype(jnp.float32)


class StateMLP(nn.Module):
  """Standardised features -> normalised chunk [N, H, A] (3 hidden layers of `width`)."""
  horizon: int
  action_dim: int
  width: int = 256
  depth: int = 3

  @nn.compact
  def __call__(self, x):
    for i in range(self.depth):
      x = nn.gelu(nn.Dense(self.width, name=f"fc{i}")(x))
    out = nn.Dense(self.horizon * self.action_dim, name="out")(x)
    return out.reshape(x.shape[0], self.horizon, self.action_dim)


def state_dataset(config, split: str | None = None) -> dict[str, np.ndarray]:
  """Every frame of the recorded split: features [N, F] (from the privileged sidecar) and the
  VLA's own labels: actions [N, H, A] (normalised chunks), action_pad [N, H]; plus the
  dataset statistics (q01, q99) the chunks were normalised with."""
  from damvla_jax.data import pipeline
  from damvla_jax.sim import demos
  split = split or config.data.split
  (h,) = pipeline.open_datasets(config, split)
  priv = demos.load_privileged(h.ds.directory, split)
  lengths = priv["episode_lengths"]
  if len(lengths) != h.ds.num_episodes:
    raise ValueError(f"{h.ds.directory}: privileged-{split}.npz holds {len(lengths)} episodes, the "
                     f"RLDS split {h.ds.num_episodes}")
  tok = pipeline.make_tokenizer(config, [h])
  to_frames = pipeline.EpisodeToFrames(h, tok, horizon=config.model.horizon,
                                       max_text_len=config.data.max_text_len,
                                       sigma_l=config.weights.sigma_l, sigma_r=config.weights.sigma_r)
  acts, pads = [], []
  for i in range(h.ds.num_episodes):
    fr = to_frames.flat_map(i)
    if len(fr) != lengths[i]:
      raise ValueError(f"{h.ds.where(i)}: {len(fr)} frames, privileged-{split}.npz has {lengths[i]}")
    acts += [f["actions"] for f in fr]
    pads += [f["action_pad"] for f in fr]
  feats = np.asarray(state_features({k: jnp.asarray(priv[k]) for k in demos.PRIVILEGED_KEYS}))
  a = h.stats["action"]
  return {"features": feats, "actions": np.stack(acts).astype(np.float32), "action_pad": np.stack(pads),
          "q01": np.asarray(a["q01"], np.float32), "q99": np.asarray(a["q99"], np.float32)}


@dataclasses.dataclass
class StateRun:
  """A trained state policy: params, feature standardisation, statistics, and its report."""
  params: Any
  mean: np.ndarray
  std: np.ndarray
  q01: np.ndarray
  q99: np.ndarray
  horizon: int
  action_dim: int
  report: dict

  def sim_policy(self, ensemble_horizon: int | None = 7, alpha: float = 0.1) -> policy_lib.SimPolicy:
    arrays = dict(params=self.params, mean=jnp.asarray(self.mean), std=jnp.asarray(self.std),
                  q01=jnp.asarray(self.q01), q99=jnp.asarray(self.q99),
                  identity=jnp.zeros((self.action_dim - 1,), bool))
    return StateSimPolicy(_StateFn(self.horizon, self.action_dim), arrays, horizon=self.horizon,
                          action_dim=self.action_dim, ensemble_horizon=ensemble_horizon,
                          ensemble_alpha=alpha)


@dataclasses.dataclass(frozen=True)
class _StateFn:
  """(params, standardised features) -> un-normalised chunk; hashable (a static pytree part)."""
  horizon: int
  action_dim: int

  def __call__(self, a: dict, feats: jax.Array) -> jax.Array:
    x = (feats - a["mean"]) / a["std"]
    norm = StateMLP(self.horizon, self.action_dim).apply({"params": a["params"]}, x)
    return policy_lib.postprocess_actions(norm, a["q01"], a["q99"], a["identity"])


@jax.tree_util.register_pytree_node_class
class StateSimPolicy(policy_lib.SimPolicy):
  """SimPolicy whose chunks come from the privileged state (obs state, object, target, task)."""

  def _predict(self, obs, key):
    """(chunk, router weight): a state policy has no router, so the weight is 0 (arm head)."""
    chunk = self.fn(self.arrays, state_features(obs))
    return chunk, jnp.zeros(chunk.shape[:1], jnp.float32)


def train_state_policy(config, *, steps: int = 3000, batch: int = 256, lr: float = 1e-3,
                       seed: int = 0, data: dict | None = None) -> StateRun:
  """Fits StateMLP to the recorded split (MSE on the normalised chunk, padded entries
  included as the VLA sees them) with AdamW and a cosine schedule."""
  d = state_dataset(config) if data is None else data
  h, a_dim = d["actions"].shape[1:]
  mean, std = d["features"].mean(0), d["features"].std(0) + 1e-3
  x = jnp.asarray((d["features"] - mean) / std)
  y = jnp.asarray(d["actions"])
  model = StateMLP(h, a_dim)
  params = model.init(jax.random.key(seed), x[:1])["params"]
  tx = optax.adamw(optax.warmup_cosine_decay_schedule(0.0, lr, max(steps // 20, 1), max(steps, 2), lr * 0.02),
                   weight_decay=1e-4)
  opt = tx.init(params)

  @jax.jit
  def step(p, o, idx):
    loss, g = jax.value_and_grad(lambda q: jnp.mean((model.apply({"params": q}, x[idx]) - y[idx]) ** 2))(p)
    u, o = tx.update(g, o, p)
    return optax.apply_updates(p, u), o, loss

  rng = np.random.default_rng(seed)
  t0 = time.time()
  loss = first = jnp.nan
  for i in range(steps):
    params, opt, loss = step(params, opt, jnp.asarray(rng.integers(0, len(x), batch)))
    if i == 0:
      first = loss
  pred = np.asarray(jax.jit(lambda p: model.apply({"params": p}, x))(params))
  y0, p0 = d["actions"][:, 0, : a_dim - 1], pred[:, 0, : a_dim - 1]
  r2 = 1.0 - ((p0 - y0) ** 2).sum() / max(((y0 - y0.mean(0)) ** 2).sum(), 1e-12)
  report = {"frames": int(len(x)), "steps": steps, "batch": batch, "lr": lr,
            "initial_loss": float(first), "final_loss": float(loss),
            "train_arm_r2_step0": float(r2), "seconds": time.time() - t0}
  return StateRun(params, mean.astype(np.float32), std.astype(np.float32), d["q01"], d["q99"], h, a_dim, report)
