"""The train command on CPU (8 fake devices, debug config, synthetic data).

Every run is a real `python -m damvla_jax.train` subprocess (train_harness.py).
"""

import json
import os
import shutil

import numpy as np
import pytest

import jax

from train_harness import losses, metrics, run_train

pytestmark = pytest.mark.slow  # every test runs the train command in a subprocess


@pytest.fixture(scope="module")
def two_step_run(tmp_path_factory):
  """A workdir trained for 2 steps (checkpoint at 2): the 'interrupted' half of the resume test."""
  wd = tmp_path_factory.mktemp("two_step")
  run_train(wd, "--config.num_steps=2", "--config.checkpoint_every=2")
  return wd


def test_resume_is_bit_identical_and_loss_falls(two_step_run, tmp_path):
  """2 steps, stop, re-run the command to 40 == 40 steps straight: losses and params bit for
  bit. The straight run also shows the debug config learning the synthetic data."""
  resumed = tmp_path / "resumed"
  shutil.copytree(two_step_run, resumed)
  p = run_train(resumed, "--config.num_steps=40", "--config.checkpoint_every=20")
  assert "resumed from" in p.stderr and "/checkpoints/2 " in p.stderr
  straight = tmp_path / "straight"
  run_train(straight, "--config.num_steps=40", "--config.checkpoint_every=20")
  a, b = losses(straight), losses(resumed)
  assert sorted(a) == sorted(b) == list(range(1, 41))
  assert a == b  # exact float equality
  for x, y in zip(metrics(straight), metrics(resumed)):
    for k in ("loss_move", "loss_mani", "loss_class", "router_acc", "grad_norm", "lr"):
      assert x[k] == y[k], (k, x, y)
  from damvla_jax import checkpoints
  pa = checkpoints.load_inference_params(straight)
  pb = checkpoints.load_inference_params(resumed)
  same = jax.tree.map(lambda u, v: bool(np.array_equal(np.asarray(u), np.asarray(v))), pa, pb)
  assert all(jax.tree.leaves(same))
  first, last = np.mean([a[s] for s in range(1, 11)]), np.mean([a[s] for s in range(31, 41)])
  assert last < 0.85 * first, (first, last)


def test_resume_drops_a_torn_last_metrics_line(two_step_run, tmp_path):
  """A crash mid-write leaves half a row in metrics.jsonl: the resume drops it, says so, and
  rewrites the rows past the restored step."""
  wd = tmp_path / "torn"
  shutil.copytree(two_step_run, wd)
  with open(wd / "metrics.jsonl", "a") as f:
    f.write('{"step": 3, "loss": 1.2}\n{"step": 4, "lo')
  p = run_train(wd, "--config.num_steps=4", "--config.checkpoint_every=2")
  assert "torn last line" in p.stderr and "rows past step 2" in p.stderr
  assert [r["step"] for r in metrics(wd)] == [1, 2, 3, 4]
  assert metrics(wd)[2]["loss"] != 1.2  # the stale row was replaced by the replayed step


def test_metrics_and_checkpoint_layout(two_step_run):
  """metrics.jsonl rows carry every term; the checkpoint has state/params/assets/data items."""
  rows = metrics(two_step_run)
  assert [r["step"] for r in rows] == [1, 2]
  for r in rows:
    for k in ("loss", "loss_move", "loss_mani", "loss_class", "router_acc", "grad_norm", "lr",
              "samples_per_sec"):
      assert isinstance(r[k], float) and np.isfinite(r[k]), (k, r)
  assert any(f.startswith("events.out.tfevents") for f in os.listdir(two_step_run / "tensorboard"))
  step_dir = two_step_run / "checkpoints" / "2"
  assert {"state", "params", "assets", "data"} <= set(os.listdir(step_dir))
  assert [f for f in os.listdir(step_dir / "data") if f.endswith(".json")] == ["process_0-of-1.json"]
  assert json.loads((step_dir / "data" / "process_0-of-1.json").read_text())["step"] == 2

  from damvla_jax import checkpoints, step as step_lib
  from damvla_jax import config as config_lib
  assets = checkpoints.load_assets(two_step_run)
  assert assets["step"] == 2 and assets["config"]["name"] == "debug"
  assert assets["config"]["data"]["name"] == "synthetic"
  assert "synthetic" in assets["dataset_statistics"]
  params = checkpoints.load_inference_params(two_step_run)  # no optimizer state needed
  config = config_lib.load_config("debug")
  want = step_lib.Trainer(config, _one_device_mesh()).abstract_state.params
  assert jax.tree.structure(params) == jax.tree.structure(want)
  assert all(a.shape == b.shape for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(want)))


