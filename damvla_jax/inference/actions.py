"""From the model's normalised chunk to the action a robot executes (SPEC §1.7).

  postprocess_actions  the gripper binarised, the arm dims un-normalised (data.transforms)
  resolve_stats        the q01 / q99 of the dataset whose actions to produce
  adaptive_ensemble    CogACT's adaptive ensemble of the last K chunks, pure; ActionEnsembler
                       keeps one robot's history on the host, SimPolicy runs it inside the
                       jitted MJX rollout (damvla_jax/sim/rollout.py's policy interface)
  ensemble_horizon_for K per dataset, from data.transforms' registry (7 Bridge, 2 Fractal)
"""

from __future__ import annotations

import functools
from typing import Callable, Mapping

import numpy as np

import jax
import jax.numpy as jnp

from damvla_jax.data import transforms

# K for the statistics of a dataset the registry does not hold: its default (the WidowX value).
DEFAULT_ENSEMBLE_HORIZON = transforms.DatasetSpec.ensemble_horizon


def dataset_name(name: str) -> str:
  """A registered dataset's name for itself or one of its aliases (data.transforms.REGISTRY),
  e.g. "bridge_orig" -> "bridge_dataset"; any other name as it is."""
  spec = transforms.REGISTRY.get(name)
  return spec.name if spec is not None else name


def ensemble_horizon_for(dataset: str | None) -> int:
  """CogACT's ensemble window K for actions un-normalised with `dataset`'s statistics: the
  registry's ensemble_horizon, else DEFAULT_ENSEMBLE_HORIZON."""
  spec = transforms.REGISTRY.get(dataset or "")
  return spec.ensemble_horizon if spec is not None else DEFAULT_ENSEMBLE_HORIZON


def postprocess_actions(norm_actions: jax.Array, q01: jax.Array, q99: jax.Array,
                        identity: jax.Array | bool = False) -> jax.Array:
  """SPEC §1.7: gripper (last dim) binarised in normalised space (< 0.5 -> 0, else 1); the arm
  dims un-normalised by data.transforms.unnormalize_arm, `a = 0.5 (a + 1) (q99 - q01) + q01`.

  norm_actions float[..., A] in [-1, 1]; q01, q99 float[A] (only the first A-1 are used);
  identity: True for statistics marked "normalised" (the arm dims are already in action units).
  """
  a = jnp.asarray(norm_actions, jnp.float32)
  n_arm = a.shape[-1] - 1
  q01 = jnp.asarray(q01, jnp.float32)[:n_arm]
  q99 = jnp.asarray(q99, jnp.float32)[:n_arm]
  arm = a[..., :n_arm]
  arm = jnp.where(identity, arm, transforms.unnormalize_arm(arm, q01, q99))
  grip = jnp.where(a[..., n_arm:] < 0.5, 0.0, 1.0)
  return jnp.concatenate([arm, grip], axis=-1)


def resolve_stats(stats: Mapping | None, unnorm_key: str | None, action_dim: int):
  """-> (dataset name or None, q01 float32[A], q99 float32[A], identity bool).

  `stats` is {dataset: {"action": {"q01", "q99", ...}, ...}} (what checkpoints save), or one
  dataset's {"action": ...}, or None (no statistics: actions stay in normalised units).
  """
  if stats is None:
    return None, -np.ones(action_dim, np.float32), np.ones(action_dim, np.float32), True
  stats = dict(stats)
  if "action" in stats:
    name, entry = unnorm_key, stats
  else:
    if not stats:
      raise ValueError("dataset statistics are empty; expected {dataset name: {'action': {...}}}")
    if unnorm_key is None:
      if len(stats) > 1:
        raise ValueError(f"the checkpoint has statistics for {sorted(stats)}; pass unnorm_key= "
                         f"(--unnorm-key) to pick the dataset whose actions to produce")
      unnorm_key = next(iter(stats))
    name = unnorm_key if unnorm_key in stats else dataset_name(unnorm_key)
    if name not in stats:
      raise KeyError(f"unnorm_key={unnorm_key!r}: no statistics for it; have {sorted(stats)}")
    entry = stats[name]
  try:
    a = entry["action"]
    q01 = np.asarray(a["q01"], np.float32).reshape(-1)
    q99 = np.asarray(a["q99"], np.float32).reshape(-1)
  except (KeyError, TypeError) as e:
    raise ValueError(f"statistics of {name!r}: expected 'action' with 'q01' and 'q99' ({e})") from None
  if q01.shape != (action_dim,) or q99.shape != (action_dim,):
    raise ValueError(f"statistics of {name!r}: q01/q99 have shapes {q01.shape}/{q99.shape}, "
                     f"expected ({action_dim},) (config.model.action_dim)")
  return name, q01, q99, bool(entry.get("normalised", False))


