"""The converted-weights directory, `--config.init_from=DIR`: `DIR/params` (an orbax checkpoint
of the converted leaves, a partial params tree) and `DIR/convert.json` (what was converted,
from where, leaf shapes and dtypes).

`save_params` writes it atomically; `load_params` restores the stored leaves onto the model's
shapes and shardings and initialises every other leaf as the model's own init would
(`merge_params` lays a partial tree over a full one). Param paths are '/'-joined
(`flatten_tree` / `unflatten`).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import time
import uuid
from typing import Any

import numpy as np

from damvla_jax.convert.readers import ConversionError
from damvla_jax.tree_paths import path_str

CONVERT_JSON = "convert.json"
PARAMS_SUBDIR = "params"


def flatten_tree(tree) -> dict[str, Any]:
  import jax
  return {path_str(p): x for p, x in jax.tree_util.tree_leaves_with_path(tree)}


def unflatten(flat: dict[str, Any]) -> dict:
  out: dict = {}
  for k, v in flat.items():
    node = out
    parts = k.split("/")
    for p in parts[:-1]:
      node = node.setdefault(p, {})
    node[parts[-1]] = v
  return out


def _checkpointer(save_concurrent_gb: int = 2):
  import orbax.checkpoint as ocp
  return ocp.Checkpointer(ocp.StandardCheckpointHandler(save_concurrent_gb=save_concurrent_gb,
                                                        restore_concurrent_gb=save_concurrent_gb))


@contextlib.contextmanager
def atomic_dir(out_dir: str, overwrite: bool = False, tmp_dir: str | None = None):
  """Yields a temporary sibling folder of `out_dir` (or `tmp_dir`) to write into; when the
  block completes it is renamed to `out_dir` (replacing it with overwrite), on an error it is
  removed: `out_dir` is whole or absent."""
  out_dir = os.path.abspath(out_dir)
  if os.path.exists(out_dir) and not overwrite:
    raise FileExistsError(f"{out_dir} exists (pass overwrite=True / --overwrite)")
  tmp = tmp_dir or os.path.join(os.path.dirname(out_dir), f".{os.path.basename(out_dir)}.tmp-{uuid.uuid4().hex[:8]}")
  os.makedirs(tmp, exist_ok=True)
  try:
    yield tmp
    old = None
    if os.path.exists(out_dir):
      old = f"{tmp}.old"
      os.rename(out_dir, old)
    os.rename(tmp, out_dir)
    if old:
      shutil.rmtree(old, ignore_errors=True)
  except BaseException:
    shutil.rmtree(tmp, ignore_errors=True)
    raise


def save_params(flat: dict[str, np.ndarray], out_dir: str, info: dict | None = None,
                overwrite: bool = False, tmp_dir: str | None = None) -> str:
  """Writes `flat` as an orbax checkpoint OUT/params + OUT/convert.json, atomically: everything
  goes to a temporary sibling folder that is renamed to OUT only when complete."""
  import orbax.checkpoint as ocp
  with atomic_dir(out_dir, overwrite, tmp_dir) as tmp:
    ckptr = _checkpointer()
    ckptr.save(os.path.join(tmp, PARAMS_SUBDIR), args=ocp.args.StandardSave(unflatten(flat)))
    meta = dict(info or {})
    meta["leaves"] = {k: [list(v.shape), str(v.dtype)] for k, v in sorted(flat.items())}
    meta["created"] = time.strftime("%Y-%m-%dT%H:%M:%S")
    with open(os.path.join(tmp, CONVERT_JSON), "w") as f:
      json.dump(meta, f, indent=1, default=str)
    shutil.rmtree(os.path.join(tmp, "scratch"), ignore_errors=True)
  return os.path.abspath(out_dir)


def read_info(directory: str) -> dict:
  p = os.path.join(directory, CONVERT_JSON)
  if not os.path.exists(p):
    raise FileNotFoundError(f"{directory}: no {CONVERT_JSON}; not a directory written by "
                            "`python -m damvla_jax.convert`")
  with open(p) as f:
    return json.load(f)


def load_params(directory: str, abstract_params, shardings=None, *, partial: bool = False,
                config=None, seed: int = 0) -> dict:
  """Params for `--config.init_from=DIR`: the converted leaves of DIR restored onto the model's
  shapes, dtypes and shardings, and every leaf the checkpoint does not hold (router, reasoning
  token, DiT `vis_proj`, ...) freshly initialised exactly as the model's own init would.

  abstract_params: the model's params tree of jax.ShapeDtypeStruct (e.g.
    `Trainer.abstract_state.params`, with or without `.sharding` on the leaves);
  shardings: a matching tree of jax.sharding.Sharding (e.g. `Trainer.state_shardings.params`),
    else each leaf's own `.sharding`, else device 0;
  partial=True: return only the stored leaves (a nested dict; see `merge_params`);
  config: the model config for the fresh leaves (default: the one stored in DIR/convert.json);
  seed: the init seed for the fresh leaves.
  Returns a tree with the structure of `abstract_params`. A stored leaf the model lacks, or
  of another shape, is an error naming the leaf and both shapes.
  """
  import jax
  import orbax.checkpoint as ocp
  info = read_info(directory)
  flat_abs = flatten_tree(abstract_params)
  flat_sh = flatten_tree(shardings) if shardings is not None else {}
  default = jax.sharding.SingleDeviceSharding(jax.devices()[0])
  sharding_of = lambda path: flat_sh.get(path) or getattr(flat_abs[path], "sharding", None) or default
  target = {}
  for path, (shape, _) in info["leaves"].items():
    if path not in flat_abs:
      raise ConversionError(f"{directory}: stored leaf {path} {tuple(shape)} has no counterpart "
                            "in the configured model (was it converted for another config?)")
    a = flat_abs[path]
    if tuple(shape) != tuple(a.shape):
      raise ConversionError(f"{directory}: stored leaf {path} has shape {tuple(shape)}, the "
                            f"configured model expects {tuple(a.shape)}")
    target[path] = jax.ShapeDtypeStruct(tuple(a.shape), a.dtype, sharding=sharding_of(path))
  restored = _checkpointer().restore(os.path.join(directory, PARAMS_SUBDIR),
                                     args=ocp.args.StandardRestore(unflatten(target)))
  if partial:
    return restored
  flat = flatten_tree(restored)
  missing = sorted(k for k in flat_abs if k not in flat)
  if missing:
    flat.update(_fresh_leaves(config if config is not None else stored_config(info), missing,
                              flat_abs, sharding_of, seed))
  leaves = [flat[path_str(p)] for p, _ in jax.tree_util.tree_leaves_with_path(abstract_params)]
  return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(abstract_params), leaves)


def stored_config(info: dict):
  """The config a conversion was made for (base_config() updated with convert.json's copy)."""
  from damvla_jax import config as config_lib
  c = config_lib.base_config()
  def update(node, values):
    for k, v in values.items():
      if k not in node:
        continue
      if isinstance(node[k], config_lib.ConfigDict):
        update(node[k], v)
      else:
        node[k] = tuple(v) if isinstance(node[k], tuple) else v
  stored = info.get("config") or {}
  if "model" not in stored:
    raise ConversionError("convert.json holds no model config; pass config= to load_params")
  update(c.model, stored["model"])
  update(c.ablation, stored.get("ablation", {}))
  return c


def _fresh_leaves(config, paths: list[str], flat_abs: dict, sharding_of, seed: int) -> dict:
  """The model's own init of the named leaves only (XLA drops the rest of the init), placed on
  their shardings."""
  import jax
  from damvla_jax.model import params as params_lib
  shapes = flatten_tree(params_lib.abstract_params(config))
  for p in paths:
    if p not in shapes:
      raise ConversionError(f"the model built from the stored config has no leaf {p}")
  for p in paths:
    if tuple(shapes[p].shape) != tuple(flat_abs[p].shape):
      raise ConversionError(f"fresh init of {p} has shape {tuple(shapes[p].shape)}, the model "
                            f"expects {tuple(flat_abs[p].shape)}: pass the training config as "
                            "load_params(config=...)")
  model_init = params_lib.model_init(params_lib.checkpoint_model(config), config)

  def init(rng):
    flat = flatten_tree(model_init(rng))
    return {p: flat[p].astype(flat_abs[p].dtype) for p in paths}
  out_sh = {p: sharding_of(p) for p in paths}
  return jax.jit(init, out_shardings=out_sh)(jax.random.key(seed))


def merge_params(base, loaded: dict):
  """`base` (a full params tree) with every leaf present in `loaded` replaced."""
  if not isinstance(loaded, dict):
    return loaded
  if not isinstance(base, dict):
    raise ConversionError(f"cannot merge a subtree into leaf {type(base).__name__}")
  out = dict(base)
  for k, v in loaded.items():
    if k not in base:
      raise ConversionError(f"loaded params have {k!r}, which the model does not")
    out[k] = merge_params(base[k], v)
  return out


def load_init_params(path: str, abstract_params, config):
  """Params for --config.init_from=PATH: a damvla-jax checkpoint's params item, else converted
  weights (load_params: leaves the directory lacks get the model's own init from config.seed)."""
  from damvla_jax import checkpoints as ckpt_lib
  if ckpt_lib.is_checkpoint(path):
    return ckpt_lib.load_inference_params(path, abstract_params=abstract_params)
  return load_params(path, abstract_params, config=config, seed=config.seed)


def init_state_from(trainer, directory: str):
  """Trainer state for `--config.init_from=DIR`: converted leaves + fresh init of the rest,
  a new optimiser state (Trainer.init_from_params)."""
  params = load_params(directory, trainer.abstract_state.params, trainer.state_shardings.params,
                       config=trainer.config, seed=trainer.config.seed)
  return trainer.init_from_params(params)
