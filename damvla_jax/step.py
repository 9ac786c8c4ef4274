"""Train state, optimiser (with the bf16 kernel shadow), sharded init and the jitted train step.

openpi/MaxText pattern: the abstract params (model.params) -> the state's shapes -> logical
specs -> NamedShardings -> `jax.jit(init, out_shardings=...)`; the step is jitted with explicit
in/out shardings and the state donated. train.py and the benchmarks call exactly these
functions.
"""

from __future__ import annotations

import re
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import flax
import flax.linen as nn
import optax

from damvla_jax import batch as batch_lib
from damvla_jax import lora as lora_lib
from damvla_jax import losses, sharding
from damvla_jax.tree_paths import path_keys, path_str
from damvla_jax.model import damvla, params as params_lib

SHIFT_STREAM = 1000  # fold_in index of the augmentation's key (the loss folds in 0, 1 per head)


@flax.struct.dataclass
class TrainState:
  step: jax.Array
  params: Any
  opt_state: Any
  ema: Any = None  # exponential moving average of params (optim.ema_decay > 0), else None
  # A LoRA run (config.lora): `params` holds what trains (adapters and the fully trained
  # params), `frozen` the rest of the model in model.dtype; None otherwise.
  frozen: Any = None

  @property
  def eval_params(self):
    """The params a policy should run: the EMA when training keeps one (a LoRA run's: what
    trains, which lora.load_merged merges with the base)."""
    return self.params if self.ema is None else self.ema

  @property
  def stored(self) -> "TrainState":
    """What a checkpoint's state item holds: all but the frozen base (re-read on resume)."""
    return self.replace(frozen=None)


def ema_decay(config, step: jax.Array) -> jax.Array:
  """The EMA's decay at `step` (0-based count of updates done): optim.ema_decay, warmed up as
  min(decay, (1 + step) / (10 + step)) so early averages do not remember the random init."""
  d = float(config.optim.ema_decay)
  s = step.astype(jnp.float32)
  return jnp.minimum(d, (1.0 + s) / (10.0 + s))


def update_ema(ema, params, decay: jax.Array):
  """ema <- decay * ema + (1 - decay) * params, in the EMA's dtype (float32)."""
  return jax.tree.map(lambda e, p: (decay * e + (1.0 - decay) * p.astype(e.dtype)).astype(e.dtype),
                      ema, params)


def uses_ema(config) -> bool:
  d = float(config.optim.ema_decay)
  if not 0.0 <= d < 1.0:
    raise ValueError(f"config.optim.ema_decay must be in [0, 1) (0 = no EMA), got {d}")
  return d > 0.0


def learning_rate(config):
  """Linear warm-up over optim.warmup_steps, then constant (SPEC §1.8) or, with
  optim.decay="cosine", a cosine decay to optim.lr * optim.final_lr_ratio at num_steps."""
  o = config.optim
  decay = o.decay
  if decay == "cosine":
    return optax.warmup_cosine_decay_schedule(0.0, o.lr, max(int(o.warmup_steps), 0),
                                              max(int(config.num_steps), int(o.warmup_steps) + 1),
                                              end_value=o.lr * o.final_lr_ratio)
  if decay != "constant":
    raise ValueError(f"config.optim.decay must be 'constant' or 'cosine', got {decay!r}")
  if o.warmup_steps > 0:
    return optax.linear_schedule(0.0, o.lr, o.warmup_steps)
  return optax.constant_schedule(o.lr)


def cast_floats(tree, dtype):
  """Every float leaf of `tree` (boxed leaves stay boxed) in `dtype`."""
  dt = jnp.dtype(dtype)
  return jax.tree.map(lambda x: x.astype(dt) if jnp.issubdtype(x.dtype, jnp.floating) else x, tree)


def trainable_mask(params, freeze: str):
  """True where a parameter trains; `freeze` is a regex over '/'-joined param paths."""
  if not freeze:
    return jax.tree.map(lambda _: True, params)
  pat = re.compile(freeze)
  return jax.tree_util.tree_map_with_path(lambda p, _: pat.search(path_str(p)) is None, params)


def _is_stacked_kernel(path) -> bool:
  """A `kernel` inside a layer stack: a `layers` subtree (scanned) or `layers_<i>` (unrolled).
  A trailing `.value` (flax's boxed Partitioned leaves, before unboxing) is skipped."""
  keys = path_keys(path)
  if keys and keys[-1] == "value" and not hasattr(path[-1], "key"):
    keys = keys[:-1]
  return bool(keys) and keys[-1] == "kernel" and any(
      k == "layers" or k.startswith("layers_") for k in keys[:-1])


