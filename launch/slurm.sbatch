#!/bin/bash
# Multi-node GPU training under SLURM: one task (process) per node, each sees its node's GPUs.
# jax.distributed.initialize() reads the coordinator, process count and rank from SLURM.
#
#   sbatch launch/slurm.sbatch bridge /shared/runs/bridge [--config.k=v ...]
#
# The workdir must be on a filesystem every node sees (orbax writes one checkpoint from all
# processes). Re-submitting the same command resumes from the latest checkpoint.
#SBATCH --job-name=damvla-train
#SBATCH --nodes=2
#SBATCH --ntasks-per-node=1
#SBATCH --gpus-per-node=8
#SBATCH --cpus-per-task=32
#SBATCH --time=48:00:00
#SBATCH --output=%x-%j.out
#SBATCH --requeue
set -euo pipefail
CONFIG=${1:?usage: sbatch launch/slurm.sbatch CONFIG WORKDIR [--config.k=v ...]}
WORKDIR=${2:?usage: sbatch launch/slurm.sbatch CONFIG WORKDIR [--config.k=v ...]}
shift 2
# Keep XLA from grabbing 75% of GPU memory up front only if you need to share the GPU.
export XLA_PYTHON_CLIENT_MEM_FRACTION=${XLA_PYTHON_CLIENT_MEM_FRACTION:-0.9}
srun --kill-on-bad-exit=1 python -m damvla_jax.train --config="$CONFIG" --workdir="$WORKDIR" "$@"
