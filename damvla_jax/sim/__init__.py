"""The MJX tabletop suite: SIMPLER's WidowX tasks rebuilt from primitive geoms (issue 6).

scene.py (MJCF, kinematics, IK) -> tasks.py (the four tasks, success) -> render.py (pure-JAX
ray caster; MuJoCo videos) -> rollout.py (env + jitted vmapped rollout) -> experts.py
(scripted experts). `damvla_jax.evaluate` runs policies; `data_pipelines.record_mjx_demos`
records the expert demonstrations as an RLDS dataset.

Importing this package adds `--xla_cpu_enable_concurrency_optimized_scheduler=false` to
XLA_FLAGS when it is not set yet (ENV-NOTES: batched Cholesky calls in MJX otherwise hang
XLA:CPU at 0% CPU). It only takes effect if JAX's backend has not started yet, so entry
points import damvla_jax.sim before their first JAX computation.
"""

import os as _os

_FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler"
if _FLAG not in _os.environ.get("XLA_FLAGS", ""):
  _os.environ["XLA_FLAGS"] = (_os.environ.get("XLA_FLAGS", "") + f" {_FLAG}=false").strip()
