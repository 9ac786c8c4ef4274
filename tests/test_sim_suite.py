"""The tabletop suite: scene vs SPEC §4, FK, renderer, scripted experts, success
checks, and the recorded dataset read back through the data pipeline.

One rollout (16 envs: 4 tasks x {expert, never closes, drops after lifting, closes on
nothing}) runs once per session on the default backend (BACKEND: C MuJoCo when JAX runs on
the CPU, MJX on accelerators) and is shared; the open-loop replay runs on the same backend.
tests/test_sim_cpu_backend.py checks that the two backends agree. Everything else uses C
MuJoCo directly, the small renderer jit or the expert's step alone.
"""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

import jax
import jax.numpy as jnp
import mujoco

from damvla_jax.sim import experts, render, rollout, scene, tasks

pytestmark = pytest.mark.slow  # MJX rollouts

N_TASKS = len(tasks.TASKS)
MODES = (0,) * N_TASKS + (1,) * N_TASKS + (2,) * N_TASKS + (3,) * N_TASKS  # env i: task i % 4, mode MODES[i]
T = 40
S = 64
BACKEND = "auto"


@pytest.fixture(scope="module")
def rolled():
  policy = experts.ScriptedExpert(failure_modes=MODES)
  fn = rollout.make_rollout_fn(policy, image_size=S, max_steps=T, record=True, backend=BACKEND)
  tid = jnp.arange(len(MODES), dtype=jnp.int32) % N_TASKS
  res = jax.tree.map(np.asarray, fn(tid, jax.random.key(3)))
  res["task_ids"] = np.asarray(tid)
  return res


def test_scene_matches_spec_kinematics():
  m = scene.mj_model()
  for i, (body, joint) in enumerate(zip(scene.ARM_BODIES, scene.ARM_JOINTS)):
    b = m.body(body)
    np.testing.assert_allclose(m.body_pos[b.id], scene.ARM_OFFSETS[i], atol=1e-9)
    np.testing.assert_allclose(m.body_quat[b.id], [1, 0, 0, 0], atol=1e-9)
    j = m.joint(joint)
    np.testing.assert_allclose(m.jnt_axis[j.id], np.eye(3)["xyz".index(scene.ARM_AXES[i])])
    np.testing.assert_allclose(m.jnt_range[j.id], scene.ARM_RANGES[i])
  assert tuple(scene.ARM_AXES) == ("z", "y", "y", "x", "y", "x")
  np.testing.assert_allclose(scene.ARM_OFFSETS[2], (0.04975, 0, 0.25))
  for side, rng in (("left", (0.015, 0.037)), ("right", (-0.037, -0.015))):
    np.testing.assert_allclose(m.body_pos[m.body(f"{side}_finger_link").id], (0.066, 0, 0))
    np.testing.assert_allclose(m.jnt_range[m.joint(f"{side}_finger").id], rng)
  np.testing.assert_allclose(m.key_qpos[0, :8], [0, -0.96, 1.16, 0, -0.3, 0, 0.015, -0.015])
  np.testing.assert_allclose(m.actuator_gainprm[:6, 0], 50.0)
  np.testing.assert_allclose(m.actuator_gainprm[6:8, 0], 200.0)
  np.testing.assert_allclose(m.actuator_forcerange[:6], [[-35, 35]] * 6)
  np.testing.assert_allclose(m.body_mass[m.body("upper_arm_link").id], 0.48)
  # primitive collision geoms only; no cylinders or meshes anywhere
  allowed = {mujoco.mjtGeom.mjGEOM_PLANE, mujoco.mjtGeom.mjGEOM_SPHERE,
             mujoco.mjtGeom.mjGEOM_CAPSULE, mujoco.mjtGeom.mjGEOM_BOX}
  assert set(int(t) for t in m.geom_type) <= set(int(a) for a in allowed)
  assert m.npair > 0 and np.all(m.geom_contype == 0) and np.all(m.geom_conaffinity == 0)
  assert m.cam("third_person").id >= 0


