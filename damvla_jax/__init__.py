"""damvla-jax: DAM-VLA (dynamic action model VLA) in JAX/Flax.

Ground floor (imports nothing of ours but the small helpers fileio.py and tree_paths.py):
  config.py      configs by name (`configs/*.py`), typed command-line overrides
  sharding.py    the mesh and the logical-axis rules table
  checkpoints.py orbax items: train state, params, assets
  diffusion.py   noise schedule, q_sample, DDIM with CFG
  weighting.py   the dual-scale trajectory / chunk weights
  tokenizer.py   SentencePiece and the prompt
  batch.py       the train batch's fields and shapes
  distributed.py process start: XLA flags, multi-host initialisation
Above it:
  model/         the paper's network, one module per section; model/params.py its params
  losses.py      the weighted diffusion losses and the router loss
  step.py        optimiser, sharded init and the jitted train step
  data/          RLDS readers and writer, per-dataset transforms, statistics, the Grain pipeline
  inference/     params + statistics + tokenizer -> actions (Policy)
  convert/       pretrained weights -> an init_from directory
  sim/           the MJX tabletop suite (scene, tasks, renderer, rollouts, experts)
  research/      drivers built on the library: the simulation study, tower pretraining on
                 sim renders, the privileged-state policy
Entry points (`python -m damvla_jax.<name>`): train, evaluate, serve, convert, data.stats,
research.study, research.vision_pretrain. Only their main() changes the process environment.
"""

__version__ = "0.1.0"
