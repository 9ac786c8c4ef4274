"""Per-dataset standardisation (SPEC §2): one registry entry per Open X-Embodiment dataset.

Every dataset becomes the same thing, a `Trajectory`: T transitions of a 7-D action
`[dx, dy, dz, droll, dpitch, dyaw, gripper]` with an absolute binary gripper (1 open, 0 closed),
the primary camera's JPEG bytes for the same T steps, and the instruction. Normalisation,
chunking and weights (SPEC §1.5, §2) act on trajectories, so adding a dataset is one
`register(DatasetSpec(...))` with its feature keys and a `standardize` function.

  bridge_dataset (alias bridge_orig): drop step 0; gripper binarised (> 0.95 -> 1, < 0.05 -> 0,
    in between takes the next settled value); arm actions relabelled state[t+1, :6] - state[t, :6]
    and the last step dropped; camera image_0.
  fractal20220817_data: [world_vector, rotation_delta, absolute gripper], the relative gripper
    command made absolute (> 0.1 close, < -0.1 open, hold the last command, start opposite to the
    first command); camera image.
"""

from __future__ import annotations

import hashlib
import inspect
import types
from dataclasses import dataclass
from typing import Callable

import numpy as np

from damvla_jax.data.rlds import RLDSError, get_key


@dataclass
class Trajectory:
  """A standardised episode: unnormalised actions, primary-camera JPEGs and the instruction."""

  actions: np.ndarray  # float32[T, 7], gripper in {0, 1}
  images: np.ndarray  # object[T] JPEG bytes, the observation each action is taken from
  instruction: str
  state: np.ndarray | None = None  # float32[T, D] proprioception at the same steps, if any

  def __len__(self) -> int:
    return int(self.actions.shape[0])


@dataclass(frozen=True)
class DatasetSpec:
  """What one OXE dataset needs: its feature keys and its standardisation."""

  name: str
  standardize: Callable[[dict, str], Trajectory]  # (parsed episode, where-for-errors) -> Trajectory
  image_key: str  # flat key of the primary camera, e.g. "steps/observation/image_0"
  instruction_key: str
  required_keys: tuple[str, ...]
  aliases: tuple[str, ...] = ()
  version: str | None = None  # None = newest on disk
  ensemble_horizon: int = 7  # adaptive action ensemble K at inference (SPEC §1.7)
  control_hz: float = 5.0
  notes: str = ""

  def fingerprint(self) -> str:
    """Hash of the standardisation code (the function and the helpers it calls)."""
    return _code_hash(self.standardize)


REGISTRY: dict[str, DatasetSpec] = {}


def register(spec: DatasetSpec) -> DatasetSpec:
  for n in (spec.name, *spec.aliases):
    REGISTRY[n] = spec
  return spec


def get_spec(name: str) -> DatasetSpec:
  if name not in REGISTRY:
    raise KeyError(f"Unknown dataset {name!r}; registered: {sorted(REGISTRY)}")
  return REGISTRY[name]


def _code_hash(fn: Callable, _seen: set | None = None) -> str:
  seen = set() if _seen is None else _seen
  h = hashlib.sha256()

  def visit(f):
    if id(f) in seen:
      return
    seen.add(id(f))
    try:
      h.update(inspect.getsource(f).encode())
    except (OSError, TypeError):
      h.update(repr(f).encode())
    code = getattr(f, "__code__", None)
    if code is None:
      return
    g = getattr(f, "__globals__", {})
    for n in code.co_names:
      obj = g.get(n)
      if isinstance(obj, types.FunctionType) and obj.__module__ == f.__module__:
        visit(obj)

  visit(fn)
  return h.hexdigest()[:16]


def check_episode(episode: dict, spec: DatasetSpec, where: str) -> None:
  """Raises RLDSError naming `where` (file, episode) and the first missing required key."""
  for key in spec.required_keys:
    get_key(episode, key, where)


def _text(x) -> str:
  return x.decode("utf-8") if isinstance(x, (bytes, bytearray)) else str(x)


# ----------------------------------------------------------------------------------------
# Gripper conventions.
# ----------------------------------------------------------------------------------------
def binarize_gripper(g: np.ndarray, open_above: float = 0.95, closed_below: float = 0.05) -> np.ndarray:
  """Continuous gripper command -> {0, 1}: > 0.95 open, < 0.05 closed, in between = next settled.

  Trailing in-between values with no settled value after them round to the nearer end.
  float32[T] -> float32[T].
  """
  g = np.asarray(g, np.float32).reshape(-1)
  out = np.empty_like(g)
  nxt = None
  for t in range(g.size - 1, -1, -1):
    if g[t] > open_above:
      nxt = 1.0
    elif g[t] < closed_below:
      nxt = 0.0
    out[t] = nxt if nxt is not None else float(g[t] >= 0.5)
  return out


