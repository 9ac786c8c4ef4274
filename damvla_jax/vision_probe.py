"""Vision probe (a diagnosis for issue 10, docs/results.md): can a ViT tower trained from scratch
read where the task object is and how it is turned, from one rendered MJX frame?

  python -m damvla_jax.vision_probe --patches 14,7 --frames 2048 --test-frames 512 --out FILE.json

The study's policies imitate the expert's left-right motion but not its depth (x) or wrist-yaw
actions (held-out R^2 near 0 and below 0). This probe asks the narrower question those actions
depend on. Frames are episode starts (`rollout.reset` + the JAX renderer, all four tasks, random
layouts; the arm at its home pose). A DINOv2-style tower of `vision.ViT` (CLS + registers), the
same module as the policy's, is trained with a linear read-out of the CLS token and the mean
patch to regress the object's x, y (scaled to [-1, 1] over `tasks.sample_layout`'s ranges)
and its yaw modulo the object's symmetry, as (cos, sin) of 2 pi yaw / period. Test frames come from another seed.

Reported per patch size: R^2 of x and y, and the median yaw error in degrees (a guess that
ignores the image scores period / 4: 45 degrees for the elongated objects, 22.5 for the block).
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

import damvla_jax.sim  # noqa: F401  (sets the XLA:CPU flag against the MJX Cholesky hang first)
import jax
import jax.numpy as jnp
import flax.linen as nn
import optax

from damvla_jax import fileio


def render_layouts(n: int, image_size: int, seed: int, batch: int = 64) -> dict[str, np.ndarray]:
  """n episode-start frames (tasks cycled) -> image uint8[n, S, S, 3], obj_pos [n, 3],
  obj_yaw [n], task_id [n]."""
  from damvla_jax.sim import rollout, scene
  reset_all, _, _ = rollout._batched_env_fns(int(image_size), True)
  model = scene.mjx_model()
  out = {k: [] for k in ("image", "obj_pos", "obj_yaw", "task_id")}
  key = jax.random.key(seed)
  for s in range(0, n, batch):
    task_id = jnp.asarray((np.arange(batch) + s) % 4, jnp.int32)
    _, obs = reset_all(model, rollout.reset_keys(jax.random.fold_in(key, s), batch), task_id)
    for k in out:
      out[k].append(np.asarray(obs[k] if k != "task_id" else task_id))
  return {k: np.concatenate(v)[:n] for k, v in out.items()}


def targets(frames: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
  """-> (float32[n, 4] = x, y in [-1, 1], cos, sin of the symmetric yaw angle; period[n])."""
  from damvla_jax.sim import tasks
  period = np.asarray([t.grasp_yaw_period for t in tasks.TASKS], np.float32)[frames["task_id"]]
  scale = lambda v, lo, hi: 2.0 * (v - lo) / (hi - lo) - 1.0
  ang = 2.0 * np.pi * frames["obj_yaw"] / period
  y_max = tasks.OBJ_ABS_Y_RANGE[1]  # either side of the workspace
  y = np.stack([scale(frames["obj_pos"][:, 0], *tasks.OBJ_X_RANGE),
                scale(frames["obj_pos"][:, 1], -y_max, y_max),
                np.cos(ang), np.sin(ang)], -1)
  return y.astype(np.float32), period


def probe_scores(pred: np.ndarray, y: np.ndarray, period: np.ndarray) -> dict[str, float]:
  """R^2 of x and y; yaw error (degrees, modulo the symmetry) of the predicted angle."""
  r2 = lambda p, t: float(1.0 - ((p - t) ** 2).sum() / max(((t - t.mean()) ** 2).sum(), 1e-12))
  ang = lambda v: np.arctan2(v[:, 3], v[:, 2])
  err = np.abs(np.angle(np.exp(1j * (ang(pred) - ang(y)))))  # wrapped to [0, pi]
  err_deg = np.degrees(err * period / (2.0 * np.pi))
  return {"r2_x": r2(pred[:, 0], y[:, 0]), "r2_y": r2(pred[:, 1], y[:, 1]),
          "yaw_err_deg_median": float(np.median(err_deg)), "yaw_err_deg_mean": float(err_deg.mean())}


class Probe(nn.Module):
  """vision.ViT (DINOv2-style: CLS + 4 registers) -> [CLS, mean patch] -> Dense(4)."""
  tower: dict

  @nn.compact
  def __call__(self, image_u8):
    from damvla_jax.model import vision
    t = self.tower
    x = vision.normalize(image_u8, t["mean"], t["std"])
    out = vision.ViT(width=t["width"], num_blocks=t["depth"], heads=t["heads"], mlp_dim=t["mlp_dim"],
                     patch_size=t["patch_size"], image_size=image_u8.shape[1], cls_token=True,
                     num_registers=t["num_registers"], layerscale=t["layerscale"], act=t["act"],
                     norm_eps=t["norm_eps"], name="tower")(x)
    feat = jnp.concatenate([out["cls"], out["patches"].mean(1)], -1)
    return nn.Dense(4, name="readout")(nn.LayerNorm(name="norm")(feat))


def train_probe(train: tuple[np.ndarray, np.ndarray], test: tuple[np.ndarray, np.ndarray, np.ndarray],
                tower: dict, *, steps: int, batch: int, lr: float, seed: int = 0,
                shift_pad: int = 0) -> dict:
  """Trains the probe on (images, targets), returns test scores, the final train loss, s/step."""
  from damvla_jax import batch as batch_lib
  (x_tr, y_tr), (x_te, y_te, p_te) = train, test
  model = Probe(tower)
  params = model.init(jax.random.key(seed), jnp.asarray(x_tr[:1]))["params"]
  tx = optax.adamw(optax.warmup_cosine_decay_schedule(0.0, lr, max(steps // 20, 1), steps, lr * 0.05),
                   weight_decay=1e-4)
  opt = tx.init(params)

  @jax.jit
  def step(params, opt, x, y, key):
    x = batch_lib.random_shift(x, key, shift_pad)
    loss, g = jax.value_and_grad(lambda p: jnp.mean((model.apply({"params": p}, x) - y) ** 2))(params)
    upd, opt = tx.update(g, opt, params)
    return optax.apply_updates(params, upd), opt, loss

  predict = jax.jit(lambda p, x: model.apply({"params": p}, x))
  rng = np.random.default_rng(seed)
  t0, losses = time.time(), []
  for i in range(steps):
    idx = rng.integers(0, len(x_tr), batch)
    params, opt, loss = step(params, opt, x_tr[idx], y_tr[idx], jax.random.key(i))
    if i >= steps - 50:
      losses.append(float(loss))
  sec = (time.time() - t0) / steps
  pred = np.concatenate([np.asarray(predict(params, x_te[s:s + 256])) for s in range(0, len(x_te), 256)])
  return dict(probe_scores(pred, y_te, p_te), train_loss=float(np.mean(losses)), s_per_step=sec)


def main(argv=None) -> dict:
  p = argparse.ArgumentParser(prog="python -m damvla_jax.vision_probe", description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--patches", default="14,7", help="comma list of patch sizes")
  p.add_argument("--image-size", type=int, default=112)
  p.add_argument("--frames", type=int, default=2048, help="training frames (episode starts)")
  p.add_argument("--test-frames", type=int, default=512)
  p.add_argument("--width", type=int, default=128)
  p.add_argument("--depth", type=int, default=4)
  p.add_argument("--steps", type=int, default=1500)
  p.add_argument("--batch", type=int, default=64)
  p.add_argument("--lr", type=float, default=3e-3)
  p.add_argument("--shift-pad", type=int, default=0)
  p.add_argument("--out", default=None, help="also write the results as JSON here")
  a = p.parse_args(argv)
  from damvla_jax import config as config_lib
  t0 = time.time()
  tr = render_layouts(a.frames, a.image_size, seed=0)
  te = render_layouts(a.test_frames, a.image_size, seed=1)
  print(f"[probe] rendered {a.frames} + {a.test_frames} frames in {time.time() - t0:.0f}s", file=sys.stderr)
  y_tr, _ = targets(tr)
  y_te, p_te = targets(te)
  tower = dict(config_lib.vit_dinov2_reg("S"), width=a.width, depth=a.depth,
               heads=max(a.width // 32, 1), mlp_dim=4 * a.width)
  res = {"device": jax.devices()[0].device_kind, "args": vars(a), "runs": []}
  for patch in [int(v) for v in a.patches.split(",") if v]:
    r = train_probe((tr["image"], y_tr), (te["image"], y_te, p_te), dict(tower, patch_size=patch),
                    steps=a.steps, batch=a.batch, lr=a.lr, shift_pad=a.shift_pad)
    r["patch"] = patch
    r["tokens"] = (a.image_size // patch) ** 2
    res["runs"].append(r)
    print(json.dumps(r), flush=True)
  if a.out:
    fileio.atomic_write_json(a.out, res, indent=1)
  return res


if __name__ == "__main__":
  main()
