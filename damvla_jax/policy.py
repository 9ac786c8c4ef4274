"""DAM-VLA inference (SPEC §1.7): params + statistics + tokenizer -> un-normalised action chunks.

  images uint8[B, H, W, 3] --resize--> [B, S, S, 3] --vision, LLM--> f_rea, f_cog, f_cls, f_reg
    --router--> w --(only the routed head; lax.cond at batch 1)--> DDIM 10 steps with CFG 1.5
    --> a in [-1, 1]^{16x7} --gripper binarised (< 0.5 -> 0), arm dims un-normalised--> actions

Everything after tokenisation is one jitted function (`InferenceFn`), run on accelerators as
four programs back to back (`Program`, chosen per backend by `program_for`) and compiled once per
(batch size, input image shape, text width); the sampler is `damvla.predict` /
`damvla.sample_head`, not a copy. Tokenisation (strings) happens on the host, memoised per
instruction.

Three front ends share that function:
  * `Policy.act` / `Policy.act_batch`: numpy in, numpy out (serving, SimplerEnv, scripts);
  * `SimPolicy` (`make_sim_policy`): pure JAX `init(num_envs)` / `step(state, obs, key)` for
    the jitted MJX rollout (damvla_jax/sim/rollout.py's interface);
  * the adaptive action ensemble (CogACT), as pure functions `push_chunk` / `adaptive_ensemble`
    plus a small host-side `ActionEnsembler`.

This module imports neither damvla_jax.data nor the tokenizer / orbax at import time, so the
GPU benchmark image (no grain / tfds) can use it.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import threading
from typing import Any, Mapping, Sequence

import numpy as np

import jax
import jax.numpy as jnp
import flax.linen as nn

from damvla_jax import config as config_lib
from damvla_jax.model import damvla, llm as llm_lib, params as params_lib, quant, vision as vision_lib
from damvla_jax.model.layout import Layout

HEAD_NAMES = {0: damvla.ARM_HEAD, 1: damvla.GRIPPER_HEAD}
# Parameter subtrees kept in float32 when the rest is cast to bf16: the router (its fp32 logit
# is compared against the 0.5 threshold) and, unless they compute in that dtype anyway, the
# heads (see fp32_subtrees).
HEAD_SUBTREES = ("arm_head", "gripper_head", "action_head")
FP32_SUBTREES = HEAD_SUBTREES + ("router",)
# CogACT's ensemble window per dataset (SPEC §1.7), also in data.transforms' registry.
ENSEMBLE_HORIZON = {"bridge_dataset": 7, "bridge_orig": 7, "fractal20220817_data": 2, "fractal": 2,
                    "rt_1": 2}
DATASET_ALIASES = {"bridge_orig": "bridge_dataset", "fractal": "fractal20220817_data",
                   "rt_1": "fractal20220817_data"}


# ----------------------------------------------------------------------------------------
# Pure functions: preprocessing, post-processing, the ensemble.
# ----------------------------------------------------------------------------------------
def resize_images(images: jax.Array, size: int) -> jax.Array:
  """uint8[B, H, W, 3] -> uint8[B, size, size, 3], bicubic with antialias (SPEC §1.1 test-time
  resize). Identity when the images already have the model's size."""
  b, h, w, c = images.shape
  if (h, w) == (size, size):
    return images
  x = jax.image.resize(images.astype(jnp.float32), (b, size, size, c), method="cubic", antialias=True)
  return jnp.clip(jnp.round(x), 0, 255).astype(jnp.uint8)


def postprocess_actions(norm_actions: jax.Array, q01: jax.Array, q99: jax.Array,
                        identity: jax.Array | bool = False) -> jax.Array:
  """SPEC §1.7: gripper (last dim) binarised in normalised space (< 0.5 -> 0, else 1); the arm
  dims un-normalised `a = 0.5 (a + 1) (q99 - q01) + q01` (as data.transforms.unnormalize_actions).

  norm_actions float[..., A] in [-1, 1]; q01, q99 float[A] (only the first A-1 are used);
  identity: True for statistics marked "normalised" (the arm dims are already in action units).
  """
  a = jnp.asarray(norm_actions, jnp.float32)
  n_arm = a.shape[-1] - 1
  q01 = jnp.asarray(q01, jnp.float32)[:n_arm]
  q99 = jnp.asarray(q99, jnp.float32)[:n_arm]
  arm = a[..., :n_arm]
  arm = jnp.where(identity, arm, 0.5 * (arm + 1.0) * (q99 - q01) + q01)
  grip = jnp.where(a[..., n_arm:] < 0.5, 0.0, 1.0)
  return jnp.concatenate([arm, grip], axis=-1)


def push_chunk(history: jax.Array, chunk: jax.Array) -> jax.Array:
  """Ensemble history update: history float[..., K, H, A] (index 0 = newest) <- chunk [..., H, A]."""
  return jnp.concatenate([chunk[..., None, :, :], history[..., :-1, :, :]], axis=-3)