def relative_to_absolute_gripper(cmd: np.ndarray, threshold: float = 0.1) -> np.ndarray:
  """RT-1 relative gripper command -> absolute state, 1 = open, 0 = closed (SPEC §2).

  > threshold = close, < -threshold = open, otherwise hold the last command; before the first
  command the gripper is in the state opposite to it (open if there is no command at all).
  float32[T] -> float32[T].
  """
  c = np.asarray(cmd, np.float32).reshape(-1)
  sign = np.where(c > threshold, -1.0, np.where(c < -threshold, 1.0, 0.0))  # +1 open, -1 close
  nz = np.nonzero(sign)[0]
  state = -sign[nz[0]] if nz.size else 1.0
  out = np.empty_like(c)
  for t in range(c.size):
    if sign[t] != 0:
      state = sign[t]
    out[t] = state
  return (out + 1.0) / 2.0


# ----------------------------------------------------------------------------------------
# Datasets.
# ----------------------------------------------------------------------------------------
def _bridge_layout(episode: dict, where: str):
  """(state float32[T, 7], action float32[T, 7], image_0 JPEGs [T], instruction) of a
  Bridge-layout episode."""
  state = np.asarray(get_key(episode, "steps/observation/state", where), np.float32)
  action = np.asarray(get_key(episode, "steps/action", where), np.float32)
  images = get_key(episode, "steps/observation/image_0", where)
  lang = get_key(episode, "steps/language_instruction", where)
  return state, action, images, (_text(lang[0]) if len(lang) else "")


def standardize_bridge(episode: dict, where: str) -> Trajectory:
  """bridge_dataset 1.0.0 -> Trajectory (SPEC §2). T steps give T - 2 transitions."""
  state, action, images, instruction = _bridge_layout(episode, where)
  if state.ndim != 2 or state.shape[1] < 6 or action.ndim != 2 or action.shape[1] != 7:
    raise RLDSError(f"{where}: expected steps/observation/state [T, 7] and steps/action [T, 7], "
                    f"got {list(state.shape)} and {list(action.shape)}")
  gripper = binarize_gripper(action[:, 6])
  t = np.arange(1, state.shape[0] - 1)  # drop step 0 and the last step
  arm = state[t + 1, :6] - state[t, :6]
  actions = np.concatenate([arm, gripper[t, None]], axis=1).astype(np.float32)
  return Trajectory(actions=actions, images=np.asarray(images, object)[t], instruction=instruction,
                    state=state[t])


def standardize_fractal(episode: dict, where: str) -> Trajectory:
  """fractal20220817_data 0.1.0 (RT-1) -> Trajectory (SPEC §2). T steps give T transitions."""
  wv = np.asarray(get_key(episode, "steps/action/world_vector", where), np.float32)
  rd = np.asarray(get_key(episode, "steps/action/rotation_delta", where), np.float32)
  gc = np.asarray(get_key(episode, "steps/action/gripper_closedness_action", where), np.float32)
  images = get_key(episode, "steps/observation/image", where)
  lang = get_key(episode, "steps/observation/natural_language_instruction", where)
  pose = episode.get("steps", {}).get("observation", {}).get("base_pose_tool_reached")
  gripper = relative_to_absolute_gripper(gc.reshape(gc.shape[0], -1)[:, 0])
  actions = np.concatenate([wv.reshape(-1, 3), rd.reshape(-1, 3), gripper[:, None]], axis=1)
  instruction = _text(lang[0]) if len(lang) else ""
  return Trajectory(actions=actions.astype(np.float32), images=np.asarray(images, object),
                    instruction=instruction,
                    state=None if pose is None else np.asarray(pose, np.float32))


BRIDGE = register(DatasetSpec(
    name="bridge_dataset", aliases=("bridge_orig",), standardize=standardize_bridge,
    image_key="steps/observation/image_0", instruction_key="steps/language_instruction",
    required_keys=("steps/observation/state", "steps/action", "steps/observation/image_0",
                   "steps/language_instruction"),
    ensemble_horizon=7, control_hz=5.0, notes="WidowX 250, BridgeData V2 (RAIL release)."))


