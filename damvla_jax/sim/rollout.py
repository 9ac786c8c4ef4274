"""The tabletop environment in MJX and the vmapped policy-in-the-loop rollout.

Two physics backends run this env (`make_rollout_fn(..., backend="auto")` picks one,
`resolve_backend` says how): MJX, here, where reset / step / observe of all N envs are one
jitted, vmapped JAX program (the backend on accelerators), and C MuJoCo
(`sim.mujoco_rollout`, the backend on CPU hosts), which steps the physics on the host and runs
the rest of this module's functions (`initial_state`, `new_episode`, `control`,
`after_physics`, `observe`, `final_metrics`) jitted and vmapped, exactly as here. Both take
`rollout`'s arguments and return its dict.

Control (SPEC §1): 5 Hz; the 7-D action `[dx, dy, dz, droll, dpitch, dyaw, gripper]` moves an
end-effector target in the base frame (deltas, rpy added to the target's roll/pitch/yaw) and
sets the gripper absolutely (1 = open, 0 = closed). Damped-least-squares IK (scene.ik_step)
turns the target into joint position targets for the arm's position actuators (arm links
are gravity compensated); scene.SUBSTEPS physics steps run per control step.

State (Bridge convention, SPEC §2): `[ee xyz, ee roll/pitch/yaw, gripper opening in [0, 1]]`
measured from the simulation, so `state[t+1, :6] - state[t, :6]` is the action the Bridge
standardisation relabels.

The policy interface (a pytree; its step is jitted on its own, with the policy as an argument):

  policy.init(num_envs: int) -> policy_state (any pytree)
  policy.step(policy_state, obs, key) -> (policy_state, action float32[N, 7], un-normalised)

with obs = {"image": uint8[N, S, S, 3], "task_id": int32[N], "step": int32 (scalar),
            "state": float32[N, 7], and privileged "obj_pos" float32[N, 3], "obj_yaw" float32[N],
            "target_pos" float32[N, 3]} (a learned policy must only read image/task_id/step/state).
"""

from __future__ import annotations

import dataclasses
import functools
import time
from typing import Any, Protocol

import numpy as np

import jax
import jax.numpy as jnp

from damvla_jax.sim import import_mjx
from damvla_jax.sim import render as render_lib
from damvla_jax.sim import scene
from damvla_jax.sim import tasks as tasks_lib

mjx = import_mjx()

MAX_STEPS = 120  # SIMPLER WidowX episode length (SPEC §3)


class Policy(Protocol):
  def init(self, num_envs: int) -> Any: ...
  def step(self, state: Any, obs: dict, key: jax.Array) -> tuple[Any, jax.Array]: ...


@jax.tree_util.register_dataclass
@dataclasses.dataclass
class EnvState:
  data: mjx.Data
  q_cmd: jax.Array        # float[6] arm joint targets
  ee_target: jax.Array    # float[6] commanded ee xyz + rpy
  task_id: jax.Array      # int32[]
  step: jax.Array         # int32[]
  init_dist: jax.Array    # float[] initial object-target xy distance
  grasped: jax.Array      # bool[] object was ever lifted in the closed gripper
  progress: jax.Array     # float[] max over steps of 1 - d_xy/d_xy(0), clipped to [0, 1]
  on_target_ever: jax.Array  # bool[]
  # Failure diagnostics (final_metrics): a close was commanded; a close missed (the fingers
  # shut on nothing before holding the object); the object fell out of the still-closed
  # gripper; ee-object distance when the first close was commanded (-1 if never); the object
  # was held (lifted) at the previous step; it has been held since the gripper last opened.
  close_attempted: jax.Array  # bool[]
  closed_on_nothing: jax.Array  # bool[]
  dropped: jax.Array  # bool[]
  first_close_dist: jax.Array  # float[] (m)
  held: jax.Array  # bool[]
  held_since_close: jax.Array  # bool[]


def _quat_yaw(yaw: jax.Array) -> jax.Array:
  return jnp.stack([jnp.cos(yaw / 2), 0.0 * yaw, 0.0 * yaw, jnp.sin(yaw / 2)])


def _yaw_of_quat(q: jax.Array) -> jax.Array:
  w, x, y, z = q[0], q[1], q[2], q[3]
  return jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def _gripper_opening(qpos: jax.Array) -> jax.Array:
  lay = scene.layout()
  lo, hi = scene.FINGER_RANGE
  w = 0.5 * (qpos[lay.finger_qpos[0]] - qpos[lay.finger_qpos[1]])
  return jnp.clip((w - lo) / (hi - lo), 0.0, 1.0)