def push_chunk(history: jax.Array, chunk: jax.Array) -> jax.Array:
  """Ensemble history update: history float[..., K, H, A] (index 0 = newest) <- chunk [..., H, A]."""
  return jnp.concatenate([chunk[..., None, :, :], history[..., :-1, :, :]], axis=-3)


def adaptive_ensemble(history: jax.Array, num_valid: jax.Array | int, alpha: float) -> jax.Array:
  """CogACT's adaptive action ensemble (SPEC §1.7) -> the action to execute now, float[..., A].

  history float[..., K, H, A]: the last K chunks, index i = the chunk predicted i steps ago
  (K <= H); num_valid: how many of them exist (1..K). From chunk i take its entry i (its
  prediction for the current step) a_i; weights w_i = exp(alpha * cos(a_i, a_0)), normalised over
  the valid i; returns sum_i w_i a_i.
  """
  k, h = history.shape[-3], history.shape[-2]
  if k > h:
    raise ValueError(f"adaptive_ensemble: horizon K={k} exceeds the chunk length H={h}")
  i = jnp.arange(k)
  preds = history[..., i, i, :]                                   # [..., K, A]
  ref = preds[..., :1, :]
  cos = jnp.sum(preds * ref, -1) / (jnp.linalg.norm(preds, axis=-1) * jnp.linalg.norm(ref, axis=-1) + 1e-7)
  w = jnp.exp(alpha * cos) * (i < num_valid)
  w = w / jnp.sum(w, -1, keepdims=True)
  return jnp.sum(w[..., None] * preds, axis=-2)


def ensembled_action(history: jax.Array, num_valid: jax.Array | int, alpha: float) -> jax.Array:
  """The action to execute from un-normalised chunks: `adaptive_ensemble`, then the gripper
  (last dim) binarised again (< 0.5 -> 0, else 1), as SIMPLER's CogACT policy does. Averaging
  0/1 gripper commands of K chunks otherwise half-closes the fingers for several steps around
  every flip (the learned policy then lifts before it has a grip)."""
  a = adaptive_ensemble(history, num_valid, alpha)
  return jnp.concatenate([a[..., :-1], jnp.where(a[..., -1:] < 0.5, 0.0, 1.0)], axis=-1)


class ActionEnsembler:
  """Host-side state around `ensembled_action` (one robot): `__call__(chunk [H, A]) -> [A]`."""

  def __init__(self, horizon: int, alpha: float = 0.1):
    if horizon < 1:
      raise ValueError(f"ensemble horizon must be >= 1, got {horizon}")
    self.horizon, self.alpha = int(horizon), float(alpha)
    self.reset()

  def reset(self) -> None:
    self.history: np.ndarray | None = None
    self.count = 0

  def __call__(self, chunk: np.ndarray) -> np.ndarray:
    chunk = np.asarray(chunk, np.float32)
    if self.history is None:
      self.history = np.zeros((self.horizon,) + chunk.shape, np.float32)
    self.history = np.concatenate([chunk[None], self.history[:-1]], axis=0)
    self.count = min(self.count + 1, self.horizon)
    return np.asarray(_ensemble_jit(self.history, self.count, self.alpha))


@functools.partial(jax.jit, static_argnums=(2,))
def _ensemble_jit(history, count, alpha):
  return ensembled_action(history, count, alpha)


