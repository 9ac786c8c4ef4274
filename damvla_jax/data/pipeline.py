"""The Grain input pipeline: RLDS episodes -> `damvla_jax.batch` batches (SPEC §1.5, §2).

Per dataset of the mixture:
  episode ids [process_index::process_count]  (per-host share of the episodes)
    -> shuffle (a new order every epoch) -> repeat
    -> read + parse + standardise + normalise ONE episode, emit all its frames: action chunk
       (16 x 7, padded), pad mask, trajectory weights, router label, tokens, JPEG bytes
Then: frame-level mixture with weights w_i * num_transitions_i -> window shuffle of
`data.shuffle_buffer` frames -> decode + resize (+ augment, seeded) -> batch of
config.batch_size // process_count -> optional multiprocess prefetch (`data.num_workers`).

Episodes are read once per epoch and flattened into frames (ENV-NOTES: per-step random access
re-reads a whole multi-MB episode per sample). The iterator is a `grain.DatasetIterator`:
`get_state()` / `set_state()` resume a run exactly where it stopped.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

import grain

from damvla_jax import weighting
from damvla_jax.data import images, rlds, stats as stats_lib, transforms
from damvla_jax.tokenizer import Tokenizer

# Mixtures (SPEC §2): name -> [(dataset, weight w_i)]; sampled with w_i * num_transitions_i.
MIXTURES: dict[str, list[tuple[str, float]]] = {
    "bridge": [("bridge_dataset", 1.0)],
    "bridge_rt_1": [("bridge_dataset", 1.0), ("fractal20220817_data", 1.0)],
    "fractal": [("fractal20220817_data", 1.0)],
}


def resolve_mixture(name: str) -> list[tuple[str, float]]:
  """A mixture name, or one registered dataset name -> [(dataset, weight)]."""
  if name in MIXTURES:
    return list(MIXTURES[name])
  if name in transforms.REGISTRY:
    return [(transforms.get_spec(name).name, 1.0)]
  raise KeyError(f"config.data.name={name!r} is neither a mixture {sorted(MIXTURES)} nor a "
                 f"registered dataset {sorted(transforms.REGISTRY)}")


@dataclass
class DatasetHandle:
  """One dataset of a mixture: where it is, its statistics and (episode, step) index."""

  spec: transforms.DatasetSpec
  ds: rlds.RLDSDataset
  stats: dict
  episode_lengths: np.ndarray  # int32[num_episodes] transitions per episode
  instructions: list[str]
  weight: float

  @property
  def num_transitions(self) -> int:
    return int(self.stats["num_transitions"])

  def step_index(self) -> np.ndarray:
    """int32[num_transitions, 2] (episode, step) pairs: the frame-level index."""
    ep = np.repeat(np.arange(len(self.episode_lengths)), self.episode_lengths)
    starts = np.cumsum(self.episode_lengths) - self.episode_lengths
    return np.stack([ep, np.arange(ep.size) - starts[ep]], 1).astype(np.int32)


def open_datasets(config, split: str | None = None) -> list[DatasetHandle]:
  """Opens every dataset of config.data.name and loads (or computes) its statistics."""
  d = config.data
  split = split or d.split
  if not d.data_dir:
    raise ValueError("config.data.data_dir is empty: set it to the directory holding "
                     "<dataset>/<version>/ RLDS folders")
  cache = d.cache_dir or None
  fixed = {}
  if d.stats_path:
    fixed = load_stats_file(d.stats_path)
  out = []
  for name, w in resolve_mixture(d.name):
    spec = transforms.get_spec(name)
    ds = rlds.open_rlds(d.data_dir, spec.name, split, version=spec.version, aliases=spec.aliases)
    st, lengths, texts = stats_lib.load_or_compute(ds, spec, cache)
    if spec.name in fixed:  # training statistics from a checkpoint / file win
      st = dict(fixed[spec.name], num_transitions=st["num_transitions"],
                num_trajectories=st["num_trajectories"])
    stats_lib.validate_stats(st, f"stats of {spec.name}")
    out.append(DatasetHandle(spec, ds, st, lengths, texts, w))
  return out


def dataset_statistics(handles: Sequence[DatasetHandle]) -> dict[str, dict]:
  """{dataset name: stats}: what checkpoints save next to the params (SPEC §2)."""
  return {h.spec.name: h.stats for h in handles}


def save_stats_file(handles: Sequence[DatasetHandle], path: str | os.PathLike) -> None:
  Path(path).parent.mkdir(parents=True, exist_ok=True)
  Path(path).write_text(json.dumps(dataset_statistics(handles), indent=2))


def load_stats_file(path: str | os.PathLike) -> dict[str, dict]:
  """Reads {dataset: stats} (or a single dataset's stats, keyed by nothing: returned as {"": s})."""
  data = json.loads(Path(path).read_text())
  if "action" in data:
    raise ValueError(f"{path}: holds one dataset's statistics; config.data.stats_path expects "
                     f"{{dataset name: stats}} as written by save_stats_file")
  return data


def make_tokenizer(config, handles: Sequence[DatasetHandle]) -> Tokenizer:
  """config.data.tokenizer if set, else a SentencePiece model trained on the instructions."""
  d = config.data
  vocab = int(config.model.llm.vocab_size)
  if d.tokenizer:
    tok = Tokenizer.load(d.tokenizer)
  else:
    texts = sorted({t for h in handles for t in h.instructions})
    cache = Path(d.cache_dir or stats_lib.default_cache_dir()) / "tokenizers"
    tok = Tokenizer.from_corpus_cached(texts, min(int(d.tokenizer_vocab_size), vocab), cache)
  if tok.vocab_size > vocab:
    raise ValueError(f"tokenizer {tok.path} has {tok.vocab_size} ids but config.model.llm.vocab_size "
                     f"is {vocab}")
  return tok


# ----------------------------------------------------------------------------------------
# Grain transforms (module level so multiprocess workers can pickle them).
# ----------------------------------------------------------------------------------------
class EpisodeToFrames(grain.experimental.FlatMapTransform):
  """Episode id -> the list of its frames, each with its chunk, weights and tokens."""

  max_fan_out = 1  # unused by IterDataset flat maps (only MapDataset's FlatMap reads it)

  def __init__(self, handle: DatasetHandle, tokenizer: Tokenizer, *, horizon: int, max_text_len: int,
               sigma_l: float, sigma_r: float):
    self.ds = handle.ds
    self.spec = handle.spec
    a = handle.stats["action"]
    self.q01, self.q99 = np.asarray(a["q01"], np.float32), np.asarray(a["q99"], np.float32)
    self.pad_arm = transforms.normalize_actions(np.zeros((1, 7), np.float32), self.q01, self.q99)[0, :6]
    self.tokenizer = tokenizer
    self.horizon, self.max_text_len = horizon, max_text_len
    self.sigma_l, self.sigma_r = sigma_l, sigma_r
    self.image_shape = handle.ds.image_keys().get(handle.spec.image_key)

  def flat_map(self, episode_index) -> list[dict]:
    i = int(episode_index)
    where = self.ds.where(i)
    ep = self.ds[i]
    transforms.check_episode(ep, self.spec, where)
    traj = self.spec.standardize(ep, where)
    return episode_frames(traj, self.q01, self.q99, self.pad_arm, self.tokenizer, horizon=self.horizon,
                          max_text_len=self.max_text_len, sigma_l=self.sigma_l, sigma_r=self.sigma_r,
                          where=f"{where} {self.spec.image_key}", image_shape=self.image_shape)


def episode_frames(traj: transforms.Trajectory, q01, q99, pad_arm, tokenizer: Tokenizer, *, horizon: int,
                   max_text_len: int, sigma_l: float, sigma_r: float, where: str = "",
                   image_shape=None) -> list[dict]:
  """A standardised trajectory -> one dict per step (SPEC §1.5 weights, §2 chunks)."""
  T = len(traj)
  if T == 0:
    return []
  norm = transforms.normalize_actions(traj.actions, q01, q99)
  chunks, pad, idx = transforms.make_chunks(norm, horizon, pad_arm)
  w = weighting.trajectory_weights(traj.actions[:, 6], sigma_l, sigma_r)  # [T]
  labels = weighting.router_labels(w)
  tokens, mask = tokenizer.tokenize_batch([traj.instruction], max_text_len)
  return [{
      "jpeg": traj.images[t],
      "where": f"{where}[{t}]",
      "image_shape": image_shape,
      "tokens": tokens[0],
      "token_mask": mask[0],
      "actions": chunks[t],
      "action_pad": pad[t],
      "traj_weight": w[idx[t]],
      "router_label": np.int32(labels[t]),
  } for t in range(T)]


class DecodeImage(grain.transforms.RandomMap):
  """Frame -> training example: decode, resize to model.image_size, augment (seeded)."""

  def __init__(self, image_size: int, augment: bool):
    self.image_size, self.augment = image_size, augment

  def random_map(self, frame: dict, rng: np.random.Generator) -> dict:
    out = {k: v for k, v in frame.items() if k not in ("jpeg", "where", "image_shape")}
    out["image"] = images.preprocess(frame["jpeg"], self.image_size, rng, augment=self.augment,
                                     expected_shape=frame["image_shape"], where=frame["where"])
    return out


# ----------------------------------------------------------------------------------------
# The dataset.
# ----------------------------------------------------------------------------------------
def make_iter_dataset(config, *, split: str | None = None, process_index: int = 0, process_count: int = 1,
                      seed: int | None = None, handles: Sequence[DatasetHandle] | None = None,
                      tokenizer: Tokenizer | None = None, num_workers: int | None = None) -> grain.IterDataset:
  """The pipeline as a `grain.IterDataset` of batches (see the module doc)."""
  d = config.data
  seed = int(config.seed if seed is None else seed)
  if config.batch_size % process_count:
    raise ValueError(f"config.batch_size={config.batch_size} is not divisible by process_count={process_count}")
  local_batch = config.batch_size // process_count
  handles = list(handles) if handles is not None else open_datasets(config, split)
  tokenizer = tokenizer or make_tokenizer(config, handles)
  streams, weights = [], []
  for k, h in enumerate(handles):
    n = h.ds.num_episodes
    if n < process_count:
      raise ValueError(f"{h.ds.directory}: {n} episodes cannot be split over {process_count} processes")
    episodes = grain.MapDataset.range(n)[process_index::process_count]
    episodes = episodes.shuffle(seed=seed + 7919 * k).repeat()
    frames = grain.experimental.FlatMapIterDataset(
        episodes.to_iter_dataset(),
        EpisodeToFrames(h, tokenizer, horizon=config.model.horizon, max_text_len=d.max_text_len,
                        sigma_l=config.weights.sigma_l, sigma_r=config.weights.sigma_r))
    streams.append(frames)
    weights.append(h.weight * h.num_transitions)
  mixed = streams[0] if len(streams) == 1 else grain.IterDataset.mix(streams, weights)
  if d.shuffle_buffer > 1:
    mixed = grain.experimental.WindowShuffleIterDataset(mixed, window_size=int(d.shuffle_buffer),
                                                        seed=seed + 104729 * (process_index + 1))
  examples = mixed.random_map(DecodeImage(config.model.image_size, bool(d.augment)),
                              seed=seed + 15485863 * (process_index + 1))
  batches = examples.batch(local_batch, drop_remainder=True)
  workers = resolve_num_workers(d.num_workers if num_workers is None else num_workers)
  if workers > 0:
    batches = batches.mp_prefetch(grain.MultiprocessingOptions(num_workers=int(workers)))
  return batches


def resolve_num_workers(n: int) -> int:
  """data.num_workers -> worker processes: n >= 0 as given; -1 = one per CPU core this process
  may run on (`os.sched_getaffinity`: a container's or taskset's share, not the host's count),
  and 0 (in process) when that is a single core."""
  n = int(n)
  if n >= 0:
    return n
  if n != -1:
    raise ValueError(f"config.data.num_workers={n}: expected >= 0, or -1 for one per available core")
  cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
  return cores if cores > 1 else 0


def load_frames(handle: DatasetHandle, tokenizer: Tokenizer, config, episodes: Sequence[int]) -> dict[str, np.ndarray]:
  """Every frame of `episodes` of one dataset, images decoded at their stored size, stacked
  into host arrays (the same per-episode transform as the streaming pipeline)."""
  to_frames = EpisodeToFrames(handle, tokenizer, horizon=config.model.horizon,
                              max_text_len=config.data.max_text_len,
                              sigma_l=config.weights.sigma_l, sigma_r=config.weights.sigma_r)
  rows = []
  for i in episodes:
    for f in to_frames.flat_map(i):
      img = images.decode_jpeg(f["jpeg"], f["where"], f["image_shape"])
      rows.append(dict({k: v for k, v in f.items() if k not in ("jpeg", "where", "image_shape")},
                       image=img))
  if not rows:
    raise ValueError(f"{handle.ds.directory}: no frames in episodes {list(episodes)[:8]}...")
  return {k: np.stack([r[k] for r in rows]) for k in rows[0]}


class InMemoryIterator:
  """data.in_memory: batches of frames held in host memory (see make_in_memory_dataset).

  Batch k draws its frames i.i.d. from numpy's default_rng((seed, process_index, k)): dataset
  i of a mixture gets w_i n_i / sum_j w_j n_j of the draws (the mixture rule, n = transitions),
  uniform over its frames. The iterator state is the batch counter alone.
  Gathering a batch is one fancy index per key; only augmentation (or a size change) runs
  per example.
  """

  def __init__(self, arrays: dict[str, np.ndarray], probs: np.ndarray | None, batch_size: int, *,
               seed: int, process_index: int, image_size: int, augment: bool):
    self.arrays, self.probs, self.batch_size = arrays, probs, int(batch_size)
    self.n = len(arrays["image"])
    self.seed, self.process_index = int(seed), int(process_index)
    self.image_size, self.augment = int(image_size), bool(augment)
    self.step = 0

  def __iter__(self):
    return self

  def __next__(self) -> dict[str, np.ndarray]:
    rng = np.random.default_rng((self.seed, self.process_index, self.step))
    idx = (rng.integers(0, self.n, self.batch_size) if self.probs is None
           else rng.choice(self.n, self.batch_size, p=self.probs))
    out = {k: v[idx] for k, v in self.arrays.items()}
    if self.augment or out["image"].shape[1:3] != (self.image_size, self.image_size):
      out["image"] = np.stack([images.preprocess_decoded(im, self.image_size, rng, augment=self.augment)
                               for im in out["image"]])
    self.step += 1
    return out

  def get_state(self) -> dict:
    return {"in_memory_step": self.step, "seed": self.seed}

  def set_state(self, state: dict) -> None:
    if "in_memory_step" not in state:
      raise ValueError(f"data iterator state {sorted(state)} is not an in-memory one: the run was "
                       f"started with data.in_memory=False (keep the setting when resuming)")
    self.step = int(state["in_memory_step"])


def make_in_memory_dataset(config, *, split: str | None = None, process_index: int = 0,
                           process_count: int = 1, seed: int | None = None,
                           handles: Sequence[DatasetHandle] | None = None,
                           tokenizer: Tokenizer | None = None) -> InMemoryIterator:
  """data.in_memory: this process's episodes are read once through the same per-episode
  transform as the streaming pipeline and their images decoded into host memory; batches are
  then gathered from those arrays (InMemoryIterator). For datasets that fit in RAM (the
  embedded MJX data, a debug shard): no JPEG decode or episode parse per step, so a small
  model on a GPU is not input bound."""
  seed = int(config.seed if seed is None else seed)
  handles = list(handles) if handles is not None else open_datasets(config, split)
  tokenizer = tokenizer or make_tokenizer(config, handles)
  tables = [load_frames(h, tokenizer, config, range(h.ds.num_episodes)[process_index::process_count])
            for h in handles]
  arrays = {k: np.concatenate([t[k] for t in tables]) for k in tables[0]}
  sizes = np.asarray([len(t["image"]) for t in tables], np.float64)
  w = np.asarray([h.weight * h.num_transitions for h in handles], np.float64)
  probs = None
  if len(handles) > 1:  # dataset i gets w_i n_i / sum, spread evenly over its frames here
    probs = np.concatenate([np.full(int(n), wi / w.sum() / n) for n, wi in zip(sizes, w)])
    probs /= probs.sum()
  return InMemoryIterator(arrays, probs, config.batch_size // process_count, seed=seed,
                          process_index=process_index, image_size=config.model.image_size,
                          augment=bool(config.data.augment))


def make_dataset(config, *, split: str | None = None, process_index: int = 0, process_count: int = 1,
                 seed: int | None = None, **kwargs) -> grain.DatasetIterator:
  """An endless iterator of numpy batches in the `damvla_jax.batch` format.

  Each batch has config.batch_size // process_count examples (this process's share). The
  iterator's `get_state()` is a small dict to save with the checkpoint; `set_state(state)` on a
  fresh iterator from the same config continues the exact same sequence.
  """
  if config.data.in_memory:
    kwargs.pop("num_workers", None)
    return make_in_memory_dataset(config, split=split, process_index=process_index,
                                  process_count=process_count, seed=seed, **kwargs)
  return iter(make_iter_dataset(config, split=split, process_index=process_index,
                                process_count=process_count, seed=seed, **kwargs))


def global_batch(local_batch: dict[str, np.ndarray], mesh, shardings=None) -> dict[str, Any]:
  """Assembles per-process batches into global jax.Arrays (multi-host data loading).

  Args:
    local_batch: this process's batch (leading dim = global batch / process count).
    mesh: the jax.sharding.Mesh.
    shardings: a dict key -> Sharding, one Sharding for all keys, or None: the batch dim over
      the mesh axes named "data" and "fsdp" (those present).
  """
  import jax
  from jax.sharding import NamedSharding, PartitionSpec as P
  if shardings is None:
    axes = tuple(a for a in ("data", "fsdp") if a in mesh.axis_names)
    shardings = NamedSharding(mesh, P(axes if axes else None))
  out = {}
  for k, v in local_batch.items():
    s = shardings[k] if isinstance(shardings, dict) else shardings
    out[k] = jax.make_array_from_process_local_data(s, np.asarray(v))
  return out
