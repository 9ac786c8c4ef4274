"""Importing damvla_jax and its modules leaves the process environment alone: XLA_FLAGS is set
only by the entry points' main() and by the sim where it builds the MJX model
(distributed.set_xla_flags). Checked in a fresh interpreter, with XLA_FLAGS unset."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

MODULES = (
    "damvla_jax", "damvla_jax.config", "damvla_jax.distributed", "damvla_jax.sharding",
    "damvla_jax.checkpoints", "damvla_jax.model.damvla", "damvla_jax.model.params",
    "damvla_jax.losses", "damvla_jax.step", "damvla_jax.data.pipeline",
    "damvla_jax.data.rlds_writer", "damvla_jax.data.stats", "damvla_jax.inference.policy",
    "damvla_jax.convert.weights", "damvla_jax.convert.__main__", "damvla_jax.export",
    "damvla_jax.sim.rollout", "damvla_jax.sim.mujoco_rollout", "damvla_jax.sim.demos",
    "damvla_jax.evaluate", "damvla_jax.train", "damvla_jax.serve", "damvla_jax.simpler_env",
    "damvla_jax.research.study", "damvla_jax.research.vision_pretrain",
    "damvla_jax.research.state_policy", "data_pipelines.record_mjx_demos",
)

CODE = """
import importlib, os, sys
for name in sys.argv[1:]:
  importlib.import_module(name)
print("after imports:", repr(os.environ.get("XLA_FLAGS")))
from damvla_jax import distributed
distributed.set_xla_flags()
print("after set_xla_flags:", repr(os.environ.get("XLA_FLAGS")))
"""


def test_importing_the_package_does_not_touch_xla_flags():
  env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
  env["JAX_PLATFORMS"] = "cpu"
  out = subprocess.run([sys.executable, "-c", CODE, *MODULES], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=900)
  assert out.returncode == 0, out.stderr[-4000:]
  lines = [l for l in out.stdout.splitlines() if l.startswith("after ")]
  assert lines == ["after imports: None",
                   "after set_xla_flags: '--xla_cpu_enable_concurrency_optimized_scheduler=false'"]