def _one_device_mesh():
  from damvla_jax import sharding
  return sharding.make_mesh({"data": 1, "fsdp": 1, "tensor": 1}, jax.devices()[:1])


def test_refuses_workdir_of_another_config(two_step_run, tmp_path):
  """A different config in the same workdir is refused, naming the key; --overwrite restarts."""
  wd = tmp_path / "wd"
  shutil.copytree(two_step_run, wd)
  p = run_train(wd, "--config.num_steps=3", "--config.optim.lr=0.0005", check=False)
  assert p.returncode != 0
  assert "different config" in p.stderr and "optim.lr" in p.stderr and "--overwrite" in p.stderr
  assert sorted(os.listdir(wd / "checkpoints")) == ["2"]  # untouched
  # (a data-only difference keeps the compiled program the same: the test reuses the cache)
  p = run_train(wd, "--config.num_steps=1", "--config.data.shuffle_buffer=17", "--overwrite")
  assert "resumed from" not in p.stderr
  assert sorted(os.listdir(wd / "checkpoints")) == ["1"]
  assert [r["step"] for r in metrics(wd)] == [1]
  assert json.loads((wd / "config.json").read_text())["data"]["shuffle_buffer"] == 17


def test_lowering_choices_may_differ_on_resume_and_the_experiment_may_not():
  """Resuming may switch the remat policy or scan unrolling (same params, same math, another
  program); a changed model or optimizer field is another experiment."""
  from damvla_jax import config as config_lib, train
  old = json.loads(json.dumps(config_lib.load_config("debug").to_dict()))
  fast = config_lib.load_config("debug", ["--config.model.remat=dots_attention_norms",
                                          "--config.model.scan_unroll=true",
                                          "--config.num_steps=9"])
  assert train.config_differences(old, json.loads(json.dumps(fast.to_dict()))) == []
  other = config_lib.load_config("debug", ["--config.model.scan_unroll=true",
                                           "--config.model.llm.depth=4", "--config.optim.lr=0.5"])
  assert train.config_differences(old, json.loads(json.dumps(other.to_dict()))) == [
      "model.llm.depth", "optim.lr"]


def test_nan_stops_before_checkpoint(tmp_path):
  """A huge lr (a real override) blows up the params; the run stops naming the step and the
  non-finite state is never checkpointed."""
  p = run_train(tmp_path, "--config.num_steps=6", "--config.checkpoint_every=1",
                "--config.optim.lr=1e38", devices=1, check=False)
  assert p.returncode != 0
  line = [l for l in p.stderr.splitlines() if "non-finite" in l or "NaN/Inf" in l]
  assert line, p.stderr[-3000:]
  bad = int(line[-1].split("step ")[1].split(":")[0])
  saved = sorted(int(s) for s in os.listdir(tmp_path / "checkpoints") if s.isdigit())
  assert bad not in saved and all(s < bad for s in saved), (bad, saved)
  assert all(r["step"] < bad for r in metrics(tmp_path))
  if saved:  # what was saved is finite
    from damvla_jax import checkpoints
    params = checkpoints.load_inference_params(tmp_path)
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(params))


def test_finetune_init_from_with_freeze(two_step_run, tmp_path):
  """--config.init_from loads a checkpoint's params (no optimizer), freeze regex keeps the
  vision towers bit-identical while the rest trains."""
  p = run_train(tmp_path, f"--config.init_from={two_step_run}", "--config.optim.freeze=^vision/",
                "--config.num_steps=2", "--config.checkpoint_every=2", devices=1)
  assert "initialised params from" in p.stderr
  from damvla_jax import checkpoints, step as step_lib
  before = checkpoints.load_inference_params(two_step_run)
  after = checkpoints.load_inference_params(tmp_path)
  flat_b = {step_lib.path_str(k): v for k, v in jax.tree_util.tree_flatten_with_path(before)[0]}
  flat_a = {step_lib.path_str(k): v for k, v in jax.tree_util.tree_flatten_with_path(after)[0]}
  frozen = [k for k in flat_a if k.startswith("vision/")]
  trained = [k for k in flat_a if not k.startswith("vision/")]
  assert frozen and trained
  assert all(np.array_equal(flat_a[k], flat_b[k]) for k in frozen)
  assert sum(not np.array_equal(flat_a[k], flat_b[k]) for k in trained) > len(trained) // 2


