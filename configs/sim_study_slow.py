"""The simulation study's second suite variant: a Bridge-like slow approach, where the paper's
premise holds (docs/results.md).

In `sim_study` the scripted expert moves up to 35 mm per 5 Hz step and closes the gripper at
step ~10: sigma_l = 6 covers most of the approach and half the frames are labelled "gripper".
Here it moves at most 15 mm per step, as slow as a teleoperator: the approach lasts longer
than 2 sigma_l (the first close at step 14, median) and arm-motion frames are the majority
(57%; docs/results.md).
Episodes are longer, so the evaluation runs 160 steps (not SIMPLER's 120). Everything else is
`sim_study`'s.
"""

from damvla_jax import config as cfg


def get_config():
  c = cfg.get_config("sim_study")
  c.unlock()
  c.name = "sim_study_slow"
  d = c.data
  d.data_dir = "~/.cache/damvla_jax/datasets/sim_study_slow"
  d.mjx_expert_max_step = 0.015
  d.mjx_max_steps = 150  # the slowest layouts take ~130 steps at this speed
  d.mjx_dart_noise = 0.003  # DART noise scaled with the step
  c.eval_max_steps = 160  # the expert succeeds in 93% of episodes within 110 steps, 97% within 160
  return c
