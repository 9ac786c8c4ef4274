"""JAX's persistent compilation cache, on by default for train, evaluate and serve.

A re-run, a resume or a second `evaluate` of the same model then loads its compiled programs
from disk instead of compiling them again. The cache lives in $DAMVLA_COMPILE_CACHE (default
~/.cache/damvla_jax/jax); DAMVLA_COMPILE_CACHE=off turns it off. A cache directory the user
gives JAX itself (JAX_COMPILATION_CACHE_DIR or jax.config) is left as it is.
"""

from __future__ import annotations

import os
from pathlib import Path

ENV = "DAMVLA_COMPILE_CACHE"
MIN_COMPILE_SECONDS = 1.0  # programs that compile faster are not worth a disk entry


def default_dir() -> Path:
  return Path.home() / ".cache" / "damvla_jax" / "jax"


def first_compile_note(what: str) -> str:
  """One line for the log before a long first compile. XLA logs a "Very slow compile?" banner,
  which reads like an error, for any compile over two minutes and has no switch to turn it
  off; on a small CPU host the step's first compile can take that long."""
  import jax
  where = jax.config.jax_compilation_cache_dir
  cached = f"; kept in {where} for re-runs" if where else ""
  return (f"compiling {what}{cached}. If XLA prints 'Very slow compile?', that is its note on a "
          f"compile over 2 minutes, not an error")


def enable() -> str | None:
  """Turns the cache on for this process (before the first compile); returns its directory,
  or None when it is off."""
  import jax
  if os.environ.get("JAX_COMPILATION_CACHE_DIR") or jax.config.jax_compilation_cache_dir:
    return jax.config.jax_compilation_cache_dir or os.environ["JAX_COMPILATION_CACHE_DIR"]
  where = os.environ.get(ENV, "")
  if where.lower() in ("off", "0", "false", "none"):
    return None
  path = Path(os.path.expanduser(where)) if where else default_dir()
  path.mkdir(parents=True, exist_ok=True)
  jax.config.update("jax_compilation_cache_dir", str(path))
  jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_SECONDS)
  return str(path)
