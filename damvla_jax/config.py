"""Configs: Python files in `configs/` picked by name, with typed command-line overrides.

`load_config("debug", ["--config.batch_size=8"])` imports `configs/debug.py`, calls its
`get_config()` and applies the overrides. Configs are locked `ml_collections.ConfigDict`s,
so a typo in an override is an error that names the key.

This module is the ground floor: it imports nothing of ours, and `configs/*.py` import
only this module (for `base_config()` and the size presets).
"""

from __future__ import annotations

import ast
import difflib
import importlib
import importlib.util
import math
import os
import re
import sys
from typing import Any, Mapping, Sequence

import ml_collections

ConfigDict = ml_collections.ConfigDict

CONFIGS_DIR = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "configs")


# ----------------------------------------------------------------------------------------
# Size presets (SPEC §1.1, §1.2, §1.4).
# ----------------------------------------------------------------------------------------
def vit_dinov2_reg(size: str = "L") -> dict:
  """DINOv2-with-registers ViT/14: CLS + 4 registers, LayerScale, exact GELU."""
  width, depth, heads = {"S": (384, 12, 6), "B": (768, 12, 12), "L": (1024, 24, 16),
                         "g": (1536, 40, 24)}[size]
  return dict(width=width, depth=depth, heads=heads, mlp_dim=4 * width, patch_size=14,
              cls_token=True, num_registers=4, layerscale=True, act="gelu", norm_eps=1e-6,
              mean=(0.485, 0.456, 0.406), std=(0.229, 0.224, 0.225))


def vit_siglip(size: str = "So400m") -> dict:
  """SigLIP ViT/14: no CLS token, tanh-GELU, MAP head unused."""
  width, depth, heads, mlp = {"B": (768, 12, 12, 3072), "L": (1024, 24, 16, 4096),
                              "So400m": (1152, 27, 16, 4304)}[size]
  return dict(width=width, depth=depth, heads=heads, mlp_dim=mlp, patch_size=14,
              cls_token=False, num_registers=0, layerscale=False, act="gelu_tanh",
              norm_eps=1e-6, mean=(0.5, 0.5, 0.5), std=(0.5, 0.5, 0.5))


def llama(size: str = "7B") -> dict:
  """LLaMA-2 decoder sizes (vocab padded to 32064 for <PAD>).

  prune_last_layer: the last decoder layer computes only the two rows the latents read (f_rea's
  and f_cog's) past its keys and values. Same latents; 7.2% fewer train-step FLOPs at 8 layers.
  A scanned stack runs the first depth - 1 layers as a scan and that layer apart
  (layers.Stack._scan_then_row_tail)."""
  width, depth, heads, kv_heads, mlp = {
      "7B": (4096, 32, 32, 32, 11008),
      "13B": (5120, 40, 40, 40, 13824),
      "1B": (2048, 16, 16, 16, 5632),  # TinyLlama-like width, MHA
  }[size]
  return dict(vocab_size=32064, width=width, depth=depth, heads=heads, kv_heads=kv_heads,
              mlp_dim=mlp, rope_theta=10000.0, norm_eps=1e-5, reasoning_layer=2,
              prune_last_layer=True)


def dit(size: str = "B") -> dict:
  """CogACT DiT action-head sizes (SPEC §1.4)."""
  width, depth, heads = {"S": (384, 6, 4), "B": (768, 12, 12), "L": (1024, 24, 16)}[size]
  return dict(width=width, depth=depth, heads=heads, mlp_ratio=4)


