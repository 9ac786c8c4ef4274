"""Readers for TFDS-prepared RLDS directories (SPEC §2), TFRecord or ArrayRecord, no TensorFlow.

A dataset is `<data_dir>/<name>/<version>/` with `features.json`, `dataset_info.json` and shards
`<name>-<split>.<fileformat>-XXXXX-of-YYYYY`; one record is one whole episode (a serialized
`tf.train.Example` with the `steps` sequence stored flat).

Both file formats get a random-access source of raw records:
  * ArrayRecord: `grain.sources.ArrayRecordDataSource` (what `tfds.data_source` uses inside).
  * TFRecord: `TFRecordSource` builds an offset index of each local shard once (reading only the
    12-byte frame headers), then serves records by offset with the CRCs checked, so Grain can
    shuffle and shard the original OXE files without a conversion step.
Records are parsed with TFDS's numpy parser into {"steps": {... [T, ...]}, "episode_metadata"}
with images kept as JPEG bytes (decoded later, only for the camera and steps that are used).
"""

from __future__ import annotations

import json
import os
import re
import struct
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from damvla_jax.data.tfrecord import masked_crc32c


class RLDSError(ValueError):
  """Bad or mismatched RLDS input; the message names the file and the feature key."""


# ----------------------------------------------------------------------------------------
# Random-access TFRecord.
# ----------------------------------------------------------------------------------------
def tfrecord_offsets(path: str | os.PathLike) -> np.ndarray:
  """(offset, length) of every record in a TFRecord file, from the frame headers. int64[N, 2].

  Raises RLDSError naming the file if a frame is truncated or a length checksum is wrong.
  """
  path = os.fspath(path)
  size = os.path.getsize(path)
  out = []
  pos = 0
  with open(path, "rb") as f:
    while pos < size:
      header = f.read(12)
      if len(header) < 12:
        raise RLDSError(f"{path}: truncated TFRecord: record {len(out)} at byte {pos} has a "
                        f"{len(header)}-byte header (expected 12); the file is cut short")
      (length,) = struct.unpack("<Q", header[:8])
      (crc,) = struct.unpack("<I", header[8:])
      if crc != masked_crc32c(header[:8]):
        raise RLDSError(f"{path}: corrupt TFRecord: bad length checksum in record {len(out)} at "
                        f"byte {pos} (not a TFRecord file, or compressed?)")
      end = pos + 12 + length + 4
      if end > size:
        raise RLDSError(f"{path}: truncated TFRecord: record {len(out)} at byte {pos} needs "
                        f"{length + 16} bytes, only {size - pos} remain")
      out.append((pos + 12, length))
      pos = end
      f.seek(pos)
  return np.asarray(out, np.int64).reshape(-1, 2)


class TFRecordSource:
  """Random access over the records of local TFRecord shards (Grain's RandomAccessDataSource).

  The offset index is built once at construction; file handles are opened lazily per process,
  so the source pickles into Grain workers.
  """

  def __init__(self, paths: Sequence[str | os.PathLike], verify_crc: bool = True):
    self.paths = [os.fspath(p) for p in paths]
    self.verify_crc = verify_crc
    self._index = [tfrecord_offsets(p) for p in self.paths]
    self._starts = np.cumsum([0] + [len(i) for i in self._index])
    self._files: dict[int, Any] = {}
    self._lock = threading.Lock()

  def __getstate__(self):
    state = dict(self.__dict__)
    state["_files"], state["_lock"] = {}, None
    return state

  def __setstate__(self, state):
    self.__dict__.update(state)
    self._lock = threading.Lock()

  def __len__(self) -> int:
    return int(self._starts[-1])

  def locate(self, index: int) -> tuple[str, int]:
    """Global record index -> (shard path, record index within the shard)."""
    if not 0 <= index < len(self):
      raise IndexError(f"record {index} out of range [0, {len(self)})")
    shard = int(np.searchsorted(self._starts, index, side="right") - 1)
    return self.paths[shard], int(index - self._starts[shard])

  def __getitem__(self, index: int) -> bytes:
    index = int(index)
    path, local = self.locate(index)
    shard = self.paths.index(path)
    offset, length = self._index[shard][local]
    with self._lock:
      f = self._files.get(shard)
      if f is None:
        f = self._files[shard] = open(path, "rb")
    data = os.pread(f.fileno(), int(length) + 4, int(offset))
    if len(data) != length + 4:
      raise RLDSError(f"{path}: record {local} truncated while reading")
    record = data[:length]
    if self.verify_crc and struct.unpack("<I", data[length:])[0] != masked_crc32c(record):
      raise RLDSError(f"{path}: corrupt TFRecord: data checksum mismatch in record {local}")
    return record

  def __repr__(self) -> str:
    return f"TFRecordSource({len(self.paths)} shards, {len(self)} records)"


