"""LoRA fine-tuning (config.lora): low-rank adapters on the LLM's projections, the base frozen.

  W_eff = W + (alpha / rank) A B     A = lora_a/kernel [*in, r] (random), B = lora_b/kernel [r, *out] (0)

The train program (`train_layout`) is the model with an adapter beside the `dense/kernel` of
every projection config.lora.targets matches (layers.Dense); the product runs as x W +
s (x A) B, so no full-size W_eff or weight gradient exists. Its params split three ways
(`split_params`):

  adapters  every lora_a / lora_b leaf                   train
  full      the params config.lora.train matches         train (heads, router, projector, the
                                                         reasoning and cognition tokens)
  frozen    everything else                              held once in model.dtype: no gradient,
                                                         no optimizer state, never checkpointed

A LoRA run's checkpoints hold what trains (adapters + full) and the config, whose init_from
names the base ("" = the seed's random init). `merge_lora` folds adapters into their kernels;
`load_merged` gives a LoRA checkpoint's ordinary params (what Policy.from_checkpoint runs);
`write_merged` (`python -m damvla_jax.lora --checkpoint=RUN --out=DIR`) stores them as an
ordinary checkpoint that needs no base.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import re
import sys
from typing import Callable, Sequence

import jax
import jax.numpy as jnp

from damvla_jax.model import damvla, params as params_lib
from damvla_jax.model.layout import Layout
from damvla_jax.tree_paths import path_str

ADAPTER_KEYS = ("lora_a", "lora_b")
# The kernels an adapter can sit beside: the attention and MLP projections of the LLM's and the
# vision towers' blocks (groups: tower, part, projection).
_PROJECTION = re.compile(r"^(?:llm|vision/(dino|siglip))/(?:.*/)?(attn|mlp)/(q|k|v|o|gate|up|down)/dense/kernel$")


def uses_lora(config) -> bool:
  return int(config.lora.rank) > 0


# ----------------------------------------------------------------------------------------
# The train program's layout.
# ----------------------------------------------------------------------------------------
def targets(config) -> tuple[str, ...]:
  """The projections config.lora.targets matches, as "TOWER/attn/q" ... names (Layout's
  lora_targets). The regex runs over the '/'-joined kernel paths of the checkpoint layout; a
  scanned stack's layers share one Block, so a match adapts that projection in every layer.
  Raises ValueError when it matches a param that is no block projection, or nothing."""
  pattern = re.compile(config.lora.targets)
  found = set()
  for path, _ in jax.tree_util.tree_leaves_with_path(params_lib.abstract_params(config)):
    p = path_str(path)
    if not pattern.search(p):
      continue
    m = _PROJECTION.match(p)
    if m is None:
      raise ValueError(f"config.lora.targets={config.lora.targets!r} matches {p}: adapters go on "
                       "the attn/{q,k,v,o} and mlp/{gate,up,down} kernels of the LLM and the "
                       "vision towers only")
    found.add(f"{m.group(1) or 'llm'}/{m.group(2)}/{m.group(3)}")
  if not found:
    raise ValueError(f"config.lora.targets={config.lora.targets!r} matches no projection kernel "
                     "(e.g. llm/layers/layers/block/attn/q/dense/kernel)")
  return tuple(sorted(found))


def train_layout(config, layout: Layout | None = None) -> Layout:
  """`layout` (default training's, Layout.of) with config.lora's adapters; unchanged when
  LoRA is off."""
  layout = layout or Layout.of(config.model)
  if not uses_lora(config):
    return layout
  return dataclasses.replace(layout, lora_targets=targets(config), lora_rank=int(config.lora.rank),
                             lora_alpha=float(config.lora.alpha))


# ----------------------------------------------------------------------------------------
# Partial param trees: nested dicts holding some of a tree's leaves.
# ----------------------------------------------------------------------------------------
def select(tree, keep: Callable[[str], bool], prefix: str = ""):
  """The partial tree of `tree`'s leaves (any non-dict value: arrays, boxed leaves) whose
  '/'-joined path `keep` accepts; subtrees left empty are dropped."""
  out = {}
  for k, v in tree.items():
    path = f"{prefix}{k}"
    if isinstance(v, dict):
      sub = select(v, keep, path + "/")
      if sub:
        out[k] = sub
    elif keep(path):
      out[k] = v
  return out


def combine(*trees):
  """One tree of disjoint partial trees (a leaf in two of them is an error)."""
  out: dict = {}
  for tree in trees:
    for k, v in tree.items():
      if k not in out:
        out[k] = v
      elif isinstance(out[k], dict) and isinstance(v, dict):
        out[k] = combine(out[k], v)
      else:
        raise ValueError(f"lora.combine: {k!r} is in two of the trees")
  return out


def is_adapter(path: str) -> bool:
  return any(k in ADAPTER_KEYS for k in path.split("/"))


def split_params(params, config):
  """(trained, frozen): the adapters and the params config.lora.train matches; the rest."""
  full = re.compile(config.lora.train)
  trains = lambda p: is_adapter(p) or full.search(p) is not None
  return select(params, trains), select(params, lambda p: not trains(p))


def split_adapters(tree):
  """(adapters, the rest) of a tree."""
  return select(tree, is_adapter), select(tree, lambda p: not is_adapter(p))


# ----------------------------------------------------------------------------------------
# Merging.
# ----------------------------------------------------------------------------------------
def fold(kernel, a, b, scale):
  """kernel [*lead, *in, *out] + scale * A B, in float32. A: [*lead, *in, r], B: [*lead, r,
  *out] (lead: a scanned stack's layers axis)."""
  n_lead = a.ndim + b.ndim - 2 - kernel.ndim
  lead = kernel.shape[:n_lead]
  r = a.shape[-1]
  delta = jnp.matmul(a.astype(jnp.float32).reshape(*lead, -1, r),
                     b.astype(jnp.float32).reshape(*lead, r, -1))
  return kernel.astype(jnp.float32) + scale * delta.reshape(kernel.shape)


_fold = jax.jit(fold)


def merge_lora(params, lora, config):
  """Ordinary params: `params` (the checkpoint layout, any dtype) with each adapter of `lora`
  (a tree of lora_a / lora_b subtrees at the projections, split_adapters) folded into the
  kernel beside it, W + (alpha / rank) A B in float32. Raises ValueError naming a path where
  `lora` and `params` disagree."""
  scale = float(config.lora.alpha) / int(config.lora.rank)

  def walk(p, l, path):
    if any(k in l for k in ADAPTER_KEYS):
      if set(l) != set(ADAPTER_KEYS) or not isinstance(p, dict) or "kernel" not in p.get("dense", {}):
        raise ValueError(f"merge_lora: {path} holds {sorted(l)}; expected lora_a and lora_b beside "
                         "a dense/kernel")
      kernel = _fold(p["dense"]["kernel"], l["lora_a"]["kernel"], l["lora_b"]["kernel"], scale)
      return {**p, "dense": {**p["dense"], "kernel": kernel}}
    missing = sorted(set(l) - set(p))
    if missing:
      raise ValueError(f"merge_lora: the params have no {missing} under '{path or '<root>'}'")
    return {k: walk(v, l[k], f"{path}/{k}".lstrip("/")) if k in l else v for k, v in p.items()}
  return walk(params, lora, "")


def merged_params(trained, frozen, config):
  """A LoRA run's ordinary params from its trained tree and its frozen base."""
  adapters, full = split_adapters(trained)
  return merge_lora(combine(frozen, full), adapters, config)


# ----------------------------------------------------------------------------------------
# The base and the checkpoints.
# ----------------------------------------------------------------------------------------
def random_frozen(config, key):
  """The frozen params of a LoRA run without init_from: the seed's random init of the train
  model (what step.Trainer.init draws), float32."""
  init = params_lib.model_init(damvla.build_model(config, train_layout(config, _rolled(config))), config)
  return split_params(init(key), config)[1]


def _rolled(config) -> Layout:
  return Layout(scan_layers=bool(config.model.scan_layers))


def abstract_trained(config):
  """ShapeDtypeStructs of what a LoRA run trains and checkpoints (split_params' first half)."""
  return split_params(params_lib.abstract_params(config, train_layout(config, _rolled(config))), config)[0]


def load_merged(path: str, config, *, step: int | None = None, device=None):
  """The ordinary params of the LoRA checkpoint `path` (its stored config: `config`): its
  trained tree merged with the base its config.init_from names (a damvla-jax checkpoint or
  converted weights; "" = the seed's random init), on `device` (default: the first)."""
  from damvla_jax import checkpoints as ckpt_lib
  dev = jax.sharding.SingleDeviceSharding(device or jax.local_devices()[0])
  on_dev = lambda tree: jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=dev), tree)
  trained = ckpt_lib.load_inference_params(path, step=step, abstract_params=on_dev(abstract_trained(config)))
  if config.init_from:
    from damvla_jax.convert import store
    base = store.load_init_params(config.init_from, on_dev(params_lib.abstract_params(config)), config)
    frozen = split_params(base, config)[1]
  else:
    frozen = jax.jit(lambda k: random_frozen(config, k), out_shardings=dev)(jax.random.key(config.seed))
  return merged_params(trained, frozen, config)


