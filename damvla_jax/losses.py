"""§1.6 Losses: weighted diffusion losses of both heads + router BCE.

  L_move  = sum_j w_move[j] ||eps_arm[j]  - eps[j]||^2 / sum_j w_move[j]
  L_mani  = sum_j w_mani[j] ||eps_grip[j] - eps[j]||^2 / sum_j w_mani[j]
  L_class = BCE(w, w_hat)
  L       = 1.0 L_move + 1.0 L_mani + 1e-4 L_class

Normalisation: the squared error is averaged over the 7 action dims and the weighted sum is
divided by the sum of the weights over the batch (and the repeated diffusion draws), so the
loss is a weighted mean whose scale does not drift with how many gripper-phase steps a batch
holds; with all weights 1 it is CogACT's MSE. A batch whose weights are all zero gives 0.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax

from damvla_jax import diffusion, weighting
from damvla_jax.model import damvla


def weighted_eps_loss(eps_pred, eps, weights):
  """eps_pred, eps: [B, R, H, A]; weights: [B, H] -> scalar weighted mean squared error."""
  se = jnp.mean(jnp.square(eps_pred - eps), axis=-1)  # [B, R, H]
  w = jnp.broadcast_to(weights[:, None, :], se.shape)
  return jnp.sum(w * se) / jnp.maximum(jnp.sum(w), 1e-8)


def router_bce(logit, label):
  """Binary cross-entropy on the router logit (numerically stable). logit [B], label [B]."""
  return jnp.mean(optax.sigmoid_binary_cross_entropy(logit, label.astype(jnp.float32)))


def head_loss_weights(batch, config) -> dict[str, jax.Array]:
  """Per-head chunk weights [B, H] with the ablation switches ACW, TW, DAM applied."""
  ab, h = config.ablation, config.model.horizon
  w_a = jnp.asarray(weighting.chunk_weights(h, config.weights.gamma if ab.acw else 1.0))
  traj = batch["traj_weight"]
  keep = jnp.ones_like(traj)
  if config.loss.mask_padded_actions:
    keep = 1.0 - batch["action_pad"].astype(jnp.float32)
  if not ab.dam:
    return {damvla.SINGLE_HEAD: keep * w_a}
  w_move, w_mani = weighting.head_weights(traj, w_a, trajectory=ab.tw)
  return {damvla.ARM_HEAD: keep * w_move, damvla.GRIPPER_HEAD: keep * w_mani}


LOSS_TERM = {damvla.ARM_HEAD: "move", damvla.GRIPPER_HEAD: "mani", damvla.SINGLE_HEAD: "move"}


def compute_loss(model, params, batch, rng, config):
  """Returns (L, metrics). rng drives timesteps, noise and the CFG null-condition dropout."""
  d = config.model.diffusion
  sched = diffusion.make_schedule(d.train_steps, d.schedule)
  lat = model.apply({"params": params}, batch["image"], batch["tokens"], batch["token_mask"],
                    method=damvla.DAMVLA.encode)
  actions = batch["actions"].astype(jnp.float32)
  b, h, a = actions.shape
  r = d.repeated_steps
  weights = head_loss_weights(batch, config)
  metrics, total = {}, 0.0
  for i, head in enumerate(damvla.head_names(config.ablation)):
    k_t, k_n, k_d = jax.random.split(jax.random.fold_in(rng, i), 3)
    t = jax.random.randint(k_t, (b, r), 0, d.train_steps)
    noise = jax.random.normal(k_n, (b, r, h, a), jnp.float32)
    x_t = diffusion.q_sample(sched, actions[:, None], t, noise)
    drop = jax.random.bernoulli(k_d, d.cfg_dropout, (b,))
    rep = lambda x: None if x is None else jnp.repeat(x, r, axis=0)
    vis = damvla.head_visual_tokens(head, lat, config.ablation)
    eps = model.apply({"params": params}, head, x_t.reshape(b * r, h, a), t.reshape(b * r),
                      rep(lat["f_cog"]), rep(vis), rep(drop), method=damvla.DAMVLA.denoise)
    loss_h = weighted_eps_loss(eps.reshape(b, r, h, a), noise, weights[head])
    term = LOSS_TERM[head]
    metrics[f"loss_{term}"] = loss_h
    total = total + getattr(config.loss, term) * loss_h
  if config.ablation.dam:
    l_class = router_bce(lat["router_logit"], batch["router_label"])
    pred = (jax.nn.sigmoid(lat["router_logit"]) >= 0.5).astype(jnp.int32)
    metrics["loss_class"] = l_class
    metrics["router_acc"] = jnp.mean((pred == batch["router_label"]).astype(jnp.float32))
    total = total + config.loss.router * l_class
  metrics["loss"] = total
  return total, metrics
