"""Weight import (SPEC §1.1, §1.2, §1.4): tiny random HF / CogACT models converted and
compared with our forward pass in float32 (max abs error <= 1e-4)."""

from __future__ import annotations

import json
import os
import warnings

import numpy as np
import pytest

torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")
import torch.nn.functional as F  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import flax.linen as nn  # noqa: E402

from damvla_jax import config as C  # noqa: E402
from damvla_jax.convert import __main__ as convert_cli  # noqa: E402
from damvla_jax.convert import hf, readers, resampling, store, weights, writer  # noqa: E402
from damvla_jax.model import damvla, llm, vision  # noqa: E402

TOL = 1e-4
IMG = 42  # 3x3 patches of 14 px
ERRORS: dict[str, float] = {}


def record(name: str, ours, theirs) -> float:
  err = float(np.max(np.abs(np.asarray(ours, np.float64) - np.asarray(theirs, np.float64))))
  ERRORS[name] = err
  print(f"max abs error {name}: {err:.2e}")
  assert err <= TOL, f"{name}: max abs error {err:.3e} > {TOL}"
  return err


def tiny_config(overrides=()):
  """Debug config with widths matching the tiny HF models below (none a power of two)."""
  c = C.load_config("debug")
  m = c.model
  m.image_size = IMG
  m.dino.update(width=40, depth=3, heads=2, mlp_dim=80)
  m.siglip.update(width=48, depth=3, heads=3, mlp_dim=72)
  m.projector_hidden = (72, 56)
  m.llm.update(vocab_size=128, width=56, depth=3, heads=7, kv_heads=1, mlp_dim=88)
  m.head.update(width=36, depth=2, heads=3)
  m.dtype = "float32"
  return C.apply_overrides(c, list(overrides))


def randomize(module: "torch.nn.Module", seed: int) -> None:
  """Every parameter random (norm / LayerScale weights around 1), so nothing is trivially 0/1."""
  g = torch.Generator().manual_seed(seed)
  with torch.no_grad():
    for name, p in module.named_parameters():
      r = torch.randn(p.shape, generator=g)
      if p.ndim == 1 and ("norm" in name or "lambda" in name) and name.endswith(("weight", "lambda1")):
        p.copy_(1.0 + 0.1 * r)
      else:
        p.copy_(0.15 * r)


def hf_dinov2(seed=0, image_size=IMG):
  cfg = transformers.Dinov2WithRegistersConfig(
      hidden_size=40, num_hidden_layers=3, num_attention_heads=2, mlp_ratio=2, image_size=image_size,
      patch_size=14, num_register_tokens=4, layer_norm_eps=1e-6, hidden_act="gelu",
      attn_implementation="eager")
  m = transformers.Dinov2WithRegistersModel(cfg).eval()
  randomize(m, seed)
  return m


def hf_siglip(seed=1):
  cfg = transformers.SiglipVisionConfig(
      hidden_size=48, intermediate_size=72, num_hidden_layers=3, num_attention_heads=3,
      image_size=IMG, patch_size=14, attn_implementation="eager")
  m = transformers.SiglipVisionModel(cfg).eval()
  randomize(m, seed)
  return m


def hf_llama(seed=2, vocab=100):
  cfg = transformers.LlamaConfig(
      vocab_size=vocab, hidden_size=56, intermediate_size=88, num_hidden_layers=3,
      num_attention_heads=7, num_key_value_heads=1, rms_norm_eps=1e-5, max_position_embeddings=64,
      tie_word_embeddings=False, attn_implementation="eager")
  m = transformers.LlamaForCausalLM(cfg).eval()
  randomize(m, seed)
  return m


def images(seed=0, n=2, size=IMG):
  return np.random.default_rng(seed).normal(size=(n, size, size, 3)).astype(np.float32)


def to_nchw(x):
  return torch.from_numpy(np.ascontiguousarray(x.transpose(0, 3, 1, 2)))


def tower_apply(cfg, name, flat, x):
  sub = store.unflatten({k[len(f"vision/{name}/"):]: v for k, v in flat.items()
                           if k.startswith(f"vision/{name}/")})
  tower = vision.make_tower(cfg.model[name], cfg.model, name)
  return tower.apply({"params": jax.tree.map(jnp.asarray, sub)}, jnp.asarray(x))