def adaptive_ensemble(history: jax.Array, num_valid: jax.Array | int, alpha: float) -> jax.Array:
  """CogACT's adaptive action ensemble (SPEC §1.7) -> the action to execute now, float[..., A].

  history float[..., K, H, A]: the last K chunks, index i = the chunk predicted i steps ago
  (K <= H); num_valid: how many of them exist (1..K). From chunk i take its entry i (its
  prediction for the current step) a_i; weights w_i = exp(alpha * cos(a_i, a_0)), normalised over
  the valid i; returns sum_i w_i a_i.
  """
  k, h = history.shape[-3], history.shape[-2]
  if k > h:
    raise ValueError(f"adaptive_ensemble: horizon K={k} exceeds the chunk length H={h}")
  i = jnp.arange(k)
  preds = history[..., i, i, :]                                   # [..., K, A]
  ref = preds[..., :1, :]
  cos = jnp.sum(preds * ref, -1) / (jnp.linalg.norm(preds, axis=-1) * jnp.linalg.norm(ref, axis=-1) + 1e-7)
  w = jnp.exp(alpha * cos) * (i < num_valid)
  w = w / jnp.sum(w, -1, keepdims=True)
  return jnp.sum(w[..., None] * preds, axis=-2)


def ensembled_action(history: jax.Array, num_valid: jax.Array | int, alpha: float) -> jax.Array:
  """The action to execute from un-normalised chunks: `adaptive_ensemble`, then the gripper
  (last dim) binarised again (< 0.5 -> 0, else 1), as SIMPLER's CogACT policy does. Averaging
  0/1 gripper commands of K chunks otherwise half-closes the fingers for several steps around
  every flip (the learned policy then lifts before it has a grip)."""
  a = adaptive_ensemble(history, num_valid, alpha)
  return jnp.concatenate([a[..., :-1], jnp.where(a[..., -1:] < 0.5, 0.0, 1.0)], axis=-1)


class ActionEnsembler:
  """Host-side state around `ensembled_action` (one robot): `__call__(chunk [H, A]) -> [A]`."""

  def __init__(self, horizon: int, alpha: float = 0.1):
    if horizon < 1:
      raise ValueError(f"ensemble horizon must be >= 1, got {horizon}")
    self.horizon, self.alpha = int(horizon), float(alpha)
    self.reset()

  def reset(self) -> None:
    self.history: np.ndarray | None = None
    self.count = 0

  def __call__(self, chunk: np.ndarray) -> np.ndarray:
    chunk = np.asarray(chunk, np.float32)
    if self.history is None:
      self.history = np.zeros((self.horizon,) + chunk.shape, np.float32)
    self.history = np.concatenate([chunk[None], self.history[:-1]], axis=0)
    self.count = min(self.count + 1, self.horizon)
    return np.asarray(_ensemble_jit(self.history, self.count, self.alpha))


@functools.partial(jax.jit, static_argnums=(2,))
def _ensemble_jit(history, count, alpha):
  return ensembled_action(history, count, alpha)


def fp32_subtrees(config, dtype: str | None) -> tuple[str, ...]:
  """The subtrees `cast_params(..., dtype)` keeps in float32 for this config. The router always.
  The heads only when their compute dtype (model.dtype) differs from `dtype`: a DiT with
  model.dtype bfloat16 casts every weight to bf16 where it uses it, so storing its weights in
  bf16 changes no output bit and halves the bytes its 10 DDIM steps read."""
  if dtype is not None and jnp.dtype(config.model.dtype) == jnp.dtype(dtype):
    return ("router",)
  return FP32_SUBTREES


_CASTABLE = tuple(jnp.dtype(d) for d in ("float64", "float32", "bfloat16", "float16"))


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


# ----------------------------------------------------------------------------------------
# Config, statistics, tokenizer resolution.
# ----------------------------------------------------------------------------------------
def as_config(config):
  """A ConfigDict from a ConfigDict or the dict in a checkpoint's assets/config.json (read by
  config.stored_config: fields this code removed are dropped, fields added since get defaults)."""
  import ml_collections
  if isinstance(config, ml_collections.ConfigDict):
    return config
  if isinstance(config, Mapping):
    return config_lib.stored_config(json.loads(json.dumps(dict(config))))
  raise TypeError(f"config must be a ConfigDict or a dict, got {type(config).__name__}")


