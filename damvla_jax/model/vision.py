"""§1.1 Vision: DINOv2-with-registers and SigLIP towers, fused on channels, projected to the LLM.

Both towers see the same 224 px image (each with its own normalisation) and produce 256
patch tokens taken from the second-to-last block (no final norm). DINOv2 also gives the
class token `f_cls` and the 4 register tokens `f_reg` at that layer.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import flax.linen as nn

from damvla_jax import sharding
from damvla_jax.model.layers import Dense, _dtype, partitioned
from damvla_jax.model.layout import Layout
from damvla_jax.model.stack import Stack


def patchify(images: jax.Array, patch: int) -> jax.Array:
  """[B, S, S, C] -> [B, (S/p)^2, p*p*C] in (row, col, channel) order within a patch."""
  b, h, w, c = images.shape
  if h % patch or w % patch:
    raise ValueError(f"image size {h}x{w} is not a multiple of the patch size {patch}")
  gh, gw = h // patch, w // patch
  x = images.reshape(b, gh, patch, gw, patch, c).transpose(0, 1, 3, 2, 4, 5)
  return x.reshape(b, gh * gw, patch * patch * c)


class ViT(nn.Module):
  """A ViT tower: patch embedding, learned position embedding on patches only, optional
  CLS + register prefix, `num_blocks` pre-LN blocks (the blocks after the feature layer are
  not instantiated: their outputs are never used).

  Returns dict(patches=[B, N, D], cls=[B, D] | None, registers=[B, R, D] | None).
  """
  width: int
  num_blocks: int
  heads: int
  mlp_dim: int
  patch_size: int
  image_size: int
  cls_token: bool
  num_registers: int
  layerscale: bool
  act: str
  norm_eps: float
  dtype: Any = jnp.float32
  scan: bool = True
  scan_unroll: bool = False
  fused_qkv: bool = False  # one q/k/v projection per block (Layout.fused_qkv)
  remat: str = "none"
  attention: str = "xla"
  adapters: Any = None  # the blocks' LoRA fields (Layout.adapters(tower name)), or None

  @nn.compact
  def __call__(self, x):  # x: float [B, S, S, 3], already normalised
    n = (self.image_size // self.patch_size) ** 2
    tokens = Dense(self.width, kernel_axes=("patch", "embed"), dtype=self.dtype,
                   name="patch_embed")(patchify(x.astype(self.dtype), self.patch_size))
    pos = self.param("pos_embed", partitioned(nn.initializers.normal(0.02), (None, None, "embed")),
                     (1, n, self.width))
    tokens = tokens + pos.astype(self.dtype)
    prefix = []
    if self.cls_token:
      prefix.append(self.param("cls", partitioned(nn.initializers.normal(1e-6), (None, None, "embed")),
                               (1, 1, self.width)))
    if self.num_registers:
      prefix.append(self.param("registers", partitioned(nn.initializers.normal(1e-6), (None, None, "embed")),
                               (1, self.num_registers, self.width)))
    num_prefix = sum(p.shape[1] for p in prefix)
    if prefix:
      b = tokens.shape[0]
      prefix = jnp.concatenate([jnp.broadcast_to(p, (b,) + p.shape[1:]) for p in prefix], axis=1)
      tokens = jnp.concatenate([prefix.astype(self.dtype), tokens], axis=1)
    block = dict(num_heads=self.heads, mlp_dim=self.mlp_dim, norm="layernorm", norm_eps=self.norm_eps,
                 mlp=self.act, use_bias=True, layerscale=self.layerscale, attention=self.attention,
                 fused_qkv=self.fused_qkv, dtype=self.dtype, **(self.adapters or {}))
    tokens, _ = Stack(self.num_blocks, block, scan=self.scan, remat=self.remat,
                      scan_unroll=self.scan_unroll, name="blocks")(tokens)
    return dict(
        patches=tokens[:, num_prefix:],
        cls=tokens[:, 0] if self.cls_token else None,
        registers=tokens[:, int(self.cls_token):int(self.cls_token) + self.num_registers]
        if self.num_registers else None)


def tower_blocks(depth: int, feature_layer: int) -> int:
  """How many blocks to run so the output is block `feature_layer` (negative = from the end)."""
  used = depth + 1 + feature_layer if feature_layer < 0 else feature_layer
  if not 1 <= used <= depth:
    raise ValueError(f"vision_feature_layer={feature_layer} is outside a {depth}-block tower")
  return used


def make_tower(tower_cfg, model_cfg, name: str, layout: Layout | None = None) -> ViT:
  t, lay = tower_cfg, layout or Layout.of(model_cfg)
  return ViT(width=t.width, num_blocks=tower_blocks(t.depth, model_cfg.vision_feature_layer),
             heads=t.heads, mlp_dim=t.mlp_dim, patch_size=t.patch_size,
             image_size=model_cfg.image_size, cls_token=t.cls_token, num_registers=t.num_registers,
             layerscale=t.layerscale, act=t.act, norm_eps=t.norm_eps,
             dtype=_dtype(model_cfg.dtype), scan=lay.scan_layers, remat=model_cfg.remat,
             scan_unroll=lay.scan_unroll, attention=model_cfg.attention, fused_qkv=lay.fused_qkv,
             adapters=lay.adapters(name) or None, name=name)


def normalize(image_u8: jax.Array, mean, std) -> jax.Array:
  x = image_u8.astype(jnp.float32) / 255.0
  return (x - jnp.asarray(mean, jnp.float32)) / jnp.asarray(std, jnp.float32)


class Projector(nn.Module):
  """Fused GELU MLP 2176 -> 8704 -> 4096 -> 4096 (Prismatic `fused-gelu-mlp`)."""
  hidden: tuple[int, ...]
  out_dim: int
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x):
    for i, h in enumerate(self.hidden):
      x = nn.gelu(Dense(h, kernel_axes=("embed", "mlp") if i == 0 else ("mlp", "embed"),
                        dtype=self.dtype, name=f"fc{i + 1}")(x), approximate=False)
    return Dense(self.out_dim, kernel_axes=("embed", "mlp"), dtype=self.dtype,
                 name=f"fc{len(self.hidden) + 1}")(x)


def _tower_and_input(model_cfg, name: str, image_u8: jax.Array, layout: Layout | None = None):
  """Tower `name` ("dino" | "siglip") and the image in that tower's normalisation."""
  t = getattr(model_cfg, name)
  return make_tower(t, model_cfg, name, layout), normalize(image_u8, t.mean, t.std)