def stacked_kernel_shadow(params, dtype):
  """Every float32 `kernel` inside a layer stack of `params` (a `layers` subtree, scanned, or
  `layers_<i>` with model.scan_layers=False) cast to `dtype`, in a tree of params' structure
  with `optax.MaskedNode()` at every other leaf (an empty pytree: it holds no memory and
  checkpoints as nothing). Boxed (nn.Partitioned) leaves stay boxed, so the shadow's logical
  sharding is its kernels'. The optimizer state keeps this for a low-precision model
  (kernel_shadow)."""
  dt = jnp.dtype(dtype)
  is_box = lambda x: isinstance(x, nn.meta.AxisMetadata)

  def pick(path, x):
    value = x.unbox() if is_box(x) else x
    if not (_is_stacked_kernel(path) and value.dtype == jnp.float32):
      return optax.MaskedNode()
    return x.replace_boxed(value.astype(dt)) if is_box(x) else value.astype(dt)
  return jax.tree_util.tree_map_with_path(pick, params, is_leaf=is_box)


def with_stacked_kernels(params, shadow):
  """`params` with each stacked kernel replaced by the shadow's (stacked_kernel_shadow)."""
  return jax.tree.map(lambda s, p: p if isinstance(s, optax.MaskedNode) else s, shadow, params,
                      is_leaf=lambda x: isinstance(x, optax.MaskedNode))


class KernelShadowState(NamedTuple):
  inner: Any  # the wrapped optimizer's state
  kernels: Any  # the current params' stacked kernels in model.dtype (stacked_kernel_shadow)


def kernel_shadow(inner: optax.GradientTransformation, dtype) -> optax.GradientTransformation:
  """`inner`, whose state also carries the params' stacked layer kernels cast to `dtype` (the
  model's compute dtype), which the next forward reads instead of casting the float32 ones.

  Without it every layer casts its float32 kernels in the forward and again in the
  rematerialised backward (~1,150 casts per 7B-shaped step). The copy is cast from the updated
  params inside the update, where the new values are already being written, so no pass reads
  the float32 stacks only to cast them. The forward sees the values its own casts would give, so
  loss, gradients and params are those of casting in every layer. The copy is part of the
  checkpointed state (+2 bytes per stacked kernel parameter): a restored run continues exactly."""
  def init(params):
    return KernelShadowState(inner.init(params), stacked_kernel_shadow(params, dtype))

  def update(updates, state, params=None):
    if params is None:
      raise ValueError("kernel_shadow needs the params in update() (to cast the updated ones)")
    updates, inner_state = inner.update(updates, state.inner, params)
    new = stacked_kernel_shadow(optax.apply_updates(params, updates), dtype)
    return updates, KernelShadowState(inner_state, new)
  return optax.GradientTransformation(init, update)


def uses_kernel_shadow(config) -> bool:
  """The kernel shadow is on exactly when the model computes in a low-precision dtype: the
  params are always float32, so a bf16 model.dtype means every layer kernel is cast per use."""
  return jnp.dtype(config.model.dtype) != jnp.float32


def adamw(config) -> optax.GradientTransformation:
  """AdamW (constant lr 2e-5, wd 0) after global-norm clipping at 1.0; frozen params get 0.
  optim.mu_dtype stores the first moment in that dtype (big_vision's bf16 option)."""
  o = config.optim
  mu_dtype = o.mu_dtype or None
  if mu_dtype is not None:
    try:
      mu_dtype = jnp.dtype(mu_dtype)
    except TypeError:
      raise ValueError(f"config.optim.mu_dtype must be '' (the params' dtype) or a dtype name "
                       f"such as 'bfloat16', got {o.mu_dtype!r}") from None
  tx = optax.chain(
      optax.clip_by_global_norm(o.grad_clip),
      optax.adamw(learning_rate(config), b1=o.b1, b2=o.b2, eps=o.eps, weight_decay=o.weight_decay,
                  mu_dtype=mu_dtype))
  if o.freeze:
    tx = optax.chain(optax.masked(optax.set_to_zero(),
                                  lambda p: jax.tree.map(lambda m: not m, trainable_mask(p, o.freeze))),
                     optax.masked(tx, lambda p: trainable_mask(p, o.freeze)))
  return tx


def make_optimizer(config) -> optax.GradientTransformation:
  """`adamw`, with the kernel shadow in its state when the model computes in low precision
  (uses_kernel_shadow)."""
  tx = adamw(config)
  return kernel_shadow(tx, config.model.dtype) if uses_kernel_shadow(config) else tx


def rolled_config(config):
  """`config` with every layer scan rolled (model.scan_unroll off): the same param tree and
  values, a small program. `config` itself when nothing is unrolled."""
  if not config.model.scan_unroll:
    return config
  rolled = config.copy_and_resolve_references()
  with rolled.unlocked():
    rolled.model.scan_unroll = False
  return rolled