def resolve_stats(stats: Mapping | None, unnorm_key: str | None, action_dim: int):
  """-> (dataset name or None, q01 float32[A], q99 float32[A], identity bool).

  `stats` is {dataset: {"action": {"q01", "q99", ...}, ...}} (what checkpoints save), or one
  dataset's {"action": ...}, or None (no statistics: actions stay in normalised units).
  """
  if stats is None:
    return None, -np.ones(action_dim, np.float32), np.ones(action_dim, np.float32), True
  stats = dict(stats)
  if "action" in stats:
    name, entry = unnorm_key, stats
  else:
    if not stats:
      raise ValueError("dataset statistics are empty; expected {dataset name: {'action': {...}}}")
    if unnorm_key is None:
      if len(stats) > 1:
        raise ValueError(f"the checkpoint has statistics for {sorted(stats)}; pass unnorm_key= "
                         f"(--unnorm-key) to pick the dataset whose actions to produce")
      unnorm_key = next(iter(stats))
    name = unnorm_key if unnorm_key in stats else DATASET_ALIASES.get(unnorm_key, unnorm_key)
    if name not in stats:
      raise KeyError(f"unnorm_key={unnorm_key!r}: no statistics for it; have {sorted(stats)}")
    entry = stats[name]
  try:
    a = entry["action"]
    q01 = np.asarray(a["q01"], np.float32).reshape(-1)
    q99 = np.asarray(a["q99"], np.float32).reshape(-1)
  except (KeyError, TypeError) as e:
    raise ValueError(f"statistics of {name!r}: expected 'action' with 'q01' and 'q99' ({e})") from None
  if q01.shape != (action_dim,) or q99.shape != (action_dim,):
    raise ValueError(f"statistics of {name!r}: q01/q99 have shapes {q01.shape}/{q99.shape}, "
                     f"expected ({action_dim},) (config.model.action_dim)")
  return name, q01, q99, bool(entry.get("normalised", False))


def load_tokenizer(tokenizer):
  """A damvla_jax.tokenizer.Tokenizer from a Tokenizer, model bytes, a path, or None."""
  if tokenizer is None:
    return None
  from damvla_jax import tokenizer as tok_lib
  if isinstance(tokenizer, tok_lib.Tokenizer):
    return tokenizer
  if isinstance(tokenizer, (bytes, bytearray)):
    return tok_lib.Tokenizer(bytes(tokenizer))
  if isinstance(tokenizer, (str, os.PathLike)):
    return tok_lib.Tokenizer.load(tokenizer)
  raise TypeError(f"tokenizer must be a Tokenizer, bytes or a path, got {type(tokenizer).__name__}")


def check_images(images: Any, *, batched: bool, where: str = "image") -> np.ndarray:
  """Host-side validation: uint8[H, W, 3] (or [B, H, W, 3] when batched). Raises ValueError."""
  if not isinstance(images, np.ndarray):
    raise ValueError(f"{where}: expected a numpy uint8 array, got {type(images).__name__}")
  want = 4 if batched else 3
  shape = "[B, H, W, 3]" if batched else "[H, W, 3]"
  if images.ndim != want or images.shape[-1] != 3:
    raise ValueError(f"{where}: expected shape {shape}, got {list(images.shape)}")
  if images.dtype != np.uint8:
    raise ValueError(f"{where}: expected dtype uint8, got {images.dtype}")
  if min(images.shape[-3:-1]) < 1 or (batched and images.shape[0] < 1):
    raise ValueError(f"{where}: empty image of shape {list(images.shape)}")
  return images


# ----------------------------------------------------------------------------------------
# The inference program: one path per backend, its layout derived from the trained config.
# ----------------------------------------------------------------------------------------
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