def _finger_ctrl(g: jax.Array) -> jax.Array:
  lo, hi = scene.FINGER_RANGE
  f = lo + jnp.clip(g, 0.0, 1.0) * (hi - lo)
  return jnp.stack([f, -f])


def object_pose(env: EnvState) -> tuple[jax.Array, jax.Array]:
  """The task object's position float[3] and yaw float[]."""
  adr = jnp.asarray(scene.layout().obj_qpos)[env.task_id]
  q = jax.lax.dynamic_slice(env.data.qpos, (adr,), (7,))
  return q[:3], _yaw_of_quat(q[3:])


def target_pos(env: EnvState) -> jax.Array:
  return env.data.mocap_pos[jnp.asarray(scene.layout().target_mocap)[env.task_id]]


def ee_state(data: mjx.Data) -> jax.Array:
  """Bridge state float[7]: ee xyz, ee rpy, gripper opening (1 open, 0 closed)."""
  i = scene.layout().ee_site
  rpy = scene.mat_to_rpy(data.site_xmat[i])
  return jnp.concatenate([data.site_xpos[i], rpy, _gripper_opening(data.qpos)[None]])


def initial_state(key: jax.Array, task_id: jax.Array) -> dict[str, jax.Array]:
  """The start of an episode of task `task_id` (int32[]) with poses drawn from `key`, as the
  simulator's inputs (both backends set these): qpos float[nq], mocap_pos float[nmocap, 3],
  ctrl float[nu], the arm's joint targets q_cmd float[6] and the initial object-target xy
  distance init_dist float[]."""
  m = scene.mj_model()
  lay = scene.layout()
  sample_pose = tasks_lib.sample_layout(key, task_id)
  qpos = jnp.asarray(m.key_qpos[0], jnp.float32)
  q_ready = jnp.asarray(scene.ready_arm_qpos(), jnp.float32)
  qpos = qpos.at[lay.arm_qpos].set(q_ready)
  qpos = qpos.at[lay.finger_qpos].set(jnp.asarray([scene.FINGER_RANGE[1], -scene.FINGER_RANGE[1]]))
  adr = jnp.asarray(lay.obj_qpos)[task_id]
  qpos = jax.lax.dynamic_update_slice(
      qpos, jnp.concatenate([sample_pose["obj_pos"], _quat_yaw(sample_pose["obj_yaw"])]), (adr,))
  mocap = jnp.asarray(m.body_pos[m.body_mocapid >= 0][np.argsort(m.body_mocapid[m.body_mocapid >= 0])],
                      jnp.float32)
  mocap = mocap.at[jnp.asarray(lay.target_mocap)[task_id]].set(sample_pose["target_pos"])
  ctrl = jnp.concatenate([q_ready, _finger_ctrl(jnp.float32(1.0))])
  d0 = jnp.linalg.norm(sample_pose["obj_pos"][:2] - sample_pose["target_pos"][:2])
  return {"qpos": qpos, "mocap_pos": mocap, "ctrl": ctrl, "q_cmd": q_ready, "init_dist": d0}


def new_episode(data: Any, init: dict[str, jax.Array], task_id: jax.Array) -> EnvState:
  """The EnvState of a fresh episode: `data` holds the simulator's state after a forward pass
  from `initial_state`'s `init` (anything with mjx.Data's qpos, mocap_pos, site_xpos,
  site_xmat, geom_xpos and geom_xmat fields)."""
  st = ee_state(data)
  no = jnp.bool_(False)
  return EnvState(data=data, q_cmd=init["q_cmd"], ee_target=st[:6], task_id=jnp.int32(task_id),
                  step=jnp.int32(0), init_dist=init["init_dist"], grasped=no,
                  progress=jnp.float32(0.0), on_target_ever=no, close_attempted=no,
                  closed_on_nothing=no, dropped=no, first_close_dist=jnp.float32(-1.0), held=no,
                  held_since_close=no)


def reset(model: mjx.Model, key: jax.Array, task_id: jax.Array) -> EnvState:
  """A fresh episode of task `task_id` (int32[]) with poses drawn from `key`."""
  init = initial_state(key, task_id)
  data = mjx.make_data(model).replace(qpos=init["qpos"], mocap_pos=init["mocap_pos"],
                                      ctrl=init["ctrl"])
  return new_episode(mjx.forward(model, data), init, task_id)


