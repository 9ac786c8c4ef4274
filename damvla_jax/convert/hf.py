"""Hugging Face checkpoints -> DAM-VLA params (SPEC §1.1 vision, §1.2 LLM).

  Dinov2WithRegistersModel                            -> vision/dino
  SiglipVisionModel / the vision half of SiglipModel  -> vision/siglip
  LlamaForCausalLM                                    -> llm

Each config.json that comes with a checkpoint is checked against the configured model.
  * DINOv2-reg: HF adds position_embeddings[:, 0] to CLS; our CLS has no position embedding
    (timm style), so that row is folded into `cls` (exact). Registers get no position.
  * LLaMA RoPE is the HF rotate_half layout: q/k map without permutation.
  * Vocabulary padding (32000 -> 32064): new rows = the mean of the existing rows (embedding
    and lm_head alike), deterministic. `cognition_token` starts as the EOS embedding row
    (CogACT reads its cognition feature at the trailing EOS).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from damvla_jax.convert import links
from damvla_jax.convert.readers import ConversionError, Prefixed, SafetensorsSource, TensorSource
from damvla_jax.convert.resampling import grid_of, resample_pos_embed
from damvla_jax.convert.writer import (ParamWriter, check_depth, put_vector, skip_layers_from,
                                       tower_info)


def _check_hf_config(cfg: dict, checks: dict[str, tuple[Any, str]], label: str) -> None:
  """cfg: config.json; checks: {hf_field: (our value, our field name)} (absent fields skip)."""
  for k, (ours, name) in checks.items():
    if k in cfg and cfg[k] is not None and cfg[k] != ours:
      if isinstance(ours, float) and isinstance(cfg[k], (int, float)) and math.isclose(cfg[k], ours):
        continue
      raise ConversionError(f"{label}/config.json: {k}={cfg[k]!r} but the configured model has "
                            f"{name}={ours!r}")


_HF_ACT = {"gelu": "gelu", "gelu_pytorch_tanh": "gelu_tanh", "gelu_new": "gelu_tanh",
           "gelu_fast": "gelu_tanh"}
HF_ACT_OF = {"gelu": "gelu", "gelu_tanh": "gelu_pytorch_tanh"}  # ours -> the HF name written


def _check_hf_act(cfg: dict, ours: str, name: str, label: str) -> None:
  """config.json's hidden_act (when given) must be the activation the configured tower runs."""
  act = cfg.get("hidden_act")
  if act is not None and _HF_ACT.get(act) != ours:
    raise ConversionError(f"{label}/config.json: hidden_act={act!r} but {name}={ours!r}")


def convert_hf_dinov2(src: TensorSource, w: ParamWriter, config, antialias: bool = True,
                      prefix: str = "vision/dino") -> None:
  """HF Dinov2WithRegistersModel -> vision/dino. CLS gets position row 0 folded in."""
  t, used, grid = tower_info(config, "dino")
  roots = [n[: -len("embeddings.register_tokens")] for n in src.names()
           if n.endswith("embeddings.register_tokens")]
  if not roots:
    raise ConversionError(f"{src.label}: no 'embeddings.register_tokens' tensor: not a "
                          "Dinov2WithRegistersModel checkpoint")
  s = Prefixed(src, roots[0])
  if isinstance(src, SafetensorsSource):
    c = src.config()
    _check_hf_config(c, {"hidden_size": (t.width, "model.dino.width"),
                         "num_hidden_layers": (t.depth, "model.dino.depth"),
                         "num_attention_heads": (t.heads, "model.dino.heads"),
                         "patch_size": (t.patch_size, "model.dino.patch_size"),
                         "num_register_tokens": (t.num_registers, "model.dino.num_registers"),
                         "layer_norm_eps": (t.norm_eps, "model.dino.norm_eps"),
                         "use_swiglu_ffn": (False, "(SwiGLU FFN unsupported)")}, src.label)
    _check_hf_act(c, t.act, "model.dino.act", src.label)
  check_depth(s, r"encoder\.layer\.(\d+)\.", t.depth, "DINOv2")
  # Embeddings: CLS (+ its position row), registers, patch positions resampled to our grid.
  pos_name = "embeddings.position_embeddings"
  s.require(pos_name, f"{prefix}/pos_embed")
  pshape = tuple(s.shape(pos_name))
  if len(pshape) != 3 or pshape[-1] != t.width:
    raise ConversionError(f"{src.label}: tensor {s.full(pos_name)!r} has shape {pshape}, "
                          f"the configured model needs (1, 1 + N, {t.width})")
  pos = np.asarray(s.get(pos_name), np.float32)[0]
  g = grid_of(pos.shape[0] - 1, s.full(pos_name))
  cls = np.asarray(s.get("embeddings.cls_token"), np.float32).reshape(1, 1, -1)
  put_vector(w, s, "embeddings.cls_token", f"{prefix}/cls", value=cls + pos[0].reshape(1, 1, -1))
  put_vector(w, s, "embeddings.register_tokens", f"{prefix}/registers")
  patch_pos = resample_pos_embed(pos[1:].reshape(g, g, -1), (grid, grid), antialias)
  w.put(f"{prefix}/pos_embed", patch_pos.reshape(1, grid * grid, -1),
        f"{s.full(pos_name)}[1:] ({g}x{g} -> {grid}x{grid})")
  s.skip(lambda n: n in ("embeddings.mask_token", "layernorm.weight", "layernorm.bias"))
  # Blocks up to the feature layer; the rest are never run.
  skip_layers_from(s, r"encoder\.layer\.(\d+)\.", used)
  links.put(links.hf_dinov2_links(t, used, prefix), w, s)
  src.check_all_used(roots[0])