def test_mjx_import_prints_no_warp_notice():
  """Importing the suite does not print mujoco-mjx's "Failed to import warp" lines (Warp is an
  optional backend we do not use); the module still gets the real MJX."""
  code = ("import damvla_jax.sim.rollout as r, mujoco.mjx as m; "
          "assert r.mjx is m and hasattr(m, 'step'); print('imported')")
  p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
  assert p.returncode == 0, p.stderr[-2000:]
  assert p.stdout.strip() == "imported", p.stdout
  assert "warp" not in p.stderr.lower(), p.stderr[-2000:]


def test_fk_matches_mujoco():
  m = scene.mj_model()
  d = mujoco.MjData(m)
  rng = np.random.default_rng(0)
  lay = scene.layout()
  fk = jax.jit(scene.arm_fk)
  for _ in range(3):
    q = rng.uniform(scene.ARM_RANGES[:, 0] * 0.6, scene.ARM_RANGES[:, 1] * 0.6)
    d.qpos[lay.arm_qpos] = q
    mujoco.mj_kinematics(m, d)
    pos, rot, _, _ = fk(jnp.asarray(q, jnp.float32))
    np.testing.assert_allclose(pos, d.site_xpos[lay.ee_site], atol=1e-5)
    np.testing.assert_allclose(rot, d.site_xmat[lay.ee_site].reshape(3, 3), atol=1e-5)
  # the episode start pose points the gripper straight down (rpy 0) at READY_EE
  pos, rot, _, _ = fk(jnp.asarray(scene.ready_arm_qpos()))
  np.testing.assert_allclose(pos, scene.READY_EE, atol=2e-3)
  np.testing.assert_allclose(rot, np.eye(3), atol=1e-2)


def test_renderer_image_changes_when_object_moves():
  m = scene.mj_model()
  d = mujoco.MjData(m)
  mujoco.mj_resetDataKeyframe(m, d, 0)
  lay = scene.layout()
  d.qpos[lay.arm_qpos] = scene.ready_arm_qpos()
  a = lay.obj_qpos[2]  # green block into view
  d.qpos[a:a + 3] = (0.30, 0.10, 0.016)
  r = render.Renderer(S)
  f = jax.jit(r.render)
  mujoco.mj_kinematics(m, d)
  img0 = np.asarray(f(jnp.asarray(d.geom_xpos), jnp.asarray(d.geom_xmat)))
  d.qpos[a:a + 3] = (0.30, -0.10, 0.016)
  mujoco.mj_kinematics(m, d)
  img1 = np.asarray(f(jnp.asarray(d.geom_xpos), jnp.asarray(d.geom_xmat)))
  assert img0.shape == (S, S, 3) and img0.dtype == np.uint8
  changed = np.any(img0 != img1, -1)
  assert changed.mean() > 0.005, changed.mean()
  # green pixels appear where the block is, and the rest of the image is unchanged
  green = (img1[..., 1] > 120) & (img1[..., 0] < 90) & (img1[..., 2] < 100)
  assert green.sum() > 4
  assert changed.mean() < 0.2
  assert img0.std() > 10  # not a blank frame


def test_scripted_experts_succeed(rolled):
  m = rolled["metrics"]
  expert = np.asarray(MODES) == 0
  assert m["success"][expert].all(), {k: v[expert] for k, v in m.items()}
  assert m["grasped"][expert].all() and m["released"][expert].all()
  assert (m["progress"][expert] > 0.9).all()
  img = rolled["obs"]["image"]
  assert img.shape == (T + 1, len(MODES), S, S, 3) and img.dtype == np.uint8
  assert np.any(img[0] != img[-1])


def test_success_rejects_never_grasped_and_dropped(rolled):
  m = rolled["metrics"]
  never = np.asarray(MODES) == 1
  drop = np.asarray(MODES) == 2
  assert not m["success"][never].any() and not m["grasped"][never].any()
  assert m["grasped"][drop].all(), m["grasped"][drop]       # it was lifted ...
  assert not m["success"][drop].any()                       # ... but dropped short of the target
  assert not m["on_target"][never | drop].any()