def control(ee_target: jax.Array, q_cmd: jax.Array, action: jax.Array
            ) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
  """The controller of one control step (both backends run this function): action float[7]
  (un-normalised, Bridge convention) moves the commanded ee target float[6] (deltas clipped,
  xyz clipped to the workspace, roll/pitch clipped, yaw wrapped) and the IK turns it into arm
  joint targets, starting from the previous ones q_cmd float[6]. Returns (ee_target float[6],
  q_cmd float[6], ctrl float[nu] for the actuators, closing bool[]: the gripper command)."""
  action = jnp.nan_to_num(action.astype(jnp.float32))
  dpos = jnp.clip(action[:3], -0.1, 0.1)
  drot = jnp.clip(action[3:6], -0.5, 0.5)
  pos = jnp.clip(ee_target[:3] + dpos, jnp.asarray(scene.WORKSPACE_LO, jnp.float32),
                 jnp.asarray(scene.WORKSPACE_HI, jnp.float32))
  rpy = ee_target[3:] + drot
  rpy = jnp.concatenate([jnp.clip(rpy[:2], -1.2, 1.2), jnp.mod(rpy[2:] + np.pi, 2 * np.pi) - np.pi])
  q_cmd = scene.ik_step(q_cmd, pos, scene.rpy_to_mat(rpy))
  ctrl = jnp.concatenate([q_cmd, _finger_ctrl(action[6])])
  return jnp.concatenate([pos, rpy]), q_cmd, ctrl, action[6] < 0.5


def after_physics(env: EnvState, data: Any, ee_target: jax.Array, q_cmd: jax.Array,
                  closing: jax.Array) -> EnvState:
  """The EnvState after the physics of a control step (`data`: the simulator's state, as in
  `new_episode`), with the episode metrics updated."""
  env = dataclasses.replace(env, data=data, q_cmd=q_cmd, ee_target=ee_target, step=env.step + 1)
  return _update_metrics(env, closing=closing)


def step(model: mjx.Model, env: EnvState, action: jax.Array) -> EnvState:
  """One 5 Hz control step with action float[7] (un-normalised, Bridge convention)."""
  ee_target, q_cmd, ctrl, closing = control(env.ee_target, env.q_cmd, action)
  data = env.data.replace(ctrl=ctrl)
  data = jax.lax.fori_loop(0, scene.SUBSTEPS, lambda _, d: mjx.step(model, d), data)
  return after_physics(env, data, ee_target, q_cmd, closing)


def _metrics(env: EnvState) -> dict[str, jax.Array]:
  obj, _ = object_pose(env)
  st = ee_state(env.data)
  return tasks_lib.evaluate_state(env.task_id, obj, target_pos(env), st[:3], st[6])


EMPTY_CLOSE_OPENING = 0.05  # gripper opening (of 1) below which nothing is between the pads


def _update_metrics(env: EnvState, closing: jax.Array) -> EnvState:
  """Accumulates the episode metrics after a step whose gripper command was `closing`."""
  m = _metrics(env)
  obj, _ = object_pose(env)
  st = ee_state(env.data)
  d = jnp.linalg.norm(obj[:2] - target_pos(env)[:2])
  prog = jnp.clip(1.0 - d / jnp.maximum(env.init_dist, 1e-3), 0.0, 1.0)
  first = closing & ~env.close_attempted
  held = m["lifted_grasp"]
  held_since_close = closing & (env.held_since_close | held)
  missed = closing & (st[6] < EMPTY_CLOSE_OPENING) & ~held_since_close
  return dataclasses.replace(
      env, grasped=env.grasped | held, progress=jnp.maximum(env.progress, prog),
      on_target_ever=env.on_target_ever | m["on_target"],
      close_attempted=env.close_attempted | closing,
      closed_on_nothing=env.closed_on_nothing | missed, held_since_close=held_since_close,
      dropped=env.dropped | (env.held & closing & (jnp.linalg.norm(obj - st[:3]) > 0.035)),
      first_close_dist=jnp.where(first, jnp.linalg.norm(obj - st[:3]), env.first_close_dist),
      held=held)