class ArrayRecordSource:
  """Random access over ArrayRecord shards, with `locate` for error messages."""

  def __init__(self, paths: Sequence[str | os.PathLike], lengths: Sequence[int]):
    import grain
    self.paths = [os.fspath(p) for p in paths]
    self._starts = np.cumsum([0] + list(lengths))
    self._source = grain.sources.ArrayRecordDataSource(self.paths)
    if len(self._source) != self._starts[-1]:
      raise RLDSError(f"{os.path.dirname(self.paths[0])}: ArrayRecord shards hold "
                      f"{len(self._source)} records, dataset_info.json says {int(self._starts[-1])}")

  def __len__(self) -> int:
    return len(self._source)

  def locate(self, index: int) -> tuple[str, int]:
    shard = int(np.searchsorted(self._starts, index, side="right") - 1)
    return self.paths[shard], int(index - self._starts[shard])

  def __getitem__(self, index: int) -> bytes:
    return self._source[int(index)]

  def __repr__(self) -> str:
    return f"ArrayRecordSource({len(self.paths)} shards, {len(self)} records)"


# ----------------------------------------------------------------------------------------
# Dataset directories.
# ----------------------------------------------------------------------------------------
def _version_key(v: str):
  return tuple(int(x) if x.isdigit() else x for x in re.split(r"[.]", v))


def find_dataset_dir(data_dir: str | os.PathLike, name: str, version: str | None = None,
                     aliases: Sequence[str] = ()) -> Path:
  """`<data_dir>/<name or alias>/<version>`; the newest version when `version` is None.

  `data_dir` may also point at the version directory itself.
  """
  root = Path(os.path.expanduser(str(data_dir)))
  if (root / "dataset_info.json").exists():
    return root
  tried = []
  for n in (name, *aliases):
    d = root / n
    tried.append(str(d))
    if not d.is_dir():
      continue
    if version is not None:
      if (d / version).is_dir():
        return d / version
      continue
    versions = sorted((p.name for p in d.iterdir() if p.is_dir() and (p / "dataset_info.json").exists()),
                      key=_version_key)
    if versions:
      return d / versions[-1]
  raise RLDSError(f"No RLDS dataset {name!r}{'' if version is None else ' version ' + version} under "
                  f"{root}: looked for {tried} containing <version>/dataset_info.json")


@dataclass
class RLDSDataset:
  """One split of a TFDS-prepared RLDS directory: the raw-record source and the parser."""

  directory: Path
  split: str
  name: str
  version: str
  file_format: str
  shard_paths: list[str]
  shard_lengths: list[int]
  features: Any = field(repr=False)
  _source: Any = field(default=None, repr=False)
  _parser: Any = field(default=None, repr=False)

  @property
  def num_episodes(self) -> int:
    return int(sum(self.shard_lengths))

  @property
  def source(self):
    """Random-access source of serialized episodes (bytes)."""
    if self._source is None:
      if self.file_format == "array_record":
        self._source = ArrayRecordSource(self.shard_paths, self.shard_lengths)
      else:
        self._source = TFRecordSource(self.shard_paths)
        if len(self._source) != self.num_episodes:
          raise RLDSError(f"{self.directory}: TFRecord shards of split {self.split!r} hold "
                          f"{len(self._source)} records, dataset_info.json says {self.num_episodes}")
    return self._source

  def flat_keys(self) -> dict[str, Any]:
    from tensorflow_datasets.core import utils as tfds_utils
    return tfds_utils.flatten_nest_dict(self.features.get_serialized_info())

  def image_keys(self) -> dict[str, tuple[int, ...]]:
    return image_feature_shapes(self.features)

  def parse(self, record: bytes, index: int | None = None) -> dict:
    """Serialized episode -> nested numpy dict; images stay JPEG bytes (object[T])."""
    if self._parser is None:
      from tensorflow_datasets.core import example_parser
      self._parser = example_parser.ExampleParserNp(self.features.get_serialized_info())
    try:
      return self._parser.parse_example(record)
    except Exception as e:
      where = self.where(index)
      raise RLDSError(f"{where}: cannot parse the episode against {self.directory / 'features.json'}: {e}") from e

  def where(self, index: int | None) -> str:
    if index is None:
      return str(self.directory)
    path, local = self.source.locate(index)
    return f"{path} (episode {local})"

  def __getitem__(self, index: int) -> dict:
    return self.parse(self.source[index], index)

  def __len__(self) -> int:
    return self.num_episodes

  def __getstate__(self):
    state = dict(self.__dict__)
    state["_parser"] = None
    return state


