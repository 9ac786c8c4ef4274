"""SimplerEnv-style wrapper: euler -> axis-angle, WidowX / Google-robot gripper post-processing,
and the wrapper driven by frames rendered from the MJX tabletop suite (closed loop, 3 steps)."""

import math
import os

import numpy as np
import pytest

import jax
import jax.numpy as jnp

from damvla_jax import config as C, simpler_env as S
from damvla_jax.inference import policy as P
from damvla_jax import tokenizer as tok_lib

STATS = {"bridge_dataset": {"action": {"q01": [-0.02] * 6 + [0.0], "q99": [0.02] * 6 + [1.0]}},
         "fractal20220817_data": {"action": {"q01": [-0.5] * 6 + [0.0], "q99": [0.5] * 6 + [1.0]}}}


def _rodrigues(axis, angle):
  k = np.asarray(axis, np.float64)
  K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
  return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def _rx(a):
  return np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])


def _ry(a):
  return np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])


def _rz(a):
  return np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])


def test_euler_to_axangle():
  axis, angle = S.euler_to_axangle(0.0, 0.0, 0.3)
  np.testing.assert_allclose(axis, [0, 0, 1], atol=1e-12)
  assert math.isclose(angle, 0.3, rel_tol=1e-12)
  axis, angle = S.euler_to_axangle(-0.2, 0.0, 0.0)
  np.testing.assert_allclose(axis * angle, [-0.2, 0, 0], atol=1e-12)
  axis, angle = S.euler_to_axangle(0.0, 0.0, 0.0)
  assert angle == 0.0 and axis.tolist() == [1.0, 0.0, 0.0]
  rng = np.random.default_rng(0)
  for r, p, y in rng.uniform(-1.2, 1.2, size=(20, 3)):
    axis, angle = S.euler_to_axangle(r, p, y)
    assert math.isclose(np.linalg.norm(axis), 1.0, rel_tol=1e-9) and 0 <= angle <= math.pi
    np.testing.assert_allclose(_rodrigues(axis, angle), _rz(y) @ _ry(p) @ _rx(r), atol=1e-9)  # static xyz


def test_sticky_gripper_sequence():
  sticky = S.StickyGripper(num_repeat=3)
  opens = [1, 1, 0, 0, 0, 0, 0, 1, 1, 1, 1]
  # first step 0; a change of more than 0.5 is held for 3 steps; previous updates on acceptance
  assert [sticky(g) for g in opens] == [0, 0, 1, 1, 1, 0, 0, -1, -1, -1, 0]
  sticky.reset()
  # |0 - 0.3| <= 0.5: not sticky, the small relative command passes through (as in CogACT)
  assert sticky(0.0) == 0.0 and math.isclose(sticky(0.3), -0.3) and math.isclose(sticky(0.2), -0.2)


@pytest.fixture(scope="module")
def policy(tmp_path_factory):
  from damvla_jax.sim import tasks as sim_tasks
  path = tmp_path_factory.mktemp("tok") / "tokenizer.model"
  tok = tok_lib.Tokenizer.train_from_corpus(sim_tasks.INSTRUCTIONS, 256, path)
  cfg = C.load_config("debug")
  return P.Policy(cfg, P.init_params(cfg, jax.random.key(0)), STATS, tok, unnorm_key="bridge_orig")


def test_widowx_and_google_postprocessing(policy):
  w = S.SimplerPolicy(policy, "widowx_bridge", action_scale=2.0)
  act = w.postprocess(dict(world_vector=np.array([0.01, 0, -0.02]), rotation_delta=np.array([0, 0, 0.1]),
                           open_gripper=np.array([0.7])))
  np.testing.assert_allclose(act["world_vector"], [0.02, 0, -0.04])
  np.testing.assert_allclose(act["rot_axangle"], [0, 0, 0.2], atol=1e-12)
  assert act["gripper"].tolist() == [1.0] and act["terminate_episode"].tolist() == [0.0]
  assert w.postprocess(dict(world_vector=np.zeros(3), rotation_delta=np.zeros(3),
                            open_gripper=np.array([0.3])))["gripper"].tolist() == [-1.0]
  g = S.SimplerPolicy(policy, "google_robot")
  assert policy.unnorm_key == "fractal20220817_data" and g.sticky.num_repeat == 10
  assert g.ensembler.horizon == 2
  with pytest.raises(ValueError, match="policy_setup"):
    S.SimplerPolicy(policy, "franka")


def _mjx_frames_loop(policy, closed_loop: bool):
  from damvla_jax.sim import rollout, scene, tasks as sim_tasks
  model = scene.mjx_model()
  renderer = rollout.render_lib.Renderer(56)
  reset = jax.jit(lambda k: rollout.reset(model, k, jnp.int32(1)))
  env_step = jax.jit(lambda e, a: rollout.step(model, e, a))
  render = jax.jit(lambda e: rollout.observe(e, renderer)["image"])
  wrapper = S.SimplerPolicy(policy, "widowx_bridge")
  assert policy.unnorm_key == "bridge_dataset"
  wrapper.reset(sim_tasks.INSTRUCTIONS[1])
  compiles = policy.trace_count
  env = reset(jax.random.key(0))
  for t in range(3):
    if not closed_loop and t:
      env = reset(jax.random.key(t))  # a new randomised layout each frame
    image = np.asarray(render(env))
    assert image.shape == (56, 56, 3) and image.dtype == np.uint8 and image.std() > 0
    raw, action = wrapper.step(image)
    assert raw["chunk"].shape == (16, 7)
    if t == 0:  # the ensemble's first action is the first chunk's first entry
      np.testing.assert_allclose(np.concatenate([raw["world_vector"], raw["rotation_delta"], raw["open_gripper"]]),
                                 raw["chunk"][0], atol=1e-6)
    assert np.all(np.abs(raw["world_vector"]) <= 0.02 + 1e-6)  # bridge statistics' range
    assert action["rot_axangle"].shape == (3,) and action["gripper"].item() in (-1.0, 1.0)
    if closed_loop:  # the raw action is the env's convention (rpy deltas, gripper 1 = open)
      env = env_step(env, jnp.asarray(np.concatenate([raw["world_vector"], raw["rotation_delta"],
                                                      raw["open_gripper"]]), jnp.float32))
  assert policy.trace_count - compiles <= 1  # at most the one 56x56 program
  if closed_loop:
    assert int(env.step) == 3


@pytest.mark.slow
def test_wrapper_on_mjx_frames(policy):
  """Frames rendered from the MJX tabletop suite go through reset/step."""
  _mjx_frames_loop(policy, closed_loop=False)


@pytest.mark.skipif(not os.environ.get("DAMVLA_SLOW_TESTS"), reason="~90 s on 2 cores (MJX step compile); "
                    "set DAMVLA_SLOW_TESTS=1")
def test_wrapper_closed_loop_on_mjx(policy):
  """As above, with the raw action driving the MJX env for 3 control steps."""
  _mjx_frames_loop(policy, closed_loop=True)
