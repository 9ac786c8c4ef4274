"""Record scripted-expert demonstrations in the MJX tabletop suite as an RLDS dataset in the
Bridge layout (SPEC §2), so the data pipeline reads it exactly like bridge_dataset.

  python -m data_pipelines.record_mjx_demos --out DIR --episodes-per-task 8 --image-size 64

writes `DIR/mjx_widowx/1.0.0/` (features.json, dataset_info.json,
`mjx_widowx-train.tfrecord-00000-of-0000N`), one record per episode:

  steps/observation/image_0  uint8[T, S, S, 3] JPEG   the fixed third-person camera (JAX renderer)
  steps/observation/state    float32[T, 7]           ee xyz, ee roll/pitch/yaw, gripper opening [0, 1]
  steps/action               float32[T, 7]           ee delta xyz, delta rpy, gripper 1 = open / 0 = closed
  steps/language_instruction str                      SIMPLER's instruction for the task
  steps/is_first, is_last, is_terminal, reward (1 on the last step), discount
  episode_metadata/file_path "mjx://<task>/<seed>/<i>", episode_id, has_image_0 ...

and beside them recording.json (the settings) and privileged-<split>.npz (the simulator's
object / target poses and task id at every step, for the privileged-state policy).

The expert runs on C MuJoCo when JAX runs on the CPU and on MJX elsewhere (--backend).
Only successful episodes are kept (failed ones are re-drawn with new keys). Each episode ends
a couple of steps after the expert has released the object and retreated.
"""

from __future__ import annotations

import argparse

from damvla_jax import distributed
from damvla_jax.sim.demos import DATASET_NAME, DATASET_VERSION, MAX_STEPS, record_dataset


def main(argv=None) -> str:
  distributed.set_xla_flags()  # before anything starts JAX's backend
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--out", required=True, help="root directory; writes OUT/mjx_widowx/1.0.0/")
  p.add_argument("--episodes-per-task", "--episodes_per_task", type=int, default=8)
  p.add_argument("--image-size", "--image_size", type=int, default=64)
  p.add_argument("--tasks", default="all")
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--max-steps", "--max_steps", type=int, default=MAX_STEPS,
                 help="an episode the expert has not finished by then is re-drawn (and counted)")
  p.add_argument("--batch-size", "--batch_size", type=int, default=None,
                 help="envs per rollout (default: all episodes at once)")
  p.add_argument("--noise", type=float, default=0.0,
                 help="DART: std (m) of the noise on the executed translation; labels stay clean")
  p.add_argument("--backend", default="auto", choices=("auto", "mjx", "mujoco"),
                 help="physics: auto = C MuJoCo when JAX runs on the CPU, else MJX")
  p.add_argument("--split", default="train")
  p.add_argument("--name", default=DATASET_NAME)
  p.add_argument("--version", default=DATASET_VERSION)
  p.add_argument("--file-format", "--file_format", default="tfrecord", choices=("tfrecord", "array_record"))
  a = p.parse_args(argv)
  if a.episodes_per_task < 1:
    p.error("--episodes-per-task must be >= 1")
  path = record_dataset(a.out, a.episodes_per_task, a.image_size, tasks=a.tasks, seed=a.seed,
                        max_steps=a.max_steps, batch_size=a.batch_size, noise=a.noise,
                        split=a.split, name=a.name, version=a.version,
                        file_format=a.file_format, backend=a.backend)
  return str(path)


if __name__ == "__main__":
  main()
