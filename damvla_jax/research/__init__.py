"""Research drivers built on the library, not part of it: the simulation study (study.py:
variants, seeds, evaluation with confidence intervals and diagnostics), pretraining the towers
on the sim's renders (vision_pretrain.py) and the privileged-state policy that calibrates the
suite (state_policy.py). Entry points: `python -m damvla_jax.research.study`,
`python -m damvla_jax.research.vision_pretrain`."""
