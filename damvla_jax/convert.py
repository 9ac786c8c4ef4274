"""Import pretrained weights into DAM-VLA params (issue 4; SPEC §1.1 vision, §1.2 LLM, §1.4 heads).

Sources (all local, nothing is downloaded):
  * Hugging Face `Dinov2WithRegistersModel`   -> vision/dino        (--dinov2 DIR)
  * Hugging Face `SiglipVisionModel` / the vision half of `SiglipModel` -> vision/siglip (--siglip DIR)
  * Hugging Face `LlamaForCausalLM`           -> llm                (--llama DIR)
    (single `model.safetensors` or sharded `model.safetensors.index.json`)
  * the CogACT release (.pt state dict: vision_backbone / projector / llm_backbone /
    action_model, nested under "model" or flat with a `vlm.` prefix) -> vision, projector,
    llm and the DiT copied into every action head                   (--cogact FILE)

The result is a *partial* params tree (only the converted leaves) written as an orbax
checkpoint `DIR/params` plus `DIR/convert.json` (what was converted, from where, leaf shapes
and dtypes). Training starts from it with `--config.init_from=DIR`: `load_params` restores the
stored leaves onto the model's shardings and `merge_params` lays them over a fresh init (see
docs/weights.md).

Conventions our modules use and how HF/timm/CogACT tensors map onto them:
  * Dense kernels are [in, out] (torch Linear weight transposed); attention q/k/v kernels are
    [embed, heads, head_dim] with biases [heads, head_dim], o is [heads, head_dim, embed].
  * patch embedding = Dense over patches flattened (row, col, channel): conv [D, C, p, p] ->
    [p * p * C, D].
  * ViT towers run only the blocks up to the feature layer (vision.tower_blocks); later
    blocks and the final norm / pooling heads are skipped.
  * DINOv2-reg: HF adds position_embeddings[:, 0] to CLS; our CLS has no position embedding
    (timm style), so that row is folded into `cls` (exact). Registers get no position.
  * LLaMA RoPE is the HF rotate_half layout: q/k map without permutation.
  * Vocabulary padding (32000 -> 32064): new rows = the mean of the existing rows (embedding
    and lm_head alike), deterministic. `cognition_token` starts as the EOS embedding row
    (CogACT reads its cognition feature at the trailing EOS).

Streaming: tensors are read one at a time (safetensors `safe_open`; `torch.load(mmap=True)`),
stacked [L, ...] arrays are assembled layer by layer into preallocated buffers, which are
`np.memmap` files in a scratch folder for arrays over 64 MiB when writing to disk, and orbax
writes with a bounded number of bytes in flight.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import shutil
import sys
import time
import uuid
import warnings
from typing import Any, Callable, Iterable

import numpy as np
import ml_dtypes

from damvla_jax.tree_paths import path_str

CONVERT_JSON = "convert.json"
PARAMS_SUBDIR = "params"
MEMMAP_MIN_BYTES = 64 << 20
FLOAT_DTYPES = (np.dtype(np.float32), np.dtype(np.float16), np.dtype(ml_dtypes.bfloat16))


class ConversionError(ValueError):
  """A checkpoint does not fit the configured model: says which tensor and both shapes."""


# ========================================================================================
# Position-embedding resampling (bicubic, torch semantics, align_corners=False).
# ========================================================================================
def _cubic(x: np.ndarray, a: float) -> np.ndarray:
  """Keys cubic convolution kernel with parameter a (torch: -0.75 plain, -0.5 antialias)."""
  x = np.abs(x)
  return np.where(x < 1.0, ((a + 2.0) * x - (a + 3.0)) * x * x + 1.0,
                  np.where(x < 2.0, (((x - 5.0) * x + 8.0) * x - 4.0) * a, 0.0))


def bicubic_weights(in_size: int, out_size: int, antialias: bool) -> np.ndarray:
  """[out_size, in_size] matrix W with out = W @ in, equal to torch's 1-D bicubic resampling
  (`F.interpolate(mode="bicubic", align_corners=False, antialias=...)` given `size`)."""
  scale = in_size / out_size
  w = np.zeros((out_size, in_size), np.float64)
  if not antialias:
    for i in range(out_size):
      src = scale * (i + 0.5) - 0.5
      x0 = math.floor(src)
      t = src - x0
      coeffs = _cubic(np.array([t + 1.0, t, 1.0 - t, 2.0 - t]), -0.75)
      for k, c in enumerate(coeffs):
        w[i, min(max(x0 - 1 + k, 0), in_size - 1)] += c  # border replicate
    return w
  support = 2.0 * scale if scale >= 1.0 else 2.0
  invscale = 1.0 / scale if scale >= 1.0 else 1.0
  for i in range(out_size):
    center = scale * (i + 0.5)
    xmin = max(int(center - support + 0.5), 0)
    xmax = min(int(center + support + 0.5), in_size)
    j = np.arange(xmin, xmax)
    ww = _cubic((j - center + 0.5) * invscale, -0.5)
    total = ww.sum()
    w[i, xmin:xmax] = ww / total if total != 0 else ww
  return w


def resample_pos_embed(pos: np.ndarray, new_grid: tuple[int, int], antialias: bool = True) -> np.ndarray:
  """Resamples a patch position embedding grid: pos [gh, gw, D] -> [nh, nw, D] (float32).

  Matches torch `F.interpolate(pos.permute(2, 0, 1)[None], size=new_grid, mode="bicubic",
  align_corners=False, antialias=antialias)`. antialias=True is what HF
  (Dinov2WithRegisters.interpolate_pos_encoding) and timm (`resample_abs_pos_embed`, used by
  Prismatic/CogACT when building DINOv2 at 224 px) do; antialias=False is plain bicubic.
  """
  gh, gw, _ = pos.shape
  nh, nw = new_grid
  if (gh, gw) == (nh, nw):
    return np.asarray(pos, np.float32)
  wh = bicubic_weights(gh, nh, antialias)
  ww = bicubic_weights(gw, nw, antialias)
  x = np.asarray(pos, np.float64)
  out = np.einsum("oh,hwd->owd", wh, x)
  out = np.einsum("pw,owd->opd", ww, out)
  return out.astype(np.float32)


def pad_vocab(table: np.ndarray, rows: int, what: str) -> np.ndarray:
  """[V, D] -> [rows, D]; new rows are the mean of the existing rows (SPEC §1.2 <PAD> padding)."""
  v = table.shape[0]
  if v > rows:
    raise ConversionError(f"{what}: checkpoint vocabulary {v} is larger than the configured "
                          f"model.llm.vocab_size={rows} (shape {tuple(table.shape)} vs "
                          f"({rows}, {table.shape[1]}))")
  if v == rows:
    return table
  mean = np.asarray(table, np.float32).mean(axis=0, keepdims=True).astype(table.dtype)
  return np.concatenate([np.asarray(table), np.repeat(mean, rows - v, axis=0)], axis=0)


# ========================================================================================
# Tensor sources: name -> tensor, one tensor at a time, with bookkeeping of what was used.
# ========================================================================================
def torch_to_numpy(t) -> np.ndarray:
  """A torch tensor as numpy without a float32 round trip (bf16 -> ml_dtypes.bfloat16)."""
  import torch
  t = t.detach()
  if t.dtype == torch.bfloat16:
    return t.contiguous().view(torch.int16).numpy().view(ml_dtypes.bfloat16)
  return t.numpy()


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


# ========================================================================================
# The target: our params tree, flat 'a/b/c' -> ShapeDtypeStruct, and a writer that checks.
# ========================================================================================
def flatten_tree(tree) -> dict[str, Any]:
  import jax
  return {path_str(p): x for p, x in jax.tree_util.tree_leaves_with_path(tree)}


def unflatten(flat: dict[str, Any]) -> dict:
  out: dict = {}
  for k, v in flat.items():
    node = out
    parts = k.split("/")
    for p in parts[:-1]:
      node = node.setdefault(p, {})
    node[parts[-1]] = v
  return out


def abstract_params(config, lm_head: bool = False) -> dict[str, Any]:
  """Flat {path: ShapeDtypeStruct} of the configured model's params (no memory used).
  lm_head=True adds `llm/head/dense/kernel` (LlamaForCausalLM logits; not part of DAM-VLA)."""
  import jax
  import flax.linen as nn
  from damvla_jax.model import damvla, llm
  model = damvla.build_model(config)
  init = lambda r: nn.meta.unbox(model.init(r, *damvla.init_inputs(config, 1))["params"])
  flat = flatten_tree(jax.eval_shape(init, jax.random.key(0)))
  if lm_head:
    lm = llm.make_llm(config.model, lm_head=True)
    tok = jax.numpy.ones((1, 4), jax.numpy.int32)
    sub = jax.eval_shape(lambda r: nn.meta.unbox(lm.init(r, tok)["params"]), jax.random.key(0))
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


def check_depth(src, pattern: str, depth: int, what: str) -> None:
  found = layer_indices(src, pattern)
  if found != list(range(depth)):
    raise ConversionError(f"{src.label}: the checkpoint has {len(found)} {what} layers "
                          f"(indices {found[:3]}...{found[-3:]}), the configured model has {depth}")


def _grid_of(n: int, what: str) -> int:
  g = int(round(math.sqrt(n)))
  if g * g != n:
    raise ConversionError(f"{what}: {n} position rows are not a square grid")
  return g


# ========================================================================================
# Vision towers (SPEC §1.1).
# ========================================================================================
def _tower_info(config, tower: str):
  from damvla_jax.model.vision import tower_blocks
  m = config.model
  t = m[tower]
  return t, tower_blocks(t.depth, m.vision_feature_layer), m.image_size // t.patch_size


def _check_hf_config(cfg: dict, checks: dict[str, tuple[Any, str]], label: str) -> None:
  """cfg: config.json; checks: {hf_field: (our value, our field name)} (absent fields skip)."""
  for k, (ours, name) in checks.items():
    if k in cfg and cfg[k] is not None and cfg[k] != ours:
      if isinstance(ours, float) and isinstance(cfg[k], (int, float)) and math.isclose(cfg[k], ours):
        continue
      raise ConversionError(f"{label}/config.json: {k}={cfg[k]!r} but the configured model has "
                            f"{name}={ours!r}")


_HF_ACT = {"gelu": "gelu", "gelu_pytorch_tanh": "gelu_tanh", "gelu_new": "gelu_tanh",
           "gelu_fast": "gelu_tanh"}


def convert_hf_dinov2(src: TensorSource, w: ParamWriter, config, antialias: bool = True,
                      prefix: str = "vision/dino") -> None:
  """HF Dinov2WithRegistersModel -> vision/dino. CLS gets position row 0 folded in."""
  t, used, grid = _tower_info(config, "dino")
  roots = [n[: -len("embeddings.register_tokens")] for n in src.names()
           if n.endswith("embeddings.register_tokens")]
  if not roots:
    raise ConversionError(f"{src.label}: no 'embeddings.register_tokens' tensor: not a "
                          "Dinov2WithRegistersModel checkpoint")
  s = Prefixed(src, roots[0])
  if isinstance(src, SafetensorsSource):
    c = src.config()
    _check_hf_config(c, {"hidden_size": (t.width, "model.dino.width"),
                         "num_hidden_layers": (t.depth, "model.dino.depth"),
                         "num_attention_heads": (t.heads, "model.dino.heads"),
                         "patch_size": (t.patch_size, "model.dino.patch_size"),
                         "num_register_tokens": (t.num_registers, "model.dino.num_registers"),
                         "layer_norm_eps": (t.norm_eps, "model.dino.norm_eps"),
                         "use_swiglu_ffn": (False, "(SwiGLU FFN unsupported)")}, src.label)
    act = c.get("hidden_act")
    if act is not None and _HF_ACT.get(act) != t.act:
      raise ConversionError(f"{src.label}/config.json: hidden_act={act!r} but model.dino.act={t.act!r}")
  check_depth(s, r"encoder\.layer\.(\d+)\.", t.depth, "DINOv2")
  # Embeddings: CLS (+ its position row), registers, patch positions resampled to our grid.
  pos_name = "embeddings.position_embeddings"
  s.require(pos_name, f"{prefix}/pos_embed")
  pshape = tuple(s.shape(pos_name))
  if len(pshape) != 3 or pshape[-1] != t.width:
    raise ConversionError(f"{src.label}: tensor {s.full(pos_name)!r} has shape {pshape}, "
                          f"the configured model needs (1, 1 + N, {t.width})")
  pos = np.asarray(s.get(pos_name), np.float32)[0]
  g = _grid_of(pos.shape[0] - 1, s.full(pos_name))
  cls = np.asarray(s.get("embeddings.cls_token"), np.float32).reshape(1, 1, -1)
  put_vector(w, s, "embeddings.cls_token", f"{prefix}/cls", value=cls + pos[0].reshape(1, 1, -1))
  put_vector(w, s, "embeddings.register_tokens", f"{prefix}/registers")
  patch_pos = resample_pos_embed(pos[1:].reshape(g, g, -1), (grid, grid), antialias)
  w.put(f"{prefix}/pos_embed", patch_pos.reshape(1, grid * grid, -1),
        f"{s.full(pos_name)}[1:] ({g}x{g} -> {grid}x{grid})")
  put_patch_embed(w, s, "embeddings.patch_embeddings.projection", f"{prefix}/patch_embed", t.patch_size)
  s.skip(lambda n: n in ("embeddings.mask_token", "layernorm.weight", "layernorm.bias"))
  # Blocks up to the feature layer; the rest are never run.
  B = f"{prefix}/blocks/layers/block"
  for l in range(t.depth):
    p = f"encoder.layer.{l}."
    if l >= used:
      s.skip(lambda n, p=p: n.startswith(p))
      continue
    for ours, theirs in (("norm1", "norm1"), ("norm2", "norm2")):
      put_vector(w, s, p + theirs + ".weight", f"{B}/{ours}/scale", l)
      put_vector(w, s, p + theirs + ".bias", f"{B}/{ours}/bias", l)
    for ours, names, kind in (("q", ("attention.attention.query", "attention.q_proj"), "heads_in"),
                              ("k", ("attention.attention.key", "attention.k_proj"), "heads_in"),
                              ("v", ("attention.attention.value", "attention.v_proj"), "heads_in"),
                              ("o", ("attention.output.dense", "attention.o_proj"), "heads_out")):
      name = s.first_present([p + n + ".weight" for n in names], f"{B}/attn/{ours}")[:-len(".weight")]
      put_linear(w, s, name, f"{B}/attn/{ours}", l, kind=kind)
    put_vector(w, s, p + "layer_scale1.lambda1", f"{B}/ls1", l)
    put_vector(w, s, p + "layer_scale2.lambda1", f"{B}/ls2", l)
    put_linear(w, s, p + "mlp.fc1", f"{B}/mlp/up", l)
    put_linear(w, s, p + "mlp.fc2", f"{B}/mlp/down", l)
  src.check_all_used(roots[0])


def convert_hf_siglip(src: TensorSource, w: ParamWriter, config, antialias: bool = False,
                      prefix: str = "vision/siglip") -> None:
  """HF SiglipVisionModel (or the vision_model.* half of a SiglipModel) -> vision/siglip."""
  t, used, grid = _tower_info(config, "siglip")
  roots = [n[: -len("embeddings.patch_embedding.weight")] for n in src.names()
           if n.endswith("embeddings.patch_embedding.weight") and "text_model" not in n]
  if not roots:
    raise ConversionError(f"{src.label}: no 'embeddings.patch_embedding.weight': not a SigLIP "
                          "vision checkpoint")
  root = roots[0]
  s = Prefixed(src, root)
  if isinstance(src, SafetensorsSource):
    c = src.config()
    c = c.get("vision_config", c)
    _check_hf_config(c, {"hidden_size": (t.width, "model.siglip.width"),
                         "num_hidden_layers": (t.depth, "model.siglip.depth"),
                         "num_attention_heads": (t.heads, "model.siglip.heads"),
                         "patch_size": (t.patch_size, "model.siglip.patch_size"),
                         "layer_norm_eps": (t.norm_eps, "model.siglip.norm_eps")}, src.label)
    act = c.get("hidden_act")
    if act is not None and _HF_ACT.get(act) != t.act:
      raise ConversionError(f"{src.label}/config.json: hidden_act={act!r} but model.siglip.act={t.act!r}")
  check_depth(s, r"encoder\.layers\.(\d+)\.", t.depth, "SigLIP")
  pname = "embeddings.position_embedding.weight"
  s.require(pname, f"{prefix}/pos_embed")
  pshape = tuple(s.shape(pname))
  if len(pshape) != 2 or pshape[-1] != t.width:
    raise ConversionError(f"{src.label}: tensor {s.full(pname)!r} has shape {pshape}, the "
                          f"configured model needs (N, {t.width})")
  pos = s.get(pname)
  g = _grid_of(pos.shape[0], s.full(pname))
  if g != grid:
    pos = resample_pos_embed(np.asarray(pos, np.float32).reshape(g, g, -1), (grid, grid), antialias)
  w.put(f"{prefix}/pos_embed", np.asarray(pos).reshape(1, grid * grid, -1), s.full(pname))
  put_patch_embed(w, s, "embeddings.patch_embedding", f"{prefix}/patch_embed", t.patch_size)
  s.skip(lambda n: n.startswith("post_layernorm.") or n.startswith("head."))
  B = f"{prefix}/blocks/layers/block"
  for l in range(t.depth):
    p = f"encoder.layers.{l}."
    if l >= used:
      s.skip(lambda n, p=p: n.startswith(p))
      continue
    for ours, theirs in (("norm1", "layer_norm1"), ("norm2", "layer_norm2")):
      put_vector(w, s, p + theirs + ".weight", f"{B}/{ours}/scale", l)
      put_vector(w, s, p + theirs + ".bias", f"{B}/{ours}/bias", l)
    for ours, theirs, kind in (("q", "q_proj", "heads_in"), ("k", "k_proj", "heads_in"),
                               ("v", "v_proj", "heads_in"), ("o", "out_proj", "heads_out")):
      put_linear(w, s, p + "self_attn." + theirs, f"{B}/attn/{ours}", l, kind=kind)
    put_linear(w, s, p + "mlp.fc1", f"{B}/mlp/up", l)
    put_linear(w, s, p + "mlp.fc2", f"{B}/mlp/down", l)
  # A full SiglipModel also carries the text tower and the contrastive scalars: not ours.
  src.skip(lambda n: n.startswith("text_model.") or n in ("logit_scale", "logit_bias"))
  src.check_all_used("")


def convert_timm_vit(s: Prefixed, w: ParamWriter, config, tower: str, antialias: bool = True) -> None:
  """timm VisionTransformer (Prismatic `featurizer` = DINOv2-reg, `fused_featurizer` = SigLIP)
  -> vision/<tower>. Fused qkv is split; pos_embed covers patches only (no_embed_class)."""
  t, used, grid = _tower_info(config, tower)
  prefix = f"vision/{tower}"
  check_depth(s, r"blocks\.(\d+)\.", t.depth, f"timm {tower}")
  s.require("pos_embed", f"{prefix}/pos_embed")
  pshape = tuple(s.shape("pos_embed"))
  if len(pshape) != 3 or pshape[-1] != t.width:
    raise ConversionError(f"{s.label}: tensor {s.full('pos_embed')!r} has shape {pshape}, the "
                          f"configured model needs (1, N, {t.width})")
  pos = np.asarray(s.get("pos_embed"))[0]
  n_prefix = 0
  if _grid_of_or_none(pos.shape[0]) is None and t.cls_token and _grid_of_or_none(pos.shape[0] - 1):
    n_prefix = 1  # a timm model with a position row for CLS: fold it like HF's
  g = _grid_of(pos.shape[0] - n_prefix, s.full("pos_embed"))
  if t.cls_token:
    cls = np.asarray(s.get("cls_token"), np.float32).reshape(1, 1, -1)
    if n_prefix:
      cls = cls + np.asarray(pos[0], np.float32).reshape(1, 1, -1)
    put_vector(w, s, "cls_token", f"{prefix}/cls", value=cls)
  if t.num_registers:
    put_vector(w, s, "reg_token", f"{prefix}/registers")
  patch_pos = pos[n_prefix:]
  if g != grid:
    patch_pos = resample_pos_embed(np.asarray(patch_pos, np.float32).reshape(g, g, -1), (grid, grid),
                                   antialias)
  w.put(f"{prefix}/pos_embed", np.asarray(patch_pos).reshape(1, grid * grid, -1), s.full("pos_embed"))
  put_patch_embed(w, s, "patch_embed.proj", f"{prefix}/patch_embed", t.patch_size)
  s.skip(lambda n: n.split(".")[0] in ("norm", "fc_norm", "head", "attn_pool", "mask_token"))
  B = f"{prefix}/blocks/layers/block"
  for l in range(t.depth):
    p = f"blocks.{l}."
    if l >= used:
      s.skip(lambda n, p=p: n.startswith(p))
      continue
    for nm in ("norm1", "norm2"):
      put_vector(w, s, p + nm + ".weight", f"{B}/{nm}/scale", l)
      put_vector(w, s, p + nm + ".bias", f"{B}/{nm}/bias", l)
    _put_fused_qkv(w, s, p + "attn.qkv", B, l)
    put_linear(w, s, p + "attn.proj", f"{B}/attn/o", l, kind="heads_out")
    if t.layerscale:
      put_vector(w, s, p + "ls1.gamma", f"{B}/ls1", l)
      put_vector(w, s, p + "ls2.gamma", f"{B}/ls2", l)
    put_linear(w, s, p + "mlp.fc1", f"{B}/mlp/up", l)
    put_linear(w, s, p + "mlp.fc2", f"{B}/mlp/down", l)


def _grid_of_or_none(n: int):
  g = int(round(math.sqrt(max(n, 0))))
  return g if g * g == n and n > 0 else None


def _put_fused_qkv(w: ParamWriter, s, name: str, block_path: str, layer: int | None) -> None:
  """timm `attn.qkv` ([3 * heads * head_dim, D], rows q | k | v) -> our q, k, v."""
  exp = w.expected(f"{block_path}/attn/q/dense/kernel")
  n = exp[-2] * exp[-1]
  for i, part in enumerate("qkv"):
    put_linear(w, s, name, f"{block_path}/attn/{part}", layer, kind="heads_in",
               rows=slice(i * n, (i + 1) * n))


# ========================================================================================
# LLaMA (SPEC §1.2).
# ========================================================================================
def convert_hf_llama(s, w: ParamWriter, config, eos_id: int = 2, hf_config: dict | None = None,
                     prefix: str = "llm") -> None:
  """HF LlamaForCausalLM names (under `s`) -> llm. Vocab padded to model.llm.vocab_size with
  the mean row; cognition_token := embed[eos_id]; lm_head only if the target has llm/head."""
  L = config.model.llm
  if hf_config:
    _check_hf_config(hf_config, {"hidden_size": (L.width, "model.llm.width"),
                                 "num_hidden_layers": (L.depth, "model.llm.depth"),
                                 "num_attention_heads": (L.heads, "model.llm.heads"),
                                 "num_key_value_heads": (L.kv_heads, "model.llm.kv_heads"),
                                 "intermediate_size": (L.mlp_dim, "model.llm.mlp_dim"),
                                 "rms_norm_eps": (L.norm_eps, "model.llm.norm_eps"),
                                 "rope_theta": (L.rope_theta, "model.llm.rope_theta"),
                                 "hidden_act": ("silu", "(SwiGLU with SiLU)"),
                                 "attention_bias": (False, "(no attention bias)"),
                                 "mlp_bias": (False, "(no MLP bias)")}, s.label)
    rp = hf_config.get("rope_parameters") or {}
    theta = rp.get("rope_theta", hf_config.get("rope_theta"))
    if theta is not None and not math.isclose(float(theta), L.rope_theta):
      raise ConversionError(f"{s.label}/config.json: rope_theta={theta} but model.llm.rope_theta={L.rope_theta}")
    rtype = rp.get("rope_type", "default") if rp else "default"
    if hf_config.get("rope_scaling") or rtype != "default":
      raise ConversionError(f"{s.label}/config.json: rope scaling {hf_config.get('rope_scaling') or rp} "
                            "is not supported (our RoPE is the plain LLaMA-2 one)")
  check_depth(s, r"model\.layers\.(\d+)\.", L.depth, "LLaMA")
  ename = "model.embed_tokens.weight"
  s.require(ename, f"{prefix}/embed/embedding")
  have = tuple(s.shape(ename))
  if len(have) != 2 or have[1] != L.width:
    raise ConversionError(f"{s.label}: tensor {s.full(ename)!r} has shape {have}, the configured "
                          f"model needs ({L.vocab_size}, {L.width})")
  emb = pad_vocab(s.get(ename), L.vocab_size, s.full(ename))
  w.put(f"{prefix}/embed/embedding", emb, s.full(ename))
  if not 0 <= eos_id < have[0]:
    raise ConversionError(f"eos_id={eos_id} is outside the checkpoint vocabulary {have[0]}")
  w.put(f"{prefix}/cognition_token", np.asarray(emb[eos_id]), f"{s.full(ename)}[{eos_id}] (EOS)")
  put_vector(w, s, "model.norm.weight", f"{prefix}/final_norm/scale")
  if f"{prefix}/head/dense/kernel" in w.target:
    hname = "lm_head.weight" if s.has("lm_head.weight") else ename  # tied embeddings
    head = pad_vocab(s.get(hname), L.vocab_size, s.full(hname))
    w.put(f"{prefix}/head/dense/kernel", head.T, s.full(hname))
  else:
    s.skip(lambda n: n == "lm_head.weight")
  s.skip(lambda n: n.endswith("rotary_emb.inv_freq"))
  B = f"{prefix}/layers/layers/block"
  for l in range(L.depth):
    p = f"model.layers.{l}."
    put_vector(w, s, p + "input_layernorm.weight", f"{B}/norm1/scale", l)
    put_vector(w, s, p + "post_attention_layernorm.weight", f"{B}/norm2/scale", l)
    for ours, theirs, kind in (("q", "q_proj", "heads_in"), ("k", "k_proj", "heads_in"),
                               ("v", "v_proj", "heads_in"), ("o", "o_proj", "heads_out")):
      put_linear(w, s, p + "self_attn." + theirs, f"{B}/attn/{ours}", l, bias=False, kind=kind)
    for ours, theirs in (("gate", "gate_proj"), ("up", "up_proj"), ("down", "down_proj")):
      put_linear(w, s, p + "mlp." + theirs, f"{B}/mlp/{ours}", l, bias=False)


# ========================================================================================
# CogACT release: projector + DiT action model (SPEC §1.1 projector, §1.4 heads).
# ========================================================================================
def convert_projector(s: Prefixed, w: ParamWriter, config, prefix: str = "vision/projector") -> None:
  """Prismatic FusedMLPProjector: `projector.{0,2,4}` (or OpenVLA-HF `fc1/fc2/fc3`) -> fc1..fc3."""
  n = len(config.model.projector_hidden) + 1
  for i in range(n):
    cand = [f"projector.{2 * i}", f"fc{i + 1}", f"{2 * i}"]
    name = s.first_present([c + ".weight" for c in cand], f"{prefix}/fc{i + 1}")[:-len(".weight")]
    put_linear(w, s, name, f"{prefix}/fc{i + 1}")


def dit_head_names(target: dict[str, Any]) -> list[str]:
  return sorted({k.split("/")[0] for k in target if k.split("/")[0].endswith("_head")})


def convert_cogact_dit(s: Prefixed, w: ParamWriter, config, seed: int = 0) -> list[str]:
  """CogACT `net.*` DiT -> every action head of the model (arm, gripper; or the single one).

  pos_embed rows: ours are [c, vis tokens..., actions]; CogACT's are [c, actions]. The rows
  for our visual tokens and `vis_proj` have no CogACT counterpart: the rows get N(0, 0.02)
  (our pos_embed init, seeded), `vis_proj` is not written (it keeps the model's fresh init).
  """
  m = config.model
  heads = dit_head_names(w.target)
  if not heads:
    raise ConversionError("the configured model has no action head to receive the CogACT DiT")
  check_depth(s, r"net\.blocks\.(\d+)\.", m.head.depth, "DiT")
  s.skip(lambda n: n.startswith("net.history_embedder."))  # CogACT: "not used now"
  rng = np.random.default_rng(seed)
  for h in heads:
    put_linear(w, s, "net.x_embedder.linear", f"{h}/action_proj")
    put_linear(w, s, "net.t_embedder.mlp.0", f"{h}/t_mlp1")
    put_linear(w, s, "net.t_embedder.mlp.2", f"{h}/t_mlp2")
    put_linear(w, s, "net.z_embedder.linear", f"{h}/cond_proj")
    put_vector(w, s, "net.z_embedder.uncondition", f"{h}/null_cond")
    put_linear(w, s, "net.final_layer.linear", f"{h}/final_proj")
    pos_path = f"{h}/pos_embed"
    exp = w.expected(pos_path)  # [1, 1 + V + horizon, H]
    pname = "net.positional_embedding"
    s.require(pname, pos_path)
    have = tuple(s.shape(pname))
    n_vis = exp[1] - 1 - m.horizon
    if have != (1 + m.horizon, exp[2]):
      raise ConversionError(f"{s.label}: tensor {s.full(pname)!r} has shape {have}, but {pos_path} "
                            f"{exp} needs ({1 + m.horizon}, {exp[2]}) (1 condition + "
                            f"{m.horizon} action rows)")
    cpos = np.asarray(s.get(pname), np.float32)
    vis_rows = rng.normal(0.0, 0.02, (n_vis, exp[2])).astype(np.float32)
    pos = np.concatenate([cpos[:1], vis_rows, cpos[1:]], axis=0)[None]
    w.put(pos_path, pos, f"{s.full(pname)} (+{n_vis} visual-token rows N(0, 0.02))")
    B = f"{h}/blocks/layers/block"
    for l in range(m.head.depth):
      p = f"net.blocks.{l}."
      _put_fused_qkv(w, s, p + "attn.qkv", B, l)
      put_linear(w, s, p + "attn.proj", f"{B}/attn/o", l, kind="heads_out")
      put_linear(w, s, p + "mlp.fc1", f"{B}/mlp/up", l)
      put_linear(w, s, p + "mlp.fc2", f"{B}/mlp/down", l)
  return heads


def _cogact_root(src: TensorSource) -> tuple[str, list[str]]:
  """The name prefix under which vision_backbone / projector / llm_backbone / action_model sit."""
  for root in ("model.vlm.", "vlm.", "model.", ""):
    parts = [p for p in ("vision_backbone.", "projector.", "llm_backbone.")
             if any(n.startswith(root + p) for n in src.names())]
    if parts:
      return root, parts
  raise ConversionError(f"{src.label}: no vision_backbone.* / projector.* / llm_backbone.* "
                        f"tensors: not a CogACT/Prismatic checkpoint (first names: {src.names()[:5]})")


def convert_cogact(src: TensorSource, w: ParamWriter, config, antialias: bool = True,
                   eos_id: int = 2) -> dict:
  """The CogACT release: vision (timm names), projector, LLaMA and the DiT into both heads."""
  root, _ = _cogact_root(src)
  notes = {}
  if config.model.siglip.act != "gelu":
    msg = ("CogACT/Prismatic built SigLIP through timm `vit_so400m_patch14_siglip_224`, whose MLP "
           "uses exact GELU; the configured model.siglip.act="
           f"{config.model.siglip.act!r}. Set --config.model.siglip.act=gelu to reproduce CogACT.")
    warnings.warn(msg)
    notes["siglip_act"] = msg
  vb = root + "vision_backbone."
  convert_timm_vit(Prefixed(src, vb + "featurizer."), w, config, "dino", antialias)
  convert_timm_vit(Prefixed(src, vb + "fused_featurizer."), w, config, "siglip", antialias)
  convert_projector(Prefixed(src, root + "projector."), w, config)
  convert_hf_llama(Prefixed(src, root + "llm_backbone.llm."), w, config, eos_id=eos_id)
  am = [r for r in (root + "action_model.", "action_model.", "model.action_model.")
        if any(n.startswith(r) for n in src.names())]
  if not am:
    raise ConversionError(f"{src.label}: no action_model.net.* tensors (the CogACT DiT)")
  notes["heads"] = convert_cogact_dit(Prefixed(src, am[0]), w, config)
  src.skip(lambda n: ".ema_diffusion." in f".{n}")  # EMA copy of the DiT, if saved
  src.check_all_used("")
  return notes


# ========================================================================================
# Orchestration, saving (atomic) and loading.
# ========================================================================================
def convert_params(config, *, dinov2: str | None = None, siglip: str | None = None,
                   llama: str | None = None, cogact: str | TensorSource | None = None,
                   dtype: str = "source", lm_head: bool = False, antialias: bool = True,
                   eos_id: int = 2, scratch: str | None = None) -> tuple[dict[str, np.ndarray], dict]:
  """Converts the given checkpoints for `config`. Returns (flat {path: array}, info)."""
  if not any((dinov2, siglip, llama, cogact)):
    raise ValueError("nothing to convert: give at least one of dinov2, siglip, llama, cogact")
  w = ParamWriter(abstract_params(config, lm_head=lm_head), dtype=dtype, scratch=scratch)
  info: dict = {"sources": {}}
  if cogact is not None:
    src = cogact if isinstance(cogact, TensorSource) else load_torch_checkpoint(cogact)
    info["sources"]["cogact"] = src.label
    info["cogact"] = convert_cogact(src, w, config, antialias=antialias, eos_id=eos_id)
  if dinov2:
    src = dinov2 if isinstance(dinov2, TensorSource) else SafetensorsSource(dinov2)
    info["sources"]["dinov2"] = src.label
    convert_hf_dinov2(src, w, config, antialias=antialias)
  if siglip:
    src = siglip if isinstance(siglip, TensorSource) else SafetensorsSource(siglip)
    info["sources"]["siglip"] = src.label
    convert_hf_siglip(src, w, config)
  if llama:
    src = llama if isinstance(llama, TensorSource) else SafetensorsSource(llama)
    info["sources"]["llama"] = src.label
    hf_cfg = src.config() if isinstance(src, SafetensorsSource) else None
    convert_hf_llama(Prefixed(src, ""), w, config, eos_id=eos_id, hf_config=hf_cfg)
    src.check_all_used("")
  out = w.finish()
  info["origin"] = w.origin
  info["not_converted"] = sorted(k for k in w.target if k not in out)
  return out, info


def _checkpointer(save_concurrent_gb: int = 2):
  import orbax.checkpoint as ocp
  return ocp.Checkpointer(ocp.StandardCheckpointHandler(save_concurrent_gb=save_concurrent_gb,
                                                        restore_concurrent_gb=save_concurrent_gb))


def save_params(flat: dict[str, np.ndarray], out_dir: str, info: dict | None = None,
                overwrite: bool = False, tmp_dir: str | None = None) -> str:
  """Writes `flat` as an orbax checkpoint OUT/params + OUT/convert.json, atomically: everything
  goes to a temporary sibling folder that is renamed to OUT only when complete."""
  import orbax.checkpoint as ocp
  out_dir = os.path.abspath(out_dir)
  if os.path.exists(out_dir) and not overwrite:
    raise FileExistsError(f"{out_dir} exists (pass overwrite=True / --overwrite)")
  tmp = tmp_dir or os.path.join(os.path.dirname(out_dir), f".{os.path.basename(out_dir)}.tmp-{uuid.uuid4().hex[:8]}")
  os.makedirs(tmp, exist_ok=True)
  try:
    ckptr = _checkpointer()
    ckptr.save(os.path.join(tmp, PARAMS_SUBDIR), args=ocp.args.StandardSave(unflatten(flat)))
    meta = dict(info or {})
    meta["leaves"] = {k: [list(v.shape), str(v.dtype)] for k, v in sorted(flat.items())}
    meta["created"] = time.strftime("%Y-%m-%dT%H:%M:%S")
    with open(os.path.join(tmp, CONVERT_JSON), "w") as f:
      json.dump(meta, f, indent=1, default=str)
    shutil.rmtree(os.path.join(tmp, "scratch"), ignore_errors=True)
    old = None
    if os.path.exists(out_dir):
      old = f"{tmp}.old"
      os.rename(out_dir, old)
    os.rename(tmp, out_dir)
    if old:
      shutil.rmtree(old, ignore_errors=True)
  except BaseException:
    shutil.rmtree(tmp, ignore_errors=True)
    raise
  return out_dir


def convert_to_dir(config, out_dir: str, overwrite: bool = False, **sources) -> str:
  """convert_params + save_params with large stacked leaves memory-mapped in the temp folder."""
  out_dir = os.path.abspath(out_dir)
  if os.path.exists(out_dir) and not overwrite:
    raise FileExistsError(f"{out_dir} exists (pass --overwrite)")
  tmp = os.path.join(os.path.dirname(out_dir), f".{os.path.basename(out_dir)}.tmp-{uuid.uuid4().hex[:8]}")
  os.makedirs(tmp)
  try:
    flat, info = convert_params(config, scratch=os.path.join(tmp, "scratch"), **sources)
    info["config"] = {"name": config.name, "model": config.model.to_dict(),
                      "ablation": config.ablation.to_dict()}
    return save_params(flat, out_dir, info, overwrite=overwrite, tmp_dir=tmp)
  except BaseException:
    shutil.rmtree(tmp, ignore_errors=True)
    raise


def read_info(directory: str) -> dict:
  p = os.path.join(directory, CONVERT_JSON)
  if not os.path.exists(p):
    raise FileNotFoundError(f"{directory}: no {CONVERT_JSON}; not a directory written by "
                            "`python -m damvla_jax.convert`")
  with open(p) as f:
    return json.load(f)


def load_params(directory: str, abstract_params, shardings=None, *, partial: bool = False,
                config=None, seed: int = 0) -> dict:
  """Params for `--config.init_from=DIR`: the converted leaves of DIR restored onto the model's
  shapes, dtypes and shardings, and every leaf the checkpoint does not hold (router, reasoning
  token, DiT `vis_proj`, ...) freshly initialised exactly as the model's own init would.

  abstract_params: the model's params tree of jax.ShapeDtypeStruct (e.g.
    `Trainer.abstract_state.params`, with or without `.sharding` on the leaves);
  shardings: a matching tree of jax.sharding.Sharding (e.g. `Trainer.state_shardings.params`),
    else each leaf's own `.sharding`, else device 0;
  partial=True: return only the stored leaves (a nested dict; see `merge_params`);
  config: the model config for the fresh leaves (default: the one stored in DIR/convert.json);
  seed: the init seed for the fresh leaves.
  Returns a tree with the structure of `abstract_params`. A stored leaf the model lacks, or
  of another shape, is an error naming the leaf and both shapes.
  """
  import jax
  import orbax.checkpoint as ocp
  info = read_info(directory)
  flat_abs = flatten_tree(abstract_params)
  flat_sh = flatten_tree(shardings) if shardings is not None else {}
  default = jax.sharding.SingleDeviceSharding(jax.devices()[0])
  sharding_of = lambda path: flat_sh.get(path) or getattr(flat_abs[path], "sharding", None) or default
  target = {}
  for path, (shape, _) in info["leaves"].items():
    if path not in flat_abs:
      raise ConversionError(f"{directory}: stored leaf {path} {tuple(shape)} has no counterpart "
                            "in the configured model (was it converted for another config?)")
    a = flat_abs[path]
    if tuple(shape) != tuple(a.shape):
      raise ConversionError(f"{directory}: stored leaf {path} has shape {tuple(shape)}, the "
                            f"configured model expects {tuple(a.shape)}")
    target[path] = jax.ShapeDtypeStruct(tuple(a.shape), a.dtype, sharding=sharding_of(path))
  restored = _checkpointer().restore(os.path.join(directory, PARAMS_SUBDIR),
                                     args=ocp.args.StandardRestore(unflatten(target)))
  if partial:
    return restored
  flat = flatten_tree(restored)
  missing = sorted(k for k in flat_abs if k not in flat)
  if missing:
    flat.update(_fresh_leaves(config if config is not None else stored_config(info), missing,
                              flat_abs, sharding_of, seed))
  leaves = [flat[path_str(p)] for p, _ in jax.tree_util.tree_leaves_with_path(abstract_params)]
  return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(abstract_params), leaves)


def stored_config(info: dict):
  """The config a conversion was made for (base_config() updated with convert.json's copy)."""
  from damvla_jax import config as config_lib
  c = config_lib.base_config()
  def update(node, values):
    for k, v in values.items():
      if k not in node:
        continue
      if isinstance(node[k], config_lib.ConfigDict):
        update(node[k], v)
      else:
        node[k] = tuple(v) if isinstance(node[k], tuple) else v
  stored = info.get("config") or {}
  if "model" not in stored:
    raise ConversionError("convert.json holds no model config; pass config= to load_params")
  update(c.model, stored["model"])
  update(c.ablation, stored.get("ablation", {}))
  return c


def _fresh_leaves(config, paths: list[str], flat_abs: dict, sharding_of, seed: int) -> dict:
  """The model's own init of the named leaves only (XLA drops the rest of the init), placed on
  their shardings."""
  import jax
  import flax.linen as nn
  from damvla_jax.model import damvla
  model = damvla.build_model(config)
  def init(rng):
    flat = flatten_tree(nn.meta.unbox(model.init(rng, *damvla.init_inputs(config, 1))["params"]))
    for p in paths:
      if p not in flat:
        raise ConversionError(f"the model built from the stored config has no leaf {p}")
    return {p: flat[p].astype(flat_abs[p].dtype) for p in paths}
  shapes = jax.eval_shape(init, jax.random.key(seed))
  for p in paths:
    if tuple(shapes[p].shape) != tuple(flat_abs[p].shape):
      raise ConversionError(f"fresh init of {p} has shape {tuple(shapes[p].shape)}, the model "
                            f"expects {tuple(flat_abs[p].shape)}: pass the training config as "
                            "load_params(config=...)")
  out_sh = {p: sharding_of(p) for p in paths}
  return jax.jit(init, out_shardings=out_sh)(jax.random.key(seed))


def merge_params(base, loaded: dict):
  """`base` (a full params tree) with every leaf present in `loaded` replaced."""
  if not isinstance(loaded, dict):
    return loaded
  if not isinstance(base, dict):
    raise ConversionError(f"cannot merge a subtree into leaf {type(base).__name__}")
  out = dict(base)
  for k, v in loaded.items():
    if k not in base:
      raise ConversionError(f"loaded params have {k!r}, which the model does not")
    out[k] = merge_params(base[k], v)
  return out


def init_state_from(trainer, directory: str):
  """Trainer state for `--config.init_from=DIR`: converted leaves + fresh init of the rest,
  a new optimiser state (Trainer.init_from_params)."""
  params = load_params(directory, trainer.abstract_state.params, trainer.state_shardings.params,
                       config=trainer.config, seed=trainer.config.seed)
  return trainer.init_from_params(params)


# ========================================================================================
# CLI.
# ========================================================================================
USAGE = """python -m damvla_jax.convert --config=NAME [--config.key=value ...] --out=DIR SOURCES
  SOURCES (one or more): --dinov2=HF_DIR --siglip=HF_DIR --llama=HF_DIR --cogact=FILE.pt
  options: --dtype=source|float32|bfloat16|float16  --pos-resample=bicubic_aa|bicubic
           --eos-id=2  --overwrite"""


def main(argv: list[str] | None = None) -> int:
  from damvla_jax import config as config_lib
  argv = sys.argv[1:] if argv is None else argv
  name, overrides, rest = config_lib.split_argv(argv)
  ap = argparse.ArgumentParser(prog="python -m damvla_jax.convert", usage=USAGE)
  ap.add_argument("--out", required=True)
  ap.add_argument("--dinov2")
  ap.add_argument("--siglip")
  ap.add_argument("--llama")
  ap.add_argument("--cogact")
  ap.add_argument("--dtype", default="source", choices=["source", "float32", "bfloat16", "float16"])
  ap.add_argument("--pos-resample", default="bicubic_aa", choices=["bicubic_aa", "bicubic"])
  ap.add_argument("--eos-id", type=int, default=2)
  ap.add_argument("--overwrite", action="store_true")
  args = ap.parse_args(rest)
  if name is None:
    ap.error("--config=NAME is required (the model the weights are converted for)")
  config = config_lib.load_config(name, overrides)
  t0 = time.time()
  out = convert_to_dir(config, args.out, overwrite=args.overwrite, dinov2=args.dinov2,
                       siglip=args.siglip, llama=args.llama, cogact=args.cogact, dtype=args.dtype,
                       antialias=args.pos_resample == "bicubic_aa", eos_id=args.eos_id)
  info = read_info(out)
  n = sum(int(np.prod(s)) for s, _ in info["leaves"].values())
  print(f"wrote {len(info['leaves'])} leaves ({n / 1e6:.1f}M values) to {out} in {time.time() - t0:.0f}s")
  print(f"not converted (keep the model's fresh init): {len(info['not_converted'])} leaves, e.g. "
        f"{info['not_converted'][:6]}")
  print(f"train from it with --config={name} --config.init_from={out}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
