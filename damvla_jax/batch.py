"""The training batch: the one place that says what a batch is.

Every producer (the Grain pipeline, the MJX recorder, tests, benchmarks) yields dicts of
numpy arrays with exactly these keys; the model and losses consume them.

  image         uint8[B, S, S, 3]   primary camera, already resized to model.image_size (S)
  tokens        int32[B, L]         BOS + tokenised prompt, right padded (L = data.max_text_len)
  token_mask    bool[B, L]          True on real tokens (BOS included)
  actions       float32[B, H, 7]    normalised action chunk a_t .. a_{t+H-1} (H = model.horizon)
  action_pad    bool[B, H]          True where the chunk runs past the episode end
  traj_weight   float32[B, H]       trajectory weight w_t of the step each chunk entry refers to
  router_label  int32[B]            w_hat = 1 if w_t(current step) > 0.5 (gripper head) else 0

The reasoning and cognition tokens are not in `tokens`: the model appends them after each
example's last real token (see model/llm.py).
"""

from __future__ import annotations

import numpy as np

import jax
import jax.numpy as jnp

KEYS = ("image", "tokens", "token_mask", "actions", "action_pad", "traj_weight", "router_label")


def batch_spec(config, batch_size: int | None = None) -> dict[str, jax.ShapeDtypeStruct]:
  b = config.batch_size if batch_size is None else batch_size
  s, h, L = config.model.image_size, config.model.horizon, config.data.max_text_len
  a = config.model.action_dim
  return {
      "image": jax.ShapeDtypeStruct((b, s, s, 3), jnp.uint8),
      "tokens": jax.ShapeDtypeStruct((b, L), jnp.int32),
      "token_mask": jax.ShapeDtypeStruct((b, L), jnp.bool_),
      "actions": jax.ShapeDtypeStruct((b, h, a), jnp.float32),
      "action_pad": jax.ShapeDtypeStruct((b, h), jnp.bool_),
      "traj_weight": jax.ShapeDtypeStruct((b, h), jnp.float32),
      "router_label": jax.ShapeDtypeStruct((b,), jnp.int32),
  }


def fake_batch(config, batch_size: int | None = None, seed: int = 0) -> dict[str, np.ndarray]:
  """A random batch with valid structure (varying prompt lengths, some gripper-phase steps)."""
  rng = np.random.default_rng(seed)
  spec = batch_spec(config, batch_size)
  b, L = spec["tokens"].shape
  h = config.model.horizon
  vocab = config.model.llm.vocab_size
  lengths = rng.integers(max(2, L // 3), L + 1, size=b)
  tokens = rng.integers(3, min(vocab, 32000), size=(b, L)).astype(np.int32)
  tokens[:, 0] = 1  # BOS
  mask = np.arange(L)[None, :] < lengths[:, None]
  tokens = np.where(mask, tokens, 0).astype(np.int32)
  actions = np.clip(rng.normal(0, 0.5, size=spec["actions"].shape), -1, 1).astype(np.float32)
  actions[..., -1] = (rng.random((b, h)) > 0.5).astype(np.float32)
  centre = rng.integers(-4, h + 4, size=b)
  traj = np.exp(-((np.arange(h)[None, :] - centre[:, None]) ** 2) / 8.0).astype(np.float32)
  pad_from = rng.integers(h // 2, h + 4, size=b)
  return {
      "image": rng.integers(0, 256, size=spec["image"].shape, dtype=np.uint8),
      "tokens": tokens,
      "token_mask": mask,
      "actions": actions,
      "action_pad": np.arange(h)[None, :] >= pad_from[:, None],
      "traj_weight": traj,
      "router_label": (traj[:, 0] > 0.5).astype(np.int32),
  }


def random_shift(images: jax.Array, key: jax.Array, pad: int) -> jax.Array:
  """Device-side augmentation (DrQ's random shift): each image of uint8[B, S, S, 3] padded by
  `pad` pixels (edges repeated) and cropped back to S x S at its own random offset in
  [0, 2 pad]^2, i.e. translated by up to +-pad pixels. pad = 0 is the identity. Runs inside
  the jitted train step (data.shift_pad), so the in-memory pipeline stays a pure gather."""
  if pad <= 0:
    return images
  b, h, w, _ = images.shape
  padded = jnp.pad(images, ((0, 0), (pad, pad), (pad, pad), (0, 0)), mode="edge")
  off = jax.random.randint(key, (b, 2), 0, 2 * pad + 1)
  crop = lambda img, o: jax.lax.dynamic_slice(img, (o[0], o[1], 0), (h, w, img.shape[-1]))
  return jax.vmap(crop)(padded, off)


def validate(batch: dict, config, where: str = "batch") -> None:
  """Raises a ValueError naming the key, the expected and the actual shape/dtype."""
  spec = batch_spec(config, batch_size=np.shape(batch.get("tokens", np.zeros((0, 0))))[0])
  for k, s in spec.items():
    if k not in batch:
      raise ValueError(f"{where}: missing key {k!r}; expected keys {KEYS}")
    v = batch[k]
    if tuple(v.shape) != tuple(s.shape) or np.dtype(v.dtype) != np.dtype(s.dtype):
      raise ValueError(f"{where}[{k!r}]: expected {s.dtype}{list(s.shape)}, "
                       f"got {np.dtype(v.dtype)}{list(v.shape)}")