def test_init_from_missing_dir_is_clear(tmp_path):
  """A bad --config.init_from names the directory."""
  p = run_train(tmp_path / "wd", f"--config.init_from={tmp_path / 'nope'}", "--config.num_steps=1",
                devices=1, check=False)
  last = [l for l in p.stderr.splitlines() if l.strip()][-1]
  assert p.returncode != 0 and "nope" in last, p.stderr[-2000:]


def test_eval_hook_logs_skip_line():
  """eval_every > 0 without a usable MJX evaluation logs one clear line and training goes on."""
  import importlib.util
  from damvla_jax import config as config_lib, train
  lines = []
  class Log:
    info = staticmethod(lines.append)
  config = config_lib.load_config("debug", ["--config.eval_every=5", "--config.data.name=synthetic"])
  assert train.make_evaluator(config, None, "", Log) is None
  assert len(lines) == 1 and "in-loop validation skipped" in lines[0]
  if importlib.util.find_spec("damvla_jax.evaluate") is not None:
    assert "no tokenizer" in lines[0]
  config = config_lib.load_config("debug")  # eval_every=0: off, silently
  assert train.make_evaluator(config, None, "", Log) is None and len(lines) == 1


def test_finetune_config_is_the_paper_recipe():
  """configs/finetune.py: SPEC §1.8 hyper-parameters, full fine-tuning, user's RLDS data."""
  from damvla_jax import config as config_lib
  c = config_lib.load_config("finetune", ["--config.init_from=/ckpt", "--config.data.data_dir=/data"])
  assert (c.optim.lr, c.optim.weight_decay, c.optim.grad_clip, c.batch_size) == (2e-5, 0.0, 1.0, 256)
  assert c.optim.freeze == "" and c.init_from == "/ckpt" and c.model.dtype == "bfloat16"


def test_resume_real_bridge_pipeline(oxe_debug_dir, tmp_path):
  """The same resume equality through the Grain pipeline on the real Bridge shard: the
  iterator state in the checkpoint brings back the exact batch sequence (window shuffle,
  augmentation RNG and all). Same shapes as the synthetic runs: the compile is shared."""
  real = ["--config.data.name=bridge", f"--config.data.data_dir={oxe_debug_dir}",
          "--config.data.shuffle_buffer=16", f"--config.data.cache_dir={tmp_path / 'cache'}"]
  straight, resumed = tmp_path / "straight", tmp_path / "resumed"
  run_train(straight, *real, "--config.num_steps=4", "--config.checkpoint_every=4")
  run_train(resumed, *real, "--config.num_steps=2", "--config.checkpoint_every=2")
  p = run_train(resumed, *real, "--config.num_steps=4", "--config.checkpoint_every=4")
  assert "/checkpoints/2 " in p.stderr
  a, b = losses(straight), losses(resumed)
  assert sorted(a) == [1, 2, 3, 4] and a == b
  assets = checkpoints_assets(resumed)
  assert "bridge_dataset" in assets["dataset_statistics"] and assets["tokenizer"]


def checkpoints_assets(workdir):
  from damvla_jax import checkpoints
  return checkpoints.load_assets(workdir)


def test_a_workdir_written_before_fields_were_removed_resumes(tmp_path):
  """config.json of a run from before REMOVED_KEYS went (lowering switches now fixed or
  automatic) is not "another experiment"."""
  from damvla_jax import config as config_lib, train
  config = config_lib.load_config("debug")
  old = json.loads(json.dumps(config.to_dict()))
  old["model"].update(kernel_shadow=False, cast_kernels_once=False, routed_head="cond")
  old["model"]["llm"].update(matmul="", prune_tail="slice", scan_unroll=False)
  (tmp_path / "config.json").write_text(json.dumps(old))
  assert train.check_workdir(str(tmp_path), config, overwrite=False) is False
  train.record_config(str(tmp_path), config)
  assert "kernel_shadow" not in json.loads((tmp_path / "config.json").read_text())["model"]


