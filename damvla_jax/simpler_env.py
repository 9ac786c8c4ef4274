"""SimplerEnv-style policy wrapper (SPEC §1.7, §3), the interface SIMPLER's evaluation loop calls:

    model = SimplerPolicy(Policy.from_checkpoint(DIR), policy_setup="widowx_bridge")
    model.reset(task_description)
    raw_action, action = model.step(image_uint8_hw3)     # each control step
    env.step(np.concatenate([action["world_vector"], action["rot_axangle"], action["gripper"]]))

Post-processing follows SIMPLER's policy adapters as CogACT's `sim_cogact` uses them:
  * rotation: the predicted (roll, pitch, yaw) delta -> axis-angle (static-xyz Euler, as
    transforms3d's `euler2axangle` default), times `action_scale`;
  * WidowX (Bridge): gripper = 2 * (open > 0.5) - 1 (absolute, +1 open / -1 close);
  * Google robot (Fractal): a *relative* gripper command `previous - current`, made sticky: once
    |relative| > 0.5 it is repeated for `sticky_gripper_num_repeat` (CogACT: 10) steps;
  * the adaptive action ensemble over the last K un-normalised chunks (K 7 Bridge, 2 Google
    robot, alpha 0.1) before all of the above.
The raw action keeps the model's units: world_vector, rotation_delta (rpy), open_gripper (1 open).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from damvla_jax.inference import actions as actions_lib, policy as policy_lib

SETUPS = {
    # policy_setup: (statistics key, sticky repeat); the ensemble K is the dataset's
    # (actions_lib.ensemble_horizon_for: 7 Bridge, 2 Fractal)
    "widowx_bridge": ("bridge_dataset", 1),
    "google_robot": ("fractal20220817_data", 10),
}


def euler_to_axangle(roll: float, pitch: float, yaw: float) -> tuple[np.ndarray, float]:
  """Static-xyz Euler angles (R = Rz(yaw) Ry(pitch) Rx(roll)) -> (unit axis float64[3], angle).

  Through the quaternion, as transforms3d does: angle = 2 acos(w) in [0, 2 pi]; a rotation
  below 1e-6 rad returns axis (1, 0, 0) and angle 0.
  """
  hr, hp, hy = roll / 2.0, pitch / 2.0, yaw / 2.0
  cr, sr, cp, sp, cy, sy = math.cos(hr), math.sin(hr), math.cos(hp), math.sin(hp), math.cos(hy), math.sin(hy)
  w = cp * cr * cy + sp * sr * sy
  x = cp * sr * cy - sp * cr * sy
  y = cp * sr * sy + sp * cr * cy
  z = cp * cr * sy - sp * sr * cy
  n = math.sqrt(w * w + x * x + y * y + z * z)
  w, x, y, z = w / n, x / n, y / n, z / n
  s2 = x * x + y * y + z * z
  if s2 < 1e-12:
    return np.array([1.0, 0.0, 0.0]), 0.0
  angle = 2.0 * math.acos(max(-1.0, min(1.0, w)))
  return np.array([x, y, z]) / math.sqrt(s2), angle


class StickyGripper:
  """The Google robot's relative, sticky gripper command (CogACT's variant of SIMPLER's).

  open_gripper g_t in [0, 1] (1 open) -> relative command: 0 on the first step, else
  g_prev - g_t where g_prev is the gripper value at the last *accepted* change; a command with
  |c| > 0.5 starts a sticky phase that repeats it for `num_repeat` steps (g_prev updated then);
  smaller commands pass through unchanged.
  """

  def __init__(self, num_repeat: int = 10):
    self.num_repeat = int(num_repeat)
    self.reset()

  def reset(self) -> None:
    self.previous = None
    self.sticky_on = False
    self.repeat = 0
    self.sticky_action = 0.0

  def __call__(self, open_gripper: float) -> float:
    g = float(open_gripper)
    if self.previous is None:
      rel = 0.0
      self.previous = g
    else:
      rel = self.previous - g
    if abs(rel) > 0.5 and not self.sticky_on:
      self.sticky_on, self.sticky_action, self.previous = True, rel, g
    if self.sticky_on:
      self.repeat += 1
      rel = self.sticky_action
    if self.repeat == self.num_repeat:
      self.sticky_on, self.repeat, self.sticky_action = False, 0, 0.0
    return rel


class SimplerPolicy:
  """`reset(task_description)`, `step(image) -> (raw_action, action)` around a Policy.

  Args:
    policy: a damvla_jax.inference.policy.Policy (its statistics must include the setup's dataset, or be
      a single dataset's / "normalised" statistics).
    policy_setup: "widowx_bridge" or "google_robot".
    action_ensemble: CogACT's adaptive ensemble on (K from the setup unless ensemble_horizon).
    sticky_gripper_num_repeat: Google robot sticky repeat (default 10, CogACT's value).
    action_scale: multiplies world_vector and rot_axangle (SIMPLER's adapters: 1.0).
  """

  def __init__(self, policy: "policy_lib.Policy", policy_setup: str = "widowx_bridge", *,
               unnorm_key: str | None = None, action_ensemble: bool = True,
               ensemble_horizon: int | None = None, ensemble_alpha: float = 0.1,
               sticky_gripper_num_repeat: int | None = None, action_scale: float = 1.0):
    if policy_setup not in SETUPS:
      raise ValueError(f"policy_setup={policy_setup!r}; expected one of {sorted(SETUPS)}")
    key, sticky_default = SETUPS[policy_setup]
    k_default = actions_lib.ensemble_horizon_for(key)
    self.policy, self.policy_setup = policy, policy_setup
    stats = policy.statistics or {}
    if unnorm_key is not None or (key in stats and policy.unnorm_key != key):
      policy.set_unnorm_key(unnorm_key or key)
    self.action_scale = float(action_scale)
    self.ensembler = (actions_lib.ActionEnsembler(ensemble_horizon or k_default, ensemble_alpha)
                      if action_ensemble else None)
    self.sticky = StickyGripper(sticky_default if sticky_gripper_num_repeat is None else sticky_gripper_num_repeat)
    self.task_description: str | None = None

  def reset(self, task_description: str) -> None:
    self.task_description = task_description
    if self.ensembler is not None:
      self.ensembler.reset()
    self.sticky.reset()

  def step(self, image: np.ndarray, task_description: str | None = None) -> tuple[dict, dict]:
    """image uint8[H, W, 3] (any size: resized inside the jitted program) -> (raw_action, action).

    raw_action: world_vector [3], rotation_delta [3] (rpy), open_gripper [1] in [0, 1].
    action: world_vector [3], rot_axangle [3], gripper [1], terminate_episode [1].
    """
    if task_description is not None and task_description != self.task_description:
      self.reset(task_description)
    if self.task_description is None:
      raise ValueError("call reset(task_description) (or pass task_description) before step()")
    out = self.policy.act_batch(policy_lib.check_images(image, batched=False)[None], [self.task_description])
    chunk = out["actions"][0]
    a = self.ensembler(chunk) if self.ensembler is not None else chunk[0]
    raw = dict(world_vector=np.array(a[:3], np.float32), rotation_delta=np.array(a[3:6], np.float32),
               open_gripper=np.array(a[6:7], np.float32))
    raw["chunk"], raw["head"], raw["router_weight"] = chunk, out["head"][0], float(out["router_weight"][0])
    return raw, self.postprocess(raw)

  def postprocess(self, raw: dict[str, Any]) -> dict[str, np.ndarray]:
    """SIMPLER's action from a raw action (see the module docstring)."""
    axis, angle = euler_to_axangle(*np.asarray(raw["rotation_delta"], np.float64))
    action = dict(world_vector=np.asarray(raw["world_vector"], np.float64) * self.action_scale,
                  rot_axangle=axis * angle * self.action_scale,
                  terminate_episode=np.array([0.0]))
    g = float(np.asarray(raw["open_gripper"]).reshape(-1)[0])
    if self.policy_setup == "google_robot":
      action["gripper"] = np.array([self.sticky(g)])
    else:
      action["gripper"] = np.array([2.0 * (g > 0.5) - 1.0])
    return action
