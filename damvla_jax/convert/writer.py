"""The target of a conversion: the configured model's params, and a writer that checks every
leaf put into it against the model's shape (errors name the tensor and both shapes).

Our layouts, and how torch tensors map onto them:
  * Dense kernels are [in, out] (torch Linear weight transposed); attention q/k/v kernels are
    [embed, heads, head_dim] with biases [heads, head_dim], o is [heads, head_dim, embed].
  * patch embedding = Dense over patches flattened (row, col, channel): conv [D, C, p, p] ->
    [p * p * C, D].
  * ViT towers run only the blocks up to the feature layer (vision.tower_blocks); later
    blocks and the final norm / pooling heads are skipped.

Stacked [L, ...] arrays are assembled layer by layer into preallocated buffers, which are
`np.memmap` files in a scratch folder for arrays over 64 MiB when writing to disk.
"""

from __future__ import annotations

import os
import re
from typing import Any

import numpy as np
import ml_dtypes

from damvla_jax.convert.readers import ConversionError
from damvla_jax.convert.store import flatten_tree

MEMMAP_MIN_BYTES = 64 << 20
FLOAT_DTYPES = (np.dtype(np.float32), np.dtype(np.float16), np.dtype(ml_dtypes.bfloat16))


def target_params(config, lm_head: bool = False) -> dict[str, Any]:
  """Flat {path: ShapeDtypeStruct} of the configured model's params (model.params; no memory
  used). lm_head=True adds `llm/head/dense/kernel` (LlamaForCausalLM logits; not DAM-VLA's)."""
  from damvla_jax.model import params as params_lib
  flat = flatten_tree(params_lib.abstract_params(config))
  if lm_head:
    sub = params_lib.abstract_llm_params(config.model, lm_head=True)
    for k, v in flatten_tree(sub).items():
      if k.startswith("head/"):
        flat[f"llm/{k}"] = v
  return flat


class ParamWriter:
  """Collects converted leaves, checking each against the model's shape.

  dtype: "source" keeps each tensor's checkpoint float dtype (computed leaves: float32),
  "float32" / "bfloat16" / "float16" cast everything. Stacked [L, ...] leaves are filled
  layer by layer into one preallocated buffer (a memmap under `scratch` when large).
  """

  def __init__(self, target: dict[str, Any], dtype: str = "source", scratch: str | None = None):
    if dtype not in ("source", "float32", "bfloat16", "float16"):
      raise ValueError(f"dtype={dtype!r}; expected source, float32, bfloat16 or float16")
    self.target, self.dtype, self.scratch = target, dtype, scratch
    self.out: dict[str, np.ndarray] = {}
    self.origin: dict[str, str] = {}
    self._layers_filled: dict[str, set[int]] = {}

  def expected(self, path: str) -> tuple[int, ...]:
    if path not in self.target:
      near = [k for k in self.target if k.split("/")[0] == path.split("/")[0]][:6]
      raise ConversionError(f"the configured model has no parameter {path!r} (e.g. {near})")
    return tuple(self.target[path].shape)

  def _out_dtype(self, value: np.ndarray) -> np.dtype:
    if self.dtype != "source":
      return np.dtype(ml_dtypes.bfloat16) if self.dtype == "bfloat16" else np.dtype(self.dtype)
    return value.dtype if value.dtype in FLOAT_DTYPES else np.dtype(np.float32)

  def _check(self, path, value_shape, expected, src):
    if tuple(value_shape) != tuple(expected):
      raise ConversionError(f"{src} -> {path}: converts to shape {tuple(value_shape)}, but the "
                            f"configured model expects {tuple(expected)}")

  def put(self, path: str, value: np.ndarray, src: str) -> None:
    exp = self.expected(path)
    self._check(path, value.shape, exp, src)
    if path in self.out:
      raise ConversionError(f"{path} is written twice: by {self.origin[path]} and by {src}")
    self.out[path] = np.ascontiguousarray(value, dtype=self._out_dtype(value))
    self.origin[path] = src

  def put_layer(self, path: str, layer: int, value: np.ndarray, src: str) -> None:
    exp = self.expected(path)
    self._check(path, value.shape, exp[1:], src)
    if path not in self.out:
      dt = self._out_dtype(value)
      nbytes = int(np.prod(exp)) * dt.itemsize
      if self.scratch and nbytes >= MEMMAP_MIN_BYTES:
        os.makedirs(self.scratch, exist_ok=True)
        fn = os.path.join(self.scratch, path.replace("/", "__") + ".bin")
        self.out[path] = np.memmap(fn, dtype=dt, mode="w+", shape=exp)
      else:
        self.out[path] = np.zeros(exp, dt)
      self.origin[path] = re.sub(r"\.\d+\.", ".N.", src)
      self._layers_filled[path] = set()
    if layer in self._layers_filled[path]:
      raise ConversionError(f"{path}[{layer}] is written twice (second time from {src})")
    self.out[path][layer] = value
    self._layers_filled[path].add(layer)

  def finish(self) -> dict[str, np.ndarray]:
    for path, filled in self._layers_filled.items():
      n = self.expected(path)[0]
      missing = sorted(set(range(n)) - filled)
      if missing:
        raise ConversionError(f"{path}: layers {missing} were never filled (from {self.origin[path]})")
    return self.out


# ---- tensor layout transforms (source torch layout -> our layout) ----------------------
def _linear_w(x):  # [out, in] -> [in, out]
  return np.asarray(x).T