class InferenceFn:
  """preprocess -> vision -> LLM -> router -> routed head's DDIM with CFG -> un-normalise.

  One instance (and one jit cache) per config and layout, so Policies rebuilt around new params
  (in-loop validation, a reloaded checkpoint) reuse the compiled program; `trace_count` counts
  traces.
  """

  def __init__(self, config, layout: Layout, compiler_options: Mapping[str, Any] | None = None):
    self.config, self.layout = config, layout
    # XLA options of these programs alone (e.g. {"xla_gpu_command_buffer_update_mode": ...}):
    # per executable, unlike XLA_FLAGS, which must be set before the backend starts.
    self.compiler_options = dict(compiler_options or {})
    self.model = damvla.build_model(config, layout)
    self.image_size = int(config.model.image_size)
    self.trace_count = 0
    opts = self.compiler_options or None
    self.jitted = jax.jit(self.__call__, compiler_options=opts)
    self.router_jitted = jax.jit(self.router_weight, compiler_options=opts)
    self.staged_jitted = tuple(jax.jit(f, compiler_options=opts) for f in (
        self._stage_dino, self._stage_vision, self._stage_llm, self._stage_act))

  def model_params(self, params):
    """The params as the model reads them (inside the program: packed small leaves sliced out
    of their buffers)."""
    return params.unpack() if isinstance(params, PackedParams) else params

  def router_weight(self, params, images, tokens, token_mask):
    """sigmoid(router logit) float32[B], no action head (and, with dual latents, no LLM layer
    past the one f_rea is read from)."""
    lat = self.model.apply({"params": self.model_params(params)},
                           resize_images(images, self.image_size), tokens, token_mask,
                           method=damvla.DAMVLA.encode)
    return jax.nn.sigmoid(lat["router_logit"].astype(jnp.float32)).reshape(images.shape[0])

  def __call__(self, params, images, tokens, token_mask, keys, q01, q99, identity):
    """images uint8[B, H, W, 3]; tokens int32[B, L]; token_mask bool[B, L]; keys: PRNG keys [B]
    (typed keys, or their raw uint32[B, 2] key data, which the host can make without JAX ops).

    Returns dict(actions float32[B, H, A] un-normalised, normalized_actions [B, H, A] in [-1, 1],
    router_weight float32[B], head int32[B] (0 arm, 1 gripper)). At B = 1 damvla.predict's
    lax.cond runs only the routed head; at B > 1 the heads' part is vmapped over examples so
    each draws its noise from its own key (batched == single) and takes its own routed head's
    output.
    """
    params = self.model_params(params)
    lat = self.model.apply({"params": params}, resize_images(images, self.image_size), tokens,
                           token_mask, method=damvla.DAMVLA.encode)
    return self._act(params, lat, keys, q01, q99, identity)

  def _act(self, params, lat, keys, q01, q99, identity):
    """The route, the routed head's DDIM loop and un-normalisation, from `encode`'s latents."""
    self.trace_count += 1  # Python side effect: runs once per trace, never per call
    if not jnp.issubdtype(keys.dtype, jax.dtypes.prng_key):
      keys = jax.random.wrap_key_data(keys)
    run = lambda l, k: damvla.predict_from_latents(self.model, params, l, k, self.config)
    if keys.shape[0] == 1:
      out = run(lat, keys[0])
    else:  # vmapped: a cond over examples runs both heads
      one = lambda l, k: jax.tree.map(lambda v: v[0], run(jax.tree.map(lambda v: v[None], l), k))
      out = jax.vmap(one)(lat, keys)
    return dict(actions=postprocess_actions(out["actions"], q01, q99, identity),
                normalized_actions=out["actions"], router_weight=out["router_weight"], head=out["head"])

  # -- Program.staged: the same path as four programs, dispatched back to back ---------------
  # The host prepares each program's arguments (per array, before its launch) while the
  # device still runs the previous program, so only the first program's preparation is not
  # hidden: STAGES' first holds the DINOv2 tower alone (327 of `bridge`'s 1,098 unrolled
  # arrays, 96 packed). The cut points are the towers' outputs and the latents.
  def _stage_dino(self, params, images):
    x = resize_images(images, self.image_size)
    p = self.model_params(params)["vision"]["dino"]
    return x, vision_lib.dino_features(self.config.model, p, x, self.layout)

  def _stage_vision(self, params, x, dino):
    return self.model.apply({"params": self.model_params(params)}, x, dino, method=damvla.DAMVLA.see)

  def _stage_llm(self, params, vis, tokens, token_mask):
    return self.model.apply({"params": self.model_params(params)}, None, tokens, token_mask, vis,
                            method=damvla.DAMVLA.encode)

  def _stage_act(self, params, lat, keys, q01, q99, identity):
    return self._act(self.model_params(params), lat, keys, q01, q99, identity)

  def staged_call(self, stage_params, images, tokens, token_mask, keys, q01, q99, identity):
    """`__call__` as four jitted programs; stage_params: `split_stages`' tuple (each optionally
    packed). The same outputs; nothing waits on the device until the caller reads them."""
    p_dino, p_vision, p_llm, p_act = stage_params
    dino_fn, vision_fn, llm_fn, act_fn = self.staged_jitted
    x, dino = dino_fn(p_dino, images)
    vis = vision_fn(p_vision, x, dino)
    lat = llm_fn(p_llm, vis, tokens, token_mask)
    return act_fn(p_act, lat, keys, q01, q99, identity)


STAGES = ("dino", "vision", "llm", "act")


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


_FNS: dict[str, InferenceFn] = {}
_FNS_LOCK = threading.Lock()


def inference_fn(config, layout: Layout,
                 compiler_options: Mapping[str, Any] | None = None) -> InferenceFn:
  """The InferenceFn of this config and layout, cached by what inference reads (the model and
  the ablations that change it, the layout and the XLA compiler options), so training variants
  that differ only in losses share it."""
  ab = config.ablation
  key = json.dumps({"model": config.model.to_dict(), "vt": ab.vt, "dam": ab.dam, "dl": ab.dl,
                    "layout": dataclasses.asdict(layout), "xla": dict(compiler_options or {})},
                   sort_keys=True, default=str)
  with _FNS_LOCK:
    if key not in _FNS:
      _FNS[key] = InferenceFn(config, layout, compiler_options)
    return _FNS[key]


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


# Leaves of at most this many elements (biases, norm scales, layer scales, fp8 column scales,
# the cognition token) are what a packed program (Program.packed) takes as one buffer per dtype.
PACK_MAX_SIZE = 1 << 16


