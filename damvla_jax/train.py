"""Trains DAM-VLA (SPEC §1.8): `python -m damvla_jax.train --config=NAME --workdir=DIR [--config.k=v]`.

Read top to bottom: mesh -> data -> model -> shardings -> step -> checkpoint -> loop.
Re-running the same command resumes from the latest checkpoint (data iterator included).
Multi-host: started by SLURM / Open MPI / a TPU pod, or with --coordinator=HOST:PORT
--num-processes=N --process-id=I (see launch/ and docs/training.md).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import sys
import time
from typing import Sequence

import numpy as np

import jax
import jax.numpy as jnp
from jax.experimental import multihost_utils

from damvla_jax import checkpoints as ckpt_lib
from damvla_jax import config as config_lib
from damvla_jax import compile_cache, distributed, fileio, logging_utils, sharding
from damvla_jax import step as step_lib
from damvla_jax.convert.store import load_init_params

# Fields that may change between runs in one workdir (loop length, logging, the mesh layout:
# orbax restores onto any mesh; where the data and caches live; how the same params and math
# are lowered: remat policy and scan unrolling, docs/training.md "Speed on one GPU"). Anything else differing means
# "another experiment".
MAY_DIFFER = ("num_steps", "log_every", "checkpoint_every", "keep_checkpoints", "eval_every",
              "eval_final", "eval_episodes", "eval_max_steps", "mesh", "data.num_workers", "init_from",
              "data.data_dir", "data.cache_dir", "model.remat", "model.scan_unroll")


STOP_CHECK_EVERY = 10  # steps between looks at the clock (train(stop_at=...))


def _agree(flag: bool) -> bool:
  """True on every process if it is True on process 0 (one decision for all)."""
  if jax.process_count() == 1:
    return flag
  return bool(multihost_utils.broadcast_one_to_all(np.asarray(flag)))


class NonFiniteError(FloatingPointError):
  """The loss or gradients became NaN/Inf; raised before that state is checkpointed."""


class WorkdirConflict(RuntimeError):
  """The workdir was written by a different config and --overwrite was not given."""


def parse_args(argv: Sequence[str]):
  name, overrides, rest = config_lib.split_argv(argv)
  p = argparse.ArgumentParser(prog="python -m damvla_jax.train",
                              description="Train DAM-VLA (or resume: the same command again).")
  config_lib.add_config_argument(p)
  p.add_argument("--workdir", required=True, help="checkpoints, metrics.jsonl, tensorboard/")
  p.add_argument("--overwrite", action="store_true",
                 help="if the workdir holds a run of another config, DELETE its checkpoints, "
                      "metrics and TensorBoard logs and start over")
  p.add_argument("--coordinator", default=None, help="HOST:PORT of process 0 (multi-host fallback)")
  p.add_argument("--num-processes", type=int, default=None)
  p.add_argument("--process-id", type=int, default=None)
  p.add_argument("--max-seconds", type=float, default=None,
                 help="stop after this many seconds of the loop, checkpointing first (re-run to "
                      "resume): for preemptible or time-limited jobs")
  args = p.parse_args(rest)
  if name is None:
    p.error(f"--config=NAME is required; available: {', '.join(config_lib.available_configs())}")
  return name, overrides, args


def main(argv: Sequence[str] | None = None) -> None:
  name, overrides, args = parse_args(sys.argv[1:] if argv is None else argv)
  distributed.initialize(args.coordinator, args.num_processes, args.process_id)
  compile_cache.enable()
  config = config_lib.load_config_for_cli("damvla_jax.train", name, overrides)
  try:
    stop_at = None if args.max_seconds is None else time.time() + args.max_seconds
    train(config, args.workdir, overwrite=args.overwrite, stop_at=stop_at)
  except (NonFiniteError, WorkdirConflict) as e:
    raise SystemExit(f"damvla_jax.train: {e}") from None


def train(config, workdir: str, *, overwrite: bool = False, stop_at: float | None = None) -> dict:
  """Runs (or resumes) training; returns the last step's metrics, with "step" (the last step
  run) and "finished" (False when stopped at the wall-clock time `stop_at`, time.time()'s
  clock, after checkpointing: running it again resumes there)."""
  workdir = os.path.abspath(os.path.expanduser(workdir))
  is_main = jax.process_index() == 0
  config_lib.validate(config)
  # Checked now, config.json written once the mesh, data, model and initial state have been
  # accepted, so a rejected start leaves nothing that blocks its corrected retry.
  replaces_run = check_workdir(workdir, config, overwrite=overwrite)

  # ======================================================================================
  # Mesh: axes (data, fsdp, tensor) over every device of every process.
  # ======================================================================================
  mesh = sharding.make_mesh(config.mesh)
  batch_sharding = sharding.batch_sharding(mesh)
  n_batch_shards = mesh.shape["data"] * mesh.shape["fsdp"]
  if config.batch_size % n_batch_shards or config.batch_size % jax.process_count():
    raise ValueError(f"config.batch_size={config.batch_size} must divide by data*fsdp="
                     f"{n_batch_shards} and by the {jax.process_count()} processes")

  # ======================================================================================
  # Data: each process produces its own rows of the global batch (numpy), then
  # make_array_from_process_local_data assembles the global jax.Array.
  # ======================================================================================
  data_iter, dataset_statistics, tokenizer_file = make_data(config, batch_sharding)
  global_shape = lambda v: (config.batch_size,) + v.shape[1:]
  put_batch = lambda b: {k: jax.make_array_from_process_local_data(batch_sharding, v, global_shape(v))
                         for k, v in b.items()}

  # ======================================================================================
  # Model, shardings and the train step: all in step.Trainer (eval_shape -> logical specs ->
  # NamedShardings; train_step jitted with in/out shardings, state donated).
  # ======================================================================================
  trainer = step_lib.Trainer(config, mesh)
  abstract_state = ckpt_lib.abstract_with_shardings(trainer.abstract_state, trainer.state_shardings)
  all_finite = jax.jit(lambda t: jnp.all(jnp.asarray([jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(t)])),
                       out_shardings=sharding.replicated(mesh))

  # ======================================================================================
  # Checkpoint: resume from the latest complete one, else init (or --config.init_from).
  # ======================================================================================
  if is_main and replaces_run:
    delete_run(workdir)
  if jax.process_count() > 1:
    multihost_utils.sync_global_devices("damvla_jax.train: workdir ready")
  ckpt = ckpt_lib.Checkpointer(workdir, keep=config.keep_checkpoints)
  assets = ckpt_lib.make_assets(config.to_dict(), dataset_statistics, tokenizer_file)
  start = ckpt.latest_step()
  log = logging_utils.MetricsLogger(workdir, num_steps=config.num_steps, start_step=start or 0,
                                    enabled=is_main)
  log.info(f"damvla_jax.train: config={config.name} workdir={workdir} mesh={dict(mesh.shape)} "
           f"{distributed.describe()}")
  if start is not None:
    state, data_state = restore_state(ckpt, start, trainer, abstract_state)
    if trainer.lora:  # checkpoints hold what trains: the frozen base is read again
      state = trainer.with_frozen(state, init_params(config, trainer, abstract_state)
                                  if config.init_from else None)
    data_iter.set_state(data_state)
    log.info(f"resumed from {ckpt.directory}/{start} (data iterator at {_short(data_state)})")
  elif config.init_from:
    state = trainer.init_from_params(init_params(config, trainer, abstract_state))
    log.info(f"initialised params from {config.init_from}; optimizer state fresh")
  else:
    state = trainer.init(step_lib.seed_keys(config))
  if is_main:
    record_config(workdir, config)
  start = start or 0
  runs = f" per run x {trainer.replicas} replicas (seeds {config.seed}..{config.seed + trainer.replicas - 1})"
  frozen = (f" trained ({trainer.adapted}), {step_lib.count_params(state.frozen):,} frozen"
            if trainer.lora else "")
  log.info(f"params: {step_lib.count_params(state.params) // trainer.replicas:,}{frozen}"
           f"{runs if trainer.replicas > 1 else ''}; training steps {start + 1}..{config.num_steps}")
  evaluator = make_evaluator(config, dataset_statistics, tokenizer_file, log)

  # ======================================================================================
  # Loop.
  # ======================================================================================
  host = lambda x: np.asarray(x.addressable_data(0))  # replicated scalars, any process
  speed = logging_utils.Throughput(config.batch_size)
  last = {}
  # On CPU every step's result is waited for (ENV-NOTES trap 1: XLA:CPU aborts when many
  # steps are in flight); on accelerators only logging / eval / checkpoint steps read the
  # metrics, so the host queues steps ahead of the device. Non-finite values are caught at
  # the next step that reads them, and parameters are checked before every save.
  sync_every_step = jax.default_backend() == "cpu"
  if start < config.num_steps:
    log.info(compile_cache.first_compile_note("the train step"))
  finished, step = True, start
  try:
    for step in range(start + 1, config.num_steps + 1):
      state, metrics = trainer.train_step(state, put_batch(next(data_iter)))
      speed.tick()
      log.advance()
      # Every process must agree to stop at the same step (they all save it).
      out_of_time = stop_at is not None and step % STOP_CHECK_EVERY == 0 and _agree(time.time() >= stop_at)
      is_log = (step % config.log_every == 0 or step == config.num_steps or step == start + 1
                or out_of_time)
      is_eval = bool(config.eval_every) and step % config.eval_every == 0
      is_save = step % config.checkpoint_every == 0 or step == config.num_steps or out_of_time
      if not (sync_every_step or is_log or is_eval or is_save):
        continue
      last = {k: float(host(v)) for k, v in metrics.items()}
      if not (math.isfinite(last["loss"]) and math.isfinite(last["grad_norm"])):
        raise NonFiniteError(
            f"step {step}: non-finite loss={last['loss']} grad_norm={last['grad_norm']}; stopped "
            f"before checkpointing this state (last checkpoint: step {ckpt.latest_step()})")
      if is_log:
        log.log(step, {**last, **speed.rate()})
      if is_eval and evaluator is not None:  # replica 0's policy where several train
        log.log(step, {f"eval/{k}": v for k, v in evaluator(trainer.policy_params(state), step).items()})
      if is_save:
        if not bool(host(all_finite((state.params, state.ema)))):
          raise NonFiniteError(f"step {step}: parameters contain NaN/Inf; not checkpointed "
                               f"(last checkpoint: step {ckpt.latest_step()})")
        ckpt.save(step, state, data_state=data_iter.get_state(), assets=assets)
      if out_of_time:
        finished = step == config.num_steps
        log.info(f"stopping at step {step} of {config.num_steps} (time limit); checkpointed, "
                 "re-run to resume")
        break
    final = None
    if finished and config.eval_final and evaluator is not None and step == config.num_steps:
      log.info(f"final evaluation: {config.eval_episodes} episodes per task")
      final = evaluator(trainer.policy_params(state), step, out=os.path.join(workdir, "eval", f"{step}.json"),
                        video_dir=os.path.join(workdir, "videos"))
      log.log(step, {f"eval/{k}": v for k, v in final.items()})
  finally:
    ckpt.close()  # waits for the in-flight async save
    log.close()
  if is_main and finished:
    print(summary(workdir, config, step, final), file=sys.stderr, flush=True)
  return {**last, "step": step, "finished": finished}


# ----------------------------------------------------------------------------------------
# Helpers (kept out of the main flow).
# ----------------------------------------------------------------------------------------
def _flat(d: dict, prefix: str = "") -> dict:
  out = {}
  for k, v in d.items():
    key = f"{prefix}{k}"
    if isinstance(v, dict):
      out.update(_flat(v, key + "."))
    else:
      out[key] = list(v) if isinstance(v, tuple) else v
  return out


def config_differences(old: dict, new: dict) -> list[str]:
  """Dotted keys whose values differ, ignoring MAY_DIFFER (but init_from in a LoRA run: it
  names the frozen base its checkpoints lack)."""
  a, b = _flat(old), _flat(new)
  lora = bool(b.get("lora.rank"))
  may = tuple(k for k in MAY_DIFFER if not (lora and k == "init_from"))
  keep = lambda k: not any(k == p or k.startswith(p + ".") for p in may)
  return sorted(k for k in set(a) | set(b) if keep(k) and a.get(k, "<absent>") != b.get(k, "<absent>"))


def check_workdir(workdir: str, config, *, overwrite: bool) -> bool:
  """Refuses a workdir that holds a run of another config (unless overwrite). Writes nothing;
  True when that run is to be deleted (delete_run)."""
  path = os.path.join(workdir, "config.json")
  if not os.path.exists(path):
    return False
  with open(path) as f:
    old = config_lib.drop_removed_keys(json.load(f))
  new = json.loads(json.dumps(config.to_dict()))
  diff = config_differences(old, new)
  if diff and not overwrite:
    shown = ", ".join(f"{k}: {_flat(old).get(k, '<absent>')!r} -> {_flat(new).get(k, '<absent>')!r}"
                      for k in diff[:8])
    raise WorkdirConflict(f"{workdir} holds a run of a different config ({shown}"
                          f"{', ...' if len(diff) > 8 else ''}). Use another --workdir, or pass "
                          "--overwrite to DELETE that run's checkpoints and logs and start over.")
  return bool(diff)


def delete_run(workdir: str) -> None:
  """Deletes the run check_workdir found (--overwrite): checkpoints, metrics, TensorBoard."""
  for name in ("checkpoints", "tensorboard"):
    shutil.rmtree(os.path.join(workdir, name), ignore_errors=True)
  for name in ("metrics.jsonl", "config.json"):
    if os.path.exists(os.path.join(workdir, name)):
      os.remove(os.path.join(workdir, name))


def record_config(workdir: str, config) -> None:
  """Writes this run's config.json, once everything before the loop has been accepted."""
  os.makedirs(workdir, exist_ok=True)
  fileio.atomic_write_json(os.path.join(workdir, "config.json"),
                           json.loads(json.dumps(config.to_dict())), indent=2, sort_keys=True)