@pytest.fixture(scope="module")
def dirs(tmp_path_factory):
  """The three tiny HF models, saved with save_pretrained (LLaMA sharded)."""
  root = tmp_path_factory.mktemp("hf")
  torch.manual_seed(0)
  models = dict(dinov2=hf_dinov2(), siglip=hf_siglip(), llama=hf_llama())
  out = {}
  with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    for k, m in models.items():
      d = root / k
      m.save_pretrained(d, max_shard_size="40KB" if k == "llama" else "1GB")
      out[k] = str(d)
  assert os.path.exists(os.path.join(out["llama"], "model.safetensors.index.json"))
  assert os.path.exists(os.path.join(out["dinov2"], "model.safetensors"))
  return out, models


# ------------------------------------------------------------------------------------------
# Resampling and vocabulary padding.
# ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("antialias", [False, True])
@pytest.mark.parametrize("src,dst", [((37, 37), (16, 16)), ((4, 4), (7, 7)), ((5, 7), (3, 9))])
def test_resample_matches_torch_bicubic(src, dst, antialias):
  pos = np.random.default_rng(0).normal(size=src + (6,)).astype(np.float32)
  ours = resampling.resample_pos_embed(pos, dst, antialias=antialias)
  ref = F.interpolate(torch.from_numpy(pos).permute(2, 0, 1)[None], size=dst, mode="bicubic",
                      align_corners=False, antialias=antialias)[0].permute(1, 2, 0).numpy()
  assert ours.shape == dst + (6,)
  record(f"resample {src}->{dst} aa={antialias}", ours, ref)


def test_pad_vocab_uses_mean_row():
  t = np.random.default_rng(0).normal(size=(5, 3)).astype(np.float32)
  p = hf.pad_vocab(t, 8, "t")
  np.testing.assert_array_equal(p[:5], t)
  np.testing.assert_allclose(p[5:], np.broadcast_to(t.mean(0), (3, 3)), rtol=1e-6)
  with pytest.raises(readers.ConversionError, match=r"vocabulary 5 is larger.*\(5, 3\) vs \(4, 3\)"):
    hf.pad_vocab(t, 4, "t")


# ------------------------------------------------------------------------------------------
# HF checkpoints vs HF forward.
# ------------------------------------------------------------------------------------------
def test_dinov2_reg_features_match_hf(dirs):
  d, models = dirs
  cfg = tiny_config()
  flat, info = weights.convert_params(cfg, dinov2=d["dinov2"])
  assert all(k.startswith("vision/dino/") for k in flat)
  x = images(0)
  with torch.no_grad():
    hs = models["dinov2"](pixel_values=to_nchw(x), output_hidden_states=True).hidden_states[-2].numpy()
  out = tower_apply(cfg, "dino", flat, x)
  record("dinov2 CLS", out["cls"], hs[:, 0])
  record("dinov2 registers", out["registers"], hs[:, 1:5])
  record("dinov2 patches", out["patches"], hs[:, 5:])


def test_dinov2_hf_interpolated_position_embedding(tmp_path):
  """HF model pretrained at 70 px (5x5 grid) run on 42 px images interpolates its position
  embedding on the fly (bicubic, antialias=True); our offline resampling matches it."""
  m = hf_dinov2(seed=5, image_size=70)
  with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    m.save_pretrained(tmp_path / "d70")
  cfg = tiny_config()
  flat, _ = weights.convert_params(cfg, dinov2=str(tmp_path / "d70"))
  assert flat["vision/dino/pos_embed"].shape == (1, 9, 40)
  x = images(1)
  with torch.no_grad():
    hs = m(pixel_values=to_nchw(x), output_hidden_states=True).hidden_states[-2].numpy()
  out = tower_apply(cfg, "dino", flat, x)
  record("dinov2 interpolated CLS", out["cls"], hs[:, 0])
  record("dinov2 interpolated patches", out["patches"], hs[:, 5:])


