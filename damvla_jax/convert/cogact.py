"""The CogACT release -> DAM-VLA params (SPEC §1.1 projector, §1.4 heads): one .pt state dict
(vision_backbone / projector / llm_backbone / action_model, nested under "model" or flat with a
`vlm.` prefix) -> vision (timm names), projector, llm and the DiT copied into every action head.
The same layout written by `python -m damvla_jax.export` (plus gripper_action_model, router and
the LLM's learned tokens) reads back into every leaf.
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np

from damvla_jax.convert import links
from damvla_jax.convert.hf import convert_hf_llama
from damvla_jax.convert.readers import ConversionError, Prefixed, TensorSource
from damvla_jax.convert.resampling import grid_of, grid_of_or_none, resample_pos_embed
from damvla_jax.convert.writer import (ParamWriter, check_depth, put_vector, skip_layers_from,
                                       tower_info)


def convert_timm_vit(s: Prefixed, w: ParamWriter, config, tower: str, antialias: bool = True) -> None:
  """timm VisionTransformer (Prismatic `featurizer` = DINOv2-reg, `fused_featurizer` = SigLIP)
  -> vision/<tower>. Fused qkv is split; pos_embed covers patches only (no_embed_class)."""
  t, used, grid = tower_info(config, tower)
  prefix = f"vision/{tower}"
  check_depth(s, r"blocks\.(\d+)\.", t.depth, f"timm {tower}")
  s.require("pos_embed", f"{prefix}/pos_embed")
  pshape = tuple(s.shape("pos_embed"))
  if len(pshape) != 3 or pshape[-1] != t.width:
    raise ConversionError(f"{s.label}: tensor {s.full('pos_embed')!r} has shape {pshape}, the "
                          f"configured model needs (1, N, {t.width})")
  pos = np.asarray(s.get("pos_embed"))[0]
  n_prefix = 0
  if grid_of_or_none(pos.shape[0]) is None and t.cls_token and grid_of_or_none(pos.shape[0] - 1):
    n_prefix = 1  # a timm model with a position row for CLS: fold it like HF's
  g = grid_of(pos.shape[0] - n_prefix, s.full("pos_embed"))
  if t.cls_token:
    cls = np.asarray(s.get("cls_token"), np.float32).reshape(1, 1, -1)
    if n_prefix:
      cls = cls + np.asarray(pos[0], np.float32).reshape(1, 1, -1)
    put_vector(w, s, "cls_token", f"{prefix}/cls", value=cls)
  if t.num_registers:
    put_vector(w, s, "reg_token", f"{prefix}/registers")
  patch_pos = pos[n_prefix:]
  if g != grid:
    patch_pos = resample_pos_embed(np.asarray(patch_pos, np.float32).reshape(g, g, -1), (grid, grid),
                                   antialias)
  w.put(f"{prefix}/pos_embed", np.asarray(patch_pos).reshape(1, grid * grid, -1), s.full("pos_embed"))
  s.skip(lambda n: n.split(".")[0] in ("norm", "fc_norm", "head", "attn_pool", "mask_token"))
  skip_layers_from(s, r"blocks\.(\d+)\.", used)
  links.put(links.timm_vit_links(t, used, prefix), w, s)


def convert_projector(s: Prefixed, w: ParamWriter, config, prefix: str = "vision/projector") -> None:
  """Prismatic FusedMLPProjector: `projector.{0,2,4}` (or OpenVLA-HF `fc1/fc2/fc3`) -> fc1..fc3."""
  links.put(links.projector_links(len(config.model.projector_hidden) + 1, prefix), w, s)


def dit_head_names(target: dict[str, Any]) -> list[str]:
  return sorted({k.split("/")[0] for k in target if k.split("/")[0].endswith("_head")})


def convert_cogact_dit(sources: dict[str, Prefixed], w: ParamWriter, config, seed: int = 0) -> list[str]:
  """CogACT `net.*` DiTs -> the model's action heads. sources: {head: its DiT's names}; a CogACT
  release gives its one DiT to every head (arm, gripper; or the single one).

  pos_embed rows: ours are [c, vis tokens..., actions]; CogACT's are [c, actions]. The rows for
  our visual tokens come from `net.v_positional_embedding` and `vis_proj` from
  `net.v_embedder.linear` where the file has them (a DAM-VLA export); otherwise (CogACT) the
  rows get N(0, 0.02) (our pos_embed init, seeded) and `vis_proj` is not written (it keeps the
  model's fresh init).
  """
  m = config.model
  rng = np.random.default_rng(seed)
  for h, s in sources.items():
    check_depth(s, r"net\.blocks\.(\d+)\.", m.head.depth, "DiT")
    s.skip(lambda n: n.startswith("net.history_embedder."))  # CogACT: "not used now"
    pos_path = f"{h}/pos_embed"
    exp = w.expected(pos_path)  # [1, 1 + V + horizon, H]
    n_vis = exp[1] - 1 - m.horizon
    has_vis = n_vis > 0 and s.has(links.DIT_VIS_EMBEDDER + ".weight")
    links.put(links.dit_links(h, m.head.depth, m.llm.width, has_vis), w, s)
    s.require(links.DIT_POS, pos_path)
    have = tuple(s.shape(links.DIT_POS))
    if have != (1 + m.horizon, exp[2]):
      raise ConversionError(f"{s.label}: tensor {s.full(links.DIT_POS)!r} has shape {have}, but "
                            f"{pos_path} {exp} needs ({1 + m.horizon}, {exp[2]}) (1 condition + "
                            f"{m.horizon} action rows)")
    cpos = s.get(links.DIT_POS)
    how = f"+{n_vis} visual-token rows N(0, 0.02)"
    vis_rows = rng.normal(0.0, 0.02, (n_vis, exp[2])).astype(np.float32)
    if n_vis and s.has(links.DIT_VIS_POS):
      if tuple(s.shape(links.DIT_VIS_POS)) != (n_vis, exp[2]):
        raise ConversionError(f"{s.label}: tensor {s.full(links.DIT_VIS_POS)!r} has shape "
                              f"{tuple(s.shape(links.DIT_VIS_POS))}, but {pos_path} {exp} needs "
                              f"({n_vis}, {exp[2]}) ({n_vis} visual-token rows)")
      vis_rows, how = s.get(links.DIT_VIS_POS), f"+ {s.full(links.DIT_VIS_POS)}"
    dt = np.result_type(cpos.dtype, vis_rows.dtype)
    pos = np.concatenate([cpos[:1].astype(dt), vis_rows.astype(dt), cpos[1:].astype(dt)], axis=0)[None]
    w.put(pos_path, pos, f"{s.full(links.DIT_POS)} ({how})")
  return list(sources)


def dit_sources(src: TensorSource, root: str, heads: list[str]) -> dict[str, Prefixed]:
  """{head: its DiT} of a CogACT-layout file: the arm / single head reads `action_model.`, the
  gripper head `gripper_action_model.` where present (a DAM-VLA export), else `action_model.`
  too (a CogACT release: its DiT starts both heads)."""
  def present(key):
    found = [r for r in (root + key + ".", key + ".", "model." + key + ".")
             if any(n.startswith(r) for n in src.names())]
    return found[0] if found else None
  base = present(links.HEAD_KEYS["arm_head"])
  if base is None:
    raise ConversionError(f"{src.label}: no action_model.net.* tensors (the CogACT DiT)")
  return {h: Prefixed(src, present(links.HEAD_KEYS[h]) or base) for h in heads}


def _cogact_root(src: TensorSource) -> tuple[str, list[str]]:
  """The name prefix under which vision_backbone / projector / llm_backbone / action_model sit."""
  for root in ("model.vlm.", "vlm.", "model.", ""):
    parts = [p for p in ("vision_backbone.", "projector.", "llm_backbone.")
             if any(n.startswith(root + p) for n in src.names())]
    if parts:
      return root, parts
  raise ConversionError(f"{src.label}: no vision_backbone.* / projector.* / llm_backbone.* "
                        f"tensors: not a CogACT/Prismatic checkpoint (first names: {src.names()[:5]})")


def convert_cogact(src: TensorSource, w: ParamWriter, config, antialias: bool = True,
                   eos_id: int = 2) -> dict:
  """The CogACT release: vision (timm names), projector, LLaMA and the DiT into both heads.
  A DAM-VLA export (`python -m damvla_jax.export`; it has `router.*`) also gives each head its
  own DiT, the router and the LLM's learned tokens: every leaf then comes from the file."""
  root, _ = _cogact_root(src)
  notes = {}
  own_export = any(n.startswith(root + "router.") for n in src.names())
  if config.model.siglip.act != "gelu" and not own_export:
    msg = ("CogACT/Prismatic built SigLIP through timm `vit_so400m_patch14_siglip_224`, whose MLP "
           "uses exact GELU; the configured model.siglip.act="
           f"{config.model.siglip.act!r}. Set --config.model.siglip.act=gelu to reproduce CogACT.")
    warnings.warn(msg)
    notes["siglip_act"] = msg
  vb = root + "vision_backbone."
  convert_timm_vit(Prefixed(src, vb + "featurizer."), w, config, "dino", antialias)
  convert_timm_vit(Prefixed(src, vb + "fused_featurizer."), w, config, "siglip", antialias)
  convert_projector(Prefixed(src, root + "projector."), w, config)
  lb = Prefixed(src, root + "llm_backbone.")
  tokens = {k: path for k, path in links.LLM_TOKENS.items() if lb.has(k)}  # a DAM-VLA export
  convert_hf_llama(Prefixed(src, root + "llm_backbone.llm."), w, config,
                   eos_id=None if "cognition_token" in tokens else eos_id)
  for k, path in tokens.items():
    put_vector(w, lb, k, path)
  heads = dit_head_names(w.target)
  if not heads:
    raise ConversionError("the configured model has no action head to receive the CogACT DiT")
  notes["heads"] = convert_cogact_dit(dit_sources(src, root, heads), w, config)
  if own_export:
    links.put(links.router_links(config.model.router_layernorm), w, Prefixed(src, root + "router."))
  src.skip(lambda n: ".ema_diffusion." in f".{n}")  # EMA copy of the DiT, if saved
  src.check_all_used("")
  return notes