def observe(env: EnvState, renderer: render_lib.Renderer | None) -> dict[str, jax.Array]:
  """Observation of one env (see the module docstring); image omitted when renderer is None."""
  obj, yaw = object_pose(env)
  obs = {"task_id": env.task_id, "state": ee_state(env.data), "obj_pos": obj, "obj_yaw": yaw,
         "target_pos": target_pos(env)}
  if renderer is not None:
    obs["image"] = renderer.render(env.data.geom_xpos, env.data.geom_xmat)
  return obs


def final_metrics(env: EnvState) -> dict[str, jax.Array]:
  m = _metrics(env)
  return {"success": m["success"], "on_target": m["on_target"], "released": m["released"],
          "grasped": env.grasped, "progress": env.progress, "on_target_ever": env.on_target_ever,
          "close_attempted": env.close_attempted, "closed_on_nothing": env.closed_on_nothing,
          "dropped": env.dropped, "first_close_dist": env.first_close_dist}


@jax.tree_util.register_pytree_node_class
class ActionReplay:
  """Open-loop policy: step t executes actions[min(t, T - 1)] (float32[T, N, 7]), e.g. a
  dataset's labels replayed from the episode's initial state."""

  def __init__(self, actions: jax.Array):
    self.actions = actions

  def tree_flatten(self):
    return (self.actions,), None

  @classmethod
  def tree_unflatten(cls, _, children):
    return cls(*children)

  def init(self, num_envs: int):
    return jnp.zeros((), jnp.int32)

  def step(self, state, obs: dict, key: jax.Array):
    return state, self.actions[jnp.minimum(obs["step"], self.actions.shape[0] - 1)]


@functools.lru_cache(maxsize=4)
def _batched_env_fns(image_size: int, render_images: bool):
  """The jitted, vmapped env programs of one image size (compiled once per env count and
  shared by every policy, checkpoint and task mix): reset(model, keys[N], task_id[N]) ->
  (envs, obs), step(model, envs, action[N, 7]) -> (envs, obs) and the final metrics."""
  renderer = render_lib.Renderer(image_size) if render_images else None
  obs_fn = jax.vmap(lambda e: observe(e, renderer))

  @jax.jit
  def reset_all(model, keys, task_id):
    envs = jax.vmap(lambda k, t: reset(model, k, t))(keys, task_id)
    return envs, obs_fn(envs)

  @jax.jit
  def step_all(model, envs, action):
    envs = jax.vmap(lambda e, a: step(model, e, a))(envs, action)
    return envs, obs_fn(envs)

  return reset_all, step_all, jax.jit(jax.vmap(final_metrics))


@jax.jit
def _policy_step(policy, state, obs, key):
  """One policy step; the policy is a pytree argument (its params are inputs, not constants),
  so a new checkpoint of the same model reuses the compiled program."""
  return policy.step(state, obs, key)


def reset_keys(key: jax.Array, n: int) -> jax.Array:
  """Per-env reset keys [n] from one key (what `rollout` uses when given a single key)."""
  return jax.random.split(jax.random.fold_in(key, 0), n)