def test_siglip_patch_features_match_hf(dirs):
  d, models = dirs
  cfg = tiny_config()
  flat, _ = weights.convert_params(cfg, siglip=d["siglip"])
  x = images(2)
  with torch.no_grad():
    hs = models["siglip"](pixel_values=to_nchw(x), output_hidden_states=True).hidden_states[-2].numpy()
  record("siglip patches", tower_apply(cfg, "siglip", flat, x)["patches"], hs)


def test_llama_logits_and_hidden_states_match_hf(dirs):
  """GQA (7 query heads, 1 KV head), sharded safetensors, vocab 100 padded to 128."""
  d, models = dirs
  cfg = tiny_config()
  flat, _ = weights.convert_params(cfg, llama=d["llama"], lm_head=True)
  params = store.unflatten({k[4:]: jnp.asarray(v) for k, v in flat.items() if k.startswith("llm/")})
  params["reasoning_token"] = jnp.zeros((cfg.model.llm.width,))  # DAM-VLA's own, not converted
  lm = llm.make_llm(cfg.model, lm_head=True)
  tokens = np.random.default_rng(0).integers(0, 100, (2, 11))
  hf = models["llama"]
  with torch.no_grad():
    o = hf(torch.from_numpy(tokens), output_hidden_states=True)
    final = hf.model(torch.from_numpy(tokens)).last_hidden_state.numpy()
  h, logits = lm.apply({"params": params}, jnp.asarray(tokens))
  record("llama logits", logits[..., :100], o.logits.numpy())
  record("llama final hidden", h, final)
  # Padded rows: the mean of the real lm_head rows.
  w = hf.lm_head.weight.detach().numpy()
  record("llama padded logits", logits[..., 100:], np.broadcast_to(
      (final @ w.mean(0))[..., None], logits[..., 100:].shape))
  # Per-layer hidden states at one position per example (HF hidden_states[l + 1]).
  pos = np.array([4, 9])
  emb = lm.apply({"params": params}, jnp.asarray(tokens), method=lambda mod, t: mod.embed(t))
  _, per_layer = lm.apply({"params": params}, emb, jnp.asarray(pos), method=llm.Llama.decode)
  for l in range(cfg.model.llm.depth - 1):  # HF's last entry is after the final norm
    ref = o.hidden_states[l + 1].numpy()[np.arange(2), pos]
    record(f"llama layer {l + 1} hidden", per_layer[l], ref)
  np.testing.assert_array_equal(flat["llm/cognition_token"], flat["llm/embed/embedding"][2])


# ------------------------------------------------------------------------------------------
# Mismatched checkpoints.
# ------------------------------------------------------------------------------------------
def _edit_safetensors(src_dir, dst_dir, edit):
  from safetensors.torch import load_file, save_file
  os.makedirs(dst_dir, exist_ok=True)
  sd = load_file(os.path.join(src_dir, "model.safetensors"))
  edit(sd)
  save_file(sd, os.path.join(dst_dir, "model.safetensors"))
  return str(dst_dir)


def test_mismatched_checkpoints_name_the_tensor_and_both_shapes(dirs, tmp_path):
  d, _ = dirs
  # Wrong size: the model is configured 44 wide, the checkpoint is 40 wide.
  wide = tiny_config(["--config.model.dino.width=44"])
  with pytest.raises(readers.ConversionError) as e:
    weights.convert_params(wide, dinov2=_edit_safetensors(d["dinov2"], tmp_path / "nocfg", lambda sd: None))
  msg = str(e.value)
  print(msg)
  assert "embeddings.position_embeddings" in msg and "(1, 10, 40)" in msg and "44" in msg
  # ... and with config.json present the disagreeing field is named first.
  with pytest.raises(readers.ConversionError, match=r"hidden_size=40 .*model.dino.width=44"):
    weights.convert_params(wide, dinov2=d["dinov2"])
  cfg = tiny_config()
  # Wrong size inside a block.
  def shrink(sd):
    sd["encoder.layer.1.mlp.fc1.weight"] = sd["encoder.layer.1.mlp.fc1.weight"][:50].clone()
  with pytest.raises(readers.ConversionError,
                     match=r"encoder\.layer\.1\.mlp\.fc1\.weight' has shape \(50, 40\).*needs \(80, 40\)"):
    weights.convert_params(cfg, dinov2=_edit_safetensors(d["dinov2"], tmp_path / "small", shrink))
  # Missing tensor.
  def drop(sd):
    del sd["encoder.layer.0.layer_scale2.lambda1"]
  with pytest.raises(readers.ConversionError, match=r"missing tensor 'encoder\.layer\.0\.layer_scale2\.lambda1'"):
    weights.convert_params(cfg, dinov2=_edit_safetensors(d["dinov2"], tmp_path / "missing", drop))
  # Extra tensor.
  def add(sd):
    sd["encoder.layer.0.attention.extra.weight"] = torch.zeros(3, 5)
  with pytest.raises(readers.ConversionError, match=r"unexpected tensor.*encoder\.layer\.0\.attention\.extra\.weight \(3, 5\)"):
    weights.convert_params(cfg, dinov2=_edit_safetensors(d["dinov2"], tmp_path / "extra", add))
  # Wrong depth (LLaMA: 3 layers in the checkpoint, 4 in the model).
  with pytest.raises(readers.ConversionError, match=r"num_hidden_layers=3 .*model.llm.depth=4"):
    weights.convert_params(tiny_config(["--config.model.llm.depth=4"]), llama=d["llama"])


