"""Scripted experts for the four tabletop tasks: state machines on privileged object poses.

One pure-JAX policy serves all tasks (the task id picks the heights and grasp symmetry).
Phases: 0 above the object (gripper open, yaw aligned to grasp across the object) ->
1 descend -> 2 close -> 3 lift -> 4 carry above the target -> 5 descend -> 6 open ->
7 retreat up and hold. A grasp that did not hold (the object not between the fingers once
lifting, or lost while carrying) sends the expert back to phase 0: it opens and re-grasps.
Actions follow the Bridge convention (ee delta xyz + delta rpy, absolute gripper, 1 = open)
and are clipped to Bridge-like magnitudes per 5 Hz step.

DART (Laskey et al., 2017): with `noise` > 0 the action executed is the expert's translation
plus Gaussian noise, while the label it records (`state["label"]`) is the clean action the
expert chose for the state it is in, so demonstrations show recoveries from off-course states.
"""

from __future__ import annotations

import dataclasses

import numpy as np

import jax
import jax.numpy as jnp

from damvla_jax.sim import scene
from damvla_jax.sim import tasks as tasks_lib

N_PHASES = 8
DONE_PHASE = 7


def _wrap(a):
  return jnp.mod(a + np.pi, 2 * np.pi) - np.pi


@jax.tree_util.register_static  # no arrays: the whole object is static in jitted rollout steps
@dataclasses.dataclass(frozen=True)
class ScriptedExpert:
  """policy.init(num_envs) -> {"phase": int32[N], "timer": int32[N], "done_at": int32[N]};
  policy.step(state, obs, key) -> (state, action float32[N, 7]).

  `max_step`: largest translation per step (m); `noise`: std of the Gaussian noise added to
  the executed translation (m; DART: the clean action is state["label"]); `regrasp`: go back to
  phase 0 when a grasp did not hold. `failure_modes` (tiled over the envs) makes
  some envs fail on purpose, so tests check that success detection rejects failures in the
  same compiled rollout: 0 = normal, 1 = never closes the gripper, 2 = drops the object right
  after lifting it, 3 = closes the gripper from the start (on nothing)."""
  max_step: float = 0.035
  max_rot: float = 0.3
  hover: float = 0.07
  carry_z: float = 0.12
  noise: float = 0.0
  regrasp: bool = True
  failure_modes: tuple = (0,)

  def init(self, num_envs: int) -> dict[str, jax.Array]:
    z = jnp.zeros((num_envs,), jnp.int32)
    modes = np.resize(np.asarray(self.failure_modes, np.int32), num_envs)
    return {"phase": z, "timer": z, "done_at": z - 1, "mode": jnp.asarray(modes),
            "regrasps": z, "label": jnp.zeros((num_envs, 7), jnp.float32)}

  def step(self, state: dict, obs: dict, key: jax.Array) -> tuple[dict, jax.Array]:
    phase, timer, done_at, regrasps, label = jax.vmap(
        self._one, in_axes=(0, 0, 0, 0, 0, 0, 0, None, 0))(
        state["phase"], state["timer"], state["done_at"], state["mode"], obs["state"], obs["obj_pos"],
        jnp.stack([obs["obj_yaw"], obs["task_id"].astype(jnp.float32)], -1), obs["step"],
        obs["target_pos"])
    regrasps = state["regrasps"] + regrasps
    dpos = label[:, :3] + self.noise * jax.random.normal(key, label[:, :3].shape)
    action = label.at[:, :3].set(jnp.clip(dpos, -self.max_step, self.max_step))
    return {"phase": phase, "timer": timer, "done_at": done_at, "mode": state["mode"],
            "regrasps": regrasps, "label": label}, action

  def _one(self, phase, timer, done_at, mode, st, obj, yaw_task, t, tgt):
    yaw, task_id = yaw_task[0], yaw_task[1].astype(jnp.int32)
    period = jnp.asarray([tk.grasp_yaw_period for tk in tasks_lib.TASKS], jnp.float32)[task_id]
    place_z = jnp.asarray([tk.place_z for tk in tasks_lib.TASKS], jnp.float32)[task_id]
    # grasp across the object: ee yaw = object yaw modulo its symmetry, nearest to 0
    g_yaw = yaw - period * jnp.round(yaw / period)
    grasp_z = jnp.maximum(obj[2] + 0.004, scene.PAD_HALF[0] + 0.003)
    ee, rpy = st[:3], st[3:6]
    wp = jnp.stack([
        jnp.stack([obj[0], obj[1], grasp_z + self.hover]),
        jnp.stack([obj[0], obj[1], grasp_z]),
        jnp.stack([obj[0], obj[1], grasp_z]),
        jnp.stack([ee[0], ee[1], self.carry_z]),
        jnp.stack([tgt[0], tgt[1], self.carry_z]),
        jnp.stack([tgt[0], tgt[1], place_z]),
        jnp.stack([ee[0], ee[1], ee[2]]),
        jnp.stack([ee[0], ee[1], self.carry_z + 0.03]),
    ])[phase]
    err = wp - ee
    yaw_err = _wrap(g_yaw - rpy[2])
    close = ((phase >= 2) & (phase <= 5) & (mode != 1)) | (mode == 3)
    gripper = jnp.where(close, 0.0, 1.0)
    pos_tol = jnp.asarray([0.012, 0.006, 0.0, 0.015, 0.012, 0.008, 0.0, 0.02])[phase]
    reached = jnp.linalg.norm(err) < pos_tol
    yaw_ok = jnp.abs(yaw_err) < 0.08
    timed = jnp.asarray([0, 0, 3, 0, 0, 0, 3, 0])[phase]
    adv = jnp.where(timed > 0, timer + 1 >= timed, reached & yaw_ok)
    # never stall forever: 12 steps at the default speed, as many more as a slower one needs
    stall = int(round(12 * 0.035 / self.max_step))
    adv = adv | ((timer >= stall) & (phase != DONE_PHASE))
    # failure mode 2: once lifted, skip the carry and open the gripper where it is
    drop = (mode == 2) & (phase == 3) & (ee[2] > 0.07)
    adv = adv & ~drop
    # A grasp that did not hold: once lifting (or carrying), the object is not between the
    # fingers. Open and go back above it.
    lost = (self.regrasp & (mode == 0) & (((phase == 3) & (timer >= 2)) | (phase == 4))
            & (jnp.linalg.norm(obj - ee) > 0.035))
    new_phase = jnp.where(adv, jnp.minimum(phase + 1, DONE_PHASE), phase)
    new_phase = jnp.where(drop, 6, new_phase)
    new_phase = jnp.where(lost, 0, new_phase)
    new_timer = jnp.where(adv | drop | lost, 0, timer + 1)
    done_at = jnp.where((phase == DONE_PHASE) & (done_at < 0) & reached, t, done_at)
    dpos = jnp.clip(err, -self.max_step, self.max_step)
    drot = jnp.clip(jnp.stack([-rpy[0], -rpy[1], yaw_err]), -self.max_rot, self.max_rot)
    action = jnp.concatenate([dpos, drot, gripper[None]]).astype(jnp.float32)
    return new_phase, new_timer, done_at, lost.astype(jnp.int32), action
