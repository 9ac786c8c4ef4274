"""The four tabletop tasks, mirroring SIMPLER's WidowX (Bridge) tasks with primitive objects.

Each task has SIMPLER's instruction string, one movable object and one target (scene.py
index k for task k). `sample_layout` draws the initial poses from a JAX key; `evaluate_state`
gives the per-step metrics. Success is judged at the final step (SIMPLER's rule): the object
rests on / in its target and the gripper has released it.
"""

from __future__ import annotations

import dataclasses

import numpy as np

import jax
import jax.numpy as jnp

from damvla_jax.sim import scene


@dataclasses.dataclass(frozen=True)
class Task:
  name: str
  instruction: str      # SIMPLER's string for the WidowX task
  obj: int              # index into scene.OBJECTS
  target: int           # index into scene.TARGETS
  half_xy: float        # the object's centre must lie within this of the target centre (inf-norm)
  rest_z_max: float     # ... and its centre below this height (resting, not hovering)
  rest_z_min: float     # ... and above this (on top of the target, for stacking)
  grasp_yaw_period: float  # symmetry of the object about z (pi: elongated, pi/2: square)
  place_z: float        # scripted expert: ee height when releasing over the target


TASKS = (
    Task("put_spoon_on_towel", "put the spoon on the towel", 0, 0,
         half_xy=0.065, rest_z_max=0.009 + 0.012, rest_z_min=0.0,
         grasp_yaw_period=np.pi, place_z=0.028),
    Task("put_carrot_on_plate", "put carrot on plate", 1, 1,
         half_xy=0.062, rest_z_max=0.013 + 0.012, rest_z_min=0.0,
         grasp_yaw_period=np.pi, place_z=0.03),
    Task("stack_green_block_on_yellow_block", "stack the green block on the yellow block", 2, 2,
         half_xy=0.022, rest_z_max=0.044 + 0.016 + 0.008, rest_z_min=0.044 + 0.016 - 0.008,
         grasp_yaw_period=np.pi / 2, place_z=0.044 + 0.016 + 0.01),
    Task("put_eggplant_in_basket", "put eggplant into yellow basket", 3, 3,
         half_xy=0.06, rest_z_max=0.017 + 0.012, rest_z_min=0.0,
         grasp_yaw_period=np.pi, place_z=0.045),
)
TASK_NAMES = tuple(t.name for t in TASKS)
INSTRUCTIONS = tuple(t.instruction for t in TASKS)


def task_ids(names: str | list[str]) -> list[int]:
  """'all' or a comma list / list of task names (or their instructions) -> indices."""
  if isinstance(names, str):
    names = list(TASK_NAMES) if names == "all" else [n.strip() for n in names.split(",") if n.strip()]
  out = []
  for n in names:
    if n in TASK_NAMES:
      out.append(TASK_NAMES.index(n))
    elif n in INSTRUCTIONS:
      out.append(INSTRUCTIONS.index(n))
    else:
      raise ValueError(f"unknown task {n!r}; known tasks: {', '.join(TASK_NAMES)} (or 'all')")
  return out


def _table(field: str) -> jax.Array:
  return jnp.asarray(np.array([getattr(t, field) for t in TASKS], np.float32))


# Where sample_layout puts the object: x (depth) range, and |y| range on either side.
OBJ_X_RANGE = (0.24, 0.36)
OBJ_ABS_Y_RANGE = (0.05, 0.13)


def sample_layout(key: jax.Array, task_id: jax.Array) -> dict[str, jax.Array]:
  """Initial poses for one episode. Object and target on opposite sides of the workspace
  (y), each at a random depth (x); the object gets a random yaw, the target a small one.
  Returns obj_pos float[3], obj_yaw float[], target_pos float[3]."""
  k1, k2, k3, k4, k5 = jax.random.split(key, 5)
  side = jnp.where(jax.random.bernoulli(k1), 1.0, -1.0)
  ox = jax.random.uniform(k2, (), minval=OBJ_X_RANGE[0], maxval=OBJ_X_RANGE[1])
  oy = side * jax.random.uniform(k3, (), minval=OBJ_ABS_Y_RANGE[0], maxval=OBJ_ABS_Y_RANGE[1])
  tx = jax.random.uniform(k4, (), minval=0.25, maxval=0.36)
  ty = -side * jax.random.uniform(k5, (), minval=0.07, maxval=0.13)
  yaw = jax.random.uniform(jax.random.fold_in(key, 7), (), minval=-np.pi, maxval=np.pi)
  obj_z = jnp.asarray([o.rest_z for o in scene.OBJECTS], jnp.float32)[task_id]
  tgt_z = jnp.asarray([t.rest_z for t in scene.TARGETS], jnp.float32)[task_id]
  return {"obj_pos": jnp.stack([ox, oy, obj_z]), "obj_yaw": yaw,
          "target_pos": jnp.stack([tx, ty, tgt_z])}


def evaluate_state(task_id: jax.Array, obj_pos: jax.Array, target_pos: jax.Array,
                   ee_pos: jax.Array, gripper: jax.Array) -> dict[str, jax.Array]:
  """Per-step metrics of one env (all scalars): `on_target` (object rests on/in its target),
  `released` (gripper opened past half, object away from the pads), `success` = both,
  `lifted_grasp` (object held clear of the table between closed fingers)."""
  half = _table("half_xy")[task_id]
  zmax, zmin = _table("rest_z_max")[task_id], _table("rest_z_min")[task_id]
  obj_rest = jnp.asarray([o.rest_z for o in scene.OBJECTS], jnp.float32)[task_id]
  d = jnp.abs(obj_pos[:2] - target_pos[:2])
  on_target = (jnp.max(d) < half) & (obj_pos[2] < zmax) & (obj_pos[2] > zmin)
  near_ee = jnp.linalg.norm(obj_pos - ee_pos) < 0.035
  released = (gripper > 0.5) & ~(near_ee & (obj_pos[2] > obj_rest + 0.02))
  lifted_grasp = (obj_pos[2] > obj_rest + 0.02) & near_ee & (gripper < 0.9)
  return {"on_target": on_target, "released": released, "success": on_target & released,
          "lifted_grasp": lifted_grasp}