def base_config() -> ConfigDict:
  """Every field with the paper's default (SPEC §1). Configs start from this."""
  c = ConfigDict()
  c.name = "base"
  c.seed = 0
  # Loop.
  c.num_steps = 1000
  c.batch_size = 256  # global
  c.log_every = 10
  c.checkpoint_every = 1000
  c.keep_checkpoints = 3
  c.eval_every = 0  # 0 = off
  # After the last step: evaluate the final policy in the sim, write WORKDIR/eval/<step>.json
  # (the `evaluate --out` schema) and one rollout video per task into WORKDIR/videos/.
  c.eval_final = False
  c.eval_episodes = 8  # per MJX task
  c.eval_max_steps = 120  # control steps per episode (SIMPLER WidowX: 120 at 5 Hz)
  c.init_from = ""  # orbax params directory written by `python -m damvla_jax.convert`
  # Independent runs trained side by side in one program (vmapped over a leading replica axis
  # of the state): replica r is the run of seed + r, and all read the same batches. For seed
  # studies of small models, which leave an accelerator mostly idle one at a time.
  c.replicas = 1
  c.mesh = ConfigDict(dict(data=-1, fsdp=1, tensor=1))

  # Model.
  m = c.model = ConfigDict()
  m.image_size = 224
  m.dino = vit_dinov2_reg("L")
  m.siglip = vit_siglip("So400m")
  m.vision_feature_layer = -2  # patch features from the second-to-last block
  m.projector_hidden = (8704, 4096)  # fused MLP 2176 -> 8704 -> 4096 -> llm width
  m.llm = llama("7B")
  m.head = dit("B")
  m.action_dim = 7
  m.horizon = 16  # current action + 15 future ones
  m.router_layernorm = False
  # Compute dtype; params and Adam's second moment stay float32. With a low-precision dtype the
  # optimizer state also holds the layer kernels in it, cast by the update (step.kernel_shadow).
  m.dtype = "bfloat16"
  m.scan_layers = True
  # With scan_layers: unroll each scan of the train step fully. The same params (stacked) and
  # math as a straight-line program: no per-layer loop, slicing or zero-filled residual stacks,
  # at the price of a longer compile. Trainer.init runs the rolled model (step.rolled_config).
  m.scan_unroll = False
  # none | nothing_saveable | dots | dots_attention | dots_attention_norms | qkv_proj_out |
  # everything_saveable (layers.REMAT_POLICIES: dots_attention also keeps cuDNN attention's
  # forward outputs, dots_attention_norms the pre-norm outputs too)
  m.remat = "nothing_saveable"
  # xla | cudnn. cudnn: cuDNN flash attention where it takes the call (bf16 on a GPU;
  # anything else, CPU included, runs the XLA path bit for bit). On an H100 it made the 7B-width
  # train step 12% faster and batch-1 inference 1.7 ms faster than XLA attention.
  m.attention = "cudnn"
  m.diffusion = ConfigDict(dict(
      train_steps=100, schedule="squaredcos_cap_v2", repeated_steps=4, cfg_dropout=0.1,
      cfg_scale=1.5, ddim_steps=10, clip_denoised=False))

  # Ablation switches (the paper's Table 6).
  c.ablation = ConfigDict(dict(
      vt=True,   # visual tokens f_cls / f_reg into the heads
      acw=True,  # action-chunk weights (off: gamma = 1)
      tw=True,   # trajectory weights (off: both heads weighted by w_a alone)
      dam=True,  # two heads + router (off: one head, the CogACT baseline)
      dl=True,   # dual latents (off: the router reads f_cog instead of f_rea)
  ))

  # Dual-scale weights and losses (SPEC §1.5, §1.6).
  c.weights = ConfigDict(dict(sigma_l=6.0, sigma_r=2.0, gamma=0.8))
  c.loss = ConfigDict(dict(move=1.0, mani=1.0, router=1e-4, mask_padded_actions=False))

  # Optimiser (SPEC §1.8).
  c.optim = ConfigDict(dict(lr=2e-5, weight_decay=0.0, b1=0.9, b2=0.999, eps=1e-8,
                            grad_clip=1.0, warmup_steps=0, freeze="",
                            decay="constant", final_lr_ratio=0.1,
                            # Adam's first moment: "" = the params' dtype (float32, the paper's
                            # recipe); "bfloat16" halves its bytes (big_vision's option; the
                            # bridge and vla_1b configs' default, docs/training.md)
                            mu_dtype="",
                            # > 0: keep an exponential moving average of the params (float32,
                            # warmed up: step.ema_decay); checkpoints' params/ item, which
                            # policies and init_from read, is then the EMA.
                            ema_decay=0.0))

  # LoRA fine-tuning (damvla_jax/lora.py; configs/finetune_lora.py). rank > 0: low-rank adapters
  # W + (alpha / rank) A B on the projections whose kernel paths match `targets` (a regex over
  # '/'-joined param paths; the LLM's and the towers' attn/{q,k,v,o} and mlp/{gate,up,down}).
  # They train, with the params matching `train` in full (heads, router, projector, the two
  # latent tokens); every other param is frozen, held once in model.dtype and never
  # checkpointed: checkpoints hold what trains, and init_from names the base ("" = the seed's
  # random init).
  c.lora = ConfigDict(dict(
      rank=0, alpha=16.0,
      targets=r"^llm/.*/(attn/(q|k|v|o)|mlp/(gate|up|down))/dense/kernel$",
      train=r"^(router|arm_head|gripper_head|action_head|vision/projector)/"
            r"|^llm/(reasoning|cognition)_token$"))

  # Data (SPEC §2).
  d = c.data = ConfigDict()
  d.name = "bridge"  # a mixture name or a single dataset name
  d.data_dir = ""
  d.split = "train"
  d.max_text_len = 48  # BOS + prompt tokens, right padded
  d.tokenizer = ""  # path to a SentencePiece model; "" = built from the corpus
  d.shuffle_buffer = 10000
  d.augment = True
  d.num_workers = 0  # worker processes for decode + augment; -1 = one per available core
  d.in_memory = False  # decode every frame once into host RAM (small datasets: the MJX data)
  d.shift_pad = 0  # > 0: random shift of every image by up to +-shift_pad px in the train step
  d.stats_path = ""
  # The embedded MJX demonstration dataset (data.name = "mjx_widowx"): recorded into
  # data.data_dir on first use when it is not there.
  d.mjx_episodes_per_task = 8
  d.mjx_image_size = 64
  d.mjx_record_batch = 0  # envs per recording rollout (0 = all episodes at once)
  d.mjx_dart_noise = 0.0  # DART: std (m) of the expert's executed-translation noise; clean labels
  d.mjx_max_steps = 60  # a recorded episode's step limit (unfinished ones are re-drawn, counted)
  d.mjx_expert_max_step = 0.0  # the expert's largest translation per step (m); 0 = its own 0.035
  d.cache_dir = ""  # statistics / index / tokenizer cache; "" = $DAMVLA_CACHE or ~/.cache/damvla_jax
  d.tokenizer_vocab_size = 512  # corpus-trained tokenizer (when d.tokenizer == ""), <= llm vocab
  return c


