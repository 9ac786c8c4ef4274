"""The MJX tabletop scene: a WidowX-250s-like arm of primitive geoms (SPEC §4), a table,
four task objects with their targets, and a fixed over-the-shoulder camera like Bridge's.

Kinematics follow SPEC §4 exactly (child offsets in the parent frame, all bodies unrotated,
joint axes and ranges, mirrored finger slides, link masses, position actuators kp 50 /
force ±35, gripper kp 200). Every collision geom is a plane, sphere, capsule or box, and
every contact is an explicit `<pair>` (all geoms have contype = conaffinity = 0), so MJX's
JAX backend handles every pair and checks only the pairs that matter:
each movable object against the table, its own target and the two finger pads.

Targets (towel, plate, yellow block, basket) are mocap bodies: static in the physics, but
their poses live in `Data.mocap_pos`, so every env of a vmapped batch has its own layout.
Objects not used by an episode's task are parked behind the camera, out of its view.

Also here: a pure-JAX forward kinematics of the arm (the same chain MuJoCo computes) and the
damped-least-squares IK that turns an end-effector target into joint position targets.

End-effector frame ("ee"): a site between the finger pads whose frame is the world frame
when the gripper points straight down with the fingers sliding along world y. So
`rpy = 0` is the top-down grasp, and yaw turns the gripper about world z (no gimbal lock
near the working poses).
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np

import jax
import jax.numpy as jnp

# ----------------------------------------------------------------------------------------
# SPEC §4: the WidowX 250s kinematic table.
# ----------------------------------------------------------------------------------------
ARM_JOINTS = ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate")
ARM_BODIES = ("shoulder_link", "upper_arm_link", "upper_forearm_link", "lower_forearm_link",
              "wrist_link", "gripper_link")
ARM_OFFSETS = np.array([(0, 0, 0.072), (0, 0, 0.03865), (0.04975, 0, 0.25), (0.175, 0, 0),
                        (0.075, 0, 0), (0.065, 0, 0)], np.float64)
ARM_AXES = ("z", "y", "y", "x", "y", "x")
ARM_RANGES = np.array([(-3.1416, 3.1416), (-1.885, 1.990), (-2.147, 1.606),
                       (-3.1416, 3.1416), (-1.745, 2.147), (-3.1416, 3.1416)], np.float64)
ARM_MASSES = (0.54, 0.48, 0.43, 0.23, 0.22, 0.085)   # SPEC §4 link masses (base 0.54 omitted:
GRIPPER_MASS = 0.11                                  # the base is fixed to the table)
FINGER_MASS = 0.016
FINGER_OFFSET = (0.066, 0, 0)
FINGER_RANGE = (0.015, 0.037)                        # left; the right finger is mirrored
HOME_ARM = np.array([0.0, -0.96, 1.16, 0.0, -0.3, 0.0])
ARM_KP, ARM_FORCE, GRIPPER_KP = 50.0, 35.0, 200.0

# Geometry of the finger pads (flat boxes: a line contact that holds capsules without letting
# them pivot) and the ee site (our choice; SPEC is silent).
PAD_X, PAD_HALF = 0.022, (0.022, 0.007, 0.012)      # pad centre along the finger, half sizes
PAD_Y = -0.008                                       # pad centre offset toward the other finger
EE_SITE_X = FINGER_OFFSET[0] + PAD_X                 # ee site in the gripper frame
# so the pads touch when closed: inner face at |q| + PAD_Y - PAD_HALF[1] = |q| - 0.015
MAX_GAP = 2 * (FINGER_RANGE[1] + PAD_Y - PAD_HALF[1])   # 0.044 m opening

# Control (SPEC §1, §3): 5 Hz, several physics substeps per control step.
CONTROL_HZ = 5.0
TIMESTEP = 0.01
SUBSTEPS = int(round(1.0 / CONTROL_HZ / TIMESTEP))   # 20

# Camera: fixed, elevated, facing the robot across the workspace (like Bridge's image_0).
CAMERA_POS = np.array([0.66, -0.2, 0.42])
CAMERA_LOOKAT = np.array([0.24, 0.02, 0.02])
CAMERA_FOVY = 55.0

# Workspace where ee targets are clipped (base frame, metres).
WORKSPACE_LO = np.array([0.12, -0.30, 0.005])
WORKSPACE_HI = np.array([0.50, 0.30, 0.35])
READY_EE = np.array([0.26, 0.0, 0.16])               # the episode start: gripper down, open

PARK_X = 1.4      # objects not in the task rest here, behind the camera (out of its view)


@dataclasses.dataclass(frozen=True)
class ObjectSpec:
  """A movable object (free joint) or a target (mocap body), built from primitive geoms."""
  name: str
  geoms: tuple          # tuples (type, size, pos, rgba, collide) in the body frame; capsules along x
  mass: float = 0.05
  rest_z: float = 0.0   # body-origin height when resting on the table


OBJECTS = (
    ObjectSpec("spoon", (("capsule", (0.009, 0.045), (0, 0, 0), (0.75, 0.75, 0.78, 1), True),
                         ("box", (0.022, 0.016, 0.005), (0.066, 0, -0.003), (0.8, 0.8, 0.83, 1), False)),
               mass=0.03, rest_z=0.009),
    ObjectSpec("carrot", (("capsule", (0.013, 0.042), (0, 0, 0), (0.95, 0.45, 0.08, 1), True),
                          ("capsule", (0.005, 0.012), (-0.062, 0, 0.004), (0.2, 0.6, 0.15, 1), False)),
               mass=0.04, rest_z=0.013),
    ObjectSpec("green_block", (("box", (0.016, 0.016, 0.016), (0, 0, 0), (0.15, 0.7, 0.2, 1), True),),
               mass=0.04, rest_z=0.016),
    ObjectSpec("eggplant", (("capsule", (0.017, 0.035), (0, 0, 0), (0.42, 0.15, 0.5, 1), True),
                            ("capsule", (0.007, 0.01), (-0.055, 0, 0.003), (0.25, 0.5, 0.2, 1), False)),
               mass=0.05, rest_z=0.017),
)
TARGETS = (  # flat targets are drawn only: objects rest on the table through them (cheap MJX)
    ObjectSpec("towel", (("box", (0.065, 0.065, 0.0015), (0, 0, 0), (0.25, 0.45, 0.75, 1), False),),
               rest_z=0.0015),
    ObjectSpec("plate", (("box", (0.07, 0.07, 0.002), (0, 0, 0), (0.96, 0.96, 0.93, 1), False),
                         ("box", (0.07, 0.004, 0.005), (0, 0.066, 0.005), (0.9, 0.9, 0.88, 1), False),
                         ("box", (0.07, 0.004, 0.005), (0, -0.066, 0.005), (0.9, 0.9, 0.88, 1), False),
                         ("box", (0.004, 0.07, 0.005), (0.066, 0, 0.005), (0.9, 0.9, 0.88, 1), False),
                         ("box", (0.004, 0.07, 0.005), (-0.066, 0, 0.005), (0.9, 0.9, 0.88, 1), False)),
               rest_z=0.002),
    ObjectSpec("yellow_block", (("box", (0.022, 0.022, 0.022), (0, 0, 0), (0.95, 0.85, 0.1, 1), True),),
               rest_z=0.022),
    ObjectSpec("basket", (("box", (0.07, 0.07, 0.002), (0, 0, 0), (0.85, 0.72, 0.2, 1), False),
                          ("box", (0.07, 0.004, 0.022), (0, 0.066, 0.022), (0.9, 0.78, 0.25, 1), False),
                          ("box", (0.07, 0.004, 0.022), (0, -0.066, 0.022), (0.9, 0.78, 0.25, 1), False),
                          ("box", (0.004, 0.07, 0.022), (0.066, 0, 0.022), (0.9, 0.78, 0.25, 1), False),
                          ("box", (0.004, 0.07, 0.022), (-0.066, 0, 0.022), (0.9, 0.78, 0.25, 1), False),
                          ("capsule", (0.006, 0.066), (0, 0.066, 0.02), (0.9, 0.78, 0.25, 0), True),
                          ("capsule", (0.006, 0.066), (0, -0.066, 0.02), (0.9, 0.78, 0.25, 0), True),
                          ("ycapsule", (0.006, 0.066), (0.066, 0, 0.02), (0.9, 0.78, 0.25, 0), True),
                          ("ycapsule", (0.006, 0.066), (-0.066, 0, 0.02), (0.9, 0.78, 0.25, 0), True)),
               rest_z=0.002),
)


def _f(v) -> str:
  return " ".join(f"{float(x):.6g}" for x in np.atleast_1d(v))


def _look_xyaxes(pos: np.ndarray, lookat: np.ndarray) -> np.ndarray:
  """MuJoCo camera xyaxes for a camera at `pos` looking at `lookat` (looks along -z)."""
  z = pos - lookat
  z = z / np.linalg.norm(z)
  x = np.cross([0.0, 0.0, 1.0], z)
  x = x / np.linalg.norm(x)
  y = np.cross(z, x)
  return np.concatenate([x, y])


def _geom_xml(name: str, g: tuple) -> str:
  kind, size, pos, rgba, _ = g
  if kind in ("capsule", "ycapsule"):  # along the body x (y) axis
    r, h = size
    a = (h, 0, 0) if kind == "capsule" else (0, h, 0)
    return (f'<geom name="{name}" type="capsule" fromto="{_f(np.subtract(pos, a))} '
            f'{_f(np.add(pos, a))}" size="{r}" rgba="{_f(rgba)}"/>')
  return f'<geom name="{name}" type="{kind}" size="{_f(size)}" pos="{_f(pos)}" rgba="{_f(rgba)}"/>'


def build_mjcf() -> str:
  """The scene as an MJCF string (SPEC §4). Deterministic: the same string every call."""
  axis = {"x": "1 0 0", "y": "0 1 0", "z": "0 0 1"}
  link_vis = [  # (type, size, fromto or pos) per arm body, visual only
      '<geom type="capsule" size="0.035" fromto="0 0 0 0 0 0.035" rgba="0.15 0.15 0.17 1"/>',
      '<geom type="capsule" size="0.028" fromto="0 0 0 0.04975 0 0.25" rgba="0.17 0.17 0.2 1"/>',
      '<geom type="capsule" size="0.024" fromto="0 0 0 0.175 0 0" rgba="0.17 0.17 0.2 1"/>',
      '<geom type="capsule" size="0.022" fromto="0 0 0 0.075 0 0" rgba="0.2 0.2 0.23 1"/>',
      '<geom type="capsule" size="0.02" fromto="0 0 0 0.065 0 0" rgba="0.15 0.15 0.17 1"/>',
      '<geom type="box" size="0.02 0.042 0.018" pos="0.045 0 0" rgba="0.12 0.12 0.14 1"/>',
  ]
  inertia = lambda m: _f([m * 4e-4] * 3)
  arm = ""
  for i in reversed(range(6)):
    inner = arm
    if i == 5:
      fingers = ""
      for side, sign in (("left", 1), ("right", -1)):
        lo, hi = (FINGER_RANGE if sign > 0 else (-FINGER_RANGE[1], -FINGER_RANGE[0]))
        fingers += (
            f'<body name="{side}_finger_link" pos="{_f(FINGER_OFFSET)}" gravcomp="1">'
            f'<inertial pos="0.02 0 0" mass="{FINGER_MASS}" diaginertia="{_f([2e-6] * 3)}"/>'
            f'<joint name="{side}_finger" type="slide" axis="0 1 0" range="{lo} {hi}" '
            f'armature="0.05" damping="4"/>'
            f'<geom name="{side}_pad" type="box" size="{_f(PAD_HALF)}" '
            f'pos="{_f((PAD_X, sign * PAD_Y, 0))}" rgba="0.3 0.3 0.32 1" friction="1.5 0.02 0.001"/>'
            f'</body>')
      inner = fingers + (f'<site name="ee" pos="{EE_SITE_X} 0 0" quat="0.7071068 0 -0.7071068 0" '
                         f'size="0.005"/>')
    mass = ARM_MASSES[i] if i < 5 else GRIPPER_MASS
    arm = (f'<body name="{ARM_BODIES[i]}" pos="{_f(ARM_OFFSETS[i])}" gravcomp="1">'
           f'<inertial pos="0 0 0" mass="{mass}" diaginertia="{inertia(mass)}"/>'
           f'<joint name="{ARM_JOINTS[i]}" axis="{axis[ARM_AXES[i]]}" '
           f'range="{_f(ARM_RANGES[i])}" armature="0.1" damping="3"/>'
           f'{link_vis[i]}{inner}</body>')

  objects = ""
  for k, o in enumerate(OBJECTS):
    geoms = "".join(_geom_xml(f"{o.name}_{j}", g) for j, g in enumerate(o.geoms))
    objects += (f'<body name="{o.name}" pos="{PARK_X} {-0.9 + 0.15 * k} {o.rest_z}">'
                f'<joint name="{o.name}_free" type="free" damping="0.0005"/>'
                f'<inertial pos="0 0 0" mass="{o.mass}" diaginertia="{_f([o.mass * 2e-4] * 3)}"/>'
                f'{geoms}</body>')
  for k, t in enumerate(TARGETS):
    geoms = "".join(_geom_xml(f"{t.name}_{j}", g) for j, g in enumerate(t.geoms))
    objects += (f'<body name="{t.name}" mocap="true" pos="{PARK_X + 0.3} {-0.9 + 0.2 * k} '
                f'{t.rest_z}">{geoms}</body>')

  pairs = ""
  for o, t in zip(OBJECTS, TARGETS):  # object k only ever touches target k (task k)
    for j, g in enumerate(o.geoms):
      if not g[4]:
        continue
      a = f"{o.name}_{j}"
      pairs += f'<pair geom1="table" geom2="{a}"/>'
      pairs += f'<pair geom1="left_pad" geom2="{a}"/><pair geom1="right_pad" geom2="{a}"/>'
      for jj, gg in enumerate(t.geoms):
        if gg[4]:
          pairs += f'<pair geom1="{t.name}_{jj}" geom2="{a}"/>'
  pairs += '<pair geom1="table" geom2="left_pad"/><pair geom1="table" geom2="right_pad"/>'

  actuators = "".join(
      f'<position name="{j}_act" joint="{j}" kp="{ARM_KP}" ctrlrange="{_f(ARM_RANGES[i])}" '
      f'forcerange="{-ARM_FORCE} {ARM_FORCE}"/>' for i, j in enumerate(ARM_JOINTS))
  actuators += (f'<position name="left_finger_act" joint="left_finger" kp="{GRIPPER_KP}" '
                f'ctrlrange="{_f(FINGER_RANGE)}" forcerange="-10 10"/>'
                f'<position name="right_finger_act" joint="right_finger" kp="{GRIPPER_KP}" '
                f'ctrlrange="{-FINGER_RANGE[1]} {-FINGER_RANGE[0]}" forcerange="-10 10"/>')
  home = _f(np.concatenate([HOME_ARM, [FINGER_RANGE[0], -FINGER_RANGE[0]]]))
  xyaxes = _f(_look_xyaxes(CAMERA_POS, CAMERA_LOOKAT))
  return f"""<mujoco model="damvla_widowx_tabletop">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{TIMESTEP}" integrator="implicitfast" iterations="4" ls_iterations="6"
          cone="pyramidal">
    <flag eulerdamp="disable" limit="disable"/>
  </option>
  <default><geom contype="0" conaffinity="0" condim="3" friction="1.0 0.01 0.001"
                 solref="0.02 1"/></default>
  <visual><global offwidth="640" offheight="640"/><quality shadowsize="2048"/></visual>
  <worldbody>
    <light name="sun" pos="0.3 -0.4 1.5" dir="-0.2 0.25 -1" directional="true" diffuse="0.7 0.7 0.7"/>
    <geom name="table" type="plane" size="0 0 0.05" rgba="0.62 0.5 0.36 1"/>
    <camera name="third_person" pos="{_f(CAMERA_POS)}" xyaxes="{xyaxes}" fovy="{CAMERA_FOVY}"/>
    <body name="base_link" pos="0 0 0">
      <geom type="box" size="0.05 0.05 0.02" pos="0 0 0.02" rgba="0.12 0.12 0.14 1"/>
      {arm}
    </body>
    {objects}
  </worldbody>
  <contact>{pairs}</contact>
  <actuator>{actuators}</actuator>
  <keyframe><key name="home" qpos="{home}" ctrl="{home}"/></keyframe>