def rollout(policy: Policy, task_id: jax.Array, key: jax.Array, *, image_size: int = 224,
            max_steps: int = MAX_STEPS, record: bool = False, render_images: bool = True,
            model: mjx.Model | None = None, reset_key: jax.Array | None = None,
            timings: dict | None = None) -> dict[str, Any]:
  """Runs N = len(task_id) episodes in parallel (vmapped), `max_steps` control steps each, on
  MJX (`sim.mujoco_rollout.rollout` is the same function on C MuJoCo; `make_rollout_fn` picks).

  The env (reset, physics + IK + rendering of all N envs) and the policy are separate jitted
  programs driven by a host loop over control steps: MJX's GPU compile is paid once per
  (image size, N) and shared by every policy; the policy step (a pytree whose arrays, e.g. the
  params, are arguments) compiles once per model structure. `policy` must be a pytree (a
  registered class, or a `jax.tree_util.register_static` one holding no arrays).

  key: the policy's noise (step t uses fold_in(key, t)); reset_key: per-env reset keys [N]
  (default: `reset_keys(key, N)`), so an episode's initial poses depend only on its own key.
  timings: if a dict, seconds are added to its "reset_s", "first_step_s" (compiles, if any)
  and "other_steps_s" (waiting on the device at those points).

  Returns {"metrics": {name: [N]}, "policy_state": the final one, and if record: "obs":
  {name: [T+1, N, ...]} (the observations of steps 0..T, image uint8[T+1, N, S, S, 3] when
  rendering, plus qpos and mocap_pos for videos), "action" float32[T, N, 7] (executed) and
  [T, N, ...] of each RECORDED_STATE entry the policy's state holds}.
  """
  model = scene.mjx_model() if model is None else model
  reset_all, step_all, final_all = _batched_env_fns(int(image_size), bool(render_images))
  task_id = jnp.asarray(task_id, jnp.int32)
  n = task_id.shape[0]
  if reset_key is None:
    reset_key = reset_keys(key, n)
  k_pol = jax.random.fold_in(key, 1)
  envs, obs = reset_all(model, reset_key, task_id)
  pstate = policy.init(n)
  rec_obs, rec_act, rec_state = [], [], []
  snapshot = lambda: dict(obs, qpos=envs.data.qpos, mocap_pos=envs.data.mocap_pos)
  clock = time.perf_counter()

  def lap(name):  # only when asked: waiting on the device costs the host loop its lead
    nonlocal clock
    if timings is not None:
      jax.block_until_ready((envs, pstate))
      now = time.perf_counter()
      timings[name] = timings.get(name, 0.0) + now - clock
      clock = now

  lap("reset_s")
  for t in range(max_steps):
    if record:
      rec_obs.append(snapshot())
    pstate, action = _policy_step(policy, pstate, dict(obs, step=jnp.int32(t)),
                                  jax.random.fold_in(k_pol, t))
    if record:
      rec_act.append(action)
      rec_state.append(recorded_state(pstate))
    envs, obs = step_all(model, envs, action)
    if t == 0:
      lap("first_step_s")  # includes compiling the policy step (and the env step) if new
  lap("other_steps_s")
  result = {"metrics": final_all(envs), "policy_state": pstate}
  if record:
    rec_obs.append(snapshot())
    result.update(stack_recording(rec_obs, rec_act, rec_state))
  return result


# Per-step entries of a policy's state that a recorded rollout keeps: "label", the scripted
# expert's clean action under DART noise; "router_weight", a learned policy's P(gripper head).
RECORDED_STATE = ("label", "router_weight")


def recorded_state(pstate) -> dict:
  """The RECORDED_STATE entries of one step's policy state (none for a state that is no dict)."""
  return {k: pstate[k] for k in RECORDED_STATE if isinstance(pstate, dict) and k in pstate}


def stack_recording(obs: list, actions: list, states: list) -> dict:
  """A recording's per-step lists -> {"obs": {name: [T+1, N, ...]}, "action": [T, N, 7],
  and each recorded state entry: [T, N, ...]} (both backends' result layout)."""
  out = {"obs": jax.tree.map(lambda *xs: jnp.stack(xs), *obs), "action": jnp.stack(actions)}
  if states and states[0]:
    out.update(jax.tree.map(lambda *xs: jnp.stack(xs), *states))
  return out


BACKENDS = ("auto", "mjx", "mujoco")


def resolve_backend(backend: str = "auto") -> str:
  """The physics backend of the rollout: "mjx" (this module: everything in one jitted, vmapped
  JAX program per step) or "mujoco" (sim.mujoco_rollout: C MuJoCo's physics on the host, the
  rest the same JAX code). "auto" is "mujoco" when JAX's default backend is the CPU, where
  MJX compiles for minutes and steps slowly, and "mjx" on accelerators."""
  if backend not in BACKENDS:
    raise ValueError(f"unknown sim backend {backend!r}; expected one of {', '.join(BACKENDS)}")
  if backend == "auto":
    return "mujoco" if jax.default_backend() == "cpu" else "mjx"
  return backend


def make_rollout_fn(policy: Policy, *, image_size: int = 224, max_steps: int = MAX_STEPS,
                    record: bool = False, render_images: bool = True, backend: str = "auto"):
  """fn(task_id int32[N], key, reset_key=None, ...) -> rollout result for this policy, on the
  physics backend `backend` (`resolve_backend`): `rollout` here (MJX) or
  `sim.mujoco_rollout.rollout` (C MuJoCo). Both take the same arguments, draw the same
  layouts for the same keys and return the same dict."""
  if resolve_backend(backend) == "mujoco":
    from damvla_jax.sim import mujoco_rollout
    run = mujoco_rollout.rollout
  else:
    run = rollout
  return functools.partial(run, policy, image_size=image_size, max_steps=max_steps,
                           record=record, render_images=render_images)
