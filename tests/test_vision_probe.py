"""The vision probe's targets, scores and training loop (damvla_jax/vision_probe.py) on small
synthetic data (its renders are the MJX reset + renderer of tests/test_sim_suite.py)."""

import numpy as np
import pytest

from damvla_jax import config as C, vision_probe as vp


def test_targets_and_scores():
  frames = {"obj_pos": np.array([[0.24, -0.13, 0.0], [0.36, 0.13, 0.0], [0.30, 0.0, 0.0]]),
            "obj_yaw": np.array([0.0, np.pi / 2, np.pi / 4]), "task_id": np.array([0, 1, 2])}
  y, period = vp.targets(frames)
  assert period.tolist() == pytest.approx([np.pi, np.pi, np.pi / 2])
  assert y[:, 0].tolist() == pytest.approx([-1, 1, 0], abs=1e-6)
  assert y[:, 1].tolist() == pytest.approx([-1, 1, 0], abs=1e-6)
  # yaw pi/2 of a 180-degree-symmetric object is a half turn of the angle: (cos, sin) = (-1, 0)
  assert y[1, 2:].tolist() == pytest.approx([-1, 0], abs=1e-6)
  assert y[2, 2:].tolist() == pytest.approx([-1, 0], abs=1e-6)  # pi/4 of the square block
  perfect = vp.probe_scores(y, y, period)
  assert perfect["r2_x"] == pytest.approx(1) and perfect["yaw_err_deg_median"] == pytest.approx(0, abs=1e-4)
  turned = y.copy()
  turned[:, 2:] = y[:, 2:] @ np.array([[0, 1], [-1, 0]])  # the angle + 90 degrees
  s = vp.probe_scores(turned, y, period)
  # 90 degrees of the angle = a quarter period: 45 degrees of yaw, 22.5 for the block
  assert s["yaw_err_deg_median"] == pytest.approx(45.0, abs=1e-3)
  assert s["yaw_err_deg_mean"] == pytest.approx((45 + 45 + 22.5) / 3, abs=1e-3)


def test_probe_learns_a_visible_position():
  # a bright square at a random column: the probe must read its position (target 0)
  rng = np.random.default_rng(0)
  n, S = 192, 28
  col = rng.integers(0, S - 6, n)
  img = np.zeros((n, S, S, 3), np.uint8)
  for i, c in enumerate(col):
    img[i, 10:16, c:c + 6] = 255
  y = np.zeros((n, 4), np.float32)
  y[:, 0] = 2.0 * col / (S - 6) - 1.0
  y[:, 2] = 1.0
  tower = dict(C.vit_dinov2_reg("S"), width=32, depth=1, heads=2, mlp_dim=64, patch_size=7)
  r = vp.train_probe((img[:128], y[:128]), (img[128:], y[128:], np.full(n - 128, np.pi, np.float32)),
                     tower, steps=400, batch=32, lr=3e-3)
  assert r["r2_x"] > 0.8, r
