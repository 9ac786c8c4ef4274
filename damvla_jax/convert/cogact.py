"""The CogACT release -> DAM-VLA params (SPEC §1.1 projector, §1.4 heads): one .pt state dict
(vision_backbone / projector / llm_backbone / action_model, nested under "model" or flat with a
`vlm.` prefix) -> vision (timm names), projector, llm and the DiT copied into every action head.
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np

from damvla_jax.convert.hf import convert_hf_llama
from damvla_jax.convert.readers import ConversionError, Prefixed, TensorSource
from damvla_jax.convert.resampling import grid_of, grid_of_or_none, resample_pos_embed
from damvla_jax.convert.writer import (ParamWriter, check_depth, put_linear, put_patch_embed,
                                       put_vector, tower_info)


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
  put_patch_embed(w, s, "patch_embed.proj", f"{prefix}/patch_embed", t.patch_size)
  s.skip(lambda n: n.split(".")[0] in ("norm", "fc_norm", "head", "attn_pool", "mask_token"))
  B = f"{prefix}/blocks/layers/block"
  for l in range(t.depth):
    p = f"blocks.{l}."
    if l >= used:
      s.skip(lambda n, p=p: n.startswith(p))
      continue
    for nm in ("norm1", "norm2"):
      put_vector(w, s, p + nm + ".weight", f"{B}/{nm}/scale", l)
      put_vector(w, s, p + nm + ".bias", f"{B}/{nm}/bias", l)
    _put_fused_qkv(w, s, p + "attn.qkv", B, l)
    put_linear(w, s, p + "attn.proj", f"{B}/attn/o", l, kind="heads_out")
    if t.layerscale:
      put_vector(w, s, p + "ls1.gamma", f"{B}/ls1", l)
      put_vector(w, s, p + "ls2.gamma", f"{B}/ls2", l)
    put_linear(w, s, p + "mlp.fc1", f"{B}/mlp/up", l)
    put_linear(w, s, p + "mlp.fc2", f"{B}/mlp/down", l)


def _put_fused_qkv(w: ParamWriter, s, name: str, block_path: str, layer: int | None) -> None:
  """timm `attn.qkv` ([3 * heads * head_dim, D], rows q | k | v) -> our q, k, v."""
  exp = w.expected(f"{block_path}/attn/q/dense/kernel")
  n = exp[-2] * exp[-1]
  for i, part in enumerate("qkv"):
    put_linear(w, s, name, f"{block_path}/attn/{part}", layer, kind="heads_in",
               rows=slice(i * n, (i + 1) * n))


def convert_projector(s: Prefixed, w: ParamWriter, config, prefix: str = "vision/projector") -> None:
  """Prismatic FusedMLPProjector: `projector.{0,2,4}` (or OpenVLA-HF `fc1/fc2/fc3`) -> fc1..fc3."""
  n = len(config.model.projector_hidden) + 1
  for i in range(n):
    cand = [f"projector.{2 * i}", f"fc{i + 1}", f"{2 * i}"]
    name = s.first_present([c + ".weight" for c in cand], f"{prefix}/fc{i + 1}")[:-len(".weight")]
    put_linear(w, s, name, f"{prefix}/fc{i + 1}")


def dit_head_names(target: dict[str, Any]) -> list[str]:
  return sorted({k.split("/")[0] for k in target if k.split("/")[0].endswith("_head")})


def convert_cogact_dit(s: Prefixed, w: ParamWriter, config, seed: int = 0) -> list[str]:
  """CogACT `net.*` DiT -> every action head of the model (arm, gripper; or the single one).

  pos_embed rows: ours are [c, vis tokens..., actions]; CogACT's are [c, actions]. The rows
  for our visual tokens and `vis_proj` have no CogACT counterpart: the rows get N(0, 0.02)
  (our pos_embed init, seeded), `vis_proj` is not written (it keeps the model's fresh init).
  """
  m = config.model
  heads = dit_head_names(w.target)
  if not heads:
    raise ConversionError("the configured model has no action head to receive the CogACT DiT")
  check_depth(s, r"net\.blocks\.(\d+)\.", m.head.depth, "DiT")
  s.skip(lambda n: n.startswith("net.history_embedder."))  # CogACT: "not used now"
  rng = np.random.default_rng(seed)
  for h in heads:
    put_linear(w, s, "net.x_embedder.linear", f"{h}/action_proj")
    put_linear(w, s, "net.t_embedder.mlp.0", f"{h}/t_mlp1")
    put_linear(w, s, "net.t_embedder.mlp.2", f"{h}/t_mlp2")
    put_linear(w, s, "net.z_embedder.linear", f"{h}/cond_proj")
    put_vector(w, s, "net.z_embedder.uncondition", f"{h}/null_cond")
    put_linear(w, s, "net.final_layer.linear", f"{h}/final_proj")
    pos_path = f"{h}/pos_embed"
    exp = w.expected(pos_path)  # [1, 1 + V + horizon, H]
    pname = "net.positional_embedding"
    s.require(pname, pos_path)
    have = tuple(s.shape(pname))
    n_vis = exp[1] - 1 - m.horizon
    if have != (1 + m.horizon, exp[2]):
      raise ConversionError(f"{s.label}: tensor {s.full(pname)!r} has shape {have}, but {pos_path} "
                            f"{exp} needs ({1 + m.horizon}, {exp[2]}) (1 condition + "
                            f"{m.horizon} action rows)")
    cpos = np.asarray(s.get(pname), np.float32)
    vis_rows = rng.normal(0.0, 0.02, (n_vis, exp[2])).astype(np.float32)
    pos = np.concatenate([cpos[:1], vis_rows, cpos[1:]], axis=0)[None]
    w.put(pos_path, pos, f"{s.full(pname)} (+{n_vis} visual-token rows N(0, 0.02))")
    B = f"{h}/blocks/layers/block"
    for l in range(m.head.depth):
      p = f"net.blocks.{l}."
      _put_fused_qkv(w, s, p + "attn.qkv", B, l)
      put_linear(w, s, p + "attn.proj", f"{B}/attn/o", l, kind="heads_out")
      put_linear(w, s, p + "mlp.fc1", f"{B}/mlp/up", l)
      put_linear(w, s, p + "mlp.fc2", f"{B}/mlp/down", l)
  return heads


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
  """The CogACT release: vision (timm names), projector, LLaMA and the DiT into both heads."""
  root, _ = _cogact_root(src)
  notes = {}
  if config.model.siglip.act != "gelu":
    msg = ("CogACT/Prismatic built SigLIP through timm `vit_so400m_patch14_siglip_224`, whose MLP "
           "uses exact GELU; the configured model.siglip.act="
           f"{config.model.siglip.act!r}. Set --config.model.siglip.act=gelu to reproduce CogACT.")
    warnings.warn(msg)
    notes["siglip_act"] = msg
  vb = root + "vision_backbone."
  convert_timm_vit(Prefixed(src, vb + "featurizer."), w, config, "dino", antialias)
  convert_timm_vit(Prefixed(src, vb + "fused_featurizer."), w, config, "siglip", antialias)
  convert_projector(Prefixed(src, root + "projector."), w, config)
  convert_hf_llama(Prefixed(src, root + "llm_backbone.llm."), w, config, eos_id=eos_id)
  am = [r for r in (root + "action_model.", "action_model.", "model.action_model.")
        if any(n.startswith(r) for n in src.names())]
  if not am:
    raise ConversionError(f"{src.label}: no action_model.net.* tensors (the CogACT DiT)")
  notes["heads"] = convert_cogact_dit(Prefixed(src, am[0]), w, config)
  src.skip(lambda n: ".ema_diffusion." in f".{n}")  # EMA copy of the DiT, if saved
  src.check_all_used("")
  return notes