# ------------------------------------------------------------------------------------------
# CogACT release format.
# ------------------------------------------------------------------------------------------
class RefDiT(torch.nn.Module):
  """A torch reference DiT following CogACT's published `action_model/models.py` forward:
  x_embedder -> [t_embedder(t) + z_embedder(z)] prepended -> + positional_embedding -> pre-LN
  blocks (no affine, eps 1e-6; timm Attention with fused qkv; tanh-GELU MLP) -> final_layer;
  the condition output is dropped."""

  def __init__(self, hidden, depth, heads, token_size, horizon=16, action_dim=7):
    super().__init__()
    L = torch.nn.Linear
    self.heads = heads
    self.x_embedder = torch.nn.Module()
    self.x_embedder.linear = L(action_dim, hidden)
    self.history_embedder = torch.nn.Module()
    self.history_embedder.linear = L(action_dim, hidden)  # CogACT carries it, unused
    self.t_embedder = torch.nn.Module()
    self.t_embedder.mlp = torch.nn.Sequential(L(256, hidden), torch.nn.SiLU(), L(hidden, hidden))
    self.z_embedder = torch.nn.Module()
    self.z_embedder.linear = L(token_size, hidden)
    self.z_embedder.uncondition = torch.nn.Parameter(torch.zeros(1, token_size))
    self.positional_embedding = torch.nn.Parameter(torch.zeros(horizon + 1, hidden))
    self.blocks = torch.nn.ModuleList()
    for _ in range(depth):
      b = torch.nn.Module()
      b.attn = torch.nn.Module()
      b.attn.qkv, b.attn.proj = L(hidden, 3 * hidden), L(hidden, hidden)
      b.mlp = torch.nn.Module()
      b.mlp.fc1, b.mlp.fc2 = L(hidden, 4 * hidden), L(4 * hidden, hidden)
      self.blocks.append(b)
    self.final_layer = torch.nn.Module()
    self.final_layer.linear = L(hidden, action_dim)

  @staticmethod
  def t_freq(t, dim=256, max_period=10000):
    half = dim // 2
    freqs = torch.exp(-np.log(max_period) * torch.arange(half, dtype=torch.float32) / half)
    args = t[:, None].float() * freqs[None]
    return torch.cat([torch.cos(args), torch.sin(args)], dim=-1)

  def forward(self, x, t, z, drop=None):
    ln = lambda h: F.layer_norm(h, h.shape[-1:], eps=1e-6)
    if drop is not None:
      z = torch.where(drop[:, None, None], self.z_embedder.uncondition, z)
    c = self.t_embedder.mlp(self.t_freq(t))[:, None] + self.z_embedder.linear(z)
    h = torch.cat([c, self.x_embedder.linear(x)], dim=1) + self.positional_embedding
    B, N, D = h.shape
    for b in self.blocks:
      qkv = b.attn.qkv(ln(h)).reshape(B, N, 3, self.heads, D // self.heads).permute(2, 0, 3, 1, 4)
      a = F.scaled_dot_product_attention(qkv[0], qkv[1], qkv[2])
      h = h + b.attn.proj(a.transpose(1, 2).reshape(B, N, D))
      h = h + b.mlp.fc2(F.gelu(b.mlp.fc1(ln(h)), approximate="tanh"))
    return self.final_layer.linear(ln(h))[:, 1:]


def timm_vit_state(hf_sd: dict, kind: str) -> dict:
  """HF DINOv2-reg / SigLIP state dict renamed to timm VisionTransformer names (Prismatic's
  `featurizer` / `fused_featurizer`): fused qkv, LayerScale `ls*.gamma`, no_embed_class."""
  out = {}
  if kind == "dino":
    pos = hf_sd["embeddings.position_embeddings"]
    out["cls_token"] = hf_sd["embeddings.cls_token"] + pos[:, :1]
    out["reg_token"] = hf_sd["embeddings.register_tokens"]
    out["pos_embed"] = pos[:, 1:]
    out["mask_token"] = hf_sd["embeddings.mask_token"]
    pe, lay, att = "embeddings.patch_embeddings.projection", "encoder.layer", "attention."
    names = dict(norm1="norm1", norm2="norm2", q="attention.q_proj", k="attention.k_proj",
                 v="attention.v_proj", o="attention.o_proj")
    out["norm.weight"], out["norm.bias"] = hf_sd["layernorm.weight"], hf_sd["layernorm.bias"]
  else:
    out["pos_embed"] = hf_sd["embeddings.position_embedding.weight"][None]
    pe, lay = "embeddings.patch_embedding", "encoder.layers"
    names = dict(norm1="layer_norm1", norm2="layer_norm2", q="self_attn.q_proj", k="self_attn.k_proj",
                 v="self_attn.v_proj", o="self_attn.out_proj")
    out["norm.weight"], out["norm.bias"] = hf_sd["post_layernorm.weight"], hf_sd["post_layernorm.bias"]
    out["attn_pool.latent"] = hf_sd["head.probe"]
  out["patch_embed.proj.weight"], out["patch_embed.proj.bias"] = hf_sd[pe + ".weight"], hf_sd[pe + ".bias"]
  depth = len({k.split(".")[2] for k in hf_sd if k.startswith(lay + ".")})
  for l in range(depth):
    p, q = f"{lay}.{l}.", f"blocks.{l}."
    for ours in ("norm1", "norm2"):
      for s in ("weight", "bias"):
        out[q + f"{ours}.{s}"] = hf_sd[p + f"{names[ours]}.{s}"]
    for s in ("weight", "bias"):
      out[q + f"attn.qkv.{s}"] = torch.cat([hf_sd[p + f"{names[x]}.{s}"] for x in "qkv"], 0)
      out[q + f"attn.proj.{s}"] = hf_sd[p + f"{names['o']}.{s}"]
      out[q + f"mlp.fc1.{s}"] = hf_sd[p + f"mlp.fc1.{s}"]
      out[q + f"mlp.fc2.{s}"] = hf_sd[p + f"mlp.fc2.{s}"]
    if kind == "dino":
      out[q + "ls1.gamma"] = hf_sd[p + "layer_scale1.lambda1"]
      out[q + "ls2.gamma"] = hf_sd[p + "layer_scale2.lambda1"]
  return out


@pytest.fixture(scope="module")
def cogact(dirs, tmp_path_factory):
  """A CogACT-format .pt ({"model": {vision_backbone, projector, llm_backbone, action_model}})
  from the tiny HF models (renamed to timm / Prismatic names) and a random reference DiT."""
  _, models = dirs
  cfg = tiny_config()
  m = cfg.model
  dino = {k: v.clone() for k, v in models["dinov2"].state_dict().items()}
  sig = {k: v.clone() for k, v in models["siglip"].state_dict().items()}
  lm = hf_llama(seed=7, vocab=m.llm.vocab_size)
  proj = torch.nn.Sequential(torch.nn.Linear(88, 72), torch.nn.GELU(), torch.nn.Linear(72, 56),
                             torch.nn.GELU(), torch.nn.Linear(56, 56))
  ref = RefDiT(m.head.width, m.head.depth, m.head.heads, m.llm.width)
  randomize(proj, 8)
  randomize(ref, 9)
  vb = {f"featurizer.{k}": v for k, v in timm_vit_state(dino, "dino").items()}
  vb.update({f"fused_featurizer.{k}": v for k, v in timm_vit_state(sig, "siglip").items()})
  state = {"model": {
      "vision_backbone": vb,
      "projector": {f"projector.{k}": v for k, v in proj.state_dict().items()},
      "llm_backbone": {f"llm.{k}": v for k, v in lm.state_dict().items()},
      "action_model": {f"net.{k}": v for k, v in ref.state_dict().items()},
  }}
  path = tmp_path_factory.mktemp("cogact") / "CogACT-tiny.pt"
  torch.save(state, path)
  return str(path), dict(models, proj=proj, ref=ref, lm=lm)


def test_cogact_checkpoint_converts_and_matches(cogact, tmp_path):
  path, mods = cogact
  cfg = tiny_config(["--config.ablation.vt=false"])  # heads see f_cog only = CogACT's DiT
  out_dir = tmp_path / "init"
  with pytest.warns(UserWarning, match="exact GELU"):
    weights.convert_to_dir(cfg, str(out_dir), cogact=path)
  assert sorted(os.listdir(out_dir)) == ["convert.json", "params"]
  info = store.read_info(str(out_dir))
  assert info["cogact"]["heads"] == ["arm_head", "gripper_head"]
  # load_params: onto the model's abstract params (dtype float32, device 0); the leaves CogACT
  # has no counterpart for get the model's own init (seed 0), as Trainer.init would give them.
  model = damvla.build_model(cfg)
  init = jax.jit(lambda r: nn.meta.unbox(model.init(r, *damvla.init_inputs(cfg, 1))["params"]))
  abstract = jax.eval_shape(init, jax.random.key(0))
  params = store.load_params(str(out_dir), abstract)
  assert jax.tree.structure(params) == jax.tree.structure(abstract)
  assert sorted(info["not_converted"]) == ["llm/reasoning_token", "router/fc/dense/bias",
                                           "router/fc/dense/kernel"]
  fresh = init(jax.random.key(0))
  np.testing.assert_array_equal(params["llm"]["reasoning_token"], fresh["llm"]["reasoning_token"])
  partial = store.load_params(str(out_dir), abstract, partial=True)
  assert "router" not in partial and "reasoning_token" not in partial["llm"]
  merged = store.merge_params(fresh, partial)
  assert all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(merged), jax.tree.leaves(params)))
  # Vision through timm names equals HF's features.
  x = images(3)
  flat = store.flatten_tree(params)
  dino_out = tower_apply(cfg, "dino", flat, x)
  sig_out = tower_apply(cfg, "siglip", flat, x)
  with torch.no_grad():
    hd = mods["dinov2"](pixel_values=to_nchw(x), output_hidden_states=True).hidden_states[-2].numpy()
    hsig = mods["siglip"](pixel_values=to_nchw(x), output_hidden_states=True).hidden_states[-2].numpy()
  record("cogact dino CLS", dino_out["cls"], hd[:, 0])
  record("cogact dino patches", dino_out["patches"], hd[:, 5:])
  record("cogact siglip patches", sig_out["patches"], hsig)
  # Projector (Prismatic Sequential 0/2/4).
  fused = np.random.default_rng(4).normal(size=(2, 9, 88)).astype(np.float32)
  pj = vision.Projector(tuple(cfg.model.projector_hidden), cfg.model.llm.width)
  ours = pj.apply({"params": params["vision"]["projector"]}, jnp.asarray(fused))
  with torch.no_grad():
    record("cogact projector", ours, mods["proj"](torch.from_numpy(fused)).numpy())
  # LLM final hidden states.
  tokens = np.random.default_rng(5).integers(0, 128, (2, 9))
  h, _ = llm.make_llm(cfg.model).apply({"params": params["llm"]}, jnp.asarray(tokens))
  with torch.no_grad():
    record("cogact llm hidden", h, mods["lm"].model(torch.from_numpy(tokens)).last_hidden_state.numpy())
  # Both DiT heads equal each other and the reference DiT (conditional and CFG-dropped).
  rng = np.random.default_rng(6)
  xt = rng.normal(size=(3, 16, 7)).astype(np.float32)
  t = np.array([0, 37, 99])
  z = rng.normal(size=(3, 56)).astype(np.float32)
  drop = np.array([False, True, False])
  with torch.no_grad():
    ref = mods["ref"](torch.from_numpy(xt), torch.from_numpy(t), torch.from_numpy(z)[:, None],
                      torch.from_numpy(drop)).numpy()
  outs = {}
  for h in ("arm", "gripper"):
    outs[h] = np.asarray(model.apply({"params": params}, h, jnp.asarray(xt), jnp.asarray(t),
                                     jnp.asarray(z), None, jnp.asarray(drop), method=damvla.DAMVLA.denoise))
    record(f"cogact DiT {h} head", outs[h], ref)
  np.testing.assert_array_equal(outs["arm"], outs["gripper"])


