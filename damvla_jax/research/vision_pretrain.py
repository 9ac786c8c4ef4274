"""Pretraining the vision towers on the simulator's own renders (docs/results.md).

  python -m damvla_jax.research.vision_pretrain --config=sim_study --out=DIR [--frames N --steps S]
  python -m damvla_jax.train --config=sim_study --config.init_from=DIR ...

DAM-VLA starts from pretrained DINOv2 and SigLIP towers; no model hub is reachable here, so
the stand-in is supervised pretraining on renders of the tabletop suite, where the simulator
knows the answer. Each frame is a random scene: a task's object and target at a random layout
(`tasks.sample_layout`), the arm at a random pose (near the object, near the target or
anywhere in the workspace; gripper open, closed or between; a quarter of frames hold the object
between the fingers). Both towers of the configured model (the same `vision.ViT` modules,
DINOv2-style with CLS + registers, SigLIP-style patches only) learn to read the scene's state
from the image: object position and yaw (modulo its symmetry), target position, end-effector
position, yaw and opening, and the object's offset from the end effector. The DINOv2 tower
reads it from [CLS, registers, attention-pooled patches] (the first two are what the action
heads see), the SigLIP tower from attention-pooled patches.

The towers (not the read-outs) are written as an `init_from` directory (convert.save_params'
layout: the VLA's leaves under `vision/dino`, `vision/siglip`; every other leaf is initialised
fresh by train.py). DIR/report.json holds the read-out scores.

`probe`: a ridge-regression read-out of any towers' frozen features ([CLS, mean register,
mean patch] of DINOv2, mean patch of SigLIP) on held-out renders: the same number for random,
pretrained and VLA-trained towers (the study reports it per run).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Any

import numpy as np

import jax
import jax.numpy as jnp
import flax.linen as nn
import optax

from damvla_jax import fileio

# The read-out targets, in order, and the groups the scores are reported by.
LABELS = ("obj_x", "obj_y", "obj_z", "obj_yaw_cos", "obj_yaw_sin", "target_x", "target_y",
          "ee_x", "ee_y", "ee_z", "ee_yaw_cos", "ee_yaw_sin", "gripper", "rel_x", "rel_y", "rel_z")
GROUPS = {"object_xy": ("obj_x", "obj_y"), "object_depth": ("obj_x",), "object_yaw": ("obj_yaw_cos", "obj_yaw_sin"),
          "target_xy": ("target_x", "target_y"), "ee_xyz": ("ee_x", "ee_y", "ee_z"),
          "ee_yaw": ("ee_yaw_cos", "ee_yaw_sin"), "gripper": ("gripper",),
          "object_from_ee": ("rel_x", "rel_y", "rel_z")}
HELD_FRACTION = 0.25
GRIPPER_YAW_PERIOD = np.pi  # the two fingers are mirror images


# ----------------------------------------------------------------------------------------
# Random scenes and their renders.
# ----------------------------------------------------------------------------------------
def sample_scene(key: jax.Array, task_id: jax.Array) -> dict[str, jax.Array]:
  """One random scene of task `task_id`: the layout, an ee pose, a gripper opening, and
  whether the object is held (then it sits between the closed fingers)."""
  from damvla_jax.sim import scene, tasks
  ks = jax.random.split(key, 10)
  lay = tasks.sample_layout(ks[0], task_id)
  obj, tgt = lay["obj_pos"], lay["target_pos"]
  lo, hi = jnp.asarray(scene.WORKSPACE_LO), jnp.asarray(scene.WORKSPACE_HI)
  near_obj = jnp.concatenate([obj[:2] + 0.03 * jax.random.normal(ks[1], (2,)),
                              obj[2:] + jax.random.uniform(ks[2], (1,), minval=0.0, maxval=0.12)])
  near_tgt = jnp.concatenate([tgt[:2] + 0.04 * jax.random.normal(ks[3], (2,)),
                              jax.random.uniform(ks[4], (1,), minval=0.03, maxval=0.16)])
  anywhere = jax.random.uniform(ks[5], (3,), minval=jnp.asarray([0.15, -0.25, 0.02]),
                                maxval=jnp.asarray([0.45, 0.25, 0.2]))
  which = jax.random.choice(ks[6], 3, p=jnp.asarray([0.4, 0.3, 0.3]))
  ee = jnp.clip(jnp.stack([near_obj, near_tgt, anywhere])[which], lo, hi)
  ee = ee.at[2].set(jnp.maximum(ee[2], scene.PAD_HALF[0] + 0.003))
  yaw = jax.random.uniform(ks[7], (), minval=-np.pi / 2, maxval=np.pi / 2)
  rpy = jnp.stack([0.05 * jax.random.normal(ks[8], ()), 0.05 * jax.random.normal(jax.random.fold_in(ks[8], 1), ()), yaw])
  g = jnp.where(jax.random.bernoulli(ks[9], 0.5), 1.0, jax.random.uniform(jax.random.fold_in(ks[9], 1), ()))
  held = jax.random.bernoulli(jax.random.fold_in(key, 11), HELD_FRACTION)
  return {"obj_pos": obj, "obj_yaw": lay["obj_yaw"], "target_pos": tgt, "ee_pos": ee, "ee_rpy": rpy,
          "gripper": g, "held": held, "task_id": task_id}


def _scene_data(model, s: dict[str, jax.Array]):
  """MJX data (kinematics only) of scene `s` with the arm placed by IK, and the scene as
  placed: a held object sits between the fingers (closed onto its half width) where the IK
  put the end effector, turned with it. Returns (data, scene, finger opening)."""
  from damvla_jax.sim import rollout, scene
  from damvla_jax.sim import import_mjx
  mjx = import_mjx()
  env = rollout.reset(model, jax.random.key(0), s["task_id"])
  lay = scene.layout()
  q = scene.ik_step(jnp.asarray(scene.ready_arm_qpos()), s["ee_pos"], scene.rpy_to_mat(s["ee_rpy"]),
                    iters=30)
  ee, rot, _, _ = scene.arm_fk(q)
  held = s["held"]
  obj = jnp.where(held, ee, s["obj_pos"])
  obj_yaw = jnp.where(held, scene.mat_to_rpy(rot)[2], s["obj_yaw"])
  half = jnp.asarray([0.009, 0.013, 0.016, 0.017], jnp.float32)[s["task_id"]]
  lo_f, hi_f = scene.FINGER_RANGE
  f = jnp.where(held, jnp.clip(half + scene.PAD_HALF[1] - scene.PAD_Y, lo_f, hi_f),
                lo_f + s["gripper"] * (hi_f - lo_f))
  qpos = env.data.qpos.at[lay.arm_qpos].set(q).at[lay.finger_qpos].set(jnp.stack([f, -f]))
  adr = jnp.asarray(lay.obj_qpos)[s["task_id"]]
  quat = jnp.stack([jnp.cos(obj_yaw / 2), 0.0, 0.0, jnp.sin(obj_yaw / 2)])
  qpos = jax.lax.dynamic_update_slice(qpos, jnp.concatenate([obj, quat]), (adr,))
  mocap = env.data.mocap_pos.at[jnp.asarray(lay.target_mocap)[s["task_id"]]].set(s["target_pos"])
  data = mjx.forward(model, env.data.replace(qpos=qpos, mocap_pos=mocap))
  return data, dict(s, obj_pos=obj, obj_yaw=obj_yaw), f


def scene_labels(s: dict[str, jax.Array], data, finger) -> jax.Array:
  """The read-out targets (LABELS) of one scene, from the simulator after placing it."""
  from damvla_jax.sim import rollout, scene, tasks
  st = rollout.ee_state(data)
  ee, ee_yaw = st[:3], st[5]
  period = jnp.asarray([t.grasp_yaw_period for t in tasks.TASKS], jnp.float32)[s["task_id"]]
  a_obj = 2 * np.pi * s["obj_yaw"] / period
  a_ee = 2 * np.pi * ee_yaw / GRIPPER_YAW_PERIOD
  lo_f, hi_f = scene.FINGER_RANGE
  grip = (finger - lo_f) / (hi_f - lo_f)
  obj, tgt = s["obj_pos"], s["target_pos"]
  return jnp.stack([obj[0], obj[1], obj[2], jnp.cos(a_obj), jnp.sin(a_obj), tgt[0], tgt[1],
                    ee[0], ee[1], ee[2], jnp.cos(a_ee), jnp.sin(a_ee), grip,
                    obj[0] - ee[0], obj[1] - ee[1], obj[2] - ee[2]]).astype(jnp.float32)


def render_scenes(n: int, image_size: int, seed: int, batch: int = 256,
                  verbose: bool = False) -> dict[str, np.ndarray]:
  """n random scenes (tasks cycled) -> image uint8[n, S, S, 3], labels float32[n, len(LABELS)],
  task_id int32[n]."""
  from damvla_jax.sim import render as render_lib, scene
  model = scene.mjx_model()
  renderer = render_lib.Renderer(int(image_size))

  @jax.jit
  def frames(keys, task_id):
    def one(k, t):
      data, s, f = _scene_data(model, sample_scene(k, t))
      return renderer.render(data.geom_xpos, data.geom_xmat), scene_labels(s, data, f)
    return jax.vmap(one)(keys, task_id)

  out = {"image": [], "labels": [], "task_id": []}
  key = jax.random.key(seed)
  t0 = time.time()
  for s in range(0, n, batch):
    task_id = jnp.asarray((np.arange(batch) + s) % 4, jnp.int32)
    img, lab = frames(jax.random.split(jax.random.fold_in(key, s), batch), task_id)
    out["image"].append(np.asarray(img))
    out["labels"].append(np.asarray(lab))
    out["task_id"].append(np.asarray(task_id))
    if verbose and s == 0:
      print(f"[vision_pretrain] first {batch} renders (compile included): {time.time() - t0:.1f}s",
            file=sys.stderr, flush=True)
  return {k: np.concatenate(v)[:n] for k, v in out.items()}


# ----------------------------------------------------------------------------------------
# The two towers with their read-outs.
# ----------------------------------------------------------------------------------------
class AttentionPool(nn.Module):
  """One learned query attending over tokens [B, N, D] -> [B, D] (SigLIP's MAP head, small)."""
  heads: int

  @nn.compact
  def __call__(self, x):
    q = self.param("query", nn.initializers.normal(0.02), (1, 1, x.shape[-1]))
    q = jnp.broadcast_to(q, (x.shape[0], 1, x.shape[-1])).astype(x.dtype)
    return nn.MultiHeadDotProductAttention(self.heads, name="attn")(q, x)[:, 0]


class Readout(nn.Module):
  """LayerNorm -> Dense(hidden) -> GELU -> Dense(len(LABELS))."""
  hidden: int = 256

  @nn.compact
  def __call__(self, f):
    f = nn.LayerNorm(name="norm")(f.astype(jnp.float32))
    return nn.Dense(len(LABELS), name="out")(nn.gelu(nn.Dense(self.hidden, name="hidden")(f)))


class TowerPretrainer(nn.Module):
  """The model's two towers (params under `dino` / `siglip`, as in VisionBackbone) and one
  read-out each. image uint8[B, S, S, 3] -> (dino prediction, siglip prediction) [B, L]."""
  model_cfg: Any

  @nn.compact
  def __call__(self, image):
    from damvla_jax.model import vision
    m = self.model_cfg
    d = vision.tower_features(m, "dino", image)
    s = vision.tower_features(m, "siglip", image)
    f_d = jnp.concatenate([d["cls"], d["registers"].reshape(d["registers"].shape[0], -1),
                           AttentionPool(m.dino.heads, name="dino_pool")(d["patches"])], -1)
    f_s = AttentionPool(m.siglip.heads, name="siglip_pool")(s["patches"])
    return Readout(name="dino_readout")(f_d), Readout(name="siglip_readout")(f_s)


def label_stats(labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  mean = labels.mean(0)
  return mean.astype(np.float32), np.maximum(labels.std(0), 1e-6).astype(np.float32)


def r2_scores(pred: np.ndarray, y: np.ndarray) -> dict[str, float]:
  """R^2 of each label and each group (pooled over the group's labels), in label units."""
  sse, sst = ((pred - y) ** 2).sum(0), ((y - y.mean(0)) ** 2).sum(0)
  out = {name: float(1.0 - sse[i] / max(sst[i], 1e-12)) for i, name in enumerate(LABELS)}
  for g, names in GROUPS.items():
    idx = [LABELS.index(n) for n in names]
    out[f"group/{g}"] = float(1.0 - sse[idx].sum() / max(sst[idx].sum(), 1e-12))
  return out


def position_errors_mm(pred: np.ndarray, y: np.ndarray) -> dict[str, float]:
  """Median Euclidean error (mm) of the object's xy and of its offset from the ee."""
  idx = lambda names: [LABELS.index(n) for n in names]
  e = lambda names: float(1000 * np.median(np.linalg.norm(pred[:, idx(names)] - y[:, idx(names)], axis=-1)))
  return {"object_xy_mm": e(("obj_x", "obj_y")), "object_from_ee_mm": e(("rel_x", "rel_y", "rel_z"))}


def pretrain(config, train: dict[str, np.ndarray], test: dict[str, np.ndarray], *, steps: int,
             batch: int, lr: float, seed: int = 0, log_every: int = 500) -> tuple[dict, dict]:
  """Trains both towers with their read-outs on `train` renders; returns (the towers' params
  {"dino", "siglip"}, a report with the held-out scores of each read-out)."""
  from damvla_jax import batch as batch_lib
  m = config.model
  model = TowerPretrainer(m)
  mean, std = label_stats(train["labels"])
  params = nn.meta.unbox(model.init(jax.random.key(seed), jnp.asarray(train["image"][:1]))["params"])
  sched = optax.warmup_cosine_decay_schedule(0.0, lr, max(steps // 20, 1), max(steps, 2), lr * 0.02)
  tx = optax.chain(optax.clip_by_global_norm(1.0), optax.adamw(sched, weight_decay=1e-4))
  opt = tx.init(params)
  shift = int(config.data.get("shift_pad", 0))

  def loss_fn(p, x, y):
    pd, ps = model.apply({"params": p}, x)
    return jnp.mean((pd - y) ** 2) + jnp.mean((ps - y) ** 2)

  @jax.jit
  def step(p, o, x, y, key):
    x = batch_lib.random_shift(x, key, shift) if shift else x
    loss, g = jax.value_and_grad(loss_fn)(p, x, (y - mean) / std)
    u, o = tx.update(g, o, p)
    return optax.apply_updates(p, u), o, loss

  predict = jax.jit(lambda p, x: model.apply({"params": p}, x))
  images = jax.device_put(train["image"])  # the pool lives on the device: no host copies per step
  labels = jax.device_put(train["labels"])
  rng = np.random.default_rng(seed)
  t0, losses = time.time(), []
  for i in range(steps):
    idx = jnp.asarray(rng.integers(0, len(train["image"]), batch))
    params, opt, loss = step(params, opt, images[idx], labels[idx], jax.random.key(i))
    if (i + 1) % log_every == 0 or i + 1 == steps:
      losses.append((i + 1, float(loss)))
      print(f"[vision_pretrain] step {i + 1}/{steps} loss {float(loss):.4f} "
            f"({time.time() - t0:.0f}s)", file=sys.stderr, flush=True)
  sec = time.time() - t0
  preds = [np.concatenate(z) for z in zip(*[
      [np.asarray(v) for v in predict(params, test["image"][s:s + 256])]
      for s in range(0, len(test["image"]), 256)])]
  report = {"steps": steps, "batch": batch, "lr": lr, "train_frames": int(len(train["image"])),
            "test_frames": int(len(test["image"])), "seconds": sec, "loss_curve": losses}
  for name, pr in zip(("dino", "siglip"), preds):
    pr = pr * std + mean
    report[f"readout_{name}"] = {**r2_scores(pr, test["labels"]), **position_errors_mm(pr, test["labels"])}
  return {"dino": params["dino"], "siglip": params["siglip"]}, report


# ----------------------------------------------------------------------------------------
# Frozen-feature probe: the same read-out score for any towers.
# ----------------------------------------------------------------------------------------
def tower_features(config, vision_params, images: np.ndarray, batch: int = 256) -> np.ndarray:
  """[CLS, mean register, mean patch] of the DINOv2 tower and the mean patch of the SigLIP
  tower, float32[N, F], for VLA params' `vision` subtree (or pretrained towers)."""
  from damvla_jax.model import vision
  m = config.model

  @jax.jit
  def feats(p, x):
    out = []
    for name in ("dino", "siglip"):
      tower, xin = vision._tower_and_input(m, name, x)
      t = tower.apply({"params": p[name]}, xin)
      out.append(t["patches"].mean(1))
      if t["cls"] is not None:
        out += [t["cls"], t["registers"].mean(1)]
    return jnp.concatenate(out, -1).astype(jnp.float32)

  p = {k: vision_params[k] for k in ("dino", "siglip")}
  return np.concatenate([np.asarray(feats(p, images[s:s + batch])) for s in range(0, len(images), batch)])


def ridge_probe(f_train: np.ndarray, y_train: np.ndarray, f_test: np.ndarray, y_test: np.ndarray,
                alpha: float = 1e-2) -> dict[str, float]:
  """Ridge regression (standardised features, bias) from frozen features to the labels;
  R^2 and position errors on the test set."""
  mu, sd = f_train.mean(0), f_train.std(0) + 1e-6
  a = np.concatenate([(f_train - mu) / sd, np.ones((len(f_train), 1))], 1).astype(np.float64)
  b = np.concatenate([(f_test - mu) / sd, np.ones((len(f_test), 1))], 1).astype(np.float64)
  reg = alpha * len(a) * np.eye(a.shape[1])
  reg[-1, -1] = 0.0
  w = np.linalg.solve(a.T @ a + reg, a.T @ y_train.astype(np.float64))
  pred = (b @ w).astype(np.float32)
  return {**r2_scores(pred, y_test), **position_errors_mm(pred, y_test)}


def probe(config, vision_params, train: dict[str, np.ndarray], test: dict[str, np.ndarray]) -> dict:
  return ridge_probe(tower_features(config, vision_params, train["image"]), train["labels"],
                     tower_features(config, vision_params, test["image"]), test["labels"])


def save_towers(towers: dict, out_dir: str, config, report: dict) -> str:
  """The towers as an init_from directory (the VLA's `vision/dino`, `vision/siglip` leaves)."""
  from damvla_jax.convert import store as convert
  flat = {f"vision/{k}": np.asarray(v) for k, v in convert.flatten_tree(towers).items()}
  info = {"source": "damvla_jax.research.vision_pretrain", "report": report,
          "config": {"name": config.name, "model": config.model.to_dict(),
                     "ablation": config.ablation.to_dict()}}
  return convert.save_params(flat, out_dir, info, overwrite=True)


def load_towers(directory: str) -> dict:
  """The towers `save_towers` wrote: {"dino": ..., "siglip": ...} on the first device."""
  import os
  import orbax.checkpoint as ocp
  from damvla_jax.convert import store as convert
  info = convert.read_info(directory)
  dev = jax.sharding.SingleDeviceSharding(jax.devices()[0])
  target = convert.unflatten({k: jax.ShapeDtypeStruct(tuple(shape), np.dtype(dtype), sharding=dev)
                              for k, (shape, dtype) in info["leaves"].items()})
  tree = convert._checkpointer().restore(os.path.join(directory, convert.PARAMS_SUBDIR),
                                         args=ocp.args.StandardRestore(target))
  return tree["vision"]


def main(argv=None) -> dict:
  from damvla_jax import config as config_lib
  name, overrides, rest = config_lib.split_argv(sys.argv[1:] if argv is None else argv)
  p = argparse.ArgumentParser(prog="python -m damvla_jax.research.vision_pretrain",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  config_lib.add_config_argument(p, required=False)
  p.add_argument("--out", required=True, help="the init_from directory to write (params + report.json)")
  p.add_argument("--frames", type=int, default=32768, help="training renders")
  p.add_argument("--test-frames", type=int, default=2048, help="held-out renders (another seed)")
  p.add_argument("--steps", type=int, default=4000)
  p.add_argument("--batch", type=int, default=256)
  p.add_argument("--lr", type=float, default=1e-3)
  p.add_argument("--seed", type=int, default=0)
  a = p.parse_args(rest)
  config = config_lib.load_config_for_cli("damvla_jax.research.vision_pretrain",
                                          name or "sim_study", overrides)
  s = config.model.image_size
  t0 = time.time()
  train = render_scenes(a.frames, s, seed=a.seed, verbose=True)
  test = render_scenes(a.test_frames, s, seed=a.seed + 10_000)
  t_render = time.time() - t0
  print(f"[vision_pretrain] rendered {a.frames} + {a.test_frames} scenes at {s} px in "
        f"{t_render:.0f}s", file=sys.stderr, flush=True)
  towers, report = pretrain(config, train, test, steps=a.steps, batch=a.batch, lr=a.lr, seed=a.seed)
  report["probe_pretrained"] = probe(config, towers, {k: v[:4096] for k, v in train.items()}, test)
  report.update(render_seconds=t_render, device=jax.devices()[0].device_kind, jax=jax.__version__,
                date=time.strftime("%Y-%m-%d"), config=name or "sim_study", overrides=overrides,
                args=vars(a))
  save_towers(towers, a.out, config, report)
  fileio.atomic_write_json(f"{a.out}/report.json", report, indent=1)
  print(json.dumps({k: report[k] for k in ("readout_dino", "readout_siglip", "probe_pretrained")},
                   indent=1), flush=True)
  return report


if __name__ == "__main__":
  main()
