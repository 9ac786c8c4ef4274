"""Fine-tuning recipe (SPEC §1.8): start from converted / pre-trained weights and train on a
small RLDS dataset of your own with the *same* hyper-parameters as pre-training:
AdamW, constant lr 2e-5, weight decay 0, grad clip 1.0, global batch 256, bf16 compute with
fp32 master weights, full fine-tuning (vision, projector, LLM, heads: nothing frozen).

  python -m damvla_jax.train --config=finetune --workdir=DIR \
      --config.init_from=CONVERTED_OR_CHECKPOINT_DIR \
      --config.data.data_dir=~/my_rlds --config.data.name=<registered dataset or mixture>

Freeze parameter groups by regex over '/'-joined param paths, e.g. the vision towers:
  --config.optim.freeze='^vision/'      (or '^(vision|projector)/')
The paper does not state a step count for its fine-tuning runs (500 FurnitureBench
trajectories; 50 real ones); `num_steps` below is our choice for a few-hundred-episode set.
"""

from damvla_jax import config as cfg


def get_config():
  c = cfg.base_config()  # the paper's 7B model and optimiser defaults
  c.name = "finetune"
  c.init_from = ""  # required: orbax params from `python -m damvla_jax.convert`, or a workdir
  c.num_steps = 20_000
  c.batch_size = 256
  c.log_every = 50
  c.checkpoint_every = 2000
  c.keep_checkpoints = 3
  c.mesh.update(data=1, fsdp=-1, tensor=1)
  c.optim.update(lr=2e-5, weight_decay=0.0, grad_clip=1.0, warmup_steps=0, freeze="")
  c.data.name = "bridge"  # override with your dataset's registered name
  c.data.data_dir = ""    # required: the directory holding <dataset>/<version>/
  c.data.shuffle_buffer = 10_000
  return c