def test_cogact_with_visual_tokens_keeps_vis_proj_initialised(cogact, tmp_path):
  path, mods = cogact
  cfg = tiny_config(["--config.model.siglip.act=gelu"])  # CogACT's timm SigLIP: exact GELU
  with warnings.catch_warnings():
    warnings.simplefilter("error")  # no GELU warning now
    flat, info = weights.convert_params(cfg, cogact=path, dtype="bfloat16")
  assert not any("vis_proj" in k for k in flat)
  assert all(v.dtype == jnp.bfloat16 for v in flat.values())
  sd = mods["ref"].state_dict()
  cpos = sd["positional_embedding"].numpy()
  for head, n_vis in (("arm_head", 1), ("gripper_head", 4)):
    pos = flat[f"{head}/pos_embed"].astype(np.float32)[0]
    assert pos.shape[0] == 1 + n_vis + 16
    np.testing.assert_allclose(pos[0], cpos[0], atol=1e-2)
    np.testing.assert_allclose(pos[1 + n_vis:], cpos[1:], atol=1e-2)
    np.testing.assert_array_equal(flat[f"{head}/blocks/layers/block/attn/q/dense/kernel"],
                                  flat["arm_head/blocks/layers/block/attn/q/dense/kernel"])
  # A bf16 checkpoint restores as the model's float32.
  d = store.save_params(flat, str(tmp_path / "bf16"), info)
  model = damvla.build_model(cfg)
  abstract = jax.eval_shape(lambda r: nn.meta.unbox(model.init(r, *damvla.init_inputs(cfg, 1))["params"]),
                            jax.random.key(0))
  loaded = store.load_params(d, abstract, config=cfg)
  k = loaded["arm_head"]["final_proj"]["dense"]["kernel"]
  fresh = jax.jit(lambda r: nn.meta.unbox(model.init(r, *damvla.init_inputs(cfg, 1))["params"]))(
      jax.random.key(0))
  np.testing.assert_array_equal(loaded["gripper_head"]["vis_proj"]["dense"]["kernel"],
                                fresh["gripper_head"]["vis_proj"]["dense"]["kernel"])
  assert k.dtype == jnp.float32
  np.testing.assert_array_equal(np.asarray(k), flat["arm_head/final_proj/dense/kernel"].astype(np.float32))
  # Restoring into a model of another size names the leaf and both shapes.
  other = tiny_config(["--config.model.head.width=48"])
  om = damvla.build_model(other)
  oabs = jax.eval_shape(lambda r: nn.meta.unbox(om.init(r, *damvla.init_inputs(other, 1))["params"]),
                        jax.random.key(0))
  with pytest.raises(readers.ConversionError, match=r"arm_head/.* has shape .*expects"):
    store.load_params(d, oabs, partial=True)


