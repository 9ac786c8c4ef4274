"""The MJX tabletop suite: SIMPLER's WidowX tasks rebuilt from primitive geoms (issue 6).

scene.py (MJCF, kinematics, IK) -> tasks.py (the four tasks, success) -> render.py (pure-JAX
ray caster; MuJoCo videos) -> rollout.py (env + jitted vmapped rollout) -> experts.py
(scripted experts). `damvla_jax.evaluate` runs policies; `data_pipelines.record_mjx_demos`
records the expert demonstrations as an RLDS dataset.

The XLA:CPU scheduler flag MJX needs (ENV-NOTES: batched Cholesky hang) is set by the
package root, `damvla_jax/__init__.py`, before any JAX backend starts.
"""
