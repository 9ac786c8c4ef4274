"""How the inference program runs and the params it takes, derived from the trained config.

  Program, program_for   one path per backend: unrolled, staged and packed on accelerators; the
                         scanned program in one piece on CPU and for small LLMs
  inference_layout       that program's model.layout.Layout (per-layer params, fused q / k / v,
                         fp8 LLM GEMMs with quantize="fp8"); no user config field chooses it
  program_params         trained params -> that layout: quantized, cast, fused, unstacked
  split_stages           the param subtrees of the four staged programs (STAGES)
  pack_params            small leaves as one buffer per dtype (PackedParams)
"""

from __future__ import annotations

import dataclasses
import math
from typing import Mapping, Sequence

import jax
import jax.numpy as jnp

from damvla_jax.model import llm as llm_lib, params as params_lib, quant
from damvla_jax.model.layout import Layout

# Parameter subtrees kept in float32 when the rest is cast to bf16: the router (its fp32 logit
# is compared against the 0.5 threshold) and, unless they compute in that dtype anyway, the
# heads (see fp32_subtrees).
HEAD_SUBTREES = ("arm_head", "gripper_head", "action_head")
FP32_SUBTREES = HEAD_SUBTREES + ("router",)


def fp32_subtrees(config, dtype: str | None) -> tuple[str, ...]:
  """The subtrees `cast_params(..., dtype)` keeps in float32 for this config. The router always.
  The heads only when their compute dtype (model.dtype) differs from `dtype`: a DiT with
  model.dtype bfloat16 casts every weight to bf16 where it uses it, so storing its weights in
  bf16 changes no output bit and halves the bytes its 10 DDIM steps read."""
  if dtype is not None and jnp.dtype(config.model.dtype) == jnp.dtype(dtype):
    return ("router",)
  return FP32_SUBTREES


_CASTABLE = tuple(jnp.dtype(d) for d in ("float64", "float32", "bfloat16", "float16"))


def cast_params(params, dtype: str | None, keep_fp32: Sequence[str] = FP32_SUBTREES):
  """Floating leaves to `dtype` (e.g. bfloat16: half the memory and weight-read time), except the
  subtrees named in keep_fp32. Works on arrays and on ShapeDtypeStructs."""
  if dtype is None:
    return params
  dt = jnp.dtype(dtype)

  def cast(path, x):
    top = str(getattr(path[0], "key", path[0])) if path else ""
    last = str(getattr(path[-1], "key", path[-1])) if path else ""
    # float8 kernels and their float32 scales (quantize="fp8") keep their dtypes
    if top in keep_fp32 or x.dtype not in _CASTABLE or last == "kernel_scale":
      return x
    if isinstance(x, jax.ShapeDtypeStruct):
      return jax.ShapeDtypeStruct(x.shape, dt, sharding=getattr(x, "sharding", None))
    return x.astype(dt)
  return jax.tree_util.tree_map_with_path(cast, params)


QUANTIZE = (None, "fp8")  # Policy(quantize=): the opt-in weight formats of the LLM's GEMMs


def check_quantize(quantize: str | None) -> str | None:
  """Policy(quantize=) normalised: None (model.dtype GEMMs) or "fp8"."""
  q = None if quantize in (None, "", "none") else quantize
  if q not in QUANTIZE:
    raise ValueError(f"quantize={quantize!r}; expected None or 'fp8'")
  return q


def quantize_params(config, params, layout: Layout):
  """Trained params -> the params a program of `layout` reads: with layout.llm_matmul "fp8" the
  LLM layers' kernels become float8 with per-column scales (quant.quantize_fp8; params already
  in that layout pass through). Otherwise unchanged."""
  if layout.llm_matmul != "fp8":
    return params
  llm = params.get("llm", {}).get("layers") if isinstance(params, Mapping) else None
  if llm is not None and any(getattr(p[-1], "key", None) == "kernel_fp8"
                             for p, _ in jax.tree_util.tree_flatten_with_path(llm)[0]):
    return params
  # the fp8 LLM's param shapes in the checkpoint layout (separate projections: program_params
  # fuses them after quantizing): an abstract init of the LLM alone (not the towers and heads)
  m = config.model
  target = params_lib.abstract_llm_params(
      m, Layout(scan_layers=bool(m.scan_layers), llm_matmul="fp8"))
  out = dict(params)
  out["llm"] = quant.quantize_fp8(params["llm"], target)
  return out


