"""Checkpoints survive kill -9 mid-save; the item codecs round-trip.

The kill test is real: a training subprocess saves every step (async), we kill -9 it the
moment an orbax temp directory (a save in progress) exists, then restore and re-run.
"""

import os
import signal
import subprocess
import time

import numpy as np
import pytest

import jax

from damvla_jax import checkpoints
from train_harness import REPO, env, losses, run_train, train_cmd

TMP_MARK = "orbax-checkpoint-tmp"


def _complete_steps(ckpt_dir) -> list[int]:
  return sorted(int(d) for d in os.listdir(ckpt_dir) if d.isdigit())


def _kill_during_save(workdir, timeout=240) -> tuple[list[str], list[int]]:
  """Starts training, kill -9s it while a save is in flight. Returns (tmp dirs left, steps)."""
  proc = subprocess.Popen(train_cmd(workdir, "--config.num_steps=400", "--config.checkpoint_every=1",
                                    "--config.keep_checkpoints=3"),
                          cwd=REPO, env=env(8), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
  ckpt_dir = os.path.join(workdir, "checkpoints")
  deadline = time.time() + timeout
  try:
    while time.time() < deadline and proc.poll() is None:
      names = os.listdir(ckpt_dir) if os.path.isdir(ckpt_dir) else []
      if any(TMP_MARK in n for n in names) and len(_complete_steps(ckpt_dir)) >= 2:
        os.kill(proc.pid, signal.SIGKILL)
        break
      time.sleep(0.002)
  finally:
    if proc.poll() is None and time.time() >= deadline:
      proc.kill()
    proc.wait()
  assert proc.returncode == -signal.SIGKILL, (proc.returncode, proc.stderr.read()[-3000:])
  return [n for n in os.listdir(ckpt_dir) if TMP_MARK in n], _complete_steps(ckpt_dir)


@pytest.mark.slow
def test_kill9_during_save_restores_last_complete(tmp_path):
  for _ in range(3):  # the rename may win the race with the kill; then try again
    wd = tmp_path / f"run{_}"
    left, steps = _kill_during_save(wd)
    if left:
      break
  assert left, "never caught a save in flight"
  # The interrupted save is invisible to restore; the newest complete one is picked.
  ckpt = checkpoints.Checkpointer(str(wd), keep=3)
  latest = ckpt.latest_step()
  in_flight = [int(n.split(".")[0]) for n in left if n.split(".")[0].isdigit()]
  assert latest == max(steps) and latest not in in_flight, (latest, steps, left)
  assert latest in ckpt.all_steps() and all(TMP_MARK not in str(s) for s in ckpt.all_steps())
  from damvla_jax import config as config_lib, sharding, step as step_lib
  config = config_lib.load_config("debug", ["--config.data.name=synthetic"])
  trainer = step_lib.Trainer(config, sharding.make_mesh(config.mesh))
  abstract = checkpoints.abstract_with_shardings(trainer.abstract_state, trainer.state_shardings)
  state, data_state = ckpt.restore(latest, abstract)
  ckpt.close()
  assert int(state.step) == latest and data_state["step"] == latest
  assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(state.params))
  # Re-running the command resumes from it and cleans the temp dir away.
  p = run_train(wd, f"--config.num_steps={latest + 2}", "--config.checkpoint_every=1",
                "--config.keep_checkpoints=3")
  assert f"/checkpoints/{latest} " in p.stderr
  assert not [n for n in os.listdir(wd / "checkpoints") if TMP_MARK in n]
  assert max(losses(wd)) == latest + 2
  assert checkpoints.Checkpointer(str(wd), keep=3).latest_step() == latest + 2


def test_iterator_state_codec_roundtrip():
  """Grain DataLoader states are bytes, DatasetIterator states dicts: both survive JSON."""
  for state in (b'{"a": 1}\x00\xff', {"step": 3, "nested": [1, {"b": b"xy"}]}, {"kind": "synthetic"}):
    assert checkpoints._decode(checkpoints._encode(state)) == state


def test_resolve_errors_name_the_path(tmp_path):
  for bad in (tmp_path / "nothing", tmp_path):
    try:
      checkpoints.load_inference_params(str(bad))
    except FileNotFoundError as e:
      assert str(bad) in str(e)
    else:
      raise AssertionError("expected FileNotFoundError")


def test_restore_with_another_model_shape_names_the_parameter(tmp_path):
  """Resuming a workdir whose checkpoint was written by a model of other widths fails before
  any array is read, naming the parameter and both shapes."""
  import pytest
  from damvla_jax import config as config_lib, sharding, step as step_lib
  make = lambda *o: step_lib.Trainer(config_lib.load_config("debug", ["--config.batch_size=2", *o]),
                                     sharding.make_mesh({"data": 1, "fsdp": 1, "tensor": 1}, jax.devices()[:1]))
  small = make()
  ckpt = checkpoints.Checkpointer(str(tmp_path), keep=1)
  ckpt.save(1, small.init(jax.random.key(0)), data_state={}, assets={})
  ckpt.close()
  wide = make("--config.model.dino.width=48")
  abstract = checkpoints.abstract_with_shardings(wide.abstract_state, wide.state_shardings)
  with pytest.raises(ValueError, match=r"params/.*/kernel has shape \(32, 32\) in the checkpoint, "
                                       r"the configured model expects \(48, 32\)"):
    checkpoints.Checkpointer(str(tmp_path), keep=1).restore(1, abstract)
  same = checkpoints.abstract_with_shardings(small.abstract_state, small.state_shardings)
  state, _ = checkpoints.Checkpointer(str(tmp_path), keep=1).restore(1, same)
  assert int(state.step) == 0