def convert_hf_siglip(src: TensorSource, w: ParamWriter, config, antialias: bool = False,
                      prefix: str = "vision/siglip") -> None:
  """HF SiglipVisionModel (or the vision_model.* half of a SiglipModel) -> vision/siglip."""
  t, used, grid = tower_info(config, "siglip")
  roots = [n[: -len("embeddings.patch_embedding.weight")] for n in src.names()
           if n.endswith("embeddings.patch_embedding.weight") and "text_model" not in n]
  if not roots:
    raise ConversionError(f"{src.label}: no 'embeddings.patch_embedding.weight': not a SigLIP "
                          "vision checkpoint")
  root = roots[0]
  s = Prefixed(src, root)
  if isinstance(src, SafetensorsSource):
    c = src.config()
    c = c.get("vision_config", c)
    _check_hf_config(c, {"hidden_size": (t.width, "model.siglip.width"),
                         "num_hidden_layers": (t.depth, "model.siglip.depth"),
                         "num_attention_heads": (t.heads, "model.siglip.heads"),
                         "patch_size": (t.patch_size, "model.siglip.patch_size"),
                         "layer_norm_eps": (t.norm_eps, "model.siglip.norm_eps")}, src.label)
    _check_hf_act(c, t.act, "model.siglip.act", src.label)
  check_depth(s, r"encoder\.layers\.(\d+)\.", t.depth, "SigLIP")
  pname = "embeddings.position_embedding.weight"
  s.require(pname, f"{prefix}/pos_embed")
  pshape = tuple(s.shape(pname))
  if len(pshape) != 2 or pshape[-1] != t.width:
    raise ConversionError(f"{src.label}: tensor {s.full(pname)!r} has shape {pshape}, the "
                          f"configured model needs (N, {t.width})")
  pos = s.get(pname)
  g = grid_of(pos.shape[0], s.full(pname))
  if g != grid:
    pos = resample_pos_embed(np.asarray(pos, np.float32).reshape(g, g, -1), (grid, grid), antialias)
  w.put(f"{prefix}/pos_embed", np.asarray(pos).reshape(1, grid * grid, -1), s.full(pname))
  s.skip(lambda n: n.startswith("post_layernorm.") or n.startswith("head."))
  skip_layers_from(s, r"encoder\.layers\.(\d+)\.", used)
  links.put(links.hf_siglip_links(t, used, prefix), w, s)
  # A full SiglipModel also carries the text tower and the contrastive scalars: not ours.
  src.skip(lambda n: n.startswith("text_model.") or n in ("logit_scale", "logit_bias"))
  src.check_all_used("")