def test_cli_writes_atomically(dirs, tmp_path, capsys):
  d, _ = dirs
  out = tmp_path / "ckpt"
  over = ["--config.model.image_size=42", "--config.model.dino.width=40", "--config.model.dino.heads=2",
          "--config.model.dino.mlp_dim=80"]
  rc = convert_cli.main(["--config=debug", *over, f"--out={out}", f"--dinov2={d['dinov2']}"])
  assert rc == 0 and (out / "params").is_dir()
  assert "init_from" in capsys.readouterr().out
  assert not [p for p in os.listdir(tmp_path) if ".tmp-" in p]
  # Bad input is one line naming it, exit 2: an existing output, a source of another shape.
  with pytest.raises(SystemExit) as e:
    convert_cli.main(["--config=debug", *over, f"--out={out}", f"--dinov2={d['dinov2']}"])
  assert e.value.code == 2 and "exists (pass --overwrite)" in capsys.readouterr().err
  # A failed conversion leaves neither the output nor a temp folder behind.
  bad = tmp_path / "bad"
  with pytest.raises(SystemExit) as e:
    convert_cli.main(["--config=debug", f"--out={bad}", f"--dinov2={d['dinov2']}"])
  err = capsys.readouterr().err
  assert e.value.code == 2 and len(err.strip().splitlines()) == 1 and "Traceback" not in err
  assert not bad.exists() and not [p for p in os.listdir(tmp_path) if ".tmp-" in p]
  info = json.loads((out / "convert.json").read_text())
  assert info["leaves"]["vision/dino/pos_embed"] == [[1, 9, 40], "float32"]


