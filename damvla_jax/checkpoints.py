"""Orbax checkpoints as separate items (openpi's layout), so a policy loads without the optimizer.

  WORKDIR/checkpoints/<step>/
    state/    the TrainState (step, params, optimizer state; a LoRA run's frozen base is not
              stored: its config's init_from names it)                 -> resume
    params/   the params a policy runs (fp32, state.params' tree; their EMA -> inference / init_from
              when optim.ema_decay > 0; a LoRA run's: adapters and the fully trained params,
              merged with the base at load, damvla_jax.lora.load_merged)
    assets/   config.json (resolved config), dataset_statistics.json,
              tokenizer.model (when config.data.tokenizer names a file) -> policy / serving
    data/     process_<i>-of-<n>.json: each process's data-iterator state -> exact resume
    _CHECKPOINT_METADATA

Saves are asynchronous (device -> host copy blocks, the write runs in the background) and
atomic: orbax writes `<step>.orbax-checkpoint-tmp-*` and renames it once every item is
committed, so a save killed half way is never listed by `all_steps()` and is deleted on the
next start. `keep` is keep-last-K. `load_inference_params` / `load_assets` are the entry
points for the inference side.
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import dataclasses
import json
import logging
import os
from typing import Any, Mapping

import jax
import numpy as np
import orbax.checkpoint as ocp
from etils import epath

STATE, PARAMS, ASSETS, DATA = "state", "params", "assets", "data"
ITEMS = (STATE, PARAMS, ASSETS, DATA)
CONFIG_FILE, STATS_FILE, TOKENIZER_FILE = "config.json", "dataset_statistics.json", "tokenizer.model"


# ----------------------------------------------------------------------------------------
# Two small item handlers: a directory of files (assets), per-process JSON (data state).
# ----------------------------------------------------------------------------------------
class FilesHandler(ocp.AsyncCheckpointHandler):
  """An item that is a few named files (bytes), written by the primary process."""

  async def _write(self, directory: epath.Path, files: Mapping[str, bytes]):
    if jax.process_index() == 0:
      directory.mkdir(parents=True, exist_ok=True)
      for name, data in files.items():
        (directory / name).write_bytes(data)

  async def async_save(self, directory: epath.Path, args: "FilesSave"):
    return [ocp.future.CommitFutureAwaitingContractedSignals(
        self._write(directory, dict(args.files)), name="files_save")]

  def save(self, directory: epath.Path, args: "FilesSave"):
    asyncio.run(self._write(directory, dict(args.files)))

  def restore(self, directory: epath.Path, args: "FilesRestore | None" = None) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(directory.iterdir()) if p.is_file()}


@ocp.args.register_with_handler(FilesHandler, for_save=True)
@dataclasses.dataclass
class FilesSave(ocp.args.CheckpointArgs):
  files: Mapping[str, bytes]


@ocp.args.register_with_handler(FilesHandler, for_restore=True)
@dataclasses.dataclass
class FilesRestore(ocp.args.CheckpointArgs):
  pass


def _process_file() -> str:
  return f"process_{jax.process_index()}-of-{jax.process_count()}.json"


class ProcessJsonHandler(ocp.AsyncCheckpointHandler):
  """Each process writes its own JSON file (its data iterator's state) and restores its own."""

  async def _write(self, directory: epath.Path, text: str):
    directory.mkdir(parents=True, exist_ok=True)
    (directory / _process_file()).write_text(text)

  async def async_save(self, directory: epath.Path, args: "ProcessJsonSave"):
    return [ocp.future.CommitFutureAwaitingContractedSignals(
        self._write(directory, json.dumps(_encode(args.state))), name="process_json_save")]

  def save(self, directory: epath.Path, args: "ProcessJsonSave"):
    asyncio.run(self._write(directory, json.dumps(_encode(args.state))))

  def restore(self, directory: epath.Path, args: "ProcessJsonRestore | None" = None) -> Any:
    path = directory / _process_file()
    if not path.exists():
      have = sorted(p.name for p in directory.iterdir())
      raise FileNotFoundError(f"{path}: no data-iterator state for this process; the checkpoint "
                              f"has {have} (was it written with another number of processes?)")
    return _decode(json.loads(path.read_text()))


@ocp.args.register_with_handler(ProcessJsonHandler, for_save=True)
@dataclasses.dataclass
class ProcessJsonSave(ocp.args.CheckpointArgs):
  state: Any


@ocp.args.register_with_handler(ProcessJsonHandler, for_restore=True)
@dataclasses.dataclass
class ProcessJsonRestore(ocp.args.CheckpointArgs):
  pass


def _encode(x):
  """JSON-safe form of an iterator state (Grain's DataLoader gives bytes, DatasetIterator dicts)."""
  if isinstance(x, bytes):
    return {"__bytes_b64__": base64.b64encode(x).decode()}
  if isinstance(x, dict):
    return {str(k): _encode(v) for k, v in x.items()}
  if isinstance(x, (list, tuple)):
    return [_encode(v) for v in x]
  if isinstance(x, np.generic):
    return x.item()
  return x


def _decode(x):
  if isinstance(x, dict):
    if set(x) == {"__bytes_b64__"}:
      return base64.b64decode(x["__bytes_b64__"])
    return {k: _decode(v) for k, v in x.items()}
  if isinstance(x, list):
    return [_decode(v) for v in x]
  return x


# ----------------------------------------------------------------------------------------
# The manager used by train.py.
# ----------------------------------------------------------------------------------------
def checkpoint_dir(workdir: str) -> str:
  return os.path.join(os.path.abspath(os.path.expanduser(workdir)), "checkpoints")


def make_assets(config_dict: dict, dataset_statistics: dict | None, tokenizer_path: str = "") -> dict[str, bytes]:
  """The files of the `assets` item. A tokenizer path that does not exist is an error."""
  files = {CONFIG_FILE: json.dumps(config_dict, indent=2, sort_keys=True).encode()}
  if dataset_statistics is not None:
    files[STATS_FILE] = json.dumps(dataset_statistics, indent=2, sort_keys=True).encode()
  if tokenizer_path:
    path = os.path.expanduser(tokenizer_path)
    if not os.path.isfile(path):
      raise FileNotFoundError(f"config.data.tokenizer={tokenizer_path!r}: no such file")
    with open(path, "rb") as f:
      files[TOKENIZER_FILE] = f.read()
  return files


def check_shapes(stored, abstract, where: str) -> None:
  """Raises ValueError naming the first leaf whose stored shape differs from the expected one
  (stored: orbax item metadata; abstract: ShapeDtypeStructs); a stored tree without that leaf
  is left to the restore to report."""
  from damvla_jax.tree_paths import path_str
  if stored is None:
    return
  key = lambda p: path_str(p).replace("[", "").replace("]", "")  # metadata spells indices [i]
  have = {key(p): tuple(m.shape) for p, m in jax.tree_util.tree_leaves_with_path(stored)
          if hasattr(m, "shape")}
  for p, a in jax.tree_util.tree_leaves_with_path(abstract):
    k = key(p)
    if hasattr(a, "shape") and k in have and have[k] != tuple(a.shape):
      raise ValueError(f"{where}: {k} has shape {have[k]} in the checkpoint, the configured model "
                       f"expects {tuple(a.shape)} (was it written with another model config?)")


def abstract_with_shardings(abstract_tree, shardings):
  """ShapeDtypeStructs carrying the target shardings: restore lands directly on the mesh."""
  # Shardings lead: where they hold one sharding for an empty subtree (optax.MaskedNode of
  # frozen params), the abstract subtree is kept as it is.
  return jax.tree.map(
      lambda s, x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s) if hasattr(x, "shape") else x,
      shardings, abstract_tree)