@dataclasses.dataclass(frozen=True)
class Program:
  """How the inference path runs (program_for chooses it per backend)."""
  unrolled: bool  # layer stacks as per-layer params (unstack_layers), the DDIM loop unrolled
  staged: bool  # four programs dispatched back to back (InferenceFn.staged_call)
  packed: bool  # small leaves passed as one buffer per dtype (PackedParams)


# Accelerators. A scanned stack is a device while loop with a host round trip per iteration and
# no fusion across layers: at batch 1 the ~150 iterations of towers + LLM + 10 DDIM steps x DiT
# layers dominated the latency (7B, H100: 32.6 ms scanned, 21.4 unrolled). The host handles
# each program argument on every call: packing cuts `bridge`'s 1,098 arrays to 470, and staging
# lets the host prepare each of the four programs while the device runs the one before (H200:
# 15.38 ms staged and packed against 17.62 for the one unrolled program; staged alone was slower).
ACCELERATED = Program(unrolled=True, staged=True, packed=True)
# CPU, and small models anywhere: the scanned program in one piece. It gives the same chunks and
# compiles in a fraction of the unrolled program's time; on CPU, with no kernel launches to hide,
# it runs as fast, and a model whose LLM is narrower than UNROLL_MIN_WIDTH (the sim study's)
# compiled unrolled for over a minute on a GPU to save little per call.
SCANNED = Program(unrolled=False, staged=False, packed=False)
UNROLL_MIN_WIDTH = 1024


def program_for(platform: str, llm_width: int = UNROLL_MIN_WIDTH) -> Program:
  """The one inference path of a backend ("cpu", "gpu", "tpu"...) for an LLM of `llm_width`."""
  return SCANNED if platform == "cpu" or llm_width < UNROLL_MIN_WIDTH else ACCELERATED


def inference_layout(config, program: Program, quantize: str | None = None) -> Layout:
  """How the inference program of `program` lays out the trained model of `config`; Policy
  converts the trained params to it at load (program_params).

  - Unrolled: layer stacks as per-layer params (scan_layers off) and the DDIM loop unrolled, with
    one q/k/v projection per layer in the towers, the heads and (without grouped-query attention)
    the LLM: XLA merges the three GEMMs anyway, so what goes is a slicing fusion per layer
    (-0.3 ms for the heads' 120 on an H100) and 2-4 program arguments per layer.
  - Scanned: every scan rolled, whatever model.scan_unroll says for training.
  - quantize "fp8": FP8 LLM GEMMs, with q/k/v and gate/up fused whether unrolled or not: XLA's
    dot merger otherwise joins GEMMs that share an input by concatenating their fp8 weights, which
    are program arguments, on every call (~8.9 GB per call at 7B). Fused at load, each column
    keeps its own scale, so the values are the separate projections'.
  """
  fp8 = check_quantize(quantize) == "fp8"
  return Layout(scan_layers=bool(config.model.scan_layers) and not program.unrolled,
                scan_unroll=False, fused_qkv=program.unrolled or fp8, fused_gate_up=fp8,
                llm_matmul="fp8" if fp8 else "", ddim_unroll=program.unrolled)


def fused_subtrees(config, layout: Layout) -> tuple[str, ...]:
  """The top-level param subtrees whose q / k / v projections a program of `layout` reads fused
  (quant.fuse_qkv's layout), so Policy fuses the trained params there."""
  if not layout.fused_qkv:
    return ()
  return HEAD_SUBTREES + ("vision",) + (("llm",) if llm_lib.fuses_qkv(config.model, layout) else ())


def _is_stack(k, v) -> bool:
  # stack.Stack's scanned body is named "layers"; a Stack module may itself be named
  # "layers" (the LLM's), in which case its body is one level further down.
  return k == "layers" and isinstance(v, Mapping) and "layers" not in v


def unstack_layers(params):
  """Scanned-layout params (each stack's `layers` subtree stacked on a leading axis) -> the
  unrolled layout (`layers_0`, `layers_1`, ...) that model.scan_layers=False builds."""
  if not isinstance(params, Mapping):
    return params
  out = {}
  for k, v in params.items():
    if _is_stack(k, v):
      depth = jax.tree.leaves(v)[0].shape[0]
      for i in range(depth):
        out[f"layers_{i}"] = jax.tree.map(lambda x, i=i: x[i], v)
    else:
      out[k] = unstack_layers(v)
  return out


