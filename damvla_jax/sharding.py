"""Mesh and logical-axis sharding rules (MaxText/big_vision style).

Parameters and activations carry *logical* axis names; one rules table maps them to the
mesh axes `data`, `fsdp`, `tensor`. Adding tensor parallelism is a table change.

Parameter axes:  embed, mlp, heads, kv_heads, head_dim, vocab, layers, patch, act_in, act_out
Activation axes: batch, length, act_embed, act_mlp, act_heads
"""

from __future__ import annotations

import contextlib
from typing import Any, Sequence

import numpy as np

import jax
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
import flax.linen as nn

MESH_AXES = ("data", "fsdp", "tensor")

# logical name -> mesh axis (or tuple of mesh axes, or None = replicated).
RULES: tuple[tuple[str, Any], ...] = (
    # activations
    ("batch", ("data", "fsdp")),
    ("length", None),
    ("act_embed", None),
    ("act_mlp", "tensor"),
    ("act_heads", "tensor"),
    ("act_kv_heads", None),
    # parameters
    ("embed", "fsdp"),
    ("mlp", "tensor"),
    ("heads", "tensor"),
    ("kv_heads", None),
    ("head_dim", None),
    ("vocab", "tensor"),
    ("layers", None),
    ("patch", None),
    ("act_in", None),
    ("act_out", None),
    ("norm", None),
)


def make_mesh(shape: dict | Any, devices: Sequence[jax.Device] | None = None) -> Mesh:
  """Mesh with axes (data, fsdp, tensor); one entry may be -1 (= all remaining devices)."""
  devices = list(jax.devices() if devices is None else devices)
  sizes = [int(shape[a]) for a in MESH_AXES]
  n = len(devices)
  if sizes.count(-1) > 1:
    raise ValueError(f"config.mesh: at most one axis may be -1, got {dict(zip(MESH_AXES, sizes))}")
  known = int(np.prod([s for s in sizes if s != -1]))
  if -1 in sizes:
    if n % known:
      raise ValueError(f"config.mesh {dict(zip(MESH_AXES, sizes))}: {n} devices are not "
                       f"divisible by {known}")
    sizes[sizes.index(-1)] = n // known
  if int(np.prod(sizes)) != n:
    raise ValueError(f"config.mesh {dict(zip(MESH_AXES, sizes))} needs {int(np.prod(sizes))} "
                     f"devices, but {n} are available")
  arr = np.asarray(devices, dtype=object).reshape(sizes)
  return Mesh(arr, MESH_AXES, axis_types=(jax.sharding.AxisType.Auto,) * 3)


def batch_sharding(mesh: Mesh) -> NamedSharding:
  """Batch dimension over data x fsdp, everything else replicated."""
  return NamedSharding(mesh, P(("data", "fsdp")))


def replicated(mesh: Mesh) -> NamedSharding:
  return NamedSharding(mesh, P())


# ----------------------------------------------------------------------------------------
# Activation constraints: a no-op outside a mesh context.
# ----------------------------------------------------------------------------------------
_CONTEXT: list[tuple[Mesh, Any]] = []


@contextlib.contextmanager
def use_mesh(mesh: Mesh, rules=RULES):
  """The one piece of global state: the mesh (and rules) activations are constrained to."""
  _CONTEXT.append((mesh, rules))
  try:
    with nn.logical_axis_rules(rules):
      yield mesh
  finally:
    _CONTEXT.pop()


def constrain(x: jax.Array, logical: Sequence[str | None]) -> jax.Array:
  """with_sharding_constraint by logical names; identity without a mesh context."""
  if not _CONTEXT:
    return x
  mesh, rules = _CONTEXT[-1]
  spec = nn.logical_to_mesh_axes(tuple(logical), rules)
  return jax.lax.with_sharding_constraint(x, NamedSharding(mesh, spec))
