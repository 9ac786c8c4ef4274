"""DAM-VLA wiring (the paper's Figure 3): VLM -> router -> the routed DiT head.

    f_vis, f_cls, f_reg = Vision(image)                 §1.1
    f_rea, f_cog       = LLM([BOS, f_vis, prompt, <rea>, <cog>])   §1.2
    w                  = sigmoid(Router(f_rea))         §1.3 (DL off: Router(f_cog))
    eps_arm            = ArmHead(x_t, t, f_cog, f_cls)       §1.4
    eps_grip           = GripperHead(x_t, t, f_cog, f_reg)
DAM off: one `action` head (the CogACT baseline). VT off: heads see f_cog only.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import flax.linen as nn

from damvla_jax import diffusion
from damvla_jax.model import dit, llm, router, vision
from damvla_jax.model.layout import Layout

ARM_HEAD, GRIPPER_HEAD, SINGLE_HEAD = "arm", "gripper", "action"


def head_names(ablation) -> tuple[str, ...]:
  return (ARM_HEAD, GRIPPER_HEAD) if ablation.dam else (SINGLE_HEAD,)


def head_visual_tokens(head: str, latents: dict, ablation):
  """The visual tokens a head is conditioned on (None with VT off)."""
  if not ablation.vt:
    return None
  if head == ARM_HEAD:
    return latents["f_cls"]
  if head == GRIPPER_HEAD:
    return latents["f_reg"]
  return jnp.concatenate([latents["f_cls"], latents["f_reg"]], axis=1)


class DAMVLA(nn.Module):
  model_cfg: Any
  ablation: Any
  layout: Layout  # how the program lowers the model (layout.py); build_model's default: training's

  def setup(self):
    m, ab, lay = self.model_cfg, self.ablation, self.layout
    self.vision = vision.VisionBackbone(m, lay)
    self.llm = llm.make_llm(m, layout=lay)
    self.router = router.Router(layernorm=m.router_layernorm)
    n_reg = m.dino.num_registers
    n_vis = {ARM_HEAD: 1, GRIPPER_HEAD: n_reg, SINGLE_HEAD: 1 + n_reg}
    self.heads = {h: dit.make_head(m, n_vis[h] if ab.vt else 0, name=f"{h}_head", layout=lay)
                  for h in head_names(ab)}

  def encode(self, image, tokens, token_mask, vis: dict | None = None):
    """One VLM forward -> dict(f_rea, f_cog [B, D], f_cls [B, 1, Dv], f_reg [B, R, Dv], router_logit [B]).
    vis: `see`'s output when another program computed it (the vision params are then not read)."""
    v = self.vision(image) if vis is None else vis
    f_rea, f_cog = self.llm.latents(v["f_vis"], tokens, token_mask)
    logit = self.router(f_rea if self.ablation.dl else f_cog)
    return dict(f_rea=f_rea, f_cog=f_cog, f_cls=v["f_cls"].astype(jnp.float32),
                f_reg=v["f_reg"].astype(jnp.float32), router_logit=logit)

  def see(self, image, dino: dict | None = None):
    """§1.1 alone: VisionBackbone's dict(f_vis, f_cls, f_reg); dino as VisionBackbone's."""
    return self.vision(image, dino)

  def denoise(self, head: str, x_t, t, f_cog, vis, drop=None):
    """eps prediction of one head: x_t [B, H, A], t int[B] -> [B, H, A]."""
    return self.heads[head](x_t, t, f_cog, vis, drop)

  def __call__(self, image, tokens, token_mask):
    """Touches every parameter (used for init): latents + each head at t = 0."""
    lat = self.encode(image, tokens, token_mask)
    b = image.shape[0]
    x = jnp.zeros((b, self.model_cfg.horizon, self.model_cfg.action_dim), jnp.float32)
    t = jnp.zeros((b,), jnp.int32)
    eps = {h: self.denoise(h, x, t, lat["f_cog"], head_visual_tokens(h, lat, self.ablation))
           for h in head_names(self.ablation)}
    return lat, eps


def build_model(config, layout: Layout | None = None) -> DAMVLA:
  """The model of `config`, lowered as `layout` (default: training's, Layout.of(config.model))."""
  return DAMVLA(config.model, config.ablation, layout or Layout.of(config.model))


def init_inputs(config, batch_size: int = 1):
  s, L = config.model.image_size, config.data.max_text_len
  return (jnp.zeros((batch_size, s, s, 3), jnp.uint8), jnp.ones((batch_size, L), jnp.int32),
          jnp.ones((batch_size, L), bool))


def sample_head(model: DAMVLA, params, head: str, latents: dict, key, config, x_init=None):
  """DDIM (10 steps, eta 0) with CFG for one head over the whole batch -> [B, H, A] in [-1, 1]."""
  m = config.model
  d = m.diffusion
  sched = diffusion.make_schedule(d.train_steps, d.schedule)
  f_cog = latents["f_cog"]
  vis = head_visual_tokens(head, latents, config.ablation)
  pair = lambda v: None if v is None else jnp.concatenate([v, v])  # CFG: cond + null rows
  f_cog2, vis2 = pair(f_cog), pair(vis)
  eps_cd = lambda x, t, drop: model.apply({"params": params}, head, x, t, f_cog2, vis2, drop,
                                          method=DAMVLA.denoise)
  eps_fn = diffusion.cfg_eps(eps_cd, d.cfg_scale)
  b = f_cog.shape[0]
  return diffusion.ddim_sample(eps_fn, sched, (b, m.horizon, m.action_dim), key,
                               train_steps=d.train_steps, sample_steps=d.ddim_steps,
                               clip_denoised=d.clip_denoised, x_init=x_init,
                               unroll=model.layout.ddim_unroll)


def predict(model: DAMVLA, params, image, tokens, token_mask, key, config):
  """Inference (SPEC §1.7): one VLM forward, then only the routed head's DDIM loop.

  Returns dict(actions [B, H, A] normalised in [-1, 1], router_weight [B], head int[B]
  (0 arm, 1 gripper)). With batch 1 the unrouted head is never run: a lax.cond picks the
  routed head's program. With larger batches both heads run and each example takes its routed
  head's output (as a vmapped batch-1 cond does).
  """
  lat = model.apply({"params": params}, image, tokens, token_mask, method=DAMVLA.encode)
  return predict_from_latents(model, params, lat, key, config)


def predict_from_latents(model: DAMVLA, params, lat: dict, key, config):
  """`predict` after the VLM: the route and the routed head's DDIM loop from `encode`'s
  latents (params: the heads' subtrees suffice)."""
  w = jax.nn.sigmoid(lat["router_logit"])
  b = lat["f_cog"].shape[0]
  if not config.ablation.dam:
    actions = sample_head(model, params, SINGLE_HEAD, lat, key, config)
    return dict(actions=actions, router_weight=w, head=jnp.zeros((b,), jnp.int32))
  route = router.route(lat["router_logit"])
  x_init = jax.random.normal(key, (b, config.model.horizon, config.model.action_dim))
  run = lambda h: sample_head(model, params, h, lat, key, config, x_init=x_init)
  if b == 1:
    actions = jax.lax.cond(route[0] == router.GRIPPER, lambda: run(GRIPPER_HEAD), lambda: run(ARM_HEAD))
  else:
    actions = jnp.where((route == router.GRIPPER)[:, None, None], run(GRIPPER_HEAD), run(ARM_HEAD))
  return dict(actions=actions, router_weight=w, head=route)