def tower_features(model_cfg, name: str, image_u8: jax.Array, layout: Layout | None = None) -> dict:
  """One tower on the image, inside the calling module's scope (its params under `name`)."""
  tower, x = _tower_and_input(model_cfg, name, image_u8, layout)
  return tower(x)


def dino_features(model_cfg, params, image_u8: jax.Array, layout: Layout | None = None) -> dict:
  """The DINOv2 tower as a program of its own: params = VisionBackbone's `dino` subtree.
  VisionBackbone(image, dino=this) gives what VisionBackbone(image) does (the staged inference
  program runs the two as separate programs so the host prepares one while the device runs the
  other)."""
  tower, x = _tower_and_input(model_cfg, "dino", image_u8, layout)
  return tower.apply({"params": params}, x)


class VisionBackbone(nn.Module):
  """Image uint8[B, S, S, 3] -> dict(f_vis=[B, 256, D_llm], f_cls=[B, 1, Dd], f_reg=[B, 4, Dd]).

  dino: the DINOv2 tower's output for this image when another program computed it
  (`dino_features`); its params are then not read here."""
  model_cfg: Any
  layout: Layout

  @nn.compact
  def __call__(self, image, dino: dict | None = None):
    m = self.model_cfg
    if dino is None:
      dino = tower_features(m, "dino", image, self.layout)
    sig = tower_features(m, "siglip", image, self.layout)
    fused = jnp.concatenate([dino["patches"], sig["patches"]], axis=-1)
    fused = sharding.constrain(fused, ("batch", "length", "act_embed"))
    f_vis = Projector(tuple(m.projector_hidden), m.llm.width, dtype=_dtype(m.dtype),
                      name="projector")(fused)
    return dict(f_vis=f_vis, f_cls=dino["cls"][:, None, :], f_reg=dino["registers"])
