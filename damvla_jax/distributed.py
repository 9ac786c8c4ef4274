"""Process start: the XLA flags a process needs, then the multi-host start (MaxText style):
`jax.distributed.initialize()` auto-detects SLURM, Open MPI and Cloud TPU; explicit
coordinator / process count / process id are the fallback.

Call `initialize(...)` (or `set_xla_flags()` in a single-process tool) before anything touches
a JAX backend: XLA reads XLA_FLAGS once, when its backend starts. On CPU the cross-process
collectives go through gloo (`jax_cpu_collectives_implementation`).
"""

from __future__ import annotations

import os

import jax

# XLA:CPU's concurrency-optimised scheduler deadlocks the batched Cholesky solves of MJX (at 0%
# CPU, e.g. when train.py records the embedded MJX dataset or runs the in-loop validation).
MJX_CPU_FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler"


def set_xla_flags() -> None:
  """Adds `MJX_CPU_FLAG=false` to XLA_FLAGS unless the flag is set already. Effective only
  before JAX's backend starts, so the entry points call it first (train.py through
  `initialize`), and the sim does where it builds the MJX model (sim.scene.mjx_model). It
  changes nothing on GPU."""
  flags = os.environ.get("XLA_FLAGS", "")
  if MJX_CPU_FLAG not in flags:
    os.environ["XLA_FLAGS"] = f"{flags} {MJX_CPU_FLAG}=false".strip()


def detected_cluster() -> str | None:
  """The multi-process launcher we are under, or None for a plain single-process run."""
  env = os.environ
  if int(env.get("SLURM_NTASKS", env.get("SLURM_NPROCS", "1")) or 1) > 1 and "SLURM_JOB_ID" in env:
    return "slurm"
  if int(env.get("OMPI_COMM_WORLD_SIZE", "1") or 1) > 1:
    return "openmpi"
  hosts = [h for h in env.get("TPU_WORKER_HOSTNAMES", "").split(",") if h]
  if len(hosts) > 1 or "MEGASCALE_COORDINATOR_ADDRESS" in env:
    return "tpu"
  return None


def initialize(coordinator: str | None = None, num_processes: int | None = None,
               process_id: int | None = None) -> bool:
  """Sets the process's XLA flags (set_xla_flags), then starts jax.distributed when this is a
  multi-process job. Returns True if it did.

  Explicit flags win (all three must be given); otherwise a SLURM / Open MPI / TPU job is
  detected from the environment and JAX reads the coordinator from it.
  """
  set_xla_flags()
  explicit = {"--coordinator": coordinator, "--num-processes": num_processes,
              "--process-id": process_id}
  given = {k for k, v in explicit.items() if v is not None}
  if given and given != set(explicit):
    raise ValueError(f"multi-process flags: {sorted(given)} given but {sorted(set(explicit) - given)} "
                     "missing; pass all of --coordinator=HOST:PORT --num-processes=N --process-id=I")
  if given:
    if num_processes < 1 or not 0 <= process_id < num_processes:
      raise ValueError(f"--process-id={process_id} must be in [0, --num-processes={num_processes})")
    if num_processes == 1:
      return False
    _cpu_collectives()
    jax.distributed.initialize(coordinator_address=coordinator, num_processes=num_processes,
                               process_id=process_id)
    return True
  cluster = detected_cluster()
  if cluster is None:
    return False
  _cpu_collectives()
  jax.distributed.initialize()
  return True


def _cpu_collectives() -> None:
  """Cross-process collectives for the CPU backend (harmless on GPU/TPU)."""
  try:
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
  except (AttributeError, ValueError):  # option absent in this jax: CPU multi-process unsupported
    pass


def describe() -> str:
  return (f"process {jax.process_index()}/{jax.process_count()}, "
          f"{jax.local_device_count()} local / {jax.device_count()} global {jax.default_backend()} devices")