def program_params(config, layout: Layout, params, param_dtype: str | None, put=lambda t: t):
  """Trained params -> what the inference program of `layout` takes: fp8 LLM layers quantized
  from the trained weights (layout.llm_matmul), cast to `param_dtype` (heads and router kept
  float32 unless they compute in it: fp32_subtrees), `put` (Policy: onto its device), q / k / v
  and gate / up fused where the program reads them fused, and stacked layers split into
  `layers_<i>` where it runs them unrolled. Pure jnp: also runs under jax.eval_shape
  (benchmarks/inference_aot.py)."""
  params = put(cast_params(quantize_params(config, params, layout), param_dtype,
                           fp32_subtrees(config, param_dtype)))
  fused = fused_subtrees(config, layout)  # separate q / k / v -> one projection per layer
  params = {k: quant.fuse_qkv(v) if k in fused else v for k, v in params.items()}
  if layout.fused_gate_up and "llm" in params:
    params["llm"] = quant.fuse_gate_up(params["llm"])
  if config.model.scan_layers and not layout.scan_layers:
    params = unstack_layers(params)
  return params


STAGES = ("dino", "vision", "llm", "act")


def split_stages(params) -> tuple[dict, dict, dict, dict]:
  """Model params -> the param subtrees of STAGES' programs: the DINOv2 tower; the SigLIP tower
  and the projector; the LLM and the router; the action heads (every other top-level subtree).
  Each leaf lands in exactly one."""
  if "vision" not in params or "dino" not in params["vision"]:
    raise ValueError(f"staged inference: params lack vision/dino (top-level keys {sorted(params)})")
  vis = dict(params["vision"])
  dino = {"vision": {"dino": vis.pop("dino")}}
  llm_keys = ("llm", "router")
  return (dino, {"vision": vis}, {k: params[k] for k in llm_keys if k in params},
          {k: v for k, v in params.items() if k not in llm_keys + ("vision",)})


# Leaves of at most this many elements (biases, norm scales, layer scales, fp8 column scales,
# the cognition token) are what a packed program (Program.packed) takes as one buffer per dtype.
PACK_MAX_SIZE = 1 << 16


@jax.tree_util.register_pytree_node_class
class PackedParams:
  """Params with their small leaves concatenated into one 1-D buffer per dtype.

  A jitted call costs host time per array argument (argument parsing, buffer preparation,
  input events; 0.52-0.55 us each on a CPU client, timed on a no-op over 2-1,455 leaves): for
  `bridge` the unrolled bf16 params are 1,098 arrays (q/k/v fused), 630 of them of at most
  PACK_MAX_SIZE elements (~2.5 MB in all). Packed, the program takes 470 arrays and slices the
  small leaves back out at static offsets. Each slice is read only by elementwise fusions (a
  bias add, a norm) or a GEMM epilogue's bias, never as a GEMM's matrix, so XLA fuses each
  slice into its reader instead of copying it. `unpack()` (inside the program) gives the
  original tree, leaf for leaf.
  """

  def __init__(self, big, buffers, treedef, layout):
    # big: the leaves passed as they are; buffers: {dtype name: 1-D array of the small ones}
    self.big, self.buffers = tuple(big), dict(buffers)
    # static: the tree, and per leaf ("big", index) or ("small", dtype name, offset, shape)
    self.treedef, self.layout = treedef, layout

  def tree_flatten(self):
    return (self.big, self.buffers), (self.treedef, self.layout)

  @classmethod
  def tree_unflatten(cls, aux, children):
    return cls(*children, *aux)

  def unpack(self):
    leaves = []
    for entry in self.layout:
      if entry[0] == "big":
        leaves.append(self.big[entry[1]])
      else:
        _, name, off, shape = entry
        leaves.append(jax.lax.slice_in_dim(self.buffers[name], off, off + math.prod(shape))
                      .reshape(shape))
    return jax.tree.unflatten(self.treedef, leaves)


def pack_params(params, max_size: int = PACK_MAX_SIZE) -> PackedParams:
  """params -> PackedParams: leaves of <= max_size elements concatenated per dtype (in tree
  order), the others passed as they are."""
  if isinstance(params, PackedParams):
    return params
  leaves, treedef = jax.tree.flatten(params)
  big, layout, groups, sizes = [], [], {}, {}
  for x in leaves:
    if x.size > max_size:
      layout.append(("big", len(big)))
      big.append(x)
      continue
    name = jnp.dtype(x.dtype).name
    layout.append(("small", name, sizes.get(name, 0), tuple(x.shape)))
    sizes[name] = sizes.get(name, 0) + int(x.size)
    groups.setdefault(name, []).append(jnp.ravel(x))
  buffers = {name: jnp.concatenate(parts) for name, parts in groups.items()}
  return PackedParams(big, buffers, treedef, tuple(layout))
