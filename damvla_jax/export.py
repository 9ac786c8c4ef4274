"""`python -m damvla_jax.export`: a trained checkpoint -> PyTorch files (docs/weights.md).

  OUT/damvla.pt      the whole model as a CogACT/Prismatic state dict ({"model": {...}}), which
                     `python -m damvla_jax.convert --cogact=OUT/damvla.pt` reads back exactly
  OUT/dinov2/        HF Dinov2WithRegistersModel  (model.safetensors + config.json)
  OUT/siglip/        HF SiglipVisionModel
  OUT/llama/         HF LlamaModel
  OUT/export.json    the checkpoint, step, replica, config and the tensors written

The names come from the importer's tables (convert/links.py), walked in reverse. The output is
written into a temporary sibling folder and renamed into place when complete.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from typing import Sequence

import numpy as np

from damvla_jax.convert import links
from damvla_jax.convert.cogact import dit_head_names
from damvla_jax.convert.hf import HF_ACT_OF
from damvla_jax.convert.writer import tower_info

COGACT_FILE = "damvla.pt"
HF_DIRS = ("dinov2", "siglip", "llama")
EXPORT_JSON = "export.json"
DTYPES = ("stored", "float32", "bfloat16", "float16")


class ExportError(ValueError):
  """The model cannot be written in a layout (e.g. a tower HF's class cannot express)."""


# ---- tensors the link tables do not cover -----------------------------------------------
def _placeholder_blocks(tensors: dict, prefix: str, used: int, depth: int) -> None:
  """Zero blocks `prefix`{used..depth-1}: our towers stop at the feature layer; a zero block
  of a pre-norm residual ViT is the identity, so a full-depth model loads the file and its
  block-(used - 1) features are ours."""
  last = f"{prefix}{used - 1}."
  block = {k[len(last):]: v for k, v in tensors.items() if k.startswith(last)}
  for l in range(used, depth):
    for k, v in block.items():
      tensors[f"{prefix}{l}.{k}"] = np.zeros_like(v)


def timm_tower(config, flat: dict, tower: str) -> dict[str, np.ndarray]:
  """vision/<tower> as Prismatic's timm VisionTransformer (pos_embed over the patches only)."""
  t, used, _ = tower_info(config, tower)
  p = f"vision/{tower}"
  out = links.take(links.timm_vit_links(t, used, p), flat, {})
  out["pos_embed"] = flat[f"{p}/pos_embed"]
  if t.cls_token:
    out["cls_token"] = flat[f"{p}/cls"]
  if t.num_registers:
    out["reg_token"] = flat[f"{p}/registers"]
  _placeholder_blocks(out, "blocks.", used, t.depth)
  return out


def dit(config, flat: dict, head: str) -> dict[str, np.ndarray]:
  """One head as a CogACT DiT (`net.*`); the visual-token rows of its position embedding and
  its visual-token projection go to `net.v_positional_embedding` / `net.v_embedder.linear`."""
  m = config.model
  pos = flat[f"{head}/pos_embed"][0]  # [1 + V + horizon, H]
  n_vis = pos.shape[0] - 1 - m.horizon
  out = links.take(links.dit_links(head, m.head.depth, m.llm.width, n_vis > 0), flat, {})
  out[links.DIT_POS] = np.concatenate([pos[:1], pos[1 + n_vis:]], axis=0)
  if n_vis:
    out[links.DIT_VIS_POS] = pos[1:1 + n_vis]
  return out


def llama_tensors(config, flat: dict) -> dict[str, np.ndarray]:
  """llm as HF LlamaForCausalLM names without lm_head (DAM-VLA has none)."""
  out = links.take(links.hf_llama_links(config.model.llm.depth), flat, {})
  out["model.embed_tokens.weight"] = flat["llm/embed/embedding"]
  return out


def cogact_state_dict(config, flat: dict) -> dict[str, dict[str, dict[str, np.ndarray]]]:
  """The CogACT release layout plus DAM-VLA's parts: `gripper_action_model` (the second DiT),
  `router`, and `llm_backbone.{cognition,reasoning}_token`."""
  state: dict[str, dict[str, np.ndarray]] = {
      "vision_backbone": {**{f"featurizer.{k}": v for k, v in timm_tower(config, flat, "dino").items()},
                          **{f"fused_featurizer.{k}": v
                             for k, v in timm_tower(config, flat, "siglip").items()}},
      "projector": links.take(links.projector_links(len(config.model.projector_hidden) + 1), flat, {}),
      "llm_backbone": {f"llm.{k}": v for k, v in llama_tensors(config, flat).items()},
  }
  for k, path in links.LLM_TOKENS.items():
    state["llm_backbone"][k] = flat[path]
  for head in dit_head_names(flat):
    state[links.HEAD_KEYS[head]] = dit(config, flat, head)
  state["router"] = links.take(links.router_links(config.model.router_layernorm), flat, {})
  return {"model": state}


# ---- the Hugging Face backbones ------------------------------------------------------------
def _hf_act(t, tower: str) -> str:
  if t.act not in HF_ACT_OF:
    raise ExportError(f"model.{tower}.act={t.act!r} has no Hugging Face name (have {sorted(HF_ACT_OF)})")
  return HF_ACT_OF[t.act]


def _need(cond: bool, what: str) -> None:
  if not cond:
    raise ExportError(what)


def hf_dinov2(config, flat: dict, dtype: str) -> tuple[dict, dict]:
  """(tensors, config.json) of a Dinov2WithRegistersModel. HF adds a position row to CLS;
  ours has none, so that row is written as zeros (the importer folds it back exactly). The
  final layernorm and the mask token are not ours: written as the identity and zeros."""
  t, used, _ = tower_info(config, "dino")
  _need(t.cls_token and t.layerscale and t.num_registers > 0,
        "model.dino: a Dinov2WithRegistersModel has a CLS token, registers and LayerScale")
  ratio = t.mlp_dim / t.width
  _need(int(t.width * ratio) == t.mlp_dim, f"model.dino.mlp_dim={t.mlp_dim} is not width x a ratio")
  p, d = "vision/dino", t.width
  out = links.take(links.hf_dinov2_links(t, used, p), flat, {})
  pos = flat[f"{p}/pos_embed"]
  out.update({"embeddings.cls_token": flat[f"{p}/cls"],
              "embeddings.register_tokens": flat[f"{p}/registers"],
              "embeddings.mask_token": np.zeros((1, d), pos.dtype),
              "embeddings.position_embeddings": np.concatenate([np.zeros((1, 1, d), pos.dtype), pos], 1),
              "layernorm.weight": np.ones((d,), pos.dtype), "layernorm.bias": np.zeros((d,), pos.dtype)})
  _placeholder_blocks(out, "encoder.layer.", used, t.depth)
  cfg = dict(architectures=["Dinov2WithRegistersModel"], model_type="dinov2_with_registers",
             hidden_size=d, num_hidden_layers=t.depth, num_attention_heads=t.heads,
             mlp_ratio=ratio if ratio != int(ratio) else int(ratio), hidden_act=_hf_act(t, "dino"),
             layer_norm_eps=t.norm_eps, image_size=config.model.image_size,
             patch_size=t.patch_size, num_channels=3, qkv_bias=True, layerscale_value=1.0,
             drop_path_rate=0.0, hidden_dropout_prob=0.0, attention_probs_dropout_prob=0.0,
             use_swiglu_ffn=False, num_register_tokens=t.num_registers)
  return out, _with_dtype(cfg, dtype)


def hf_siglip(config, flat: dict, dtype: str) -> tuple[dict, dict]:
  """(tensors, config.json) of a SiglipVisionModel without its pooling head (names under
  `vision_model.` as on the hub); post_layernorm is not ours: written as the identity."""
  t, used, _ = tower_info(config, "siglip")
  _need(not t.cls_token and not t.num_registers and not t.layerscale,
        "model.siglip: a SiglipVisionModel has no CLS token, registers or LayerScale")
  p, d = "vision/siglip", t.width
  out = links.take(links.hf_siglip_links(t, used, p), flat, {})
  pos = flat[f"{p}/pos_embed"]
  out.update({"embeddings.position_embedding.weight": pos[0],
              "post_layernorm.weight": np.ones((d,), pos.dtype),
              "post_layernorm.bias": np.zeros((d,), pos.dtype)})
  _placeholder_blocks(out, "encoder.layers.", used, t.depth)
  cfg = dict(architectures=["SiglipVisionModel"], model_type="siglip_vision_model", hidden_size=d,
             intermediate_size=t.mlp_dim, num_hidden_layers=t.depth, num_attention_heads=t.heads,
             num_channels=3, image_size=config.model.image_size, patch_size=t.patch_size,
             hidden_act=_hf_act(t, "siglip"), layer_norm_eps=t.norm_eps, attention_dropout=0.0,
             vision_use_head=False)
  return {f"vision_model.{k}": v for k, v in out.items()}, _with_dtype(cfg, dtype)


def hf_llama(config, flat: dict, dtype: str) -> tuple[dict, dict]:
  """(tensors, config.json) of a LlamaModel (no LM head), names under `model.` as a
  LlamaForCausalLM checkpoint has them."""
  L = config.model.llm
  head_dim = flat["llm/layers/layers/block/attn/q/dense/kernel"].shape[-1]
  cfg = dict(architectures=["LlamaModel"], model_type="llama", vocab_size=L.vocab_size,
             hidden_size=L.width, intermediate_size=L.mlp_dim, num_hidden_layers=L.depth,
             num_attention_heads=L.heads, num_key_value_heads=L.kv_heads, head_dim=int(head_dim),
             hidden_act="silu", rms_norm_eps=L.norm_eps, rope_theta=L.rope_theta,
             rope_parameters={"rope_type": "default", "rope_theta": L.rope_theta},
             max_position_embeddings=4096, attention_bias=False, mlp_bias=False,
             tie_word_embeddings=False, bos_token_id=1, eos_token_id=2)
  return llama_tensors(config, flat), _with_dtype(cfg, dtype)


def _with_dtype(cfg: dict, dtype: str) -> dict:
  return {**cfg, "torch_dtype": dtype, "dtype": dtype}


# ---- the whole export -----------------------------------------------------------------------
def _cast(flat: dict, dtype: str) -> dict:
  if dtype == "stored":
    return flat
  import ml_dtypes
  dt = np.dtype(ml_dtypes.bfloat16) if dtype == "bfloat16" else np.dtype(dtype)
  return {k: v.astype(dt) if np.issubdtype(v.dtype, np.floating) or v.dtype == ml_dtypes.bfloat16
          else v for k, v in flat.items()}


def _dtype_name(flat: dict) -> str:
  names = {str(v.dtype) for v in flat.values()}
  return names.pop() if len(names) == 1 else "float32"


def _flat_params(params, dtype: str) -> dict[str, np.ndarray]:
  from damvla_jax.convert.store import flatten_tree
  if dtype not in DTYPES:
    raise ExportError(f"dtype={dtype!r}; expected one of {', '.join(DTYPES)}")
  return _cast({k: np.asarray(v) for k, v in flatten_tree(params).items()}, dtype)


def _parts(config, flat: dict):
  """(name, builder) of each output: the CogACT-layout file, then the HF folders."""
  name = _dtype_name(flat)
  yield COGACT_FILE, lambda: cogact_state_dict(config, flat)
  for d, fn in zip(HF_DIRS, (hf_dinov2, hf_siglip, hf_llama)):
    yield d, lambda fn=fn: fn(config, flat, name)


def check_out(out_dir: str, overwrite: bool) -> None:
  """What can be wrong with --out before anything is read: it exists, or its folder does not."""
  if os.path.exists(out_dir) and not overwrite:
    raise FileExistsError(f"--out={out_dir} exists (pass --overwrite)")
  parent = os.path.dirname(os.path.abspath(out_dir))
  if not os.path.isdir(parent):
    raise FileNotFoundError(f"--out={out_dir}: the folder {parent} does not exist")


def write_export(config, params, out_dir: str, info: dict, dtype: str = "stored",
                 overwrite: bool = False) -> str:
  """Writes the export of `params` into out_dir, atomically (a temporary sibling, renamed).
  One output is built at a time and written before the next is built (host memory: the params
  plus one output)."""
  import torch
  from safetensors.torch import save_file
  from damvla_jax.convert.readers import flatten_state_dict, numpy_to_torch
  from damvla_jax.convert.store import atomic_dir
  check_out(out_dir, overwrite)
  to_torch = lambda tree: {k: to_torch(v) if isinstance(v, dict) else numpy_to_torch(v)
                           for k, v in tree.items()}
  flat = _flat_params(params, dtype)
  shapes = {}
  with atomic_dir(out_dir, overwrite) as tmp:
    for name, build in _parts(config, flat):
      if name == COGACT_FILE:
        state = build()
        torch.save(to_torch(state), os.path.join(tmp, COGACT_FILE))
        shapes[name] = {k: list(v.shape) for k, v in flatten_state_dict(state).items()}
      else:
        tensors, cfg = build()
        os.makedirs(os.path.join(tmp, name))
        save_file(to_torch(tensors), os.path.join(tmp, name, "model.safetensors"),
                  metadata={"format": "pt"})
        with open(os.path.join(tmp, name, "config.json"), "w") as f:
          json.dump(cfg, f, indent=1)
        shapes[name] = {k: list(v.shape) for k, v in sorted(tensors.items())}
    with open(os.path.join(tmp, EXPORT_JSON), "w") as f:
      json.dump({**info, "dtype": dtype, "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
                 "tensors": shapes}, f, indent=1, default=str)
  return os.path.abspath(out_dir)


def load_checkpoint(path: str, step: int | None = None, replica: int | None = None):
  """(config, params of one run, step) of a training checkpoint, read as inference does."""
  import jax
  from damvla_jax import checkpoints as ckpt_lib
  from damvla_jax.inference.policy import as_config
  from damvla_jax.model import params as params_lib
  assets = ckpt_lib.load_assets(path, step=step)
  config = as_config(assets["config"])
  dev = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
  abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=dev),
                          params_lib.abstract_params(config))
  params = ckpt_lib.load_inference_params(path, step=assets["step"], abstract_params=abstract,
                                          replica=replica)
  return config, params, assets["step"]