def test_failure_metrics_name_what_went_wrong(rolled):
  m, modes = rolled["metrics"], np.asarray(MODES)
  ok, never, drop, early = (modes == k for k in range(4))
  regrasped = rolled["policy_state"]["regrasps"] > 0
  # the expert closes on its object, except a first try that missed (it then re-grasped); an
  # object that slips out later is a drop, not a missed close
  assert m["close_attempted"][ok].all() and not m["closed_on_nothing"][ok & ~regrasped].any()
  assert not m["dropped"][drop].any()  # mode 2 opens the gripper: a release, not a slip
  assert ((m["first_close_dist"][ok] >= 0) & (m["first_close_dist"][ok] < 0.02)).all(), m["first_close_dist"][ok]
  assert not m["close_attempted"][never].any() and (m["first_close_dist"][never] == -1).all()
  assert m["close_attempted"][early].all() and m["closed_on_nothing"][early].all()
  assert (m["first_close_dist"][early] > 0.05).all() and not m["success"][early].any()
  # without DART noise the expert's label is the action it executed
  np.testing.assert_array_equal(rolled["label"], rolled["action"])


def _expert_obs(n, ee, obj, task_id=0):
  st = np.zeros((n, 7), np.float32)
  st[:, :3], st[:, 6] = ee, 1.0
  return {"state": jnp.asarray(st), "obj_pos": jnp.asarray(np.broadcast_to(obj, (n, 3)), jnp.float32),
          "obj_yaw": jnp.zeros((n,)), "target_pos": jnp.tile(jnp.asarray([[0.3, -0.1, 0.0]]), (n, 1)),
          "task_id": jnp.full((n,), task_id, jnp.int32), "step": jnp.int32(0)}


def test_dart_executes_noisy_translation_and_labels_the_clean_action():
  n, sigma = 512, 0.004
  obj = np.array([0.3, 0.1, 0.013], np.float32)
  obs = _expert_obs(n, obj + [0.0, 0.0, 0.075], obj)  # just above the hover point: small moves
  clean, noisy = experts.ScriptedExpert(), experts.ScriptedExpert(noise=sigma)
  key = jax.random.key(1)
  _, a_clean = clean.step(clean.init(n), obs, key)
  st, a_noisy = noisy.step(noisy.init(n), obs, key)
  np.testing.assert_array_equal(np.asarray(st["label"]), np.asarray(a_clean))
  np.testing.assert_array_equal(np.asarray(a_noisy)[:, 3:], np.asarray(a_clean)[:, 3:])
  d = np.asarray(a_noisy - a_clean)[:, :3]
  assert d.std() == pytest.approx(sigma, rel=0.1) and abs(d.mean()) < 5e-4
  assert np.abs(np.asarray(a_noisy)[:, :3]).max() <= noisy.max_step + 1e-7


def test_expert_regrasps_when_the_object_is_not_in_the_gripper():
  obj = np.array([0.3, 0.1, 0.013], np.float32)
  lost = _expert_obs(1, obj + [0.0, 0.0, 0.1], obj)  # carrying, the object still on the table
  held = _expert_obs(1, obj + [0.0, 0.0, 0.01], obj)
  for expert, obs, phase, regrasps in ((experts.ScriptedExpert(), lost, 0, 1),
                                       (experts.ScriptedExpert(regrasp=False), lost, 4, 0),
                                       (experts.ScriptedExpert(), held, 4, 0)):
    s = dict(expert.init(1), phase=jnp.asarray([4], jnp.int32))
    s, action = expert.step(s, obs, jax.random.key(0))
    assert int(s["phase"][0]) == phase and int(s["regrasps"][0]) == regrasps
    _, action = expert.step(s, obs, jax.random.key(0))
    assert float(action[0, 6]) == (1.0 if phase == 0 else 0.0)  # re-grasping opens first


