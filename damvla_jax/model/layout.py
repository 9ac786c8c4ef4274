"""How a program lays out and lowers the trained model: the same math, another program.

Training and checkpoints use `Layout.of(model_cfg)` (the config's model.scan_layers and
model.scan_unroll, every projection separate, float matmuls). The inference program derives its
own from the trained config in one place (inference.layout.inference_layout): layer stacks
unrolled into per-layer params, q / k / v fused, fp8 LLM projections. The params are converted
to that layout at load (inference.layout.program_params); no user config field chooses it.

A LoRA train program (damvla_jax/lora.py, config.lora) adds low-rank adapters to some
projections (`lora_targets`): its param tree is the checkpoint layout's plus the adapters, and
`lora.merge_lora` folds them back into the checkpoint layout's kernels.
"""

from __future__ import annotations

import dataclasses


@dataclasses.dataclass(frozen=True)
class Layout:
  # Layer stacks scanned over params stacked on a `layers` axis; False: one `layers_<i>` subtree
  # per layer (a straight-line program, model.scan_layers=False's param tree).
  scan_layers: bool = True
  # With scan_layers: every scan unrolled into a straight-line program over the stacked params.
  scan_unroll: bool = False
  # The towers', the heads' and (without grouped-query attention) the LLM's q / k / v as one
  # [D, 3, N, H] projection per layer (quant.fuse_qkv's layout).
  fused_qkv: bool = False
  # The LLM's SwiGLU gate and up as one [D, 2, F] projection per layer (quant.fuse_gate_up).
  fused_gate_up: bool = False
  # The LLM decoder layers' projections: "" (model.dtype) or "fp8" (quant.fp8_matmul on float8
  # kernels that quant.quantize_fp8 converts from the trained ones; inference only).
  llm_matmul: str = ""
  # The DDIM sampler's loop unrolled (diffusion.ddim_sample).
  ddim_unroll: bool = False
  # LoRA adapters of rank lora_rank (scale lora_alpha / lora_rank) on the projections named
  # "TOWER/attn/q" ... "TOWER/mlp/down", TOWER one of llm, dino, siglip (lora.layout; training).
  lora_targets: tuple[str, ...] = ()
  lora_rank: int = 0
  lora_alpha: float = 0.0

  def __post_init__(self):
    if self.llm_matmul not in ("", "fp8"):
      raise ValueError(f"Layout.llm_matmul={self.llm_matmul!r}; expected '' or 'fp8'")

  def adapters(self, tower: str) -> dict:
    """The Block fields (layers.Block: lora, lora_rank, lora_alpha) of `tower`'s adapters."""
    names = tuple(t.split("/", 1)[1] for t in self.lora_targets if t.split("/", 1)[0] == tower)
    if not names:
      return {}
    return dict(lora=names, lora_rank=self.lora_rank, lora_alpha=self.lora_alpha)

  @classmethod
  def of(cls, model_cfg) -> "Layout":
    """The layout of training and of the params checkpoints hold."""
    return cls(scan_layers=bool(model_cfg.scan_layers), scan_unroll=bool(model_cfg.scan_unroll))