def pad_vocab(table: np.ndarray, rows: int, what: str) -> np.ndarray:
  """[V, D] -> [rows, D]; new rows are the mean of the existing rows (SPEC §1.2 <PAD> padding)."""
  v = table.shape[0]
  if v > rows:
    raise ConversionError(f"{what}: checkpoint vocabulary {v} is larger than the configured "
                          f"model.llm.vocab_size={rows} (shape {tuple(table.shape)} vs "
                          f"({rows}, {table.shape[1]}))")
  if v == rows:
    return table
  mean = np.asarray(table, np.float32).mean(axis=0, keepdims=True).astype(table.dtype)
  return np.concatenate([np.asarray(table), np.repeat(mean, rows - v, axis=0)], axis=0)


def convert_hf_llama(s, w: ParamWriter, config, eos_id: int | None = 2, hf_config: dict | None = None,
                     prefix: str = "llm") -> None:
  """HF LlamaForCausalLM names (under `s`) -> llm. Vocab padded to model.llm.vocab_size with
  the mean row; cognition_token := embed[eos_id] (eos_id None: not written); lm_head only if
  the target has llm/head."""
  L = config.model.llm
  if hf_config:
    _check_hf_config(hf_config, {"hidden_size": (L.width, "model.llm.width"),
                                 "num_hidden_layers": (L.depth, "model.llm.depth"),
                                 "num_attention_heads": (L.heads, "model.llm.heads"),
                                 "num_key_value_heads": (L.kv_heads, "model.llm.kv_heads"),
                                 "intermediate_size": (L.mlp_dim, "model.llm.mlp_dim"),
                                 "rms_norm_eps": (L.norm_eps, "model.llm.norm_eps"),
                                 "rope_theta": (L.rope_theta, "model.llm.rope_theta"),
                                 "hidden_act": ("silu", "(SwiGLU with SiLU)"),
                                 "attention_bias": (False, "(no attention bias)"),
                                 "mlp_bias": (False, "(no MLP bias)")}, s.label)
    rp = hf_config.get("rope_parameters") or {}
    theta = rp.get("rope_theta", hf_config.get("rope_theta"))
    if theta is not None and not math.isclose(float(theta), L.rope_theta):
      raise ConversionError(f"{s.label}/config.json: rope_theta={theta} but model.llm.rope_theta={L.rope_theta}")
    rtype = rp.get("rope_type", "default") if rp else "default"
    if hf_config.get("rope_scaling") or rtype != "default":
      raise ConversionError(f"{s.label}/config.json: rope scaling {hf_config.get('rope_scaling') or rp} "
                            "is not supported (our RoPE is the plain LLaMA-2 one)")
  check_depth(s, r"model\.layers\.(\d+)\.", L.depth, "LLaMA")
  ename = "model.embed_tokens.weight"
  s.require(ename, f"{prefix}/embed/embedding")
  have = tuple(s.shape(ename))
  if len(have) != 2 or have[1] != L.width:
    raise ConversionError(f"{s.label}: tensor {s.full(ename)!r} has shape {have}, the configured "
                          f"model needs ({L.vocab_size}, {L.width})")
  emb = pad_vocab(s.get(ename), L.vocab_size, s.full(ename))
  w.put(f"{prefix}/embed/embedding", emb, s.full(ename))
  if eos_id is not None:
    if not 0 <= eos_id < have[0]:
      raise ConversionError(f"eos_id={eos_id} is outside the checkpoint vocabulary {have[0]}")
    w.put(f"{prefix}/cognition_token", np.asarray(emb[eos_id]), f"{s.full(ename)}[{eos_id}] (EOS)")
  if f"{prefix}/head/dense/kernel" in w.target:
    hname = "lm_head.weight" if s.has("lm_head.weight") else ename  # tied embeddings
    head = pad_vocab(s.get(hname), L.vocab_size, s.full(hname))
    w.put(f"{prefix}/head/dense/kernel", head.T, s.full(hname))
  else:
    s.skip(lambda n: n == "lm_head.weight")
  s.skip(lambda n: n.endswith("rotary_emb.inv_freq"))
  links.put(links.hf_llama_links(L.depth, prefix), w, s)
