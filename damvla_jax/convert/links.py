"""The name maps between torch checkpoints and our params, read in both directions: the
importer (`python -m damvla_jax.convert`) puts each torch tensor into our leaf, the exporter
(`python -m damvla_jax.export`) takes our leaf back into that torch tensor. Both walk the same
tables, so the two cannot drift apart.

A `Link` ties one torch tensor (a Linear or Conv2d module: its `.weight` and `.bias`) to one of
our leaves (module). The tables cover every regular tensor of each layout; the few tensors
that need arithmetic (position embeddings resampled or split, the folded DINOv2 CLS position,
the vocabulary padding) are handled beside the tables, in the importer and the exporter.

  timm_vit_links    Prismatic's timm towers (CogACT `featurizer.*` / `fused_featurizer.*`)
  hf_dinov2_links   HF Dinov2WithRegistersModel
  hf_siglip_links   HF SiglipVisionModel
  hf_llama_links    HF LlamaForCausalLM (the decoder layers and the final norm)
  projector_links   Prismatic FusedMLPProjector (`projector.{0,2,4}`)
  dit_links         a CogACT DiT (`net.*`), plus DAM-VLA's visual-token projection
  router_links      DAM-VLA's router
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from damvla_jax.convert.writer import ParamWriter, put_linear, put_patch_embed, put_vector

# Where each of our action heads sits in the CogACT-layout state dict: the arm (or the single)
# head in CogACT's own `action_model`, the gripper head in a second DiT beside it.
HEAD_KEYS = {"arm_head": "action_model", "action_head": "action_model",
             "gripper_head": "gripper_action_model"}
# DAM-VLA's extra DiT inputs, under a head's `net.` (CogACT's DiT has neither).
DIT_VIS_EMBEDDER = "net.v_embedder.linear"  # Linear(f_cls | f_reg) -> the visual tokens
DIT_VIS_POS = "net.v_positional_embedding"  # [V, H]: position rows of the visual tokens
DIT_POS = "net.positional_embedding"  # [1 + horizon, H]: CogACT's rows (condition, actions)
# DAM-VLA's learned LLM tokens, under `llm_backbone.` (Prismatic's LLM has neither).
LLM_TOKENS = {"cognition_token": "llm/cognition_token", "reasoning_token": "llm/reasoning_token"}


@dataclass(frozen=True)
class Link:
  """theirs: the torch name (for dense / heads_in / heads_out / patch: the module, without
  `.weight`); alternatives after the first are accepted on import, the first is written.
  ours: our leaf (vector) or module path (`/dense/kernel`, `/dense/bias` below it).
  kind: dense ([in, out] kernel), heads_in (q/k/v [embed, heads, head_dim]), heads_out
  (o [heads, head_dim, embed]), patch (conv [D, C, p, p] -> [(p, p, C), D]) or vector (the
  same values up to a reshape; `shape` is the torch shape when it differs from ours).
  layer: the index into our stacked [L, ...] leaf. part (i, n): rows i of n equal parts of a
  fused torch weight (timm qkv)."""
  theirs: tuple[str, ...]
  ours: str
  kind: str = "dense"
  layer: int | None = None
  bias: bool = True
  part: tuple[int, int] | None = None
  shape: tuple[int, ...] | None = None
  patch: int = 0  # kind patch: the patch size

  @property
  def name(self) -> str:
    return self.theirs[0]


def link(theirs: str | tuple[str, ...], ours: str, **kw) -> Link:
  return Link((theirs,) if isinstance(theirs, str) else tuple(theirs), ours, **kw)


def _vit_block(p: str, B: str, l: int, norms: tuple[str, str], attn: dict, fused_qkv: str | None,
               layerscale: tuple[str, str] | None) -> list[Link]:
  out = []
  for ours, theirs in zip(("norm1", "norm2"), norms):
    out += [link(p + theirs + ".weight", f"{B}/{ours}/scale", kind="vector", layer=l),
            link(p + theirs + ".bias", f"{B}/{ours}/bias", kind="vector", layer=l)]
  if fused_qkv:
    out += [link(p + fused_qkv, f"{B}/attn/{x}", kind="heads_in", layer=l, part=(i, 3))
            for i, x in enumerate("qkv")]
  for ours, theirs in attn.items():
    out.append(link(tuple(p + t for t in theirs), f"{B}/attn/{ours}",
                    kind="heads_out" if ours == "o" else "heads_in", layer=l))
  if layerscale:
    out += [link(p + layerscale[0], f"{B}/ls1", kind="vector", layer=l),
            link(p + layerscale[1], f"{B}/ls2", kind="vector", layer=l)]
  out += [link(p + "mlp.fc1", f"{B}/mlp/up", layer=l), link(p + "mlp.fc2", f"{B}/mlp/down", layer=l)]
  return out


def timm_vit_links(tower, used: int, prefix: str) -> list[Link]:
  """timm VisionTransformer blocks [0, used) + patch embedding (names under the tower)."""
  B = f"{prefix}/blocks/layers/block"
  out = [link("patch_embed.proj", f"{prefix}/patch_embed", kind="patch", patch=tower.patch_size)]
  for l in range(used):
    out += _vit_block(f"blocks.{l}.", B, l, ("norm1", "norm2"), {"o": ("attn.proj",)}, "attn.qkv",
                      ("ls1.gamma", "ls2.gamma") if tower.layerscale else None)
  return out


def hf_dinov2_links(tower, used: int, prefix: str = "vision/dino") -> list[Link]:
  """HF Dinov2WithRegisters layers [0, used) + patch embedding. The hub's checkpoints (and
  transformers 4) name the attention projections `attention.attention.query`...; transformers 5
  saves `attention.{q,k,v,o}_proj` (and still loads the hub's names, which are written)."""
  B = f"{prefix}/blocks/layers/block"
  out = [link("embeddings.patch_embeddings.projection", f"{prefix}/patch_embed", kind="patch",
              patch=tower.patch_size)]
  attn = {"q": ("attention.attention.query", "attention.q_proj"),
          "k": ("attention.attention.key", "attention.k_proj"),
          "v": ("attention.attention.value", "attention.v_proj"),
          "o": ("attention.output.dense", "attention.o_proj")}
  for l in range(used):
    out += _vit_block(f"encoder.layer.{l}.", B, l, ("norm1", "norm2"), attn, None,
                      ("layer_scale1.lambda1", "layer_scale2.lambda1"))
  return out


def hf_siglip_links(tower, used: int, prefix: str = "vision/siglip") -> list[Link]:
  """HF SiglipVisionModel layers [0, used) + patch embedding (names under `vision_model.`)."""
  B = f"{prefix}/blocks/layers/block"
  out = [link("embeddings.patch_embedding", f"{prefix}/patch_embed", kind="patch",
              patch=tower.patch_size)]
  attn = {x: (f"self_attn.{x}_proj",) for x in "qkv"} | {"o": ("self_attn.out_proj",)}
  for l in range(used):
    out += _vit_block(f"encoder.layers.{l}.", B, l, ("layer_norm1", "layer_norm2"), attn, None, None)
  return out


def hf_llama_links(depth: int, prefix: str = "llm") -> list[Link]:
  """HF LLaMA decoder layers and final norm (names under the LlamaForCausalLM root)."""
  B = f"{prefix}/layers/layers/block"
  out = [link("model.norm.weight", f"{prefix}/final_norm/scale", kind="vector")]
  for l in range(depth):
    p = f"model.layers.{l}."
    out += [link(p + "input_layernorm.weight", f"{B}/norm1/scale", kind="vector", layer=l),
            link(p + "post_attention_layernorm.weight", f"{B}/norm2/scale", kind="vector", layer=l)]
    out += [link(p + f"self_attn.{t}_proj", f"{B}/attn/{o}", layer=l, bias=False,
                 kind="heads_out" if o == "o" else "heads_in")
            for o, t in (("q", "q"), ("k", "k"), ("v", "v"), ("o", "o"))]
    out += [link(p + f"mlp.{t}_proj", f"{B}/mlp/{t}", layer=l, bias=False)
            for t in ("gate", "up", "down")]
  return out


def projector_links(n_layers: int, prefix: str = "vision/projector") -> list[Link]:
  """Prismatic FusedMLPProjector `projector.{0,2,4}` (also OpenVLA-HF `fc1..3`, a bare `0..4`)."""
  return [link((f"projector.{2 * i}", f"fc{i + 1}", f"{2 * i}"), f"{prefix}/fc{i + 1}")
          for i in range(n_layers)]


def dit_links(head: str, depth: int, cond_width: int, vis_tokens: bool) -> list[Link]:
  """A CogACT DiT (`net.*`) -> our head; vis_tokens adds DAM-VLA's `net.v_embedder.linear`.
  The position embedding (split into CogACT's rows and the visual rows) is not a link."""
  B = f"{head}/blocks/layers/block"
  out = [link("net.x_embedder.linear", f"{head}/action_proj"),
         link("net.t_embedder.mlp.0", f"{head}/t_mlp1"),
         link("net.t_embedder.mlp.2", f"{head}/t_mlp2"),
         link("net.z_embedder.linear", f"{head}/cond_proj"),
         link("net.z_embedder.uncondition", f"{head}/null_cond", kind="vector", shape=(1, cond_width)),
         link("net.final_layer.linear", f"{head}/final_proj")]
  if vis_tokens:
    out.append(link(DIT_VIS_EMBEDDER, f"{head}/vis_proj"))
  for l in range(depth):
    p = f"net.blocks.{l}."
    out += [link(p + "attn.qkv", f"{B}/attn/{x}", kind="heads_in", layer=l, part=(i, 3))
            for i, x in enumerate("qkv")]
    out += [link(p + "attn.proj", f"{B}/attn/o", kind="heads_out", layer=l),
            link(p + "mlp.fc1", f"{B}/mlp/up", layer=l), link(p + "mlp.fc2", f"{B}/mlp/down", layer=l)]
  return out


def router_links(layernorm: bool) -> list[Link]:
  """DAM-VLA's router: `fc` (Linear(D, 1)), with `norm` (LayerNorm) before it when configured."""
  out = [link("fc", "router/fc")]
  if layernorm:
    out += [link("norm.weight", "router/norm/scale", kind="vector"),
            link("norm.bias", "router/norm/bias", kind="vector")]
  return out


# ---- import: torch tensors -> our leaves ------------------------------------------------
def put(links: list[Link], w: ParamWriter, s) -> None:
  """Every link's torch tensor(s) from source `s` into the writer (shapes checked there)."""
  for k in links:
    if k.kind == "vector":
      name = k.name if len(k.theirs) == 1 else s.first_present(k.theirs, k.ours)
      put_vector(w, s, name, k.ours, k.layer)
      continue
    name = k.name
    if len(k.theirs) > 1:
      name = s.first_present([t + ".weight" for t in k.theirs], k.ours)[:-len(".weight")]
    if k.kind == "patch":
      put_patch_embed(w, s, name, k.ours, k.patch)
      continue
    rows = None
    if k.part is not None:
      exp = w.expected(f"{k.ours}/dense/kernel")
      n = exp[-2] * exp[-1]
      rows = slice(k.part[0] * n, (k.part[0] + 1) * n)
    put_linear(w, s, name, k.ours, k.layer, bias=k.bias, kind=k.kind, rows=rows)


# ---- export: our leaves -> torch tensors ------------------------------------------------
def _leaf(flat: dict, path: str, layer: int | None) -> np.ndarray:
  if path not in flat:
    raise KeyError(f"the params have no leaf {path!r}")
  x = np.asarray(flat[path])
  return x if layer is None else x[layer]


def _torch_weight(k: Link, kernel: np.ndarray) -> np.ndarray:
  """Our kernel -> the torch weight (inverse of writer.put_linear / put_patch_embed)."""
  kind = k.kind
  if kind == "patch":  # [(p, p, C), D] -> [D, C, p, p]
    return kernel.reshape(k.patch, k.patch, -1, kernel.shape[-1]).transpose(3, 2, 0, 1)
  if kind == "heads_out":  # [heads, head_dim, embed] -> [embed, heads * head_dim]
    return kernel.reshape(-1, kernel.shape[-1]).T
  return kernel.reshape(kernel.shape[0], -1).T  # dense / heads_in: [in, ...] -> [out, in]


def take(links: list[Link], flat: dict, into: dict[str, np.ndarray], prefix: str = "") -> dict:
  """Every link's torch tensor(s) from our flat params into `into` ({prefix + name: array});
  fused parts are concatenated in order. Returns `into`."""
  parts: dict[str, list] = {}
  for k in links:
    if k.kind == "vector":
      x = _leaf(flat, k.ours, k.layer)
      into[prefix + k.name] = x.reshape(k.shape) if k.shape else x
      continue
    tensors = {"weight": _torch_weight(k, _leaf(flat, f"{k.ours}/dense/kernel", k.layer))}
    if k.bias:
      tensors["bias"] = _leaf(flat, f"{k.ours}/dense/bias", k.layer).reshape(-1)
    for s, x in tensors.items():
      name = f"{prefix}{k.name}.{s}"
      if k.part is None:
        into[name] = x
      else:
        parts.setdefault(name, [None] * k.part[1])[k.part[0]] = x
  for name, xs in parts.items():
    into[name] = np.concatenate(xs, axis=0)
  return into