@jax.tree_util.register_pytree_node_class
class PackedParams:
  """Params with their small leaves concatenated into one 1-D buffer per dtype.

  A jitted call costs host time per array argument (argument parsing, buffer preparation,
  input events; 0.52-0.55 us each on a CPU client, benchmarks/dispatch_overhead.py): for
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


# ----------------------------------------------------------------------------------------
# The policy.
# ----------------------------------------------------------------------------------------
class Policy:
  """DAM-VLA policy: `act(image, instruction)` -> un-normalised 16-step chunk (SPEC §1.7).

  Args:
    config: ConfigDict (or a checkpoint's config dict).
    params: the model params (in memory; fp32 or bf16 leaves, on device or host).
    stats: dataset statistics as checkpoints save them ({dataset: {"action": {...}}}) or None.
    tokenizer: Tokenizer / SentencePiece bytes / path; needed for string instructions.
    unnorm_key: which dataset's statistics to un-normalise with (required if several).
    param_dtype: e.g. "bfloat16" to cast the params (the router stays fp32, and the heads too
      unless they compute in that dtype: fp32_subtrees).
    ensemble_horizon: K of the adaptive ensemble in `act` (None = off; "auto" = the dataset's:
      7 Bridge, 2 Fractal); ensemble_alpha: its alpha (0.1).
    seed: base of the diffusion noise (call i draws its B keys from numpy's rng((seed, i))).
    device: where the params live and the program runs (default: the first local device).
    compiler_options: XLA debug options for the inference programs only, e.g.
      {"xla_gpu_command_buffer_update_mode": ...} (docs/inference.md); a bad name or value
      fails at the first call, naming the option.
    quantize: None, or "fp8": the LLM's projections as FP8 GEMMs on float8 weights quantized
      from the trained ones at load (per-column scales; activations per token). Opt-in: its
      effect on task success is unmeasured (docs/inference.md).

  The program is the device's backend's one path (program_for: on accelerators unrolled,
  staged and packed; on CPU, or for an LLM narrower than 1024, the scanned program), laid out as inference_layout derives it from
  the trained config. Each call's text field is cut (or padded) to the width that makes the
  LLM's sequence the next multiple of 16 holding the batch's longest prompt (text_width).
  """

  def __init__(self, config, params, stats: Mapping | None = None, tokenizer=None, *,
               unnorm_key: str | None = None, param_dtype: str | None = None,
               quantize: str | None = None, ensemble_horizon: int | str | None = None,
               ensemble_alpha: float = 0.1, seed: int = 0, device: jax.Device | None = None,
               compiler_options: Mapping[str, Any] | None = None):
    self.config = as_config(config)
    m = self.config.model
    self.image_size, self.horizon, self.action_dim = int(m.image_size), int(m.horizon), int(m.action_dim)
    self.max_text_len = int(self.config.data.max_text_len)
    # LLM positions besides the text field: BOS's slot is the field's first, then the vision
    # tokens, then <rea> and <cog> (llm.multimodal_sequence)
    self._llm_extra = (self.image_size // int(m.dino.patch_size)) ** 2 + 2
    self.device = device or jax.local_devices()[0]
    self.program = program_for(self.device.platform, int(m.llm.width))
    self.quantize = check_quantize(quantize)
    self._fn = inference_fn(self.config, inference_layout(self.config, self.program, self.quantize),
                            compiler_options)
    self.model = self._fn.model
    # One canonical placement, so every Policy of a config hits the same compiled program.
    params = program_params(
        self.config, self._fn.layout, nn.meta.unbox(params), param_dtype,
        put=lambda t: jax.device_put(t, jax.sharding.SingleDeviceSharding(self.device)))
    # What the program(s) take: the params tree, or staged one subtree per program (the same
    # device arrays), each packed on its own when packed.
    pack = pack_params if self.program.packed else (lambda t: t)
    self.params = pack(params)
    self.program_params = (tuple(pack(t) for t in split_stages(params)) if self.program.staged
                           else self.params)
    self.statistics = None if stats is None else dict(stats)
    self.unnorm_key, q01, q99, identity = resolve_stats(stats, unnorm_key, self.action_dim)
    self.q01, self.q99 = jnp.asarray(q01), jnp.asarray(q99)
    self.identity = jnp.asarray(identity)
    self.tokenizer = load_tokenizer(tokenizer)
    self._token_cache: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    self.seed = int(seed)
    self._key_shape = tuple(jax.random.key_data(jax.random.key(0)).shape)
    self._calls = 0
    self._lock = threading.Lock()
    self._infer = self._fn.staged_call if self.program.staged else self._fn.jitted
    if ensemble_horizon == "auto":
      ensemble_horizon = ENSEMBLE_HORIZON.get(self.unnorm_key or "", 7)
    self.ensemble_alpha = float(ensemble_alpha)
    self.ensembler = None if ensemble_horizon is None else ActionEnsembler(int(ensemble_horizon),
                                                                           ensemble_alpha)

  # -- construction ---------------------------------------------------------------------
  @classmethod
  def from_params(cls, config, params, stats: Mapping | None = None, tokenizer=None, **kwargs) -> "Policy":
    """In-memory params (in-loop validation: no checkpoint round trip)."""
    return cls(config, params, stats, tokenizer, **kwargs)

  @classmethod
  def from_checkpoint(cls, path: str, *, step: int | None = None, tokenizer=None,
                      param_dtype: str | None = None, overrides: Sequence[str] = (),
                      **kwargs) -> "Policy":
    """Loads the `params` and `assets` items of a training checkpoint (never the optimizer).

    path: WORKDIR, WORKDIR/checkpoints or WORKDIR/checkpoints/<step>. `tokenizer` overrides
    the checkpoint's (synthetic-data checkpoints carry none). With param_dtype the params are
    restored directly in that dtype (no fp32 copy on device). `overrides` change the
    checkpoint's config for inference, e.g. ["--config.model.attention=xla"]; kwargs go to
    Policy (quantize="fp8", unnorm_key, ensemble_horizon, ...). A config.json written before
    fields were removed loads without them (config.stored_config).
    """
    from damvla_jax import checkpoints as ckpt_lib
    assets = ckpt_lib.load_assets(path, step=step)
    config = as_config(assets["config"])
    if overrides:
      config = config_lib.apply_overrides(config, list(overrides))
    abstract = cast_params(params_lib.abstract_params(config), param_dtype,
                           fp32_subtrees(config, param_dtype))
    dev = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
    abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=dev), abstract)
    try:
      params = ckpt_lib.load_inference_params(path, step=assets["step"], abstract_params=abstract)
    except (ValueError, KeyError) as e:
      raise ValueError(f"{path}: the params do not match the model its config.json describes "
                       f"(config {config.name!r}): {e}") from e
    tok = tokenizer if tokenizer is not None else assets["tokenizer"]
    policy = cls(config, params, assets["dataset_statistics"], tok, param_dtype=param_dtype, **kwargs)
    policy.checkpoint_step = assets["step"]
    return policy

  # -- the jitted path ------------------------------------------------------------------
  @property
  def trace_count(self) -> int:
    """How many times the inference function of this config was traced (= compiled)."""
    return self._fn.trace_count

  def router_weight(self, images, tokens, token_mask) -> jax.Array:
    """sigmoid(router logit) float32[B] of images uint8[B, H, W, 3] and token ids (no action
    head), jitted once per config and batch size. The program runs the vision towers and the
    LLM only up to the layer the router reads (f_rea, llm.reasoning_layer): XLA drops the rest,
    so it costs far less than a whole VLM forward. The text field is trimmed as in act_tokens."""
    tokens, token_mask = self.trim_tokens(tokens, token_mask)
    return self._fn.router_jitted(self.params, images, tokens.astype(np.int32), token_mask)

  def infer(self, params, images, tokens, token_mask, keys, q01, q99, identity):
    """The whole inference path, pure (see `InferenceFn.__call__`); for use inside other jits."""
    return self._fn(params, images, tokens, token_mask, keys, q01, q99, identity)

  def next_keys(self, batch_size: int) -> np.ndarray:
    """Raw key data uint32[B, 2] for the next call, drawn on the host (no JAX dispatch) from
    numpy's generator seeded with (seed, call index)."""
    with self._lock:
      i = self._calls
      self._calls += 1
    rng = np.random.default_rng((self.seed, i))
    return rng.integers(0, 2**32, (batch_size,) + self._key_shape, dtype=np.uint32)

  def tokenize(self, instructions: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
    """-> (int32[B, L], bool[B, L]), memoised per instruction."""
    if self.tokenizer is None:
      raise ValueError("this policy has no tokenizer (the checkpoint carries none: pass "
                       "tokenizer= a SentencePiece model, or call act_tokens with token ids)")
    toks, masks = [], []
    for text in instructions:
      if not isinstance(text, str):
        raise ValueError(f"instruction: expected a string, got {type(text).__name__}")
      if text not in self._token_cache:
        t, m = self.tokenizer.tokenize_batch([text], self.max_text_len)
        self._token_cache[text] = (t[0], m[0])
      t, m = self._token_cache[text]
      toks.append(t)
      masks.append(m)
    return np.stack(toks), np.stack(masks)

  def act_tokens(self, images: np.ndarray, tokens: np.ndarray, token_mask: np.ndarray,
                 keys: jax.Array | None = None) -> dict[str, np.ndarray]:
    """Batched inference from token ids: images uint8[B, H, W, 3] -> dict of numpy arrays
    (actions float32[B, H, A], normalized_actions, router_weight float32[B], head int32[B]).
    keys: PRNG keys [B], one per example (example i's noise depends on keys[i] only)."""
    images = check_images(images, batched=True, where="images")
    b = images.shape[0]
    tokens, token_mask = np.asarray(tokens), np.asarray(token_mask)
    if tokens.shape != (b, self.max_text_len) or token_mask.shape != tokens.shape:
      raise ValueError(f"tokens/token_mask: expected shape [{b}, {self.max_text_len}], got "
                       f"{list(tokens.shape)} / {list(token_mask.shape)}")
    keys = self.next_keys(b) if keys is None else keys
    if jnp.issubdtype(keys.dtype, jax.dtypes.prng_key):
      keys = jax.random.key_data(keys)  # one program for host-drawn and given keys
    tokens, token_mask = self.trim_tokens(tokens, token_mask)
    out = self._infer(self.program_params, images, tokens.astype(np.int32), token_mask.astype(bool),
                      keys, self.q01, self.q99, self.identity)
    return jax.tree.map(np.asarray, jax.device_get(out))

  def text_width(self, longest: int) -> int:
    """The text field's width for a batch whose longest prompt holds `longest` tokens (BOS
    included): the smallest width >= longest that makes the LLM's sequence (vision tokens, the
    field, <rea> and <cog>) a multiple of 16. For `bridge` (256 vision tokens) that is 14, 30,
    46 or 62 tokens: 272, 288, 304 or 320 positions, against 306 for the full 48-token field.
    Shorter GEMMs, and GEMM rows FP8 kernels take without padding (a 46-token field, 304
    positions, was part of the fastest 7B setting measured)."""
    return -(-(self._llm_extra + longest) // 16) * 16 - self._llm_extra

  @property
  def text_widths(self) -> dict[int, int]:
    """{width: the longest prompt it holds} for every width a call can run at (one program
    each: serve --warmup compiles them all)."""
    out: dict[int, int] = {}
    for n in range(1, self.max_text_len + 1):
      out[self.text_width(n)] = n
    return out

  def trim_tokens(self, tokens: np.ndarray, token_mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The text field cut (or padded with masked zeros) to text_width of the batch's longest
    prompt. The padding sits after the latents and attention is causal, so the chunks are those
    of any wider field; the LLM skips the padded positions. token_mask must be right padded."""
    tokens, mask = np.asarray(tokens), np.asarray(token_mask, bool)
    longest = int(mask.sum(axis=1).max()) if mask.size else 1
    width = self.text_width(max(longest, 1))
    if mask[:, width:].any() or (mask[:, 1:] & ~mask[:, :-1]).any():
      raise ValueError("token_mask: expected right padding (True then False per row), got a "
                       "True after a False")
    if width <= tokens.shape[1]:
      return tokens[:, :width], mask[:, :width]
    pad = ((0, 0), (0, width - tokens.shape[1]))
    return np.pad(tokens, pad), np.pad(mask, pad)

  def head_name(self, index: int) -> str:
    return HEAD_NAMES[int(index)] if self.config.ablation.dam else damvla.SINGLE_HEAD

  def act_batch(self, images: np.ndarray, instructions: Sequence[str],
                keys: jax.Array | None = None) -> dict[str, Any]:
    """images uint8[B, H, W, 3], B instructions -> dict(actions float32[B, 16, 7],
    router_weight float32[B], head list[str]). No ensemble (it is per robot: see `act`)."""
    images = check_images(images, batched=True, where="images")
    if isinstance(instructions, str) or len(instructions) != images.shape[0]:
      raise ValueError(f"instructions: expected a list of {images.shape[0]} strings (one per image)")
    tokens, mask = self.tokenize(instructions)
    out = self.act_tokens(images, tokens, mask, keys)
    return dict(actions=out["actions"], normalized_actions=out["normalized_actions"],
                router_weight=out["router_weight"], head=[self.head_name(h) for h in out["head"]])

  def act(self, image: np.ndarray, instruction: str, key: jax.Array | None = None) -> dict[str, Any]:
    """image uint8[H, W, 3] -> dict(actions float32[16, 7], router_weight float, head "arm" |
    "gripper", action float32[7]: the step to execute now (the ensembled one when the ensemble is
    on, else actions[0]))."""
    image = check_images(image, batched=False)
    out = self.act_batch(image[None], [instruction], None if key is None else key[None])
    chunk = out["actions"][0]
    action = self.ensembler(chunk) if self.ensembler is not None else chunk[0]
    return dict(actions=chunk, normalized_actions=out["normalized_actions"][0],
                router_weight=float(out["router_weight"][0]), head=out["head"][0],
                action=np.asarray(action, np.float32))

  def reset(self) -> None:
    """Start of an episode: clears the ensemble history."""
    if self.ensembler is not None:
      self.ensembler.reset()

  def set_unnorm_key(self, unnorm_key: str) -> None:
    """Un-normalise with another dataset's statistics (q01/q99 are program inputs: no recompile)."""
    self.unnorm_key, q01, q99, identity = resolve_stats(self.statistics, unnorm_key, self.action_dim)
    self.q01, self.q99, self.identity = jnp.asarray(q01), jnp.asarray(q99), jnp.asarray(identity)

  # -- the MJX rollout interface (damvla_jax.evaluate wraps a Policy with this) ----------
  def sim_policy(self) -> "SimPolicy":
    """make_sim_policy(self) with the sim's task instructions, built once."""
    if getattr(self, "_sim", None) is None:
      self._sim = make_sim_policy(self)
    return self._sim

  def metadata(self) -> dict[str, Any]:
    """What a client needs to know (the server's handshake)."""
    return dict(config=str(self.config.name), image_size=self.image_size, horizon=self.horizon,
                action_dim=self.action_dim, unnorm_key=self.unnorm_key,
                heads=list(damvla.head_names(self.config.ablation)),
                has_tokenizer=self.tokenizer is not None, max_text_len=self.max_text_len,
                text_widths=sorted(self.text_widths), program=dataclasses.asdict(self.program),
                quantize=self.quantize, checkpoint_step=getattr(self, "checkpoint_step", None))


def init_params(config, key: jax.Array, *, param_dtype: str | None = None, device=None):
  """Random params for a Policy (a random-weight server, benchmarks): model.params.init_params,
  cast to `param_dtype` inside the same program (cast_params, keeping fp32_subtrees)."""
  keep = fp32_subtrees(config, param_dtype)
  return params_lib.init_params(config, key, device=device,
                                transform=lambda p: cast_params(p, param_dtype, keep))


# ----------------------------------------------------------------------------------------
# The MJX rollout's policy interface (damvla_jax/sim/rollout.py).
# ----------------------------------------------------------------------------------------
@jax.tree_util.register_pytree_node_class
class SimPolicy:
  """Pure-JAX policy for the MJX rollout: `init(num_envs)`, `step(state, obs, key)`.

  Reads only obs["image"] uint8[N, S, S, 3] and obs["task_id"] int32[N] (the instruction is
  `instructions[task_id]`, tokenised once on the host) and obs["step"]. Every `replan_every`
  steps it predicts a chunk for all envs; with `ensemble_horizon` K (replan_every must be 1)
  the executed action is CogACT's adaptive ensemble of the last K chunks, else entry
  (step % replan_every) of the latest chunk.

  A pytree: the params, statistics and instruction tokens are its leaves, the inference
  function and the settings its static part, so the rollout's jitted policy step takes the
  params as an argument and a new checkpoint of the same model reuses the compiled program.
  """

  def __init__(self, fn: InferenceFn, arrays: dict, *, horizon: int, action_dim: int,
               ensemble_horizon: int | None = None, ensemble_alpha: float = 0.1, replan_every: int = 1):
    if ensemble_horizon is not None and replan_every != 1:
      raise ValueError("the adaptive ensemble needs a new chunk every step: replan_every=1")
    if not 1 <= replan_every <= horizon:
      raise ValueError(f"replan_every={replan_every} must be in 1..{horizon}")
    self.fn = fn
    self.arrays = arrays  # params, q01, q99, identity, tokens, token_mask
    self.horizon, self.action_dim = int(horizon), int(action_dim)
    self.ensemble_horizon = None if ensemble_horizon is None else int(ensemble_horizon)
    self.ensemble_alpha = float(ensemble_alpha)
    self.replan_every = int(replan_every)

  def _static(self):
    return (self.fn, self.horizon, self.action_dim, self.ensemble_horizon, self.ensemble_alpha,
            self.replan_every)

  def tree_flatten(self):
    return (self.arrays,), self._static()

  @classmethod
  def tree_unflatten(cls, static, children):
    fn, horizon, action_dim, k, alpha, replan = static
    return cls(fn, children[0], horizon=horizon, action_dim=action_dim, ensemble_horizon=k,
               ensemble_alpha=alpha, replan_every=replan)

  def init(self, num_envs: int) -> dict[str, jax.Array]:
    k = self.ensemble_horizon or 1
    return dict(history=jnp.zeros((num_envs, k, self.horizon, self.action_dim), jnp.float32),
                count=jnp.zeros((), jnp.int32))

  def _predict(self, obs, key):
    a = self.arrays
    tid = obs["task_id"]
    keys = jax.random.split(key, tid.shape[0])
    out = self.fn(a["params"], obs["image"], a["tokens"][tid], a["token_mask"][tid], keys, a["q01"],
                  a["q99"], a["identity"])
    return out["actions"]

  def step(self, state: dict, obs: dict, key: jax.Array) -> tuple[dict, jax.Array]:
    if self.ensemble_horizon is not None:
      history = push_chunk(state["history"], self._predict(obs, key))
      count = jnp.minimum(state["count"] + 1, self.ensemble_horizon)
      action = ensembled_action(history, count, self.ensemble_alpha)
      return dict(history=history, count=count), action
    t = jnp.asarray(obs["step"], jnp.int32)
    j = t % self.replan_every
    chunk = jax.lax.cond(j == 0, lambda: self._predict(obs, key), lambda: state["history"][:, 0])
    action = chunk[:, j]
    return dict(history=chunk[:, None], count=state["count"] + 1), action


def make_sim_policy(policy: Policy, instructions: Sequence[str] | None = None, *,
                    ensemble_horizon: int | str | None = "auto", ensemble_alpha: float = 0.1,
                    replan_every: int = 1) -> SimPolicy:
  """The MJX rollout policy; instructions default to damvla_jax.sim.tasks.INSTRUCTIONS (task ids
  index them). ensemble_horizon "auto" = 7 (the WidowX/Bridge value; 2 for Fractal stats)."""
  if instructions is None:
    from damvla_jax.sim import tasks as sim_tasks
    instructions = sim_tasks.INSTRUCTIONS
  if ensemble_horizon == "auto":
    ensemble_horizon = ENSEMBLE_HORIZON.get(policy.unnorm_key or "", 7) if replan_every == 1 else None
  tokens, mask = policy.trim_tokens(*policy.tokenize(tuple(instructions)))
  arrays = dict(params=policy.params, q01=policy.q01, q99=policy.q99, identity=policy.identity,
                tokens=jnp.asarray(tokens), token_mask=jnp.asarray(mask))
  return SimPolicy(policy._fn, arrays, horizon=policy.horizon, action_dim=policy.action_dim,
                   ensemble_horizon=ensemble_horizon, ensemble_alpha=ensemble_alpha,
                   replan_every=replan_every)
