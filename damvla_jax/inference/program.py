"""InferenceFn: preprocess -> vision -> LLM -> router -> routed head's DDIM with CFG ->
un-normalise, as one jitted function, or as four programs dispatched back to back
(layout.Program.staged). Compiled once per (batch size, input image shape, text width); the
sampler is `damvla.predict_from_latents`, not a copy. `inference_fn` keeps one per config,
layout and XLA options.
"""

from __future__ import annotations

import dataclasses
import json
import threading
from typing import Any, Mapping

import jax
import jax.numpy as jnp

from damvla_jax.inference.actions import postprocess_actions
from damvla_jax.inference.layout import PackedParams
from damvla_jax.model import damvla, vision as vision_lib
from damvla_jax.model.layout import Layout


def resize_images(images: jax.Array, size: int) -> jax.Array:
  """uint8[B, H, W, 3] -> uint8[B, size, size, 3], bicubic with antialias (SPEC §1.1 test-time
  resize). Identity when the images already have the model's size."""
  b, h, w, c = images.shape
  if (h, w) == (size, size):
    return images
  x = jax.image.resize(images.astype(jnp.float32), (b, size, size, c), method="cubic", antialias=True)
  return jnp.clip(jnp.round(x), 0, 255).astype(jnp.uint8)


class InferenceFn:
  """preprocess -> vision -> LLM -> router -> routed head's DDIM with CFG -> un-normalise.

  One instance (and one jit cache) per config and layout, so Policies rebuilt around new params
  (in-loop validation, a reloaded checkpoint) reuse the compiled program; `trace_count` counts
  traces.
  """

  def __init__(self, config, layout: Layout, compiler_options: Mapping[str, Any] | None = None):
    self.config, self.layout = config, layout
    # XLA options of these programs alone (e.g. {"xla_gpu_command_buffer_update_mode": ...}):
    # per executable, unlike XLA_FLAGS, which must be set before the backend starts.
    self.compiler_options = dict(compiler_options or {})
    self.model = damvla.build_model(config, layout)
    self.image_size = int(config.model.image_size)
    self.trace_count = 0
    opts = self.compiler_options or None
    self.jitted = jax.jit(self.__call__, compiler_options=opts)
    self.router_jitted = jax.jit(self.router_weight, compiler_options=opts)
    self.staged_jitted = tuple(jax.jit(f, compiler_options=opts) for f in (
        self._stage_dino, self._stage_vision, self._stage_llm, self._stage_act))

  def model_params(self, params):
    """The params as the model reads them (inside the program: packed small leaves sliced out
    of their buffers)."""
    return params.unpack() if isinstance(params, PackedParams) else params

  def router_weight(self, params, images, tokens, token_mask):
    """sigmoid(router logit) float32[B], no action head (and, with dual latents, no LLM layer
    past the one f_rea is read from)."""
    lat = self.model.apply({"params": self.model_params(params)},
                           resize_images(images, self.image_size), tokens, token_mask,
                           method=damvla.DAMVLA.encode)
    return jax.nn.sigmoid(lat["router_logit"].astype(jnp.float32)).reshape(images.shape[0])

  def __call__(self, params, images, tokens, token_mask, keys, q01, q99, identity):
    """images uint8[B, H, W, 3]; tokens int32[B, L]; token_mask bool[B, L]; keys: PRNG keys [B]
    (typed keys, or their raw uint32[B, 2] key data, which the host can make without JAX ops).

    Returns dict(actions float32[B, H, A] un-normalised, normalized_actions [B, H, A] in [-1, 1],
    router_weight float32[B], head int32[B] (0 arm, 1 gripper)). Each example runs only its
    routed head, on noise from its own key, so a batch gives each example the chunk a batch of
    one gives it (damvla.predict_from_latents: a lax.cond at B = 1, the batch split between the
    heads in static-size groups at B > 1).
    """
    params = self.model_params(params)
    lat = self.model.apply({"params": params}, resize_images(images, self.image_size), tokens,
                           token_mask, method=damvla.DAMVLA.encode)
    return self._act(params, lat, keys, q01, q99, identity)

  def _act(self, params, lat, keys, q01, q99, identity):
    """The route, the routed head's DDIM loop and un-normalisation, from `encode`'s latents."""
    self.trace_count += 1  # Python side effect: runs once per trace, never per call
    if not jnp.issubdtype(keys.dtype, jax.dtypes.prng_key):
      keys = jax.random.wrap_key_data(keys)
    out = damvla.predict_from_latents(self.model, params, lat, keys, self.config)
    return dict(actions=postprocess_actions(out["actions"], q01, q99, identity),
                normalized_actions=out["actions"], router_weight=out["router_weight"], head=out["head"])

  # -- Program.staged: the same path as four programs, dispatched back to back ---------------
  # The host prepares each program's arguments (per array, before its launch) while the
  # device still runs the previous program, so only the first program's preparation is not
  # hidden: STAGES' first holds the DINOv2 tower alone (327 of `bridge`'s 1,098 unrolled
  # arrays, 96 packed). The cut points are the towers' outputs and the latents.
  def _stage_dino(self, params, images):
    x = resize_images(images, self.image_size)
    p = self.model_params(params)["vision"]["dino"]
    return x, vision_lib.dino_features(self.config.model, p, x, self.layout)

  def _stage_vision(self, params, x, dino):
    return self.model.apply({"params": self.model_params(params)}, x, dino, method=damvla.DAMVLA.see)

  def _stage_llm(self, params, vis, tokens, token_mask):
    return self.model.apply({"params": self.model_params(params)}, None, tokens, token_mask, vis,
                            method=damvla.DAMVLA.encode)

  def _stage_act(self, params, lat, keys, q01, q99, identity):
    return self._act(self.model_params(params), lat, keys, q01, q99, identity)

  def staged_call(self, stage_params, images, tokens, token_mask, keys, q01, q99, identity):
    """`__call__` as four jitted programs; stage_params: `split_stages`' tuple (each optionally
    packed). The same outputs; nothing waits on the device until the caller reads them."""
    p_dino, p_vision, p_llm, p_act = stage_params
    dino_fn, vision_fn, llm_fn, act_fn = self.staged_jitted
    x, dino = dino_fn(p_dino, images)
    vis = vision_fn(p_vision, x, dino)
    lat = llm_fn(p_llm, vis, tokens, token_mask)
    return act_fn(p_act, lat, keys, q01, q99, identity)


_FNS: dict[str, InferenceFn] = {}
_FNS_LOCK = threading.Lock()


def inference_fn(config, layout: Layout,
                 compiler_options: Mapping[str, Any] | None = None) -> InferenceFn:
  """The InferenceFn of this config and layout, cached by what inference reads (the model and
  the ablations that change it, the layout and the XLA compiler options), so training variants
  that differ only in losses share it."""
  ab = config.ablation
  key = json.dumps({"model": config.model.to_dict(), "vt": ab.vt, "dam": ab.dam, "dl": ab.dl,
                    "layout": dataclasses.asdict(layout), "xla": dict(compiler_options or {})},
                   sort_keys=True, default=str)
  with _FNS_LOCK:
    if key not in _FNS:
      _FNS[key] = InferenceFn(config, layout, compiler_options)
    return _FNS[key]
