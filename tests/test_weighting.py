"""Dual-scale weights (SPEC §1.5) against hand-computed values."""

import math

import numpy as np
import pytest

from damvla_jax import weighting


def gauss(t, u, s_l=6.0, s_r=2.0):
  s = s_l if t <= u else s_r
  return math.exp(-((t - u) ** 2) / (2 * s * s))


def test_no_flip_is_all_zero():
  w = weighting.trajectory_weights(np.ones(20))
  assert w.dtype == np.float32 and w.shape == (20,)
  assert np.all(w == 0)
  assert np.all(weighting.router_labels(w) == 0)


def test_one_flip_asymmetric_gaussian():
  g = np.array([1] * 10 + [0] * 10)  # closes at u = 10
  w = weighting.trajectory_weights(g)
  expected = np.array([gauss(t, 10) for t in range(20)])
  np.testing.assert_allclose(w, expected / expected.max(), rtol=1e-6)
  assert w[10] == pytest.approx(1.0) and np.argmax(w) == 10
  # lead-in is wider than the tail: 4 steps before vs 4 steps after
  assert w[6] == pytest.approx(math.exp(-16 / 72), rel=1e-6)
  assert w[14] == pytest.approx(math.exp(-16 / 8), rel=1e-6)
  labels = weighting.router_labels(w)
  assert labels.dtype == np.int32
  # > 0.5: before u while (u - t)^2 < 2*36*ln2 -> u - t <= 7; after while (t - u)^2 < 8 ln2 -> t - u <= 2
  np.testing.assert_array_equal(np.nonzero(labels)[0], np.arange(3, 13))


def test_flips_close_together_sum_then_max_normalise():
  g = np.array([1] * 8 + [0] * 3 + [1] * 9)  # close at 8, open at 11
  w = weighting.trajectory_weights(g)
  raw = np.array([gauss(t, 8) + gauss(t, 11) for t in range(20)])
  np.testing.assert_allclose(w, raw / raw.max(), rtol=1e-6)
  assert w.max() == pytest.approx(1.0)
  assert raw.max() > 1.0  # overlapping bumps add before normalisation


def test_flip_at_first_and_last_step():
  g_first = np.array([0] + [1] * 9)  # u = 1 (first step with the new state)
  np.testing.assert_array_equal(weighting.gripper_transitions(g_first), [1])
  w = weighting.trajectory_weights(g_first)
  raw = np.array([gauss(t, 1) for t in range(10)])
  np.testing.assert_allclose(w, raw / raw.max(), rtol=1e-6)
  g_last = np.array([1] * 9 + [0])  # u = 9 = T - 1
  w = weighting.trajectory_weights(g_last)
  raw = np.array([gauss(t, 9) for t in range(10)])
  np.testing.assert_allclose(w, raw / raw.max(), rtol=1e-6)
  assert w[-1] == pytest.approx(1.0)


def test_custom_sigmas():
  g = np.array([1] * 5 + [0] * 5)
  w = weighting.trajectory_weights(g, sigma_l=1.0, sigma_r=1.0)
  np.testing.assert_allclose(w[4], math.exp(-0.5), rtol=1e-6)
  np.testing.assert_allclose(w[6], math.exp(-0.5), rtol=1e-6)


def test_chunk_weights_and_head_split():
  w_a = weighting.chunk_weights(16, 0.8)
  assert w_a.dtype == np.float32 and w_a.shape == (16,)
  np.testing.assert_allclose(w_a, 0.8 ** np.arange(16), rtol=1e-6)
  np.testing.assert_array_equal(weighting.chunk_weights(4, 1.0), np.ones(4))
  traj = np.linspace(0, 1, 16, dtype=np.float32)
  w_move, w_mani = weighting.head_weights(traj, w_a)
  np.testing.assert_allclose(w_move + w_mani, w_a, rtol=1e-6)
  np.testing.assert_allclose(w_mani, traj * w_a, rtol=1e-6)
  w_move, w_mani = weighting.head_weights(traj, w_a, trajectory=False)
  np.testing.assert_allclose(w_move, w_a)
  np.testing.assert_allclose(w_mani, w_a)