</mujoco>
"""


@functools.lru_cache(maxsize=None)
def mj_model():
  """The compiled C MuJoCo model (cached). The home keyframe's object poses are the park poses."""
  import mujoco
  m = mujoco.MjModel.from_xml_string(build_mjcf())
  # keyframe object qpos: park poses (the MJCF writes zeros; fill from the compiled qpos0)
  obj_adr = m.jnt_qposadr[m.joint(f"{OBJECTS[0].name}_free").id]
  m.key_qpos[0, obj_adr:] = m.qpos0[obj_adr:]
  return m


@functools.lru_cache(maxsize=None)
def mjx_model():
  """The MJX model (JAX backend), cached. Sets the XLA:CPU flag MJX needs first
  (distributed.set_xla_flags), which takes effect when no JAX backend has started yet."""
  from damvla_jax import distributed
  from damvla_jax.sim import import_mjx
  distributed.set_xla_flags()
  return import_mjx().put_model(mj_model())


@dataclasses.dataclass(frozen=True)
class Layout:
  """Static indices into the compiled model, used by tasks, rendering and the IK."""
  arm_qpos: np.ndarray      # int[6]
  finger_qpos: np.ndarray   # int[2]
  obj_qpos: np.ndarray      # int[K]  start of each object's free joint (x y z qw qx qy qz)
  obj_qvel: np.ndarray      # int[K]
  obj_body: np.ndarray      # int[K]
  target_mocap: np.ndarray  # int[K]
  ee_site: int
  nq: int
  nv: int


