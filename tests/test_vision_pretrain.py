"""Pretraining the towers on the sim's renders (damvla_jax/research/vision_pretrain.py): the
scenes and their labels, the read-out scores, training, and the towers loaded by train's init_from path.
Renders are the real MJX kinematics + JAX renderer at the debug model's 56 px."""

import numpy as np
import pytest

import jax

from damvla_jax import config as C, sharding, step as step_lib, train as train_lib
from damvla_jax.convert import store
from damvla_jax.research import vision_pretrain as vp
from damvla_jax.sim import scene, tasks

pytestmark = pytest.mark.slow  # renders and trains the towers


@pytest.fixture(scope="module")
def renders():
  return vp.render_scenes(192, 56, seed=0, batch=64), vp.render_scenes(64, 56, seed=1, batch=64)


def _col(name):
  return vp.LABELS.index(name)


def test_scenes_are_varied_and_labelled_by_the_simulator(renders):
  tr, te = renders
  y, tid = tr["labels"], tr["task_id"]
  assert tr["image"].shape == (192, 56, 56, 3) and tr["image"].dtype == np.uint8
  assert y.shape == (192, len(vp.LABELS)) and np.isfinite(y).all()
  assert tid.tolist() == [i % 4 for i in range(192)]
  rel = y[:, [_col("rel_x"), _col("rel_y"), _col("rel_z")]]
  obj = y[:, [_col("obj_x"), _col("obj_y"), _col("obj_z")]]
  ee = y[:, [_col("ee_x"), _col("ee_y"), _col("ee_z")]]
  np.testing.assert_allclose(rel, obj - ee, atol=1e-6)
  held = np.linalg.norm(rel, axis=-1) < 1e-4  # a held object sits at the end effector
  assert 0.1 < held.mean() < 0.45, held.mean()
  rest = np.asarray([o.rest_z for o in scene.OBJECTS])[tid]
  np.testing.assert_allclose(obj[~held, 2], rest[~held], atol=1e-6)  # the others on the table
  lo, hi = tasks.OBJ_X_RANGE
  assert ((obj[~held, 0] >= lo) & (obj[~held, 0] <= hi)).all()
  for c, s in (("obj_yaw_cos", "obj_yaw_sin"), ("ee_yaw_cos", "ee_yaw_sin")):
    np.testing.assert_allclose(np.hypot(y[:, _col(c)], y[:, _col(s)]), 1.0, atol=1e-5)
  g = y[:, _col("gripper")]
  assert ((g >= 0) & (g <= 1 + 1e-6)).all() and (g > 0.999).mean() > 0.2 and ((g > 0.01) & (g < 0.99)).mean() > 0.2
  assert ee[:, 2].std() > 0.02 and ee[:, 1].std() > 0.05  # the arm moves about the workspace
  # every frame differs, and a different seed gives different scenes
  flat = tr["image"].reshape(192, -1).astype(np.int16)
  assert (np.abs(flat[1:] - flat[:-1]).mean(1) > 1).all()
  assert not np.allclose(te["labels"][:8], y[:8])


def test_r2_scores_and_ridge_probe_on_known_features():
  rng = np.random.default_rng(0)
  y = rng.normal(size=(600, len(vp.LABELS))).astype(np.float32)
  mix = rng.normal(size=(len(vp.LABELS), 40))
  feats = y @ mix + 0.01 * rng.normal(size=(600, 40))
  r = vp.ridge_probe(feats[:400], y[:400], feats[400:], y[400:], alpha=1e-4)
  assert min(r[f"group/{g}"] for g in vp.GROUPS) > 0.99
  noise = vp.ridge_probe(rng.normal(size=(400, 40)), y[:400], rng.normal(size=(200, 40)), y[400:])
  assert max(noise[f"group/{g}"] for g in vp.GROUPS) < 0.1
  perfect = vp.r2_scores(y, y)
  assert perfect["obj_x"] == 1.0 and perfect["group/object_xy"] == 1.0
  assert vp.r2_scores(np.broadcast_to(y.mean(0), y.shape), y)["ee_z"] == pytest.approx(0.0, abs=1e-6)
  off = y.copy()
  off[:, _col("obj_x")] += 0.003  # 3 mm in x alone
  assert vp.position_errors_mm(off, y)["object_xy_mm"] == pytest.approx(3.0, rel=1e-3)


def test_pretraining_learns_and_its_towers_load_through_init_from(renders, tmp_path):
  tr, te = renders
  config = C.load_config("debug")
  towers, report = vp.pretrain(config, tr, te, steps=120, batch=32, lr=2e-3, log_every=40)
  curve = [loss for _, loss in report["loss_curve"]]
  assert len(curve) == 3 and curve[-1] < 0.8 * curve[0], curve
  for name in ("dino", "siglip"):
    assert np.isfinite(report[f"readout_{name}"]["group/ee_xyz"])
  out = vp.save_towers(towers, str(tmp_path / "vision"), config, report)
  info = store.read_info(out)
  assert info["leaves"] and all(k.startswith(("vision/dino/", "vision/siglip/")) for k in info["leaves"])
  # train.py's init_from path: the towers' leaves exactly, every other leaf freshly initialised
  trainer = step_lib.Trainer(config, sharding.make_mesh(config.mesh, jax.devices()[:1]))
  params = train_lib.load_init_params(out, trainer.abstract_state.params, config)
  flat, saved = store.flatten_tree(params), store.flatten_tree({"vision": towers})
  assert set(saved) < set(flat)
  for k, v in saved.items():
    np.testing.assert_array_equal(np.asarray(flat[k]), np.asarray(v))
  assert "vision/projector/fc1/dense/kernel" in flat and "router/fc/dense/kernel" in flat
  back = store.flatten_tree(vp.load_towers(out))
  assert set(back) == {k[len("vision/"):] for k in saved}
  for k, v in back.items():
    np.testing.assert_array_equal(np.asarray(v), np.asarray(saved["vision/" + k]))
  # the frozen-feature probe reads the saved towers like any VLA params' vision subtree
  probe = vp.probe(config, params["vision"], tr, te)
  assert set(probe) >= {"group/object_xy", "object_xy_mm"} and np.isfinite(probe["object_xy_mm"])