# ----------------------------------------------------------------------------------------
# Loading by name and overrides.
# ----------------------------------------------------------------------------------------
def available_configs() -> list[str]:
  return sorted(f[:-3] for f in os.listdir(CONFIGS_DIR)
                if f.endswith(".py") and not f.startswith("_"))


def get_config(name: str) -> ConfigDict:
  """Imports `configs/<name>.py` (or a path to a .py file) and calls `get_config()`."""
  if name.endswith(".py") and os.path.exists(name):
    path = name
  else:
    path = os.path.join(CONFIGS_DIR, f"{name}.py")
    if not os.path.exists(path):
      raise ValueError(f"Unknown config {name!r}: no file {path}. "
                       f"Available: {', '.join(available_configs())}")
  spec = importlib.util.spec_from_file_location(f"damvla_configs.{os.path.basename(path)[:-3]}", path)
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  if not hasattr(module, "get_config"):
    raise ValueError(f"Config file {path} has no get_config() function")
  config = module.get_config()
  config.lock()
  return config


def _parse_value(text: str, current: Any, key: str) -> Any:
  """Parses `text` into the type of the field's current value."""
  if isinstance(current, bool):
    low = text.lower()
    if low in ("true", "1", "yes"):
      return True
    if low in ("false", "0", "no"):
      return False
    raise ValueError(f"--config.{key}: expected a bool (true/false), got {text!r}")
  if isinstance(current, int):
    try:
      return int(text)
    except ValueError:
      raise ValueError(f"--config.{key}: expected an int, got {text!r}") from None
  if isinstance(current, float):
    try:
      return float(text)
    except ValueError:
      raise ValueError(f"--config.{key}: expected a float, got {text!r}") from None
  if isinstance(current, str):
    return text
  if isinstance(current, (tuple, list)):
    try:
      value = ast.literal_eval(text)
    except (ValueError, SyntaxError):
      value = tuple(v.strip() for v in text.split(",") if v.strip())
    if not isinstance(value, (tuple, list)):
      value = (value,)
    kinds = {type(v) for v in current}
    if len(kinds) == 1 and (kind := kinds.pop()) in (int, float):  # typed like the default's items
      ok = lambda v: isinstance(v, (int, float)) and not isinstance(v, bool) and (kind is float or float(v).is_integer())
      if not all(ok(v) for v in value):
        raise ValueError(f"--config.{key}: expected comma-separated {kind.__name__}s like "
                         f"{','.join(map(str, current))}, got {text!r}")
      value = [kind(v) for v in value]
    return type(current)(value)
  try:
    return ast.literal_eval(text)
  except (ValueError, SyntaxError):
    return text


