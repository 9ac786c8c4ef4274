"""Action statistics per dataset (SPEC §2): q01/q99, mean/std, min/max and counts.

Computed once over all standardised transitions of a split, cached as JSON under a key that
hashes the dataset (dataset_info.json, features.json, split, and each shard file's name, size
and modification time, so a rewritten or damaged shard is read again) and the
standardisation code, and saved with every checkpoint so inference un-normalises with the
training statistics.

  python -m damvla_jax.data.stats --data-dir DIR --dataset NAME --split SPLIT --out FILE.json

writes {"action": {"q01": [7], "q99": [7], "mean": [7], "std": [7], "min": [7], "max": [7]},
"num_transitions": N, "num_trajectories": M}.
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import os
import sys
from pathlib import Path

import numpy as np

from damvla_jax import cli
from damvla_jax.data import rlds, transforms
from damvla_jax.fileio import atomic_write


def default_cache_dir() -> Path:
  return Path(os.environ.get("DAMVLA_CACHE", Path.home() / ".cache" / "damvla_jax"))


def dataset_hash(ds: rlds.RLDSDataset, spec: transforms.DatasetSpec) -> str:
  """sha256 over the dataset's identity (info, features, split, the split's shard files: name,
  size, modification time) and the transform's code."""
  h = hashlib.sha256()
  info = json.loads((ds.directory / "dataset_info.json").read_text())
  split = [s for s in info.get("splits", []) if s["name"] == ds.split]
  h.update(json.dumps([ds.name, ds.version, ds.split, ds.file_format, split], sort_keys=True).encode())
  for path in ds.shard_paths:
    st = os.stat(path)
    h.update(json.dumps([os.path.basename(path), st.st_size, st.st_mtime_ns]).encode())
  h.update((ds.directory / "features.json").read_bytes())
  h.update(spec.name.encode())
  h.update(spec.fingerprint().encode())
  return h.hexdigest()[:16]


def iter_trajectories(ds: rlds.RLDSDataset, spec: transforms.DatasetSpec):
  """Yields (episode index, Trajectory) for every episode, in file order, images not decoded."""
  source = ds.source
  for i in range(len(source)):
    ep = ds.parse(source[i], i)
    where = ds.where(i)
    transforms.check_episode(ep, spec, where)
    yield i, spec.standardize(ep, where)


def compute_stats(ds: rlds.RLDSDataset, spec: transforms.DatasetSpec) -> tuple[dict, np.ndarray, list[str]]:
  """One pass over the split.

  Returns (stats in the documented JSON layout, int32[num_episodes] transitions per episode
  (the (episode, step) index), sorted unique instructions (the tokenizer corpus)).
  """
  actions, lengths = [], np.zeros((ds.num_episodes,), np.int32)
  instructions = set()
  for i, traj in iter_trajectories(ds, spec):
    lengths[i] = len(traj)
    if len(traj):
      actions.append(traj.actions)
      instructions.add(traj.instruction)
  if not actions:
    raise rlds.RLDSError(f"{ds.directory}: split {ds.split!r} has no transitions after "
                         f"standardisation with {spec.name!r}")
  a = np.concatenate(actions, 0).astype(np.float64)
  stats = {
      "action": {
          "q01": np.quantile(a, 0.01, axis=0).tolist(),
          "q99": np.quantile(a, 0.99, axis=0).tolist(),
          "mean": a.mean(0).tolist(),
          "std": a.std(0).tolist(),
          "min": a.min(0).tolist(),
          "max": a.max(0).tolist(),
      },
      "num_transitions": int(a.shape[0]),
      "num_trajectories": int((lengths > 0).sum()),
  }
  return stats, lengths, sorted(instructions)


def cache_paths(ds: rlds.RLDSDataset, spec: transforms.DatasetSpec, cache_dir=None) -> tuple[Path, Path, Path]:
  key = dataset_hash(ds, spec)
  base = f"{spec.name}-{ds.version}-{ds.split}-{key}"
  root = Path(cache_dir or default_cache_dir()) / "stats"
  return root / f"{base}.json", root / f"{base}.lengths.npy", root / f"{base}.instructions.json"


def load_or_compute(ds: rlds.RLDSDataset, spec: transforms.DatasetSpec, cache_dir=None) -> tuple[dict, np.ndarray, list[str]]:
  """Cached `compute_stats`: (stats, int32[num_episodes] transitions per episode, instructions)."""
  stats_path, len_path, text_path = cache_paths(ds, spec, cache_dir)
  if stats_path.exists() and len_path.exists() and text_path.exists():
    lengths = np.load(len_path)
    if lengths.shape == (ds.num_episodes,):
      return json.loads(stats_path.read_text()), lengths, json.loads(text_path.read_text())
  stats, lengths, texts = compute_stats(ds, spec)
  atomic_write(stats_path, json.dumps(stats, indent=2))
  atomic_write(text_path, json.dumps(texts))
  buf = io.BytesIO()
  np.save(buf, lengths)
  atomic_write(len_path, buf.getvalue())
  return stats, lengths, texts


def validate_stats(stats: dict, where: str = "stats") -> None:
  """Raises ValueError naming the missing or malformed field."""
  if "action" not in stats:
    raise ValueError(f"{where}: missing 'action'")
  for k in ("q01", "q99"):
    v = stats["action"].get(k)
    if v is None or len(v) != 7:
      raise ValueError(f"{where}: action.{k} must be a list of 7 numbers, got {v!r}")
  for k in ("num_transitions", "num_trajectories"):
    if k not in stats:
      raise ValueError(f"{where}: missing {k!r}")


def main(argv=None) -> int:
  p = argparse.ArgumentParser(prog="python -m damvla_jax.data.stats",
                              description="Compute action statistics of an RLDS dataset (SPEC §2).")
  p.add_argument("--data-dir", required=True, help="root holding <name>/<version>/")
  p.add_argument("--dataset", required=True, help=f"registered dataset: {sorted(transforms.REGISTRY)}")
  p.add_argument("--split", default="train")
  p.add_argument("--out", required=True, help="output JSON file")
  p.add_argument("--cache-dir", default=None, help="stats cache (default ~/.cache/damvla_jax or $DAMVLA_CACHE)")
  a = p.parse_args(argv)
  with cli.one_line_errors(p.prog, rlds.RLDSError, ValueError, KeyError, OSError):
    spec = transforms.get_spec(a.dataset)
    ds = rlds.open_rlds(a.data_dir, spec.name, a.split, version=spec.version,
                        aliases=(a.dataset, *spec.aliases))
    stats, _, _ = load_or_compute(ds, spec, a.cache_dir)
  atomic_write(Path(a.out), json.dumps(stats, indent=2))
  print(f"{spec.name} {ds.version} {a.split}: {stats['num_trajectories']} trajectories, "
        f"{stats['num_transitions']} transitions -> {a.out}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
