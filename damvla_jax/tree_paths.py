"""Names for pytree key paths: the '/'-joined parameter paths that freezing regexes, converted
checkpoints and the stacked-kernel rule of the kernel shadow (step.kernel_shadow) read.
No jax import: damvla_jax/convert uses it before it imports jax."""

from __future__ import annotations


def path_keys(path) -> list[str]:
  """The name of each key in a jax key path: a dict key, an attribute name (flax's
  GetAttrKey, e.g. a boxed leaf's `value`), else the key itself as a string."""
  return [str(getattr(k, "key", getattr(k, "name", k))) for k in path]


def path_str(path) -> str:
  return "/".join(path_keys(path))