def restore_state(ckpt, step: int, trainer, abstract_state):
  """(state, data_state) of checkpoint `step`. A low-precision run's state saved before the
  kernel shadow was automatic has none: it is restored without it and given the shadow of its
  params, which is what the update would have written (step.Trainer.with_kernel_shadow)."""
  try:
    return ckpt.restore(step, abstract_state)
  except (ValueError, KeyError, TypeError) as error:
    if not isinstance(abstract_state.opt_state, step_lib.KernelShadowState):
      raise
    legacy = abstract_state.replace(opt_state=abstract_state.opt_state.inner)
    try:
      state, data_state = ckpt.restore(step, legacy)
    except (ValueError, KeyError, TypeError):
      raise error from None
    return trainer.with_kernel_shadow(state), data_state


def local_rows(batch_sharding, batch_size: int) -> np.ndarray:
  """Global batch rows held by this process's devices (what it must feed), in order."""
  idx = batch_sharding.addressable_devices_indices_map((batch_size,))
  rows = sorted({r for sl in idx.values() for r in range(*sl[0].indices(batch_size))})
  return np.asarray(rows)


def make_data(config, batch_sharding):
  """(iterator of this process's numpy batches with get_state/set_state, dataset statistics,
  tokenizer file or "") for config.data.name: "synthetic", the embedded "mjx_widowx", or an
  OXE mixture / dataset."""
  if config.data.name == "synthetic":
    from damvla_jax.data import synthetic
    it = synthetic.SyntheticDataset(config, rows=local_rows(batch_sharding, config.batch_size),
                                    seed=config.seed)
    return it, it.statistics(), ""
  from damvla_jax.data import pipeline
  if config.data.name == "mjx_widowx":  # the embedded default: recorded once if missing
    from damvla_jax.sim import demos
    demos.ensure_for_config(config.data)
  handles = pipeline.open_datasets(config, config.data.split)
  tokenizer = pipeline.make_tokenizer(config, handles)
  it = pipeline.make_dataset(config, split=config.data.split, process_index=jax.process_index(),
                             process_count=jax.process_count(), seed=config.seed,
                             handles=handles, tokenizer=tokenizer)
  return it, pipeline.dataset_statistics(handles), str(tokenizer.path or "")