def put_linear(w: ParamWriter, src, name: str, path: str, layer: int | None = None,
               bias: bool = True, kind: str = "dense", rows: slice | None = None) -> None:
  """Copies a torch Linear (`name`.weight/.bias) into `path`/dense/{kernel,bias}.

  kind: dense ([in, out]), heads_in (q/k/v: [embed, heads, head_dim]),
  heads_out (o: [heads, head_dim, embed]). rows: a slice of the output rows (fused qkv).
  """
  kpath, bpath = f"{path}/dense/kernel", f"{path}/dense/bias"
  exp = w.expected(kpath)
  exp = exp[1:] if layer is not None else exp
  if kind == "dense":
    src_shape = (exp[1], exp[0])
  elif kind == "heads_in":
    src_shape = (exp[1] * exp[2], exp[0])
  elif kind == "heads_out":
    src_shape = (exp[2], exp[0] * exp[1])
  else:
    raise ValueError(kind)
  wname = f"{name}.weight"
  src.require(wname, kpath)
  have = tuple(src.shape(wname))
  if rows is not None:
    want = (3 * src_shape[0], src_shape[1])
  else:
    want = src_shape
  label = src.full(wname) if hasattr(src, "full") else wname
  if have != want:
    raise ConversionError(f"{src.label}: tensor {label!r} has shape {have}, but {kpath} of the "
                          f"configured model needs {want} (our kernel {exp})")
  x = src.get(wname, kpath)
  if rows is not None:
    x = x[rows]
  if kind == "dense":
    k = _linear_w(x)
  elif kind == "heads_in":
    k = _linear_w(x).reshape(exp)
  else:
    k = _linear_w(x).reshape(exp)
  (w.put_layer(kpath, layer, k, label) if layer is not None else w.put(kpath, k, label))
  if bias:
    bname = f"{name}.bias"
    bexp = w.expected(bpath)
    bexp = bexp[1:] if layer is not None else bexp
    b = src.get(bname, bpath)
    b = b[rows] if rows is not None else b
    blabel = src.full(bname) if hasattr(src, "full") else bname
    if b.size != int(np.prod(bexp)):
      raise ConversionError(f"{src.label}: tensor {blabel!r} has shape {tuple(src.shape(bname))}, "
                            f"but {bpath} of the configured model needs {bexp}")
    b = b.reshape(bexp)
    (w.put_layer(bpath, layer, b, blabel) if layer is not None else w.put(bpath, b, blabel))


def put_vector(w: ParamWriter, src, name: str, path: str, layer: int | None = None,
               value: np.ndarray | None = None) -> None:
  """Copies a tensor whose layout matches ours up to a reshape of the same size (norm scales,
  LayerScale gammas, tokens), checking the element count names both shapes."""
  exp = w.expected(path)
  exp = exp[1:] if layer is not None else exp
  label = src.full(name) if hasattr(src, "full") else name
  src.require(name, path)
  have = tuple(src.shape(name))
  if int(np.prod(have)) != int(np.prod(exp)) or (len(have) and have[-1] != exp[-1]):
    raise ConversionError(f"{src.label}: tensor {label!r} has shape {have}, but {path} of the "
                          f"configured model needs {tuple(exp)}")
  x = src.get(name, path) if value is None else value
  x = np.asarray(x).reshape(exp)
  (w.put_layer(path, layer, x, label) if layer is not None else w.put(path, x, label))


def put_patch_embed(w: ParamWriter, src, name: str, path: str, patch: int) -> None:
  """torch Conv2d [D, C, p, p] -> Dense kernel [(p, p, C) flattened, D] (vision.patchify order)."""
  kpath = f"{path}/dense/kernel"
  exp = w.expected(kpath)
  c = exp[0] // (patch * patch)
  want = (exp[1], c, patch, patch)
  label = src.full(f"{name}.weight") if hasattr(src, "full") else f"{name}.weight"
  src.require(f"{name}.weight", kpath)
  have = tuple(src.shape(f"{name}.weight"))
  if have != want:
    raise ConversionError(f"{src.label}: tensor {label!r} has shape {have}, but {kpath} "
                          f"[{exp[0]}={patch}*{patch}*{c}, {exp[1]}] needs a conv weight {want}")
  x = src.get(f"{name}.weight", kpath)
  w.put(kpath, np.asarray(x).transpose(2, 3, 1, 0).reshape(exp), label)
  put_vector(w, src, f"{name}.bias", f"{path}/dense/bias")


def layer_indices(src, pattern: str) -> list[int]:
  """Layer numbers N present in names matching `pattern` (a regex with one (\\d+) group)."""
  rx = re.compile(pattern)
  found = {int(m.group(1)) for n in src.names() if (m := rx.match(n))}
  return sorted(found)


def skip_layers_from(src, pattern: str, first: int) -> None:
  """Marks the tensors of layers N >= first (names matching `pattern`, a regex with one (\\d+)
  group) as skipped: the blocks after a tower's feature layer, which our model does not run."""
  rx = re.compile(pattern)
  src.skip(lambda n: (m := rx.match(n)) is not None and int(m.group(1)) >= first)


def check_depth(src, pattern: str, depth: int, what: str) -> None:
  found = layer_indices(src, pattern)
  if found != list(range(depth)):
    raise ConversionError(f"{src.label}: the checkpoint has {len(found)} {what} layers "
                          f"(indices {found[:3]}...{found[-3:]}), the configured model has {depth}")


def tower_info(config, tower: str):
  from damvla_jax.model.vision import tower_blocks
  m = config.model
  t = m[tower]
  return t, tower_blocks(t.depth, m.vision_feature_layer), m.image_size // t.patch_size