def test_states_follow_actions(rolled):
  """Bridge relabels arm actions as state[t+1, :6] - state[t, :6]: the commanded deltas must
  be what the simulated end effector does (within tracking error)."""
  st, act = rolled["obs"]["state"], rolled["action"]
  expert = np.asarray(MODES) == 0
  d = st[1:, expert, :3] - st[:-1, expert, :3]
  err = np.abs(d - act[:, expert, :3])
  assert np.median(err) < 3e-3, np.median(err)
  assert np.percentile(err, 90) < 1.2e-2, np.percentile(err, 90)
  assert set(np.unique(act[..., 6])) <= {0.0, 1.0}
  assert ((st[..., 6] >= 0) & (st[..., 6] <= 1)).all()


def test_dataset_labels_replayed_open_loop_succeed(rolled):
  """A perfect imitator of the embedded dataset's labels succeeds: the mjx_widowx
  standardisation's actions, replayed open loop from the same initial states (same reset
  keys, same backend and env programs as `rolled`), redo every expert episode."""
  from damvla_jax.data import transforms
  from damvla_jax.sim import demos as rec
  spec = transforms.get_spec("mjx_widowx")
  expert = [i for i, mode in enumerate(MODES) if mode == 0]
  acts = np.array(rolled["action"])  # the others replay their own (failing) commands
  eps = list(rec.episodes_from_result(rolled, [int(k) for k in rolled["task_ids"]]))
  lengths = []
  for i, ep in zip(expert, eps):
    traj = spec.standardize(ep, f"episode {i}")
    n = len(traj.actions)
    assert n == len(ep["steps"]["action"])  # every recorded step is a labelled frame
    acts[:n, i] = traj.actions
    acts[n:, i] = np.concatenate([np.zeros(6), traj.actions[-1, 6:]])  # then hold still
    lengths.append(n)
  replay = rollout.make_rollout_fn(rollout.ActionReplay(jnp.asarray(acts)), image_size=S,
                                  max_steps=min(max(lengths) + 2, T), backend=BACKEND)
  res = replay(jnp.asarray(rolled["task_ids"]), jax.random.key(3))
  assert np.asarray(res["metrics"]["success"])[expert].all(), np.asarray(res["metrics"]["success"])


@pytest.fixture(scope="module")
def recorded(rolled, tmp_path_factory):
  """The expert episodes of `rolled` written as the embedded dataset (+ its privileged sidecar)."""
  from damvla_jax.data import rlds_writer
  from damvla_jax.sim import demos as rec
  tmp_path = tmp_path_factory.mktemp("recorded")
  todo = [int(k) if mode == 0 else -1 for k, mode in zip(rolled["task_ids"], MODES)]
  ok = [i for i, k in enumerate(todo) if k >= 0]
  sub = jax.tree.map(lambda x: x, rolled)
  sub["metrics"] = {k: np.where(np.asarray(todo) >= 0, v, False) for k, v in rolled["metrics"].items()}
  priv = []
  eps = list(rec.episodes_from_result(sub, [max(k, 0) for k in todo], privileged=priv))
  assert len(eps) == len(ok) == len(priv) == N_TASKS
  path = rlds_writer.write_rlds_dataset(tmp_path, rec.DATASET_NAME, eps, split="train",
                                        version=rec.DATASET_VERSION, features="bridge_dataset",
                                        image_size=(S, S))
  rec.write_privileged(path, "train", priv)
  return tmp_path, path, eps, priv, ok