def init_params(config, trainer, abstract_state):
  """--config.init_from's params on the state's shardings; with replicas, each replica's
  (the leaves init_from lacks are initialised from that replica's seed)."""
  if trainer.replicas == 1:
    return load_init_params(config.init_from, trainer.abstract_base_params, config)
  runs = []
  for r in range(trainer.replicas):
    run_config = config.copy_and_resolve_references()
    with run_config.unlocked():
      run_config.seed, run_config.replicas = config.seed + r, 1
    runs.append(load_init_params(config.init_from, trainer.abstract_run_state.params, run_config))
  stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *runs)
  return jax.device_put(stacked, trainer.state_shardings.params)


def make_evaluator(config, dataset_statistics, tokenizer_file, log):
  """In-loop validation in the tabletop suite (damvla_jax.evaluate; physics on C MuJoCo when JAX
  runs on the CPU, MJX elsewhere), or None with one log line saying why."""
  if not (config.eval_every or config.eval_final):
    return None
  try:
    from damvla_jax import evaluate as eval_lib
    from damvla_jax.inference import policy as policy_lib
  except ImportError as e:
    log.info(f"in-loop validation skipped: the sim evaluation is not available yet ({e})")
    return None
  if not tokenizer_file:
    log.info("in-loop validation skipped: this data has no tokenizer to encode the sim's "
             f"instructions (data.name={config.data.name!r})")
    return None

  def run(params, step: int, out: str | None = None, video_dir: str | None = None) -> dict[str, float]:
    """Success rates of `params`' policy; `out`: also write the evaluate --out JSON there."""
    policy = policy_lib.Policy.from_params(config, params, dataset_statistics, tokenizer_file)
    res = eval_lib.evaluate(policy, "all", config.eval_episodes,
                            jax.random.fold_in(jax.random.key(config.seed + 1), step),
                            eval_lib.trained_image_size(config), config.eval_max_steps,
                            video_dir=video_dir)
    if out is not None:
      fileio.atomic_write_json(out, dict(res, policy=f"step {step}", step=step), indent=1)
    rates = {f"{name}/success": float(r["success"]) for name, r in res["tasks"].items()}
    return {"success": float(res["average"]), **rates}
  return run