def apply_overrides(config: ConfigDict, overrides: Sequence[str]) -> ConfigDict:
  """Applies `--config.a.b=value` (or `a.b=value`) overrides to a locked config."""
  for item in overrides:
    arg = item[2:] if item.startswith("--") else item
    if arg.startswith("config."):
      arg = arg[len("config."):]
    if "=" not in arg:
      raise ValueError(f"Override {item!r} must look like --config.key=value")
    key, text = arg.split("=", 1)
    parts = key.split(".")
    node = config
    for i, part in enumerate(parts[:-1]):
      if part not in node or not isinstance(node[part], ConfigDict):
        raise KeyError(f"Unknown config key {key!r}: {'.'.join(parts[:i + 1])!r} is not a "
                       f"config section. Sections here: {sorted(k for k in node.keys() if isinstance(node[k], ConfigDict))}")
      node = node[part]
    leaf = parts[-1]
    if leaf not in node:
      close = difflib.get_close_matches(leaf, list(node.keys()), n=1)
      hint = f"did you mean {'.'.join(parts[:-1] + close)!r}? " if close else ""
      raise KeyError(f"Unknown config key {key!r}: {hint}Known keys in this section: "
                     f"{sorted(node.keys())}")
    node[leaf] = _parse_value(text, node[leaf], key)
  return config


def load_config(name: str, overrides: Sequence[str] = ()) -> ConfigDict:
  """The config `name` with `overrides` applied, checked by validate()."""
  return validate(apply_overrides(get_config(name), overrides))


def validate(config: ConfigDict) -> ConfigDict:
  """Checks the values no code path may see (before any data is read or anything compiles);
  raises ValueError naming the first bad key and what it expects. Returns the config."""
  def get(key):
    node = config
    for part in key.split("."):
      node = node[part]
    return node

  def need(key, ok, expected):
    value = get(key)
    number = isinstance(value, (int, float)) and not isinstance(value, bool)
    if not (number and math.isfinite(value) and ok(value)):
      raise ValueError(f"config.{key}={value!r}: expected {expected}")

  for key in ("num_steps", "batch_size", "log_every", "checkpoint_every", "keep_checkpoints",
              "replicas", "model.horizon", "model.action_dim", "data.max_text_len"):
    need(key, lambda v: v >= 1 and float(v).is_integer(), "an int >= 1")
  need("eval_every", lambda v: v >= 0, "an int >= 0 (0 = off)")
  if config.eval_every:
    for key in ("eval_episodes", "eval_max_steps"):
      need(key, lambda v: v >= 1, "an int >= 1 (eval_every is on)")
  need("optim.lr", lambda v: v >= 0, "a finite learning rate >= 0")
  need("optim.weight_decay", lambda v: v >= 0, "a finite value >= 0")
  need("optim.grad_clip", lambda v: v >= 0, "a finite value >= 0 (0 = off)")
  need("optim.eps", lambda v: v > 0, "a finite value > 0")
  for key in ("optim.b1", "optim.b2", "optim.ema_decay"):
    need(key, lambda v: 0 <= v < 1, "a value in [0, 1)")
  need("optim.warmup_steps", lambda v: v >= 0, "an int >= 0")
  need("optim.final_lr_ratio", lambda v: v >= 0, "a finite value >= 0")
  for key in ("weights.sigma_l", "weights.sigma_r"):
    need(key, lambda v: v > 0, "a finite width > 0 (control steps)")
  need("weights.gamma", lambda v: 0 < v <= 1, "a decay in (0, 1]")
  for key in ("loss.move", "loss.mani", "loss.router"):
    need(key, lambda v: v >= 0, "a finite weight >= 0")
  for tower in ("dino", "siglip"):
    patch = get(f"model.{tower}.patch_size")
    if config.model.image_size % patch:
      raise ValueError(f"config.model.image_size={config.model.image_size}: expected a multiple "
                       f"of model.{tower}.patch_size={patch}")
  need("lora.rank", lambda v: v >= 0 and float(v).is_integer(), "an int >= 0 (0 = off)")
  if config.lora.rank:
    need("lora.alpha", lambda v: v > 0, "a finite scale numerator > 0 (the scale is alpha / rank)")
    for key in ("lora.targets", "lora.train"):
      try:
        re.compile(get(key))
      except (re.error, TypeError) as e:
        raise ValueError(f"config.{key}={get(key)!r}: expected a regex over param paths ({e})") from None
    if config.optim.freeze:
      raise ValueError(f"config.optim.freeze={config.optim.freeze!r}: expected '' with "
                       "lora.rank > 0 (lora.train names what trains besides the adapters)")
    if config.replicas != 1:
      raise ValueError(f"config.replicas={config.replicas}: expected 1 with lora.rank > 0")
  hidden = config.model.projector_hidden
  if not all(isinstance(h, int) and not isinstance(h, bool) and h >= 1 for h in hidden):
    raise ValueError(f"config.model.projector_hidden={hidden!r}: expected a tuple of ints >= 1")
  return config


