"""The tabletop environment on C MuJoCo: the CPU backend of the policy-in-the-loop rollout.

`rollout.make_rollout_fn(..., backend="auto")` picks this backend when JAX runs on the CPU and
MJX (`rollout.rollout`) on accelerators. On a CPU MJX is slow to compile (minutes) and slow
to step (each vmapped env pays for every contact pair, in float32 XLA code); C MuJoCo runs a
control step of one env (scene.SUBSTEPS physics steps) in about 0.4 ms and compiles nothing
(docs/sim.md, "Backends").

Only the physics moves to C MuJoCo. Everything else is the MJX env's own JAX code, jitted and
vmapped over the N envs, so the two backends share it line for line:

  reset:   rollout.initial_state (tasks.sample_layout: the same layouts for the same keys) ->
           set each MjData's qpos / mocap_pos / ctrl, mj_forward -> rollout.new_episode
  step:    the policy (rollout._policy_step, the same compiled program as MJX's rollout) ->
           rollout.control (workspace clipping, damped-least-squares IK: the same q_cmd) ->
           scene.SUBSTEPS mj_step calls per env on the host ->
           rollout.after_physics (tasks.evaluate_state and the episode metrics) and
           rollout.observe (render.Renderer on C MuJoCo's geom_xpos / geom_xmat: one jitted,
           vmapped call renders every env's image)

What the JAX side reads of C MuJoCo's state is a `SimView` (float32 copies of the mjx.Data
fields it uses). As in MJX, a step leaves the kinematics (site and geom poses) at the last
substep's start and qpos after it, so the observation is the same function of the physics.

The physics differ slightly: C MuJoCo runs in float64 and its solver is not MJX's, so
trajectories drift apart where contacts decide (tests/test_sim_cpu_backend.py measures
how far on the scripted expert).
"""

from __future__ import annotations

import dataclasses
import functools
import time
from typing import Any

import numpy as np

import jax
import jax.numpy as jnp

from damvla_jax.sim import render as render_lib
from damvla_jax.sim import rollout as rollout_lib
from damvla_jax.sim import scene


@jax.tree_util.register_dataclass
@dataclasses.dataclass
class SimView:
  """C MuJoCo's state as the env reads it (float32; the mjx.Data fields of the same names).
  For one env, or stacked over N envs in front."""
  qpos: jax.Array       # [nq]
  mocap_pos: jax.Array  # [nmocap, 3]
  site_xpos: jax.Array  # [nsite, 3]
  site_xmat: jax.Array  # [nsite, 3, 3]
  geom_xpos: jax.Array  # [ngeom, 3]
  geom_xmat: jax.Array  # [ngeom, 3, 3]


class Sims:
  """N independent C MuJoCo envs (one MjData each) of `model`, stepped on the host."""

  def __init__(self, model, num_envs: int):
    import mujoco
    self._mujoco = mujoco
    self.model = model
    self.datas = [mujoco.MjData(model) for _ in range(num_envs)]

  def reset(self, qpos: np.ndarray, mocap_pos: np.ndarray, ctrl: np.ndarray) -> None:
    """Fresh envs at qpos [N, nq], mocap_pos [N, nmocap, 3], ctrl [N, nu] (zero velocities),
    followed by a forward pass (like mjx.forward on mjx.make_data)."""
    for d, q, mp, c in zip(self.datas, qpos, mocap_pos, ctrl):
      self._mujoco.mj_resetData(self.model, d)
      d.qpos[:], d.mocap_pos[:], d.ctrl[:] = q, mp, c
      self._mujoco.mj_forward(self.model, d)

  def step(self, ctrl: np.ndarray, nstep: int = scene.SUBSTEPS) -> None:
    """`nstep` physics steps of every env under ctrl [N, nu]."""
    for d, c in zip(self.datas, ctrl):
      d.ctrl[:] = c
      self._mujoco.mj_step(self.model, d, nstep=nstep)

  def view(self) -> SimView:
    """The envs' state stacked over N, as float32 device arrays."""
    f = lambda name, shape=None: jnp.asarray(np.stack(
        [getattr(d, name) if shape is None else getattr(d, name).reshape(shape)
         for d in self.datas]).astype(np.float32))
    return SimView(qpos=f("qpos"), mocap_pos=f("mocap_pos"), site_xpos=f("site_xpos"),
                   site_xmat=f("site_xmat", (-1, 3, 3)), geom_xpos=f("geom_xpos"),
                   geom_xmat=f("geom_xmat", (-1, 3, 3)))