class Checkpointer:
  """Async, keep-last-K saves of (state, params, assets, data); restore of state + data."""

  def __init__(self, workdir: str, *, keep: int, async_save: bool = True):
    self.directory = checkpoint_dir(workdir)
    options = ocp.CheckpointManagerOptions(
        max_to_keep=keep if keep > 0 else None, create=True, cleanup_tmp_directories=True,
        enable_async_checkpointing=async_save)
    self.manager = ocp.CheckpointManager(self.directory, item_names=ITEMS, options=options)

  def latest_step(self) -> int | None:
    return self.manager.latest_step()

  def all_steps(self) -> list[int]:
    return list(self.manager.all_steps())

  def save(self, step: int, state, *, data_state: Any, assets: Mapping[str, bytes]) -> None:
    """Starts an async save of step `step`; returns once device arrays are copied off device."""
    self.manager.save(step, args=ocp.args.Composite(**{
        STATE: ocp.args.StandardSave(state.stored),
        PARAMS: ocp.args.StandardSave(state.eval_params),
        ASSETS: FilesSave(assets),
        DATA: ProcessJsonSave(data_state),
    }), force=True)

  def restore(self, step: int, abstract_state):
    """(state, data_state) of `step`, `abstract_state` = ShapeDtypeStructs with shardings (its
    `stored` part is read: a LoRA state comes back without its frozen base). A stored array
    whose shape differs from the model's is an error naming it and both shapes."""
    abstract_state = abstract_state.stored
    item = os.path.join(self.directory, str(step), STATE)
    meta = ocp.StandardCheckpointer().metadata(item)
    check_shapes(getattr(meta, "item_metadata", meta), abstract_state, item)
    out = self.manager.restore(step, args=ocp.args.Composite(**{
        STATE: ocp.args.StandardRestore(abstract_state),
        DATA: ProcessJsonRestore(),
    }))
    return out[STATE], out[DATA]

  def wait(self) -> None:
    self.manager.wait_until_finished()

  def close(self) -> None:
    self.manager.wait_until_finished()
    self.manager.close()