def test_a_rejected_start_leaves_nothing_that_blocks_its_retry(tmp_path):
  """batch_size=7 on 8 devices is refused before anything is written; the corrected command
  then runs in the same workdir. A moved dataset (data.data_dir) is not another experiment."""
  from damvla_jax import config as config_lib, train
  wd = tmp_path / "wd"
  p = run_train(wd, "--config.batch_size=7", "--config.num_steps=1", check=False)
  assert p.returncode != 0 and "batch_size=7" in p.stderr, p.stderr[-2000:]
  assert not (wd / "config.json").exists()
  fixed = config_lib.load_config("debug", ["--config.data.name=synthetic", "--config.log_every=1",
                                           "--config.batch_size=8", "--config.num_steps=1"])
  assert train.check_workdir(str(wd), fixed, overwrite=False) is False
  train.record_config(str(wd), fixed)
  moved = config_lib.load_config("debug", ["--config.data.name=synthetic", "--config.log_every=1",
                                           "--config.batch_size=8", "--config.num_steps=5",
                                           "--config.data.data_dir=/elsewhere",
                                           "--config.data.cache_dir=/elsewhere/cache"])
  assert train.check_workdir(str(wd), moved, overwrite=False) is False
  other = config_lib.load_config("debug", ["--config.batch_size=16"])
  with pytest.raises(train.WorkdirConflict, match="batch_size.*--overwrite to DELETE"):
    train.check_workdir(str(wd), other, overwrite=False)


@pytest.mark.parametrize("override,key", [
    ("--config.checkpoint_every=0", "checkpoint_every"), ("--config.num_step=3", "num_steps")])
def test_bad_config_values_are_one_line_before_any_work(tmp_path, override, key):
  """The command exits 2 with one line naming the key, before the workdir exists."""
  wd = tmp_path / "wd"
  p = run_train(wd, override, check=False, timeout=120)
  lines = [l for l in p.stderr.splitlines() if l.strip()]
  assert p.returncode == 2 and len(lines) == 1, p.stderr[-2000:]
  assert lines[0].startswith("damvla_jax.train: error:") and key in lines[0], lines
  assert not wd.exists()


@pytest.mark.parametrize("override,message", [
    ("log_every=0", "config.log_every=0: expected an int >= 1"),
    ("num_steps=-1", "config.num_steps=-1: expected an int >= 1"),
    ("batch_size=0", "config.batch_size=0: expected an int >= 1"),
    ("optim.lr=nan", "config.optim.lr=nan: expected a finite learning rate"),
    ("optim.lr=inf", "config.optim.lr=inf: expected a finite learning rate"),
    ("weights.gamma=0", "config.weights.gamma=0.0: expected a decay in (0, 1]"),
    ("model.projector_hidden=wide", "--config.model.projector_hidden: expected comma-separated ints"),
    ("model.image_size=100", "config.model.image_size=100: expected a multiple of model.dino.patch_size")])
def test_config_values_are_checked_when_loaded(override, message):
  from damvla_jax import config as config_lib
  with pytest.raises(ValueError) as e:
    config_lib.load_config("debug", [f"--config.{override}"])
  assert str(e.value).startswith(message), str(e.value)


def test_a_rerun_compiles_nothing_through_the_persistent_cache(tmp_path):
  """The train command turns JAX's persistent compilation cache on (DAMVLA_COMPILE_CACHE): a
  second run of the same config in a fresh workdir adds no cache entry, every program loads."""
  import subprocess
  from train_harness import REPO, env, train_cmd
  cache = tmp_path / "cache"
  e = {k: v for k, v in env(devices=1).items() if not k.startswith("JAX_PERSISTENT_CACHE")
       and k != "JAX_COMPILATION_CACHE_DIR"}
  e["DAMVLA_COMPILE_CACHE"] = str(cache)
  entries = lambda: sorted(p.name for p in cache.iterdir())
  for i in range(2):
    p = subprocess.run(train_cmd(tmp_path / f"wd{i}", "--config.num_steps=1"), cwd=REPO, env=e,
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    if i == 0:
      first = entries()
      assert first, "the first run wrote no cache entry"
  assert entries() == first