def write_merged(path: str, out: str, *, step: int | None = None) -> str:
  """Writes the LoRA checkpoint `path`'s merged params as an ordinary checkpoint under
  OUT/checkpoints/<step>/ (params/ and assets/, config.lora.rank 0): a policy loads it without
  the base. Returns that step's directory."""
  import orbax.checkpoint as ocp
  from damvla_jax import checkpoints as ckpt_lib
  from damvla_jax import config as config_lib
  assets = ckpt_lib.load_assets(path, step=step)
  config = config_lib.stored_config(assets["config"])
  if not uses_lora(config):
    raise ValueError(f"{path}: not a LoRA checkpoint (its config has lora.rank 0)")
  params = load_merged(path, config, step=assets["step"])
  stored = dict(assets["config"], lora=dict(assets["config"].get("lora", {}), rank=0))
  files = ckpt_lib.make_assets(stored, assets["dataset_statistics"])
  if assets["tokenizer"] is not None:
    files[ckpt_lib.TOKENIZER_FILE] = assets["tokenizer"]
  directory = ckpt_lib.checkpoint_dir(out)
  with ocp.CheckpointManager(directory, item_names=(ckpt_lib.PARAMS, ckpt_lib.ASSETS),
                             options=ocp.CheckpointManagerOptions(create=True)) as mgr:
    mgr.save(assets["step"], args=ocp.args.Composite(**{
        ckpt_lib.PARAMS: ocp.args.StandardSave(params),
        ckpt_lib.ASSETS: ckpt_lib.FilesSave(files)}), force=True)
    mgr.wait_until_finished()
  return os.path.join(directory, str(assets["step"]))


def main(argv: Sequence[str] | None = None) -> None:
  p = argparse.ArgumentParser(prog="python -m damvla_jax.lora",
                              description="Merge a LoRA run's adapters into its base: writes an "
                                          "ordinary checkpoint a policy loads without the base.")
  p.add_argument("--checkpoint", required=True, help="the LoRA run: WORKDIR or WORKDIR/checkpoints/<step>")
  p.add_argument("--out", required=True, help="a new workdir for the merged checkpoint")
  p.add_argument("--step", type=int, default=None, help="default: the latest")
  args = p.parse_args(sys.argv[1:] if argv is None else argv)
  print(json.dumps({"merged": write_merged(args.checkpoint, args.out, step=args.step)}))


if __name__ == "__main__":
  main()