# ----------------------------------------------------------------------------------------
# For the inference side: params and assets without the optimizer.
# ----------------------------------------------------------------------------------------
def _resolve(path: str, step: int | None) -> tuple[str, int]:
  """Accepts WORKDIR, WORKDIR/checkpoints or WORKDIR/checkpoints/<step>; returns (ckpt dir, step)."""
  path = os.path.abspath(os.path.expanduser(path))
  base = os.path.basename(path.rstrip("/"))
  if base.isdigit() and os.path.isdir(os.path.join(path, PARAMS)):
    return os.path.dirname(path), int(base)
  if os.path.isdir(os.path.join(path, "checkpoints")):
    path = os.path.join(path, "checkpoints")
  if not os.path.isdir(path):
    raise FileNotFoundError(f"{path}: not a damvla-jax workdir or checkpoint directory")
  steps = sorted(int(d) for d in os.listdir(path)
                 if d.isdigit() and os.path.exists(os.path.join(path, d, "_CHECKPOINT_METADATA")))
  if not steps:
    raise FileNotFoundError(f"{path}: no complete checkpoint (expected <step>/params/ inside)")
  if step is None:
    return path, steps[-1]
  if step not in steps:
    raise FileNotFoundError(f"{path}: no checkpoint for step {step}; have {steps}")
  return path, step


def is_checkpoint(path: str) -> bool:
  try:
    _resolve(path, None)
    return True
  except FileNotFoundError:
    return False


@contextlib.contextmanager
def _quiet_absl():
  """Orbax's warnings about a read-only manager (it never saves, creates nothing, and leaves
  the items it was not asked for) off while a policy reads a checkpoint; errors still show."""
  logger = logging.getLogger("absl")
  level = logger.level
  logger.setLevel(logging.ERROR)
  try:
    yield
  finally:
    logger.setLevel(level)


def stored_replicas(path: str, *, step: int | None = None) -> int:
  """How many replicas (config.replicas: runs trained side by side) a checkpoint holds."""
  return int(load_assets(path, step=step)["config"].get("replicas", 1))


def load_inference_params(path: str, *, step: int | None = None, abstract_params=None,
                          replica: int | None = None):
  """The `params` item of the latest (or given) checkpoint; no optimizer state is read.

  Args:
    path: WORKDIR, WORKDIR/checkpoints or WORKDIR/checkpoints/<step>.
    abstract_params: optional tree of ShapeDtypeStructs with shardings to restore onto (one
      run's); by default every array lands on the first local device.
    replica: of a checkpoint of several replicas (config.replicas), the one to load (default
      0); must be None or 0 for a checkpoint of one run.
  """
  directory, step = _resolve(path, step)
  replicas = stored_replicas(path, step=step)
  r = 0 if replica is None else int(replica)
  if not 0 <= r < replicas:
    raise ValueError(f"{path}: replica {r} asked for, but the checkpoint holds "
                     f"{replicas} run{'s' if replicas > 1 else ''} (replicas 0..{replicas - 1})")
  with _quiet_absl(), ocp.CheckpointManager(directory, item_names=(PARAMS,),
                                            options=ocp.CheckpointManagerOptions(read_only=True)) as mgr:
    target = abstract_params
    if abstract_params is None or replicas > 1:
      meta = mgr.item_metadata(step)[PARAMS]
      dev = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
      target = jax.tree.map(lambda m: jax.ShapeDtypeStruct(tuple(m.shape), m.dtype, sharding=dev), meta)
    params = mgr.restore(step, args=ocp.args.Composite(**{
        PARAMS: ocp.args.StandardRestore(target)}))[PARAMS]
  if replicas == 1:
    return params
  params = jax.tree.map(lambda x: x[r], params)
  if abstract_params is not None:
    check_shapes(jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), params),
                 abstract_params, f"{path} (replica {r})")
    place = lambda x, a: x.astype(a.dtype) if getattr(a, "sharding", None) is None else (
        jax.device_put(x.astype(a.dtype), a.sharding))
    params = jax.tree.map(place, params, abstract_params)
  return params


def load_assets(path: str, *, step: int | None = None) -> dict[str, Any]:
  """{"config": dict, "dataset_statistics": dict | None, "tokenizer": bytes | None, "step": int}."""
  directory, step = _resolve(path, step)
  adir = os.path.join(directory, str(step), ASSETS)
  def read(name):
    p = os.path.join(adir, name)
    if not os.path.exists(p):
      return None
    with open(p, "rb") as f:
      return f.read()
  cfg = read(CONFIG_FILE)
  if cfg is None:
    raise FileNotFoundError(f"{adir}/{CONFIG_FILE}: missing; not a damvla-jax checkpoint")
  stats = read(STATS_FILE)
  return {"config": json.loads(cfg), "dataset_statistics": None if stats is None else json.loads(stats),
          "tokenizer": read(TOKENIZER_FILE), "step": step}
