"""Pretrained checkpoints (all local, nothing is downloaded) -> the configured model's params:
`convert_params` runs each source's converter into one checked ParamWriter (flat arrays);
`convert_to_dir` writes the result as a `--config.init_from` directory (store.py).
"""

from __future__ import annotations

import os
import shutil
import uuid

import numpy as np

from damvla_jax.convert.cogact import convert_cogact
from damvla_jax.convert.hf import convert_hf_dinov2, convert_hf_llama, convert_hf_siglip
from damvla_jax.convert.readers import (Prefixed, SafetensorsSource, TensorSource,
                                        load_torch_checkpoint)
from damvla_jax.convert.store import save_params
from damvla_jax.convert.writer import ParamWriter, target_params


def convert_params(config, *, dinov2: str | None = None, siglip: str | None = None,
                   llama: str | None = None, cogact: str | TensorSource | None = None,
                   dtype: str = "source", lm_head: bool = False, antialias: bool = True,
                   eos_id: int = 2, scratch: str | None = None) -> tuple[dict[str, np.ndarray], dict]:
  """Converts the given checkpoints for `config`. Returns (flat {path: array}, info)."""
  if not any((dinov2, siglip, llama, cogact)):
    raise ValueError("nothing to convert: give at least one of dinov2, siglip, llama, cogact")
  w = ParamWriter(target_params(config, lm_head=lm_head), dtype=dtype, scratch=scratch)
  info: dict = {"sources": {}}
  if cogact is not None:
    src = cogact if isinstance(cogact, TensorSource) else load_torch_checkpoint(cogact)
    info["sources"]["cogact"] = src.label
    info["cogact"] = convert_cogact(src, w, config, antialias=antialias, eos_id=eos_id)
  if dinov2:
    src = dinov2 if isinstance(dinov2, TensorSource) else SafetensorsSource(dinov2)
    info["sources"]["dinov2"] = src.label
    convert_hf_dinov2(src, w, config, antialias=antialias)
  if siglip:
    src = siglip if isinstance(siglip, TensorSource) else SafetensorsSource(siglip)
    info["sources"]["siglip"] = src.label
    convert_hf_siglip(src, w, config)
  if llama:
    src = llama if isinstance(llama, TensorSource) else SafetensorsSource(llama)
    info["sources"]["llama"] = src.label
    hf_cfg = src.config() if isinstance(src, SafetensorsSource) else None
    convert_hf_llama(Prefixed(src, ""), w, config, eos_id=eos_id, hf_config=hf_cfg)
    src.check_all_used("")
  out = w.finish()
  info["origin"] = w.origin
  info["not_converted"] = sorted(k for k in w.target if k not in out)
  return out, info


def convert_to_dir(config, out_dir: str, overwrite: bool = False, **sources) -> str:
  """convert_params + save_params with large stacked leaves memory-mapped in the temp folder."""
  out_dir = os.path.abspath(out_dir)
  if os.path.exists(out_dir) and not overwrite:
    raise FileExistsError(f"{out_dir} exists (pass --overwrite)")
  tmp = os.path.join(os.path.dirname(out_dir), f".{os.path.basename(out_dir)}.tmp-{uuid.uuid4().hex[:8]}")
  os.makedirs(tmp)
  try:
    flat, info = convert_params(config, scratch=os.path.join(tmp, "scratch"), **sources)
    info["config"] = {"name": config.name, "model": config.model.to_dict(),
                      "ablation": config.ablation.to_dict()}
    return save_params(flat, out_dir, info, overwrite=overwrite, tmp_dir=tmp)
  except BaseException:
    shutil.rmtree(tmp, ignore_errors=True)
    raise