def standardize_commanded(episode: dict, where: str) -> Trajectory:
  """The MJX demonstrations (Bridge layout): the recorded steps/action are the controller's
  exact commands, so they are the labels (arm deltas as recorded, gripper binarised), all T
  steps. Bridge's relabelling as state differences is for a real robot's noisy action log;
  on the simulated arm the measured end effector lags its target by a few mm per step, and
  replaying those differences open loop grasps nothing (tests/test_sim_suite.py)."""
  state, action, images, instruction = _bridge_layout(episode, where)
  if action.ndim != 2 or action.shape[1] != 7:
    raise RLDSError(f"{where}: expected steps/action [T, 7], got {list(action.shape)}")
  actions = np.concatenate([action[:, :6], binarize_gripper(action[:, 6])[:, None]], axis=1)
  return Trajectory(actions=actions.astype(np.float32), images=np.asarray(images, object),
                    instruction=instruction, state=state)


MJX_WIDOWX = register(DatasetSpec(
    name="mjx_widowx", aliases=(), standardize=standardize_commanded,
    image_key=BRIDGE.image_key, instruction_key=BRIDGE.instruction_key,
    required_keys=BRIDGE.required_keys, ensemble_horizon=7, control_hz=5.0,
    notes="Scripted demonstrations of the MJX WidowX tabletop suite (damvla_jax.sim), Bridge layout."))

FRACTAL = register(DatasetSpec(
    name="fractal20220817_data", aliases=("fractal", "rt_1"), standardize=standardize_fractal,
    image_key="steps/observation/image", instruction_key="steps/observation/natural_language_instruction",
    required_keys=("steps/action/world_vector", "steps/action/rotation_delta",
                   "steps/action/gripper_closedness_action", "steps/observation/image",
                   "steps/observation/natural_language_instruction"),
    ensemble_horizon=2, control_hz=3.0, notes="Google robot (RT-1)."))


# ----------------------------------------------------------------------------------------
# Normalisation and chunks (SPEC §2), on numpy.
# ----------------------------------------------------------------------------------------
ARM_DIMS = 6


def normalize_actions(actions: np.ndarray, q01, q99) -> np.ndarray:
  """clip(2 (x - q01) / (q99 - q01 + 1e-8) - 1, -1, 1) on the six arm dims; q01 == q99 -> 0.

  The gripper (last dim) passes through. float32[..., 7] -> float32[..., 7].
  """
  a = np.asarray(actions, np.float32)
  q01 = np.asarray(q01, np.float32)[:ARM_DIMS]
  q99 = np.asarray(q99, np.float32)[:ARM_DIMS]
  arm = np.clip(2.0 * (a[..., :ARM_DIMS] - q01) / (q99 - q01 + 1e-8) - 1.0, -1.0, 1.0)
  arm = np.where(q01 == q99, 0.0, arm)
  return np.concatenate([arm, a[..., ARM_DIMS:]], axis=-1).astype(np.float32)


def unnormalize_arm(arm, q01, q99):
  """a = 0.5 (a + 1) (q99 - q01) + q01 (SPEC §1.7), elementwise: numpy or jax arrays (the
  policy's program un-normalises with it, data.transforms.unnormalize_actions on the host)."""
  return 0.5 * (arm + 1.0) * (q99 - q01) + q01


def unnormalize_actions(actions: np.ndarray, q01, q99) -> np.ndarray:
  """Inverse on the arm dims (unnormalize_arm); gripper as is."""
  a = np.asarray(actions, np.float32)
  q01 = np.asarray(q01, np.float32)[:ARM_DIMS]
  q99 = np.asarray(q99, np.float32)[:ARM_DIMS]
  arm = unnormalize_arm(a[..., :ARM_DIMS], q01, q99)
  return np.concatenate([arm, a[..., ARM_DIMS:]], axis=-1).astype(np.float32)


def make_chunks(norm_actions: np.ndarray, horizon: int, pad_arm: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """Action chunks a_t .. a_{t+H-1} for every step t of a trajectory (SPEC §2).

  Past the episode end the arm dims are `pad_arm` (the normalised zero action) and the gripper
  repeats the last value.
  Args:
    norm_actions: float32[T, 7] normalised actions.
    horizon: H (16).
    pad_arm: float32[6].
  Returns:
    chunks float32[T, H, 7], pad bool[T, H] (True past the end), index int64[T, H] (the step
    each chunk entry refers to, clamped to T - 1).
  """
  a = np.asarray(norm_actions, np.float32)
  T = a.shape[0]
  idx = np.arange(T)[:, None] + np.arange(horizon)[None, :]
  pad = idx >= T
  clamped = np.minimum(idx, T - 1)
  chunks = a[clamped].copy()
  chunks[..., :ARM_DIMS] = np.where(pad[..., None], np.asarray(pad_arm, np.float32), chunks[..., :ARM_DIMS])
  return chunks, pad, clamped