# Fields older checkpoints' config.json may hold that this code no longer has. Each chose how the
# same model was lowered (now fixed, automatic or derived by inference.layout.inference_layout),
# so a stored config that holds one is read without it.
REMOVED_KEYS = frozenset({
    "model.cast_kernels_once", "model.kernel_shadow", "model.routed_head", "model.fused_qkv",
    "model.head.kernel", "model.head.attention", "model.head.fused_qkv", "model.llm.matmul",
    "model.llm.prune_tail", "model.llm.scan_unroll", "model.llm.fused_gate_up",
    "model.diffusion.ddim_unroll"})


def drop_removed_keys(stored: Mapping) -> dict:
  """A stored config dict (config.json) without the REMOVED_KEYS it holds."""
  def walk(d, prefix):
    return {k: walk(v, f"{prefix}{k}.") if isinstance(v, Mapping) else v
            for k, v in d.items() if f"{prefix}{k}" not in REMOVED_KEYS}
  return walk(stored, "")


def stored_config(stored: Mapping) -> ConfigDict:
  """The ConfigDict of a stored config dict (a checkpoint's or workdir's config.json): its
  values over base_config()'s, so fields added since it was written take their defaults and
  REMOVED_KEYS are dropped. Lists come back as tuples where the field is a tuple."""
  c = base_config()

  def merge(node: ConfigDict, d: Mapping):
    for k, v in d.items():
      if isinstance(v, Mapping):
        if k in node and isinstance(node[k], ConfigDict):
          merge(node[k], v)
        else:
          node[k] = ConfigDict(dict(v))
      elif k in node and isinstance(node[k], tuple) and isinstance(v, list):
        node[k] = tuple(v)
      else:
        node[k] = v
  merge(c, drop_removed_keys(stored))
  return c


COMMON_OVERRIDES = ("--config.num_steps=2000", "--config.batch_size=32", "--config.optim.lr=1e-4",
                    "--config.data.data_dir=DIR", "--config.init_from=DIR", "--config.mesh.fsdp=8")


def add_config_argument(parser, required: bool = True) -> None:
  """Lists --config=NAME, the available configs and the override syntax in `parser`'s --help
  (split_argv takes --config= and --config.* out of argv before argparse reads the rest)."""
  parser.add_argument("--config", metavar="NAME", required=False,
                      help=f"{'' if required else '(optional) '}configs/NAME.py or a path to a "
                           f".py file; available: {', '.join(available_configs())}")
  parser.epilog = ((parser.epilog + "\n\n") if parser.epilog else "") + (
      "Any config field can be overridden as --config.KEY=VALUE, typed by its default, e.g. "
      + " ".join(COMMON_OVERRIDES) + ". See every field: python -m damvla_jax.config NAME")


def load_config_for_cli(prog: str, name: str, overrides: Sequence[str] = ()) -> ConfigDict:
  """load_config for an entry point: an unknown config, key or a bad value prints one line
  naming it (no traceback) and exits with status 2, as argparse does for its own errors."""
  try:
    return load_config(name, overrides)
  except (ValueError, KeyError) as e:
    print(f"{prog}: error: {e.args[0] if e.args else e}", file=sys.stderr)
    raise SystemExit(2) from None


def split_argv(argv: Sequence[str]) -> tuple[str | None, list[str], list[str]]:
  """Splits argv into (config name, --config.* overrides, other args)."""
  name, overrides, rest = None, [], []
  for a in argv:
    if a.startswith("--config="):
      name = a.split("=", 1)[1]
    elif a.startswith("--config."):
      overrides.append(a)
    else:
      rest.append(a)
  return name, overrides, rest


if __name__ == "__main__":  # python -m damvla_jax.config NAME [--config.x=y]
  print(load_config(sys.argv[1], sys.argv[2:]))
