"""2 processes x 4 CPU devices (jax.distributed over gloo, launched by
launch/local_multiprocess.sh) train the same losses as 1 process x 8 devices."""

import os
import subprocess
import sys

import numpy as np
import pytest

from train_harness import DEBUG, REPO, env, free_port, losses, metrics, run_train

pytestmark = pytest.mark.slow  # two training processes

STEPS = ["--config.num_steps=3", "--config.checkpoint_every=3"]


def test_two_processes_match_one(tmp_path):
  one = tmp_path / "one"
  run_train(one, *STEPS, devices=8)
  two = tmp_path / "two"
  e = env(4)
  e.update(PYTHON=sys.executable, PORT=str(free_port()))
  p = subprocess.run(["bash", "launch/local_multiprocess.sh", "2", "4", f"--workdir={two}", *DEBUG, *STEPS],
                     cwd=REPO, env=e, capture_output=True, text=True, timeout=420)
  log1 = (two / "process_1.log").read_text() if (two / "process_1.log").exists() else ""
  assert p.returncode == 0, p.stderr[-3000:] + "\n--- process 1 ---\n" + log1[-2000:]
  assert "process 0/2, 4 local / 8 global cpu devices" in p.stderr
  a, b = losses(one), losses(two)
  assert sorted(a) == sorted(b) == [1, 2, 3]
  np.testing.assert_allclose([b[s] for s in (1, 2, 3)], [a[s] for s in (1, 2, 3)], rtol=1e-5, atol=1e-6)
  for x, y in zip(metrics(one), metrics(two)):
    np.testing.assert_allclose(y["grad_norm"], x["grad_norm"], rtol=1e-5)
  # One metrics writer (process 0); each process saved its own data-iterator state.
  assert len(metrics(two)) == 3
  data = sorted(f for f in os.listdir(two / "checkpoints" / "3" / "data") if f.endswith(".json"))
  assert data == ["process_0-of-2.json", "process_1-of-2.json"]
