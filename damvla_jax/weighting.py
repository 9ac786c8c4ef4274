"""Dual-scale action weighting (SPEC §1.5): pure functions over one trajectory.

Trajectory scale: an asymmetric Gaussian around every gripper flip, wide on the lead-in
(sigma_l) and narrow after it (sigma_r), summed and max-normalised into [0, 1].
Chunk scale: gamma**j over the 16 entries of an action chunk.
"""

from __future__ import annotations

import numpy as np


def gripper_transitions(gripper) -> np.ndarray:
  """Indices u with g[u] != g[u-1]: the first step that has the new gripper state."""
  g = np.asarray(gripper).astype(np.float32).reshape(-1)
  if g.size < 2:
    return np.zeros((0,), np.int64)
  return np.nonzero(g[1:] != g[:-1])[0] + 1


def trajectory_weights(gripper, sigma_l: float = 6.0, sigma_r: float = 2.0) -> np.ndarray:
  """w_t = Norm(sum_k exp(-(t - u_k)^2 / (2 s^2))), s = sigma_l for t <= u_k else sigma_r.

  Args:
    gripper: [T] binary gripper state per step (1 open, 0 closed).
  Returns:
    float32[T] in [0, 1]; all zeros when the gripper never flips.
  """
  g = np.asarray(gripper).reshape(-1)
  t = np.arange(g.size, dtype=np.float64)[:, None]  # [T, 1]
  u = gripper_transitions(g).astype(np.float64)[None, :]  # [1, K]
  if u.size == 0:
    return np.zeros((g.size,), np.float32)
  s = np.where(t <= u, sigma_l, sigma_r)
  w = np.exp(-((t - u) ** 2) / (2.0 * s ** 2)).sum(axis=1)
  return (w / w.max()).astype(np.float32)


def chunk_weights(horizon: int = 16, gamma: float = 0.8) -> np.ndarray:
  """w_a[j] = gamma**j, j = 0 .. horizon-1. float32[horizon]."""
  return (gamma ** np.arange(horizon, dtype=np.float64)).astype(np.float32)


def router_labels(trajectory_weights) -> np.ndarray:
  """w_hat = 1 where the step's trajectory weight exceeds 0.5 (gripper head), else 0. int32[T]."""
  return (np.asarray(trajectory_weights) > 0.5).astype(np.int32)


def head_weights(traj_weight, chunk_weight, *, trajectory: bool = True):
  """(w_move, w_mani) = ((1 - w_t) * w_a, w_t * w_a), elementwise over the chunk.

  Works on numpy or jax arrays. `traj_weight` is [..., H], the trajectory weight of the step
  each chunk entry refers to; `chunk_weight` is [H]. With `trajectory=False` (the TW
  ablation) both heads get w_a alone.
  """
  if not trajectory:
    w = chunk_weight * (traj_weight * 0 + 1)
    return w, w
  return (1 - traj_weight) * chunk_weight, traj_weight * chunk_weight
