"""damvla-jax: DAM-VLA (dynamic action model VLA) in JAX/Flax.

Importing the package adds `--xla_cpu_enable_concurrency_optimized_scheduler=false` to
XLA_FLAGS when it is not set yet (ENV-NOTES: the batched Cholesky solves of MJX otherwise
deadlock XLA:CPU at 0% CPU, e.g. when train.py records the embedded MJX dataset or runs the
in-loop validation). It only takes effect before JAX's backend starts, which is why it lives
here: every entry point (`python -m damvla_jax.*`) imports this first. It changes nothing on GPU.
"""

import os as _os

__version__ = "0.1.0"

_FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler"
if _FLAG not in _os.environ.get("XLA_FLAGS", ""):
  _os.environ["XLA_FLAGS"] = (_os.environ.get("XLA_FLAGS", "") + f" {_FLAG}=false").strip()