def open_rlds(data_dir: str | os.PathLike, name: str, split: str = "train", *,
              version: str | None = None, aliases: Sequence[str] = ()) -> RLDSDataset:
  """Opens split `split` of `<data_dir>/<name>/<version>` (TFRecord or ArrayRecord).

  Checks that dataset_info.json, features.json and every shard it lists exist, and names the
  missing file otherwise.
  """
  import tensorflow_datasets as tfds
  directory = find_dataset_dir(data_dir, name, version, aliases)
  info_path = directory / "dataset_info.json"
  feat_path = directory / "features.json"
  if not feat_path.exists():
    raise RLDSError(f"{directory}: missing features.json (a TFDS-prepared RLDS directory needs "
                    f"features.json and dataset_info.json)")
  try:
    info = json.loads(info_path.read_text())
  except json.JSONDecodeError as e:
    raise RLDSError(f"{info_path}: not valid JSON: {e}") from e
  try:
    features = tfds.features.FeatureConnector.from_json(json.loads(feat_path.read_text()))
  except Exception as e:
    raise RLDSError(f"{feat_path}: cannot load the feature tree: {e}") from e
  file_format = info.get("fileFormat", "tfrecord")
  if file_format not in ("tfrecord", "array_record"):
    raise RLDSError(f"{info_path}: fileFormat {file_format!r} is not supported (tfrecord, array_record)")
  splits = {s["name"]: s for s in info.get("splits", [])}
  if split not in splits:
    raise RLDSError(f"{info_path}: no split {split!r}; splits: {sorted(splits)}")
  s = splits[split]
  lengths = [int(x) for x in s.get("shardLengths", [])]
  n = len(lengths)
  dataset_name = info.get("name", directory.parent.name)
  template = s.get("filepathTemplate", "{DATASET}-{SPLIT}.{FILEFORMAT}-{SHARD_X_OF_Y}")
  paths = []
  for i in range(n):
    fname = (template.replace("{DATASET}", dataset_name).replace("{SPLIT}", split)
             .replace("{FILEFORMAT}", file_format)
             .replace("{SHARD_X_OF_Y}", f"{i:05d}-of-{n:05d}"))
    p = directory / fname
    if not p.exists():
      raise RLDSError(f"{directory}: shard {fname} listed in dataset_info.json (split {split!r}) is missing")
    paths.append(str(p))
  if not paths:
    raise RLDSError(f"{info_path}: split {split!r} has no shards")
  if "steps" not in features.keys():
    raise RLDSError(f"{feat_path}: no 'steps' feature: not an RLDS dataset")
  return RLDSDataset(directory=directory, split=split, name=dataset_name,
                     version=info.get("version", directory.name), file_format=file_format,
                     shard_paths=paths, shard_lengths=lengths, features=features)


def image_feature_shapes(features) -> dict[str, tuple[int, ...]]:
  """Flat key -> (H, W, C) for every Image feature inside `steps` of a tfds FeaturesDict."""
  from tensorflow_datasets.core import features as tfds_features
  out = {}
  steps = features["steps"].feature

  def walk(node, prefix):
    if isinstance(node, tfds_features.FeaturesDict):
      for k in node.keys():
        walk(node[k], f"{prefix}/{k}")
    elif isinstance(node, tfds_features.Image):
      out[prefix] = tuple(node.shape)

  walk(steps, "steps")
  return out


def get_key(tree: dict, key: str, where: str) -> Any:
  """tree['a']['b'] for key 'a/b', or an RLDSError naming `where` and the missing key."""
  node = tree
  for part in key.split("/"):
    if not isinstance(node, dict) or part not in node:
      raise RLDSError(f"{where}: missing feature key {key!r} (expected by the dataset's "
                      f"standardisation; check features.json)")
    node = node[part]
  return node
