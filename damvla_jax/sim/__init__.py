"""The tabletop suite: SIMPLER's WidowX tasks rebuilt from primitive geoms.

scene.py (MJCF, kinematics, IK) -> tasks.py (the four tasks, success) -> render.py (pure-JAX
ray caster; MuJoCo videos) -> rollout.py (env + jitted vmapped rollout on MJX; the backend
choice) and mujoco_rollout.py (the same rollout with C MuJoCo's physics, the CPU backend) ->
experts.py (scripted experts). `damvla_jax.evaluate` runs policies;
`data_pipelines.record_mjx_demos` records the expert demonstrations as an RLDS dataset.

The XLA:CPU scheduler flag MJX needs (ENV-NOTES: batched Cholesky hang) is set by
`distributed.set_xla_flags`: the entry points call it first, and `scene.mjx_model` does before
it builds the MJX model. Importing the sim sets nothing.
"""

import contextlib
import io

_WARP_NOTICES = ("Failed to import warp:", "Failed to import mujoco_warp:")


def import_mjx():
  """`mujoco.mjx`, imported without its notices about the optional Warp backend.

  mujoco-mjx prints "Failed to import warp: ..." to stdout when NVIDIA Warp is absent (it is
  not a dependency: the suite runs MJX's JAX backend), which reads like an error at the top of
  every training run. Any other output of the import is printed as it came."""
  buf = io.StringIO()
  try:
    with contextlib.redirect_stdout(buf):
      from mujoco import mjx
  finally:  # an import that fails still shows what it printed
    rest = [l for l in buf.getvalue().splitlines() if not l.startswith(_WARP_NOTICES)]
    if rest:
      print("\n".join(rest))
  return mjx