@functools.lru_cache(maxsize=None)
def layout() -> Layout:
  m = mj_model()
  j = lambda n: m.joint(n).id
  return Layout(
      arm_qpos=np.array([m.jnt_qposadr[j(n)] for n in ARM_JOINTS]),
      finger_qpos=np.array([m.jnt_qposadr[j(n)] for n in ("left_finger", "right_finger")]),
      obj_qpos=np.array([m.jnt_qposadr[j(f"{o.name}_free")] for o in OBJECTS]),
      obj_qvel=np.array([m.jnt_dofadr[j(f"{o.name}_free")] for o in OBJECTS]),
      obj_body=np.array([m.body(o.name).id for o in OBJECTS]),
      target_mocap=np.array([m.body_mocapid[m.body(t.name).id] for t in TARGETS]),
      ee_site=m.site("ee").id, nq=m.nq, nv=m.nv)


# ----------------------------------------------------------------------------------------
# Pure-JAX kinematics of the arm (the chain of SPEC §4) and damped-least-squares IK.
# ----------------------------------------------------------------------------------------
def _rot(axis: str, a: jax.Array) -> jax.Array:
  c, s = jnp.cos(a), jnp.sin(a)
  o, z = jnp.ones_like(a), jnp.zeros_like(a)
  if axis == "x":
    return jnp.array([[o, z, z], [z, c, -s], [z, s, c]])
  if axis == "y":
    return jnp.array([[c, z, s], [z, o, z], [-s, z, c]])
  return jnp.array([[c, -s, z], [s, c, z], [z, z, o]])