def summary(workdir: str, config, step: int, final: dict | None) -> str:
  """What a finished run leaves and what to run next, for the person who started it."""
  lines = [f"damvla_jax.train: finished {step} steps of config {config.name!r}."]
  if final is not None:
    tasks = ", ".join(f"{k.split('/')[0]} {v:.2f}" for k, v in final.items() if k != "success")
    lines.append(f"  final policy, {config.eval_episodes} episodes per task: {tasks}; "
                 f"average success {final['success']:.2f}")
  have = lambda name: os.path.exists(os.path.join(workdir, name))
  lines.append(f"  {workdir}/")
  for name, what in (("checkpoints", "params/ (what a policy loads), state/ (resume), assets/"),
                     ("metrics.jsonl", "one JSON row per logged step"),
                     ("tensorboard", f"tensorboard --logdir {workdir}/tensorboard"),
                     ("eval", "the final evaluation (the evaluate --out schema)"),
                     ("videos", "one rollout per task and its router plot (<task>_router.svg)")):
    if have(name):
      lines.append(f"    {name + ('/' if os.path.isdir(os.path.join(workdir, name)) else ''):16s}{what}")
  lines += ["  next:",
            f"    python -m damvla_jax.evaluate --checkpoint={workdir} --episodes=24 "
            f"--out={workdir}/eval/more.json",
            f"    python -m damvla_jax.serve --checkpoint={workdir}",
            "    on a GPU, the study: python -m damvla_jax.research.study --config=sim_study "
            "--workdir=runs/study --pretrain-vision (docs/results.md)"]
  return "\n".join(lines)


def _short(x) -> str:
  s = json.dumps(x, default=str) if not isinstance(x, bytes) else f"<{len(x)} bytes>"
  return s if len(s) < 120 else s[:117] + "..."


if __name__ == "__main__":
  main()
