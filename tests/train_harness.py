"""Helpers for the training tests: run `python -m damvla_jax.train` as a real subprocess.

Each subprocess sets its own XLA_FLAGS (fake CPU device count) and inherits the pytest
session's JAX compilation cache (conftest.py sets it in the environment), so identical
programs compile once, in-process or not.
"""

from __future__ import annotations

import json
import os
import pathlib
import socket
import subprocess
import sys

REPO = pathlib.Path(__file__).resolve().parents[1]
# The debug config on the synthetic data, one metrics row per step.
DEBUG = ["--config=debug", "--config.data.name=synthetic", "--config.log_every=1"]


def env(devices: int = 8) -> dict:
  e = dict(os.environ)
  e.update(
      XLA_FLAGS=f"--xla_force_host_platform_device_count={devices} "
                "--xla_cpu_enable_concurrency_optimized_scheduler=false",
      JAX_PLATFORMS="cpu", PYTHONUNBUFFERED="1", TQDM_MININTERVAL="5")
  return e


def train_cmd(workdir, *args) -> list[str]:
  return [sys.executable, "-m", "damvla_jax.train", f"--workdir={workdir}", *DEBUG, *args]


def run_train(workdir, *args, devices: int = 8, timeout: int = 300, check: bool = True):
  p = subprocess.run(train_cmd(workdir, *args), cwd=REPO, env=env(devices), capture_output=True,
                     text=True, timeout=timeout)
  if check and p.returncode != 0:
    raise AssertionError(f"train exited {p.returncode}:\n{p.stderr[-4000:]}")
  return p


def metrics(workdir) -> list[dict]:
  with open(os.path.join(workdir, "metrics.jsonl")) as f:
    return [json.loads(line) for line in f if line.strip()]


def losses(workdir) -> dict[int, float]:
  return {r["step"]: r["loss"] for r in metrics(workdir) if "loss" in r}


def free_port() -> int:
  with socket.socket() as s:
    s.bind(("localhost", 0))
    return s.getsockname()[1]