_EE_ROT = np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])  # R_y(-pi/2)


def arm_fk(q: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
  """Forward kinematics. q: float[6] -> (ee_pos[3], ee_rot[3,3], joint_pos[6,3], joint_axis[6,3]),
  all in the base frame (= world; the base sits at the origin, unrotated)."""
  p = jnp.zeros(3)
  R = jnp.eye(3)
  jpos, jax_ = [], []
  unit = {"x": jnp.array([1.0, 0, 0]), "y": jnp.array([0, 1.0, 0]), "z": jnp.array([0, 0, 1.0])}
  for i in range(6):
    p = p + R @ jnp.asarray(ARM_OFFSETS[i], jnp.float32)
    jpos.append(p)
    jax_.append(R @ unit[ARM_AXES[i]])
    R = R @ _rot(ARM_AXES[i], q[i])
  ee = p + R @ jnp.array([EE_SITE_X, 0.0, 0.0])
  return ee, R @ jnp.asarray(_EE_ROT, jnp.float32), jnp.stack(jpos), jnp.stack(jax_)


def rpy_to_mat(rpy: jax.Array) -> jax.Array:
  """Extrinsic x-y-z (roll, pitch, yaw) -> R = Rz(yaw) Ry(pitch) Rx(roll). rpy: float[3]."""
  return _rot("z", rpy[2]) @ _rot("y", rpy[1]) @ _rot("x", rpy[0])


def mat_to_rpy(R: jax.Array) -> jax.Array:
  """Inverse of `rpy_to_mat` (pitch in [-pi/2, pi/2]). R: float[..., 3, 3] -> float[..., 3]."""
  roll = jnp.arctan2(R[..., 2, 1], R[..., 2, 2])
  pitch = jnp.arcsin(jnp.clip(-R[..., 2, 0], -1.0, 1.0))
  yaw = jnp.arctan2(R[..., 1, 0], R[..., 0, 0])
  return jnp.stack([roll, pitch, yaw], -1)


def ik_step(q: jax.Array, pos_des: jax.Array, rot_des: jax.Array, iters: int = 8,
            damping: float = 0.03) -> jax.Array:
  """Damped least squares through the geometric Jacobian: joints q float[6] that bring the ee
  to (pos_des float[3], rot_des float[3,3]); starts from q, clipped to the joint ranges."""
  lo, hi = jnp.asarray(ARM_RANGES[:, 0], jnp.float32), jnp.asarray(ARM_RANGES[:, 1], jnp.float32)

  def body(_, q):
    ee, R, jp, ja = arm_fk(q)
    e_pos = pos_des - ee
    e_rot = 0.5 * (jnp.cross(R[:, 0], rot_des[:, 0]) + jnp.cross(R[:, 1], rot_des[:, 1])
                   + jnp.cross(R[:, 2], rot_des[:, 2]))
    err = jnp.concatenate([e_pos, 0.3 * e_rot])
    J = jnp.concatenate([jnp.cross(ja, ee - jp).T, 0.3 * ja.T], 0)  # [6, 6]
    A = J @ J.T + damping ** 2 * jnp.eye(6)
    dq = J.T @ jnp.linalg.solve(A, err)
    dq = jnp.clip(dq, -0.5, 0.5)
    return jnp.clip(q + dq, lo, hi)

  return jax.lax.fori_loop(0, iters, body, q)


@functools.lru_cache(maxsize=None)
def ready_arm_qpos() -> np.ndarray:
  """Joint angles of the episode start pose: ee at READY_EE, pointing down (rpy 0)."""
  with jax.ensure_compile_time_eval():  # safe to call first inside a trace
    q = jnp.asarray(HOME_ARM, jnp.float32)
    for _ in range(4):
      q = ik_step(q, jnp.asarray(READY_EE, jnp.float32), jnp.eye(3), iters=50)
    return np.asarray(q)
