"""The Policy front end: `act(image, instruction)` -> an un-normalised action chunk (SPEC §1.7).

  images uint8[B, H, W, 3] --resize--> [B, S, S, 3] --vision, LLM--> f_rea, f_cog, f_cls, f_reg
    --router--> w --(each example only its routed head: a lax.cond at batch 1, the batch
    sorted into one static-size group per head above it)--> DDIM 10 steps with CFG 1.5
    --> a in [-1, 1]^{16x7} --gripper binarised (< 0.5 -> 0), arm dims un-normalised--> actions

A Policy holds the params converted to its program's layout (layout.program_params), the
dataset statistics and the tokenizer. Tokenisation (strings) runs on the host, memoised per
instruction; everything after it is one InferenceFn (program.py). `make_sim_policy` wraps a
Policy for the jitted MJX rollout (actions.SimPolicy); `init_params` makes random params for one.

Nothing here imports grain, tfds, the tokenizer or orbax at import time, so the GPU benchmark
image can use it.
"""

from __future__ import annotations

import dataclasses
import json
import os
import threading
from typing import Any, Mapping, Sequence

import numpy as np

import jax
import jax.numpy as jnp
import flax.linen as nn

from damvla_jax import config as config_lib
from damvla_jax import lora as lora_lib
from damvla_jax.lru import LRUCache
from damvla_jax.inference.actions import (ActionEnsembler, SimPolicy, ensemble_horizon_for,
                                          resolve_stats)
from damvla_jax.inference.layout import (cast_params, check_quantize, fp32_subtrees,
                                         inference_layout, pack_params, program_for,
                                         program_params, split_stages)
from damvla_jax.inference.program import inference_fn
from damvla_jax.model import damvla, params as params_lib

HEAD_NAMES = {0: damvla.ARM_HEAD, 1: damvla.GRIPPER_HEAD}


def as_config(config):
  """A ConfigDict from a ConfigDict or the dict in a checkpoint's assets/config.json (read by
  config.stored_config: fields this code removed are dropped, fields added since get defaults)."""
  import ml_collections
  if isinstance(config, ml_collections.ConfigDict):
    return config
  if isinstance(config, Mapping):
    return config_lib.stored_config(json.loads(json.dumps(dict(config))))
  raise TypeError(f"config must be a ConfigDict or a dict, got {type(config).__name__}")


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
    self._token_cache = LRUCache(4096)  # instruction -> (tokens, mask), the most recent ones
    self.seed = int(seed)
    self._key_shape = tuple(jax.random.key_data(jax.random.key(0)).shape)
    self._calls = 0
    self._lock = threading.Lock()
    self._infer = self._fn.staged_call if self.program.staged else self._fn.jitted
    if ensemble_horizon == "auto":
      ensemble_horizon = ensemble_horizon_for(self.unnorm_key)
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
                      replica: int | None = None, **kwargs) -> "Policy":
    """Loads the `params` and `assets` items of a training checkpoint (never the optimizer).

    path: WORKDIR, WORKDIR/checkpoints or WORKDIR/checkpoints/<step>. `tokenizer` overrides
    the checkpoint's (synthetic-data checkpoints carry none). With param_dtype the params are
    restored directly in that dtype (no fp32 copy on device). `overrides` change the
    checkpoint's config for inference, e.g. ["--config.model.attention=xla"]; kwargs go to
    Policy (quantize="fp8", unnorm_key, ensemble_horizon, ...). A config.json written before
    fields were removed loads without them (config.stored_config). `replica` picks one run
    of a checkpoint that trained several side by side (config.replicas; default 0). A LoRA
    run's checkpoint (config.lora.rank > 0) loads its adapters merged into the base its
    config.init_from names (lora.load_merged); a merged one (lora.write_merged) loads as any.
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
      if lora_lib.uses_lora(config):  # adapters + what trained in full, merged with the base
        params = lora_lib.load_merged(path, config, step=assets["step"])
      else:
        params = ckpt_lib.load_inference_params(path, step=assets["step"], abstract_params=abstract,
                                                replica=replica)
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
    """-> (int32[B, L], bool[B, L]), memoised per instruction (the 4096 most recent)."""
    if self.tokenizer is None:
      raise ValueError("this policy has no tokenizer (the checkpoint carries none: pass "
                       "tokenizer= a SentencePiece model, or call act_tokens with token ids)")
    toks, masks = [], []
    for text in instructions:
      if not isinstance(text, str):
        raise ValueError(f"instruction: expected a string, got {type(text).__name__}")
      entry = self._token_cache.get(text)
      if entry is None:
        t, m = self.tokenizer.tokenize_batch([text], self.max_text_len)
        entry = self._token_cache[text] = (t[0], m[0])
      t, m = entry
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
    each: the server compiles them all before it listens)."""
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


def make_sim_policy(policy: Policy, instructions: Sequence[str] | None = None, *,
                    ensemble_horizon: int | str | None = "auto", ensemble_alpha: float = 0.1,
                    replan_every: int = 1) -> SimPolicy:
  """The MJX rollout policy; instructions default to damvla_jax.sim.tasks.INSTRUCTIONS (task ids
  index them). ensemble_horizon "auto" = 7 (the WidowX/Bridge value; 2 for Fractal stats)."""
  if instructions is None:
    from damvla_jax.sim import tasks as sim_tasks
    instructions = sim_tasks.INSTRUCTIONS
  if ensemble_horizon == "auto":
    ensemble_horizon = ensemble_horizon_for(policy.unnorm_key) if replan_every == 1 else None
  tokens, mask = policy.trim_tokens(*policy.tokenize(tuple(instructions)))
  arrays = dict(params=policy.params, q01=policy.q01, q99=policy.q99, identity=policy.identity,
                tokens=jnp.asarray(tokens), token_mask=jnp.asarray(mask))
  return SimPolicy(policy._fn, arrays, horizon=policy.horizon, action_dim=policy.action_dim,
                   ensemble_horizon=ensemble_horizon, ensemble_alpha=ensemble_alpha,
                   replan_every=replan_every)
