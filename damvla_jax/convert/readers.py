"""Checkpoints seen as flat {name: tensor} maps, read one tensor at a time.

  SafetensorsSource   a Hugging Face model directory (one file or a sharded index)
  StateDictSource     an in-memory state dict; load_torch_checkpoint memory-maps a .pt file
  Prefixed            a view of a source under a name prefix

Every read and every explicitly skipped name is recorded, so a converter can flag the tensors
the configured model has no place for (`check_all_used`).
"""

from __future__ import annotations

import json
import os
import warnings
from typing import Any, Callable, Iterable

import numpy as np
import ml_dtypes


class ConversionError(ValueError):
  """A checkpoint does not fit the configured model: says which tensor and both shapes."""


def torch_to_numpy(t) -> np.ndarray:
  """A torch tensor as numpy without a float32 round trip (bf16 -> ml_dtypes.bfloat16)."""
  import torch
  t = t.detach()
  if t.dtype == torch.bfloat16:
    return t.contiguous().view(torch.int16).numpy().view(ml_dtypes.bfloat16)
  return t.numpy()


def numpy_to_torch(x: np.ndarray):
  """A numpy array as a contiguous torch tensor of the same dtype (ml_dtypes.bfloat16 too)."""
  import torch
  x = np.ascontiguousarray(x)
  with warnings.catch_warnings():  # a read-only array (a JAX buffer) shares memory, unwritten
    warnings.filterwarnings("ignore", message="The given NumPy array is not writable")
    if x.dtype == ml_dtypes.bfloat16:
      return torch.from_numpy(x.view(np.int16)).view(torch.bfloat16)
    return torch.from_numpy(x)


class TensorSource:
  """A checkpoint seen as a flat {name: tensor} map. `get` reads one tensor; every read and
  every explicitly skipped name is recorded so `check_all_used` can flag extra tensors."""

  def __init__(self, label: str):
    self.label = label
    self.used: set[str] = set()
    self.skipped: set[str] = set()

  # subclasses: names(), shape(name), _read(name)
  def names(self) -> list[str]:
    raise NotImplementedError

  def shape(self, name: str) -> tuple[int, ...]:
    raise NotImplementedError

  def _read(self, name: str) -> np.ndarray:
    raise NotImplementedError

  def has(self, name: str) -> bool:
    return name in self._name_set()

  def _name_set(self) -> set[str]:
    if not hasattr(self, "_names_cache"):
      self._names_cache = set(self.names())
    return self._names_cache

  def require(self, name: str, why: str) -> None:
    if not self.has(name):
      near = sorted(n for n in self._name_set() if n.rsplit(".", 1)[0] == name.rsplit(".", 1)[0])
      hint = f"; tensors with that prefix: {near[:8]}" if near else ""
      raise ConversionError(f"{self.label}: missing tensor {name!r} (needed for {why}){hint}")

  def get(self, name: str, why: str = "") -> np.ndarray:
    self.require(name, why)
    self.used.add(name)
    return self._read(name)

  def skip(self, predicate: Callable[[str], bool]) -> None:
    self.skipped.update(n for n in self._name_set() if predicate(n))

  def first_present(self, candidates: Iterable[str], why: str) -> str:
    candidates = list(candidates)
    for c in candidates:
      if self.has(c):
        return c
    raise ConversionError(f"{self.label}: missing tensor for {why}: none of {candidates}")

  def check_all_used(self, prefix: str = "") -> None:
    extra = sorted(n for n in self._name_set()
                   if n.startswith(prefix) and n not in self.used and n not in self.skipped)
    if extra:
      shapes = [f"{n} {self.shape(n)}" for n in extra[:12]]
      raise ConversionError(f"{self.label}: {len(extra)} unexpected tensor(s) the configured model "
                            f"has no place for: {shapes}{' ...' if len(extra) > 12 else ''}")