@functools.lru_cache(maxsize=4)
def _batched_fns(image_size: int, render_images: bool):
  """The jitted, vmapped JAX side of the env for one image size (compiled once per env count):

    initial(keys[N], task_id[N]) -> rollout.initial_state of each env
    start(view, init, task_id) -> envs                  after the reset's forward pass
    control(envs, action[N, 7]) -> (ee_target, q_cmd, ctrl, closing)
    finish(envs, view, ee_target, q_cmd, closing) -> envs   after the physics
    observe(envs) -> obs                                (renders every env's image in one call)
    final(envs) -> rollout.final_metrics
  """
  renderer = render_lib.Renderer(image_size) if render_images else None
  v = jax.vmap

  @jax.jit
  def control(envs, action):
    return v(rollout_lib.control)(envs.ee_target, envs.q_cmd, action)

  return {"initial": jax.jit(v(rollout_lib.initial_state)),
          "start": jax.jit(v(rollout_lib.new_episode)), "control": control,
          "finish": jax.jit(v(rollout_lib.after_physics)),
          "observe": jax.jit(v(lambda e: rollout_lib.observe(e, renderer))),
          "final": jax.jit(v(rollout_lib.final_metrics))}


def rollout(policy: rollout_lib.Policy, task_id: jax.Array, key: jax.Array, *,
            image_size: int = 224, max_steps: int = rollout_lib.MAX_STEPS, record: bool = False,
            render_images: bool = True, model: Any = None, reset_key: jax.Array | None = None,
            timings: dict | None = None) -> dict[str, Any]:
  """`rollout.rollout` on C MuJoCo: the same arguments (model: a mujoco.MjModel, default
  scene.mj_model()), the same keys and the same result dict (see there). `timings` also gets
  "physics_s", the host's time in mj_step."""
  model = scene.mj_model() if model is None else model
  fns = _batched_fns(int(image_size), bool(render_images))
  task_id = jnp.asarray(task_id, jnp.int32)
  n = task_id.shape[0]
  if reset_key is None:
    reset_key = rollout_lib.reset_keys(key, n)
  k_pol = jax.random.fold_in(key, 1)
  sims = Sims(model, n)
  init = fns["initial"](reset_key, task_id)
  host = jax.tree.map(lambda x: np.asarray(x, np.float64), init)
  sims.reset(host["qpos"], host["mocap_pos"], host["ctrl"])
  envs = fns["start"](sims.view(), init, task_id)
  obs = fns["observe"](envs)
  pstate = policy.init(n)
  rec_obs, rec_act, rec_state = [], [], []
  snapshot = lambda: dict(obs, qpos=envs.data.qpos, mocap_pos=envs.data.mocap_pos)
  clock = time.perf_counter()

  def lap(name):
    nonlocal clock
    if timings is not None:
      jax.block_until_ready((envs, pstate))
      now = time.perf_counter()
      timings[name] = timings.get(name, 0.0) + now - clock
      clock = now

  lap("reset_s")
  physics_s = 0.0
  for t in range(max_steps):
    if record:
      rec_obs.append(snapshot())
    pstate, action = rollout_lib._policy_step(policy, pstate, dict(obs, step=jnp.int32(t)),
                                              jax.random.fold_in(k_pol, t))
    if record:
      rec_act.append(action)
      rec_state.append(rollout_lib.recorded_state(pstate))
    ee_target, q_cmd, ctrl, closing = fns["control"](envs, action)
    ctrl = np.asarray(ctrl, np.float64)  # waits for the policy and the IK
    t0 = time.perf_counter()
    sims.step(ctrl)
    physics_s += time.perf_counter() - t0
    envs = fns["finish"](envs, sims.view(), ee_target, q_cmd, closing)
    obs = fns["observe"](envs)
    if t == 0:
      lap("first_step_s")
  lap("other_steps_s")
  if timings is not None:
    timings["physics_s"] = timings.get("physics_s", 0.0) + physics_s
  result = {"metrics": fns["final"](envs), "policy_state": pstate}
  if record:
    rec_obs.append(snapshot())
    result.update(rollout_lib.stack_recording(rec_obs, rec_act, rec_state))
  return result