@jax.tree_util.register_pytree_node_class
class SimPolicy:
  """Pure-JAX policy for the MJX rollout: `init(num_envs)`, `step(state, obs, key)`.

  Reads only obs["image"] uint8[N, S, S, 3] and obs["task_id"] int32[N] (the instruction is
  `instructions[task_id]`, tokenised once on the host) and obs["step"]. Every `replan_every`
  steps it predicts a chunk for all envs; with `ensemble_horizon` K (replan_every must be 1)
  the executed action is CogACT's adaptive ensemble of the last K chunks, else entry
  (step % replan_every) of the latest chunk.

  fn: (params, images, tokens, token_mask, keys, q01, q99, identity) -> dict(actions, ...), an
  InferenceFn (program.py). A pytree: the params, statistics and instruction tokens are its
  leaves, the inference function and the settings its static part, so the rollout's jitted
  policy step takes the params as an argument and a new checkpoint of the same model reuses
  the compiled program.
  """

  def __init__(self, fn: Callable, arrays: dict, *, horizon: int, action_dim: int,
               ensemble_horizon: int | None = None, ensemble_alpha: float = 0.1, replan_every: int = 1):
    if ensemble_horizon is not None and replan_every != 1:
      raise ValueError("the adaptive ensemble needs a new chunk every step: replan_every=1")
    if not 1 <= replan_every <= horizon:
      raise ValueError(f"replan_every={replan_every} must be in 1..{horizon}")
    self.fn = fn
    self.arrays = arrays  # params, q01, q99, identity, tokens, token_mask
    self.horizon, self.action_dim = int(horizon), int(action_dim)
    self.ensemble_horizon = None if ensemble_horizon is None else int(ensemble_horizon)
    self.ensemble_alpha = float(ensemble_alpha)
    self.replan_every = int(replan_every)

  def _static(self):
    return (self.fn, self.horizon, self.action_dim, self.ensemble_horizon, self.ensemble_alpha,
            self.replan_every)

  def tree_flatten(self):
    return (self.arrays,), self._static()

  @classmethod
  def tree_unflatten(cls, static, children):
    fn, horizon, action_dim, k, alpha, replan = static
    return cls(fn, children[0], horizon=horizon, action_dim=action_dim, ensemble_horizon=k,
               ensemble_alpha=alpha, replan_every=replan)

  def init(self, num_envs: int) -> dict[str, jax.Array]:
    """history: the last K chunks; router_weight float32[N]: the router's P(gripper head) of
    the latest chunk (a rollout records it per step)."""
    k = self.ensemble_horizon or 1
    return dict(history=jnp.zeros((num_envs, k, self.horizon, self.action_dim), jnp.float32),
                count=jnp.zeros((), jnp.int32), router_weight=jnp.zeros((num_envs,), jnp.float32))

  def _predict(self, obs, key) -> tuple[jax.Array, jax.Array]:
    a = self.arrays
    tid = obs["task_id"]
    keys = jax.random.split(key, tid.shape[0])
    out = self.fn(a["params"], obs["image"], a["tokens"][tid], a["token_mask"][tid], keys, a["q01"],
                  a["q99"], a["identity"])
    return out["actions"], jnp.asarray(out["router_weight"], jnp.float32).reshape(tid.shape[0])

  def step(self, state: dict, obs: dict, key: jax.Array) -> tuple[dict, jax.Array]:
    if self.ensemble_horizon is not None:
      chunk, weight = self._predict(obs, key)
      history = push_chunk(state["history"], chunk)
      count = jnp.minimum(state["count"] + 1, self.ensemble_horizon)
      action = ensembled_action(history, count, self.ensemble_alpha)
      return dict(history=history, count=count, router_weight=weight), action
    t = jnp.asarray(obs["step"], jnp.int32)
    j = t % self.replan_every
    chunk, weight = jax.lax.cond(j == 0, lambda: self._predict(obs, key),
                                 lambda: (state["history"][:, 0], state["router_weight"]))
    action = chunk[:, j]
    return dict(history=chunk[:, None], count=state["count"] + 1, router_weight=weight), action