USAGE = """python -m damvla_jax.export --checkpoint=DIR --out=OUT [--step=N] [--replica=R]
       [--dtype=stored|float32|bfloat16|float16] [--overwrite]"""


def main(argv: Sequence[str] | None = None) -> int:
  p = argparse.ArgumentParser(prog="python -m damvla_jax.export", usage=USAGE, description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--checkpoint", required=True, help="WORKDIR, WORKDIR/checkpoints or .../<step>")
  p.add_argument("--out", required=True, help="the folder to write (must not exist)")
  p.add_argument("--step", type=int, default=None, help="checkpoint step (default: the latest)")
  p.add_argument("--replica", type=int, default=None,
                 help="of a config.replicas > 1 checkpoint, the run to export (default 0)")
  p.add_argument("--dtype", default="stored", choices=DTYPES, help="the tensors' dtype")
  p.add_argument("--overwrite", action="store_true", help="replace an existing --out")
  args = p.parse_args(sys.argv[1:] if argv is None else list(argv))
  t0 = time.time()
  fail = lambda e: p.exit(2, f"{p.prog}: error: {e.args[0] if isinstance(e, KeyError) and e.args else e}\n")
  try:  # the messages name --out, or the checkpoint path (and the leaf, for a shape mismatch)
    check_out(args.out, args.overwrite)
    config, params, step = load_checkpoint(args.checkpoint, args.step, args.replica)
  except (FileNotFoundError, FileExistsError, ValueError, KeyError) as e:
    fail(e)
  try:
    info = {"checkpoint": os.path.abspath(args.checkpoint), "step": step,
            "replica": args.replica or 0, "config": config.to_dict()}
    out = write_export(config, params, args.out, info, args.dtype, overwrite=args.overwrite)
  except (FileNotFoundError, FileExistsError, ExportError) as e:
    fail(e)
  print(f"wrote {out} (step {step}{f', replica {args.replica}' if args.replica else ''}) in "
        f"{time.time() - t0:.0f}s: {COGACT_FILE} (read back with `python -m damvla_jax.convert "
        f"--config=... --cogact={os.path.join(out, COGACT_FILE)}`), {', '.join(HF_DIRS)}/ "
        "(transformers from_pretrained)")
  return 0


if __name__ == "__main__":
  sys.exit(main())
