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


def predict(model: DAMVLA, params, image, tokens, token_mask, keys, config):
  """Inference (SPEC §1.7): one VLM forward, then only the routed head's DDIM loop for each
  example. keys: PRNG keys [B], one per example (its noise depends on its key alone, so a batch
  gives each example the chunk a batch of one gives it).

  Returns dict(actions [B, H, A] normalised in [-1, 1], router_weight [B], head int[B]
  (0 arm, 1 gripper)). See predict_from_latents for how a batch is split between the heads.
  """
  lat = model.apply({"params": params}, image, tokens, token_mask, method=DAMVLA.encode)
  return predict_from_latents(model, params, lat, keys, config)


def initial_noise(keys, config) -> jax.Array:
  """x_T per example, float32[B, H, A]: row i is what a batch of one draws from keys[i]
  (jax.random.normal(keys[i], (1, H, A))[0])."""
  shape = (1, config.model.horizon, config.model.action_dim)
  return jax.vmap(lambda k: jax.random.normal(k, shape)[0])(keys)


# A head runs on its examples padded to the next of these fractions of the batch (plus 0: not
# at all), so a program holds ROUTE_BUCKETS + 1 static sizes per head whatever the routes.
ROUTE_BUCKETS = 4


def route_group_sizes(batch: int, buckets: int = ROUTE_BUCKETS) -> tuple[int, ...]:
  """The row counts a head can run on in a batch of `batch`, ascending: 0, then batch * k /
  buckets rounded up for k = 1..buckets (32: 0, 8, 16, 24, 32; 3: 0, 1, 2, 3)."""
  return tuple(sorted({-(-batch * k // buckets) for k in range(buckets + 1)}))


def route_groups(route: jax.Array, buckets: int = ROUTE_BUCKETS):
  """How a batch of B examples with heads `route` int[B] (0 arm, 1 gripper) is split.

  Returns (order int[B]: the examples sorted by head, stable, so arm examples come first;
  n_gripper: how many route to the gripper head; arm_index, gripper_index: which of
  route_group_sizes(B) each head runs on, the smallest that holds its examples). In sorted
  order the arm head runs on the first sizes[arm_index] rows, the gripper head on the last
  sizes[gripper_index]; together at most B + B / buckets rows (both heads on every row: 2 B).
  """
  b = route.shape[0]
  sizes = jnp.asarray(route_group_sizes(b, buckets), jnp.int32)
  order = jnp.argsort(route, stable=True)
  n_gripper = jnp.sum(route == router.GRIPPER).astype(jnp.int32)
  index = lambda n: jnp.sum(sizes < n).astype(jnp.int32)  # the first size >= n
  return order, n_gripper, index(b - n_gripper), index(n_gripper)


def predict_from_latents(model: DAMVLA, params, lat: dict, keys, config):
  """`predict` after the VLM: the route and only the routed head's DDIM loop for each example,
  from `encode`'s latents (params: the heads' subtrees suffice); keys [B] as predict's.

  Batch 1: a lax.cond runs the routed head. Batch B > 1: the examples are sorted by head
  (route_groups), each head runs once, under a lax.switch over route_group_sizes, on the rows
  of its examples padded to a static size (a head no example routes to does not run), and the
  chunks go back to the examples' order. All of it is on the device: no host round trip, one
  program per batch size.
  """
  w = jax.nn.sigmoid(lat["router_logit"])
  b = lat["f_cog"].shape[0]
  x_init = initial_noise(keys, config)
  if not config.ablation.dam:
    actions = sample_head(model, params, SINGLE_HEAD, lat, None, config, x_init=x_init)
    return dict(actions=actions, router_weight=w, head=jnp.zeros((b,), jnp.int32))
  route = router.route(lat["router_logit"])
  if b == 1:
    run = lambda h: sample_head(model, params, h, lat, None, config, x_init=x_init)
    actions = jax.lax.cond(route[0] == router.GRIPPER, lambda: run(GRIPPER_HEAD), lambda: run(ARM_HEAD))
    return dict(actions=actions, router_weight=w, head=route)
  order, n_gripper, arm_index, gripper_index = route_groups(route)
  keys_used = ("f_cog", "f_cls", "f_reg")
  sorted_lat = {k: lat[k][order] for k in keys_used}
  sorted_x = x_init[order]

  def rows(head: str, size: int, from_end: bool):
    """The head's chunks for `size` sorted rows (the first, or the last), zeros elsewhere."""
    def branch():
      if size == 0:
        return jnp.zeros_like(sorted_x)
      sl = slice(b - size, b) if from_end else slice(0, size)
      part = sample_head(model, params, head, {k: v[sl] for k, v in sorted_lat.items()}, None,
                         config, x_init=sorted_x[sl])
      pad = ((b - size, 0) if from_end else (0, b - size),) + ((0, 0),) * (part.ndim - 1)
      return jnp.pad(part, pad)
    return branch

  sizes = route_group_sizes(b)
  arm = jax.lax.switch(arm_index, [rows(ARM_HEAD, s, False) for s in sizes])
  gripper = jax.lax.switch(gripper_index, [rows(GRIPPER_HEAD, s, True) for s in sizes])
  is_gripper = (jnp.arange(b) >= b - n_gripper)[:, None, None]
  sorted_actions = jnp.where(is_gripper, gripper, arm)
  inverse = jnp.zeros((b,), jnp.int32).at[order].set(jnp.arange(b, dtype=jnp.int32))
  return dict(actions=sorted_actions[inverse], router_weight=w, head=route)