class SafetensorsSource(TensorSource):
  """A HF model directory (model.safetensors or model.safetensors.index.json) or one file."""

  def __init__(self, path: str):
    super().__init__(path)
    from safetensors import safe_open
    self._safe_open = safe_open
    if os.path.isdir(path):
      index = os.path.join(path, "model.safetensors.index.json")
      single = os.path.join(path, "model.safetensors")
      if os.path.exists(index):
        with open(index) as f:
          weight_map = json.load(f)["weight_map"]
        self._file_of = {k: os.path.join(path, v) for k, v in weight_map.items()}
      elif os.path.exists(single):
        self._file_of = None
        self._single = single
      else:
        raise ConversionError(f"{path}: no model.safetensors or model.safetensors.index.json "
                              f"(files: {sorted(os.listdir(path))[:10]})")
    elif os.path.isfile(path):
      self._file_of, self._single = None, path
    else:
      raise ConversionError(f"{path}: no such file or directory")
    self._handles: dict[str, Any] = {}
    if self._file_of is None:
      self._file_of = {k: self._single for k in self._open(self._single).keys()}
    for f in sorted(set(self._file_of.values())):
      if not os.path.exists(f):
        raise ConversionError(f"{path}: the index names shard {f}, which does not exist")

  def _open(self, f: str):
    if f not in self._handles:
      self._handles[f] = self._safe_open(f, framework="pt")
    return self._handles[f]

  def names(self) -> list[str]:
    return list(self._file_of)

  def shape(self, name: str) -> tuple[int, ...]:
    return tuple(self._open(self._file_of[name]).get_slice(name).get_shape())

  def _read(self, name: str) -> np.ndarray:
    return torch_to_numpy(self._open(self._file_of[name]).get_tensor(name))

  def config(self) -> dict:
    p = os.path.join(self.label, "config.json") if os.path.isdir(self.label) else ""
    if p and os.path.exists(p):
      with open(p) as f:
        return json.load(f)
    return {}


def flatten_state_dict(tree: Any, prefix: str = "") -> dict[str, Any]:
  out = {}
  if isinstance(tree, dict):
    for k, v in tree.items():
      out.update(flatten_state_dict(v, f"{prefix}{k}."))
  else:
    out[prefix[:-1]] = tree
  return out


class StateDictSource(TensorSource):
  """An in-memory {name: torch tensor | ndarray} map (nested dicts are flattened with '.')."""

  def __init__(self, state: dict, label: str = "<state dict>"):
    super().__init__(label)
    flat = flatten_state_dict(state)
    self._tensors = {k: v for k, v in flat.items() if hasattr(v, "shape")}

  def names(self) -> list[str]:
    return list(self._tensors)

  def shape(self, name: str) -> tuple[int, ...]:
    return tuple(self._tensors[name].shape)

  def _read(self, name: str) -> np.ndarray:
    v = self._tensors[name]
    return v if isinstance(v, np.ndarray) else torch_to_numpy(v)


def load_torch_checkpoint(path: str) -> StateDictSource:
  """A .pt file, memory-mapped (torch.load(mmap=True)) so tensors page in only when read."""
  import torch
  if not os.path.isfile(path):
    raise ConversionError(f"{path}: no such file")
  try:
    state = torch.load(path, map_location="cpu", mmap=True, weights_only=True)
  except RuntimeError as e:  # legacy (non-zip) serialisation cannot be memory-mapped
    warnings.warn(f"{path}: cannot memory-map ({e}); loading it whole")
    state = torch.load(path, map_location="cpu", weights_only=True)
  if not isinstance(state, dict):
    raise ConversionError(f"{path}: expected a state dict, got {type(state).__name__}")
  return StateDictSource(state, label=path)


class Prefixed:
  """A view of a source under a name prefix (reads and bookkeeping go to the base)."""

  def __init__(self, base: TensorSource, prefix: str):
    self.base, self.prefix = base, prefix
    self.label = f"{base.label} [{prefix}*]"

  def has(self, name): return self.base.has(self.prefix + name)
  def shape(self, name): return self.base.shape(self.prefix + name)
  def get(self, name, why=""): return self.base.get(self.prefix + name, why)
  def require(self, name, why): return self.base.require(self.prefix + name, why)

  def first_present(self, candidates, why):
    return self.base.first_present([self.prefix + c for c in candidates], why)[len(self.prefix):]

  def names(self):
    return [n[len(self.prefix):] for n in self.base.names() if n.startswith(self.prefix)]

  def skip(self, predicate):
    self.base.skip(lambda n: n.startswith(self.prefix) and predicate(n[len(self.prefix):]))

  def full(self, name): return self.prefix + name