def test_zz_print_errors():
  print("\nmax abs errors:", json.dumps(ERRORS, indent=1))


def test_init_from_restores_onto_fsdp_shardings(dirs, tmp_path):
  """train.py's --config.init_from path: converted leaves land on the Trainer's NamedShardings
  (fsdp over 4 fake devices), the rest is the Trainer's own init."""
  from damvla_jax import sharding, step
  d, models = dirs
  over = ["--config.model.image_size=42", "--config.model.dino.width=40", "--config.model.dino.heads=2",
          "--config.model.dino.mlp_dim=80", "--config.mesh.data=1", "--config.mesh.fsdp=4"]
  cfg = C.load_config("debug", over)
  out = weights.convert_to_dir(cfg, str(tmp_path / "init"), dinov2=d["dinov2"])
  mesh = sharding.make_mesh(cfg.mesh, jax.devices()[:4])
  trainer = step.Trainer(cfg, mesh)
  state = store.init_state_from(trainer, out)
  kernel = state.params["vision"]["dino"]["blocks"]["layers"]["block"]["mlp"]["up"]["dense"]["kernel"]
  assert kernel.sharding == trainer.state_shardings.params["vision"]["dino"]["blocks"]["layers"][
      "block"]["mlp"]["up"]["dense"]["kernel"]
  assert len(kernel.sharding.device_set) == 4
  hf = models["dinov2"].state_dict()["encoder.layer.1.mlp.fc1.weight"].numpy()
  np.testing.assert_array_equal(np.asarray(kernel)[1], hf.T)
  emb = state.params["llm"]["embed"]["embedding"]  # not converted: the model's own init, sharded
  assert emb.sharding == trainer.state_shardings.params["llm"]["embed"]["embedding"]
  assert 0.01 < float(jnp.std(emb)) < 0.03  # normal(0.02)


def test_memmap_stacking_round_trips(dirs, tmp_path, monkeypatch):
  """The streaming path (stacked leaves in np.memmap scratch files) saves the same numbers."""
  d, _ = dirs
  cfg = tiny_config()
  ram, _ = weights.convert_params(cfg, llama=d["llama"])
  monkeypatch.setattr(writer, "MEMMAP_MIN_BYTES", 0)
  seen = []
  orig = writer.ParamWriter.finish
  def finish(self):
    out = orig(self)
    seen.extend(k for k, v in out.items() if isinstance(v, np.memmap))
    return out
  monkeypatch.setattr(writer.ParamWriter, "finish", finish)
  out = weights.convert_to_dir(cfg, str(tmp_path / "mm"), llama=d["llama"])
  assert "llm/layers/layers/block/mlp/up/dense/kernel" in seen
  assert sorted(os.listdir(out)) == ["convert.json", "params"]  # scratch removed
  abstract = {k: jax.ShapeDtypeStruct(v.shape, v.dtype) for k, v in ram.items()}
  loaded = store.flatten_tree(store.load_params(out, store.unflatten(abstract), partial=True))
  for k, v in ram.items():
    np.testing.assert_array_equal(np.asarray(loaded[k]), v, err_msg=k)