def test_recorded_dataset_round_trips_through_data_pipeline(recorded):
  data = pytest.importorskip("damvla_jax.data.rlds")
  from damvla_jax.data import rlds_writer, transforms
  from damvla_jax.sim import demos as rec
  tmp_path, path, eps, priv, ok = recorded
  assert path == tmp_path / "mjx_widowx" / "1.0.0"
  ds = data.open_rlds(tmp_path, "mjx_widowx")
  assert len(ds) == N_TASKS
  for i, ep in enumerate(eps):
    got = ds[i]
    traj = transforms.standardize_bridge(got, f"episode {i}")
    state = ep["steps"]["observation"]["state"]
    np.testing.assert_allclose(traj.state, state[1:-1], atol=1e-6)
    np.testing.assert_allclose(traj.actions[:, :6], state[2:, :6] - state[1:-1, :6], atol=1e-6)
    np.testing.assert_array_equal(traj.actions[:, 6], ep["steps"]["action"][1:-1, 6])
    assert traj.instruction == tasks.TASKS[i].instruction
    import simplejpeg
    img = simplejpeg.decode_jpeg(traj.images[0])
    assert img.shape == (S, S, 3)
    assert np.abs(img.astype(int) - ep["steps"]["observation"]["image_0"][1]).mean() < 12
  # The same directory through the training pipeline, by the registered name `mjx_widowx`
  # (what configs/sim.py trains on): batches in the documented format.
  from damvla_jax import batch as batch_lib, config as config_lib
  from damvla_jax.data import pipeline
  cfg = config_lib.load_config("sim", ["--config.batch_size=4", f"--config.data.data_dir={tmp_path}",
                                       f"--config.data.cache_dir={tmp_path / 'cache'}",
                                       "--config.data.shuffle_buffer=16"])
  it = pipeline.make_dataset(cfg, split="train", seed=0)
  b = next(it)
  batch_lib.validate(b, cfg, "mjx_widowx batch")
  assert np.all(np.abs(b["actions"][..., :6]) <= 1.0)
  assert set(np.unique(b["actions"][..., 6])) <= {0.0, 1.0}


def test_privileged_sidecar_and_the_state_policy(rolled, recorded):
  """privileged-train.npz matches the rollout step for step; the state policy reads it beside
  the VLA's own chunk labels, trains, and acts in the rollout's policy interface; a later
  split written into the same directory keeps the sidecar."""
  from damvla_jax import config as config_lib
  from damvla_jax.research import state_policy
  from damvla_jax.data import rlds_writer
  from damvla_jax.sim import demos as rec
  tmp_path, path, eps, priv, ok = recorded
  p = rec.load_privileged(path, "train")
  lengths = [len(e["steps"]["action"]) for e in eps]
  assert p["episode_lengths"].tolist() == lengths
  first = np.cumsum([0] + lengths)[:-1]
  for j, i in enumerate(ok):
    np.testing.assert_array_equal(p["obj_pos"][first[j]:first[j] + lengths[j]], rolled["obs"]["obj_pos"][:lengths[j], i])
    np.testing.assert_array_equal(p["state"][first[j]], rolled["obs"]["state"][0, i])
  cfg = config_lib.load_config("sim", [f"--config.data.data_dir={tmp_path}",
                                       f"--config.data.cache_dir={tmp_path / 'cache'}"])
  d = state_policy.state_dataset(cfg)
  n = sum(lengths)
  assert d["features"].shape == (n, 28) and d["actions"].shape == (n, cfg.model.horizon, 7)
  np.testing.assert_allclose(d["features"][:, 10:13], p["obj_pos"], atol=1e-6)  # obj xyz column
  run = state_policy.train_state_policy(cfg, steps=200, batch=64, data=d)
  assert run.report["final_loss"] < 0.5 * run.report["initial_loss"], run.report
  pol = run.sim_policy()
  obs = {k: jnp.asarray(rolled["obs"][k][0]) for k in ("state", "obj_pos", "obj_yaw", "target_pos")}
  obs.update(task_id=jnp.asarray(rolled["task_ids"]), step=jnp.int32(0),
             image=jnp.asarray(rolled["obs"]["image"][0]))
  st, action = rollout._policy_step(pol, pol.init(len(MODES)), obs, jax.random.key(0))
  assert action.shape == (len(MODES), 7) and np.isfinite(np.asarray(action)).all()
  assert set(np.unique(np.asarray(action[:, 6]))) <= {0.0, 1.0}
  # another split into the same directory: the train sidecar stays
  rlds_writer.write_rlds_dataset(tmp_path, rec.DATASET_NAME, eps[:1], split="val",
                                 version=rec.DATASET_VERSION, features="bridge_dataset", image_size=(S, S))
  assert rec.load_privileged(path, "train")["episode_lengths"].tolist() == lengths