def seed_keys(config) -> jax.Array:
  """The init key of a run: key(seed), or with config.replicas = R the R keys key(seed + r)."""
  replicas = int(config.replicas)
  if replicas == 1:
    return jax.random.key(config.seed)
  return jax.vmap(jax.random.key)(config.seed + jnp.arange(replicas))


def replica(tree, r: int):
  """Replica r's slice of a replicated tree (config.replicas > 1)."""
  return jax.tree.map(lambda x: x[r], tree)


def replica_metrics(metrics: dict) -> dict:
  """Per-replica step metrics [R] -> their means, plus each replica's loss as loss_r<r>."""
  out = {k: jnp.mean(v) for k, v in metrics.items()}
  out.update({f"loss_r{r}": metrics["loss"][r] for r in range(metrics["loss"].shape[0])})
  return out


class Trainer:
  """Holds the model, optimiser, mesh and the jitted init / train step for one config.

  With config.replicas = R > 1 every state leaf has a leading axis of R independent runs
  (replica r: seed + r), unsharded; init takes seed_keys(config) and the step is the one-run
  step vmapped over that axis, every replica reading the same batch."""

  def __init__(self, config, mesh):
    self.config, self.mesh = config, mesh
    self.replicas = int(config.replicas)
    self.lora = lora_lib.uses_lora(config)
    self.model = damvla.build_model(config, lora_lib.train_layout(config))
    # Init builds the same params with every scan rolled: unrolling only changes the lowering
    # (config.py, scan_unroll), and an unrolled init program is minutes of XLA fusion work.
    rolled = rolled_config(config)
    self.init_model = damvla.build_model(rolled, lora_lib.train_layout(rolled))
    self.adapted = ", ".join(self.model.layout.lora_targets)
    self._init_params = params_lib.model_init(self.init_model, config, boxed=True)
    self.tx = make_optimizer(config)
    with sharding.use_mesh(mesh):
      params = params_lib.abstract_params(config, self.init_model.layout, boxed=True)
      abstract = jax.eval_shape(self._new_state, params)
    logical = nn.get_partition_spec(abstract)
    # One run's abstract state (the shapes init_from's params are read onto).
    self.abstract_run_state = nn.meta.unbox(abstract)
    self.abstract_state = self.abstract_run_state
    if self.replicas > 1:
      P = jax.sharding.PartitionSpec
      logical = jax.tree.map(lambda spec: P(None, *spec), logical,
                             is_leaf=lambda x: isinstance(x, P))
      self.abstract_state = jax.tree.map(
          lambda a: jax.ShapeDtypeStruct((self.replicas,) + a.shape, a.dtype), self.abstract_run_state)
    self.state_shardings = nn.logical_to_mesh_sharding(logical, mesh, sharding.RULES)
    # The checkpoint layout's params of one run (what init_from is read onto) and shardings.
    base_logical = lora_lib.split_adapters(nn.get_partition_spec(params))[1]
    self.base_shardings = nn.logical_to_mesh_sharding(base_logical, mesh, sharding.RULES)
    self.abstract_base_params = jax.tree.map(
        lambda a, sh: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=sh),
        lora_lib.split_adapters(nn.meta.unbox(params))[1], self.base_shardings)
    self.batch_sharding = sharding.batch_sharding(mesh)
    self.init = jax.jit(self._init, out_shardings=self.state_shardings)
    self.train_step = jax.jit(self._train_step,
                              in_shardings=(self.state_shardings, self.batch_sharding),
                              out_shardings=(self.state_shardings, sharding.replicated(mesh)),
                              donate_argnums=(0,))

  # -- init -------------------------------------------------------------------------------
  def _new_state(self, params):
    frozen = None
    if self.lora:
      params, frozen = lora_lib.split_params(params, self.config)
      frozen = cast_floats(frozen, self.config.model.dtype)
    ema = jax.tree.map(lambda p: p, params) if uses_ema(self.config) else None
    return TrainState(step=jnp.zeros((), jnp.int32), params=params, opt_state=self.tx.init(params),
                      ema=ema, frozen=frozen)

  def _init_boxed(self, rng):
    return self._new_state(self._init_params(rng))

  def _init(self, rng):
    with sharding.use_mesh(self.mesh):
      init = lambda key: nn.meta.unbox(self._init_boxed(key))
      return init(rng) if self.replicas == 1 else jax.vmap(init)(rng)

  def with_kernel_shadow(self, state):
    """`state` whose optimizer state lacks the kernel shadow (saved before it was automatic),
    with the shadow of its params: the values the update would have written."""
    dtype = self.config.model.dtype
    add = lambda s: s.replace(opt_state=KernelShadowState(
        s.opt_state, stacked_kernel_shadow(s.params, dtype)))
    return jax.jit(add, out_shardings=self.state_shardings)(state)

  def init_from_params(self, params):
    """A fresh state (step 0, new optimiser state) around given params (e.g. converted weights;
    with replicas, stacked on a leading replica axis). A LoRA run's params are the checkpoint
    layout's (abstract_base_params); its adapters are drawn from config.seed."""
    if self.lora:
      def new(p, rng):
        with sharding.use_mesh(self.mesh):
          adapters = lora_lib.split_adapters(nn.meta.unbox(self._init_params(rng)))[0]
          return nn.meta.unbox(self._new_state(lora_lib.combine(p, adapters)))
      return jax.jit(new, in_shardings=(self.base_shardings, None),
                     out_shardings=self.state_shardings)(params, jax.random.key(self.config.seed))
    new = self._new_state if self.replicas == 1 else jax.vmap(self._new_state)
    return jax.jit(new, in_shardings=(self.state_shardings.params,),
                   out_shardings=self.state_shardings)(params)

  def with_frozen(self, state, base=None):
    """A LoRA run's restored `state` (checkpoints hold no frozen base) with its frozen params:
    those of `base` (the checkpoint layout's params, init_from's), else the seed's init."""
    cast = lambda f: cast_floats(f, self.config.model.dtype)
    out = self.state_shardings.frozen
    if base is None:
      frozen = jax.jit(lambda k: cast(lora_lib.random_frozen(self.config, k)),
                       out_shardings=out)(jax.random.key(self.config.seed))
    else:
      frozen = jax.jit(lambda p: cast(lora_lib.split_params(p, self.config)[1]),
                       in_shardings=(self.base_shardings,), out_shardings=out)(base)
    return state.replace(frozen=frozen)

  def policy_params(self, state):
    """The ordinary params a policy of `state` runs (in-loop evaluation): its eval_params
    (replica 0's where several train), a LoRA run's merged with its frozen base."""
    params = state.eval_params if self.replicas == 1 else replica(state.eval_params, 0)
    return lora_lib.merged_params(params, state.frozen, self.config) if self.lora else params

  # -- step -------------------------------------------------------------------------------
  def loss_and_grads(self, params, batch, rng, kernels=None, frozen=None):
    """(metrics, float32 grads of params). `kernels`: the optimizer state's stacked kernels in
    model.dtype (kernel_shadow), read by the forward in place of params' own; without them each
    layer casts its float32 kernels where it uses them. `frozen`: a LoRA run's frozen params,
    joined to params for the forward (no gradient)."""
    whole = (lambda p: p) if frozen is None else (lambda p: lora_lib.combine(frozen, p))
    loss = lambda p, *args: losses.compute_loss(self.model, whole(p), *args)
    grad_fn = jax.value_and_grad(loss, has_aux=True)
    p = params if kernels is None else with_stacked_kernels(params, kernels)
    (_, metrics), grads = grad_fn(p, batch, rng, self.config)
    if kernels is not None:  # d/d(bf16 kernel) upcast: what the per-layer cast's transpose gives
      grads = jax.tree.map(lambda g, q: g.astype(q.dtype), grads, params)
    return metrics, grads

  def _train_step(self, state: TrainState, batch):
    if self.replicas == 1:
      return self._run_step(state, batch, self.config.seed)
    seeds = self.config.seed + jnp.arange(self.replicas)
    state, metrics = jax.vmap(self._run_step, in_axes=(0, None, 0))(state, batch, seeds)
    return state, replica_metrics(metrics)

  def _run_step(self, state: TrainState, batch, seed):
    """One run's update: its loss, gradients, optimizer and EMA step (rng from seed, step)."""
    with sharding.use_mesh(self.mesh):
      rng = jax.random.fold_in(jax.random.key(seed), state.step)
      if self.config.data.shift_pad:
        batch = dict(batch, image=batch_lib.random_shift(
            batch["image"], jax.random.fold_in(rng, SHIFT_STREAM), self.config.data.shift_pad))
      kernels = state.opt_state.kernels if isinstance(state.opt_state, KernelShadowState) else None
      metrics, grads = self.loss_and_grads(state.params, batch, rng, kernels, state.frozen)
      updates, opt_state = self.tx.update(grads, state.opt_state, state.params)
      params = optax.apply_updates(state.params, updates)
      metrics["grad_norm"] = optax.tree.norm(grads)
      metrics["lr"] = learning_rate(self.config)(state.step)
      ema = None if state.ema is None else update_ema(state.ema, params, ema_decay(self.config, state.step))
      return TrainState(step=state.step + 1, params=params, opt_state=opt_state, ema=ema,
                        frozen=state.frozen), metrics

  def put_batch(self, batch: dict):
    """Single-process: places a host batch onto the mesh, batch axis over (data, fsdp)."""
    return {k: jax.device_put(v, self.batch_sharding) for k, v in batch.items()}


def count_params(tree) -> int:
  return int(sum(x.size for x in jax.tree.leaves(tree)))

