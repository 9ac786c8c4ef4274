"""Write TFDS-prepared RLDS datasets (SPEC §2) from numpy episodes, without TensorFlow.

The result is a directory `<out_root>/<name>/<version>/` that `tfds.builder_from_directory`
opens, laid out like the Open X-Embodiment releases:

  features.json                          the feature tree (tfds FeaturesDict, as TFDS writes it)
  dataset_info.json                      name, version, fileFormat, splits with shard lengths
  <name>-<split>.tfrecord-00000-of-0000N    (or .array_record-...) one record = one episode

One record is a serialized `tf.train.Example` holding the whole episode; the nested `steps`
sequence is stored flat (`steps/observation/state` is a float list of T*7 values, each image a
JPEG in a bytes list of length T), exactly as TFDS serializes a `tfds.features.Dataset`. We build
the proto with TFDS's own serializer (`example_serializer.ExampleSerializer`, which uses TFDS's
vendored protos, not TensorFlow) and frame TFRecord files ourselves (tfrecord.py).

Used by the MJX recorder (sim/) to store its demonstrations and by tests to build synthetic
Bridge / Fractal datasets.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import uuid
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np
import simplejpeg

from tensorflow_datasets.core import example_serializer
from tensorflow_datasets.core import features as tfds_features
from tensorflow_datasets.core import utils as tfds_utils

from damvla_jax.data import rlds
from damvla_jax.data.tfrecord import write_tfrecord_file

FILE_FORMATS = ("tfrecord", "array_record")


# ----------------------------------------------------------------------------------------
# Record files.
# ----------------------------------------------------------------------------------------
def write_array_record_file(path: str | os.PathLike, records: Iterable[bytes]) -> int:
  """Writes `records` to an ArrayRecord file with group_size 1 (fast random access)."""
  from array_record.python.array_record_module import ArrayRecordWriter
  writer = ArrayRecordWriter(os.fspath(path), "group_size:1")
  for rec in records:
    writer.write(rec)
  writer.close()
  return os.path.getsize(path)


def shard_filename(name: str, split: str, file_format: str, index: int, num_shards: int) -> str:
  """`bridge_dataset-train.tfrecord-00000-of-00001`: TFDS's `{DATASET}-{SPLIT}.{FILEFORMAT}-{SHARD_X_OF_Y}`."""
  return f"{name}-{split}.{file_format}-{index:05d}-of-{num_shards:05d}"


# ----------------------------------------------------------------------------------------
# Feature layouts.
# ----------------------------------------------------------------------------------------
def bridge_features(image_size: tuple[int, int] = (256, 256)) -> tfds_features.FeaturesDict:
  """The `bridge_dataset` 1.0.0 feature tree (the RAIL release; SPEC §2), images image_size."""
  f = tfds_features
  h, w = image_size

  def image(doc):
    return f.Image(shape=(h, w, 3), dtype=np.uint8, encoding_format="jpeg", doc=doc)

  return f.FeaturesDict({
      "steps": f.Dataset({
          "observation": f.FeaturesDict({
              "image_0": image("Main camera RGB observation."),
              "image_1": image("Main camera RGB observation."),
              "image_2": image("Main camera RGB observation."),
              "image_3": image("Main camera RGB observation."),
              "state": f.Tensor(shape=(7,), dtype=np.float32,
                                doc="Robot state, consists of [3x EEF position, 3x EEF orientation "
                                    "(roll, pitch, yaw), 1x gripper opening]."),
          }),
          "action": f.Tensor(shape=(7,), dtype=np.float32,
                             doc="Robot action, consists of [3x EEF delta position, 3x EEF delta "
                                 "orientation, 1x gripper (1 open, 0 closed)]."),
          "discount": f.Scalar(dtype=np.float32, doc="Discount if provided, default to 1."),
          "reward": f.Scalar(dtype=np.float32, doc="Reward if provided, 1 on final step for demos."),
          "is_first": f.Scalar(dtype=np.bool_, doc="True on first step of the episode."),
          "is_last": f.Scalar(dtype=np.bool_, doc="True on last step of the episode."),
          "is_terminal": f.Scalar(dtype=np.bool_,
                                  doc="True on last step of the episode if it is a terminal step, "
                                      "True for demos."),
          "language_instruction": f.Text(doc="Language Instruction."),
          "language_embedding": f.Tensor(shape=(512,), dtype=np.float32,
                                         doc="Kona language embedding. See "
                                             "https://tfhub.dev/google/universal-sentence-encoder-large/5"),
      }),
      "episode_metadata": f.FeaturesDict({
          "file_path": f.Text(doc="Path to the original data file."),
          "episode_id": f.Scalar(dtype=np.int32, doc="ID of episode in file_path."),
          "has_image_0": f.Scalar(dtype=np.bool_, doc="True if image0 exists in observation, otherwise dummy value."),
          "has_image_1": f.Scalar(dtype=np.bool_, doc="True if image1 exists in observation, otherwise dummy value."),
          "has_image_2": f.Scalar(dtype=np.bool_, doc="True if image2 exists in observation, otherwise dummy value."),
          "has_image_3": f.Scalar(dtype=np.bool_, doc="True if image3 exists in observation, otherwise dummy value."),
          "has_language": f.Scalar(dtype=np.bool_, doc="True if language exists in observation, otherwise empty string."),
      }),
  })


def fractal_features(image_size: tuple[int, int] = (256, 320)) -> tfds_features.FeaturesDict:
  """The `fractal20220817_data` 0.1.0 (RT-1) step layout (SPEC §2), images image_size."""
  f = tfds_features
  h, w = image_size

  def t(*shape, dtype=np.float32):
    return f.Tensor(shape=tuple(shape), dtype=dtype)

  return f.FeaturesDict({
      "steps": f.Dataset({
          "observation": f.FeaturesDict({
              "image": f.Image(shape=(h, w, 3), dtype=np.uint8, encoding_format="jpeg"),
              "natural_language_instruction": f.Tensor(shape=(), dtype=np.str_),
              "natural_language_embedding": t(512),
              "base_pose_tool_reached": t(7),
              "gripper_closed": t(1),
              "gripper_closedness_commanded": t(1),
              "height_to_bottom": t(1),
              "orientation_box": t(2, 3),
              "orientation_start": t(4),
              "robot_orientation_positions_box": t(3, 3),
              "rotation_delta_to_go": t(3),
              "src_rotation": t(4),
              "vector_to_go": t(3),
              "workspace_bounds": t(3, 3),
          }),
          "action": f.FeaturesDict({
              "world_vector": t(3),
              "rotation_delta": t(3),
              "gripper_closedness_action": t(1),
              "terminate_episode": t(3, dtype=np.int32),
              "base_displacement_vector": t(2),
              "base_displacement_vertical_rotation": t(1),
          }),
          "reward": f.Scalar(dtype=np.float32),
          "is_first": f.Scalar(dtype=np.bool_),
          "is_last": f.Scalar(dtype=np.bool_),
          "is_terminal": f.Scalar(dtype=np.bool_),
      }),
  })


FEATURE_LAYOUTS = {
    "bridge_dataset": bridge_features,
    "bridge_orig": bridge_features,
    "fractal20220817_data": fractal_features,
}


# ----------------------------------------------------------------------------------------
# Episode -> serialized example.
# ----------------------------------------------------------------------------------------
def _default_step_value(key: str, info, length: int) -> np.ndarray:
  """Fills a step feature the caller left out: RLDS conventions for the flags, else zeros / ""."""
  leaf = key.rsplit("/", 1)[-1]
  shape = (length,) + tuple(info.shape[1:])
  if leaf == "is_first":
    v = np.zeros(shape, np.bool_)
    v[:1] = True
    return v
  if leaf in ("is_last", "is_terminal"):
    v = np.zeros(shape, np.bool_)
    v[-1:] = True
    return v
  if leaf == "discount":
    return np.ones(shape, np.float32)
  if leaf == "reward":
    v = np.zeros(shape, np.float32)
    v[-1:] = 1.0
    return v
  if _is_string(info):
    return np.array([b""] * length, dtype=object)
  return np.zeros(shape, info.np_dtype)


def _is_string(info) -> bool:
  return np.dtype(info.np_dtype).kind in "OSU"


# Step features an episode must provide (the rest default to zeros / RLDS conventions).
REQUIRED_STEP_KEYS = ("steps/action", "steps/action/world_vector", "steps/action/rotation_delta",
                      "steps/action/gripper_closedness_action", "steps/observation/state")


def _flatten(tree: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
  out = {}
  for k, v in tree.items():
    key = f"{prefix}{k}"
    if isinstance(v, Mapping):
      out.update(_flatten(v, key + "/"))
    else:
      out[key] = v
  return out


def _encode_images(key: str, value, shape: tuple[int, ...], length: int, where: str) -> np.ndarray:
  """uint8[T,H,W,3] -> object[T] of JPEG bytes (or passes through a list of JPEG bytes)."""
  if isinstance(value, (list, tuple)) and (len(value) == 0 or isinstance(value[0], (bytes, bytearray))):
    if len(value) != length:
      raise ValueError(f"{where}: {key!r} has {len(value)} JPEG frames, expected {length} (steps)")
    return np.array([bytes(v) for v in value], dtype=object)
  arr = np.asarray(value)
  if arr.dtype != np.uint8 or arr.shape != (length,) + tuple(shape):
    raise ValueError(f"{where}: {key!r} must be uint8{[length, *shape]} "
                     f"(steps, H, W, 3) to match features.json, got {arr.dtype}{list(arr.shape)}")
  return np.array([simplejpeg.encode_jpeg(np.ascontiguousarray(im), quality=95) for im in arr],
                  dtype=object)


def episode_to_serialized(features: tfds_features.FeaturesDict, episode: Mapping[str, Any], *,
                          index: int = 0, name: str = "dataset", split: str = "train",
                          where: str | None = None) -> bytes:
  """Serializes one episode (a nested dict of numpy arrays mirroring `features`) to bytes.

  `steps` leaves have a leading time axis T; missing images are zeros, missing RLDS flags get
  their conventions (is_first on step 0, is_last/is_terminal and reward 1 on the last step,
  discount 1), missing language embeddings zeros, missing `episode_metadata` entries sensible
  defaults. Anything else missing, or of the wrong shape, is an error naming the key.
  """
  where = where or f"episode {index}"
  specs = tfds_utils.flatten_nest_dict(features.get_serialized_info())
  images = rlds.image_feature_shapes(features)
  given = _flatten(episode)
  unknown = sorted(set(given) - set(specs))
  if unknown:
    raise KeyError(f"{where}: keys {unknown} are not in the feature layout; known keys: {sorted(specs)}")
  for key in REQUIRED_STEP_KEYS:
    if key in specs and key not in given:
      raise KeyError(f"{where}: missing required step key {key!r}")
  # The episode length, from the first step leaf present.
  length = None
  for key, v in given.items():
    if key.startswith("steps/"):
      n = len(v)
      if length is None:
        length = n
      elif n != length:
        raise ValueError(f"{where}: {key!r} has {n} steps, other step features have {length}")
  if not length:
    raise ValueError(f"{where}: no steps (an episode needs at least one step)")

  out = {}
  for key, info in specs.items():
    if key in images:
      value = given.get(key)
      if value is None:
        value = np.zeros((length,) + images[key], np.uint8)
      out[key] = _encode_images(key, value, images[key], length, where)
      continue
    if key.startswith("steps/"):
      if key in given:
        v = given[key]
        if _is_string(info):
          v = np.array([x.encode() if isinstance(x, str) else bytes(x) for x in v], dtype=object)
        else:
          v = np.asarray(v)
          want = (length,) + tuple(info.shape[1:])
          if v.shape != want:
            raise ValueError(f"{where}: {key!r} must have shape {list(want)} to match "
                             f"features.json, got {list(v.shape)}")
          v = v.astype(info.np_dtype)
      else:
        v = _default_step_value(key, info, length)
      out[key] = v
      continue
    # Episode-level features.
    leaf = key.rsplit("/", 1)[-1]
    if key in given:
      v = given[key]
    elif leaf.startswith("has_image_"):
      v = f"steps/observation/image_{leaf[-1]}" in given
    elif leaf == "has_language":
      v = "steps/language_instruction" in given
    elif leaf == "episode_id":
      v = index
    elif leaf == "file_path":
      v = f"{name}/{split}/episode_{index:06d}"
    elif _is_string(info):
      v = ""
    else:
      v = np.zeros(info.shape, info.np_dtype)
    if isinstance(v, str):
      v = v.encode()
    out[key] = v
  serializer = example_serializer.ExampleSerializer(features.get_serialized_info())
  try:
    return serializer.serialize_example(tfds_utils.pack_as_nest_dict(out, features.get_serialized_info()))
  except Exception as e:  # name the episode; TFDS already names the feature
    raise ValueError(f"{where}: could not serialize: {e}") from e


# ----------------------------------------------------------------------------------------
# The dataset directory.
# ----------------------------------------------------------------------------------------
def _dataset_info(name: str, version: str, file_format: str, splits: list[dict]) -> dict:
  return {
      "citation": "",
      "description": f"{name}: RLDS episodes written by damvla_jax.data.rlds_writer.",
      "fileFormat": file_format,
      "moduleName": f"damvla_jax.data.rlds_writer.{name}",
      "name": name,
      "releaseNotes": {version: "Written by damvla_jax."},
      "splits": splits,
      "version": version,
  }


def resolve_features(features, name: str, image_size: tuple[int, int] | None):
  """`features` may be a FeaturesDict, a layout name (see FEATURE_LAYOUTS) or None (Bridge)."""
  if features is None:
    features = FEATURE_LAYOUTS.get(name, bridge_features)
  elif isinstance(features, str):
    if features not in FEATURE_LAYOUTS:
      raise ValueError(f"Unknown feature layout {features!r}; known: {sorted(FEATURE_LAYOUTS)}")
    features = FEATURE_LAYOUTS[features]
  if callable(features) and not isinstance(features, tfds_features.FeatureConnector):
    features = features(tuple(image_size)) if image_size is not None else features()
  if not isinstance(features, tfds_features.FeaturesDict) or "steps" not in features.keys():
    raise TypeError("features must be a tfds FeaturesDict with a 'steps' Dataset, a layout name, or None")
  return features


def write_rlds_dataset(out_root: str | os.PathLike, name: str, episodes: Iterable[Mapping[str, Any]], *,
                       split: str = "train", version: str = "1.0.0", features=None,
                       image_size: tuple[int, int] | None = (256, 256), file_format: str = "tfrecord",
                       num_shards: int = 1) -> Path:
  """Writes `episodes` as split `split` of a TFDS-prepared RLDS dataset; returns its directory.

  Args:
    out_root: root directory; the dataset goes to `<out_root>/<name>/<version>/`.
    name: dataset name (also the shard file prefix), e.g. "bridge_dataset" or "mjx_widowx".
    episodes: iterable of nested dicts mirroring the feature tree, e.g. for Bridge
      `{"steps": {"observation": {"image_0": uint8[T,H,W,3], "state": float32[T,7]},
      "action": float32[T,7], "language_instruction": list[str] (T)}, "episode_metadata": {...}}`.
      Images may also be given as a list of T JPEG byte strings. Missing images are zeros;
      missing is_first/is_last/is_terminal/reward/discount follow RLDS conventions.
    split: split name ("train", "val", ...). Other splits already in the directory are kept,
      and so are other files beside the shards.
    version: dataset version directory.
    features: a `tfds.features.FeaturesDict`, a layout name ("bridge_dataset",
      "fractal20220817_data"), or None: the layout registered for `name`, else Bridge's.
    image_size: (H, W) of the images when `features` is a layout name or None.
    file_format: "tfrecord" (as on the OXE bucket) or "array_record" (random access, Grain).
    num_shards: episodes are split into this many shards, round robin.

  Returns:
    Path of `<out_root>/<name>/<version>`. The write is atomic: everything goes to a temporary
    directory next to it, which is renamed into place at the end, so readers never see a half
    written dataset.
  """
  if file_format not in FILE_FORMATS:
    raise ValueError(f"file_format must be one of {FILE_FORMATS}, got {file_format!r}")
  if num_shards < 1:
    raise ValueError(f"num_shards must be >= 1, got {num_shards}")
  features = resolve_features(features, name, image_size)
  final = Path(out_root) / name / version
  final.parent.mkdir(parents=True, exist_ok=True)
  tmp = Path(tempfile.mkdtemp(prefix=f".{version}.tmp-", dir=final.parent))
  try:
    shards: list[list[bytes]] = [[] for _ in range(num_shards)]
    count = 0
    for i, ep in enumerate(episodes):
      shards[i % num_shards].append(
          episode_to_serialized(features, ep, index=i, name=name, split=split,
                                where=f"{name}/{split} episode {i}"))
      count += 1
    if count == 0:
      raise ValueError(f"write_rlds_dataset({name!r}, split={split!r}): no episodes given")
    num_shards = min(num_shards, count)
    shards = shards[:num_shards]
    num_bytes = 0
    writer = write_tfrecord_file if file_format == "tfrecord" else write_array_record_file
    for s, recs in enumerate(shards):
      num_bytes += writer(tmp / shard_filename(name, split, file_format, s, num_shards), recs)
    split_infos = [{"filepathTemplate": "{DATASET}-{SPLIT}.{FILEFORMAT}-{SHARD_X_OF_Y}",
                    "name": split, "numBytes": str(num_bytes),
                    "shardLengths": [str(len(r)) for r in shards]}]
    # Keep the other splits of an existing dataset (same file format only).
    if (final / "dataset_info.json").exists():
      old = json.loads((final / "dataset_info.json").read_text())
      if old.get("fileFormat", "tfrecord") != file_format:
        raise ValueError(f"{final}: existing dataset is {old.get('fileFormat')!r}, cannot add a "
                         f"{file_format!r} split; write to another directory")
      for s in old.get("splits", []):
        if s["name"] == split:
          continue
        split_infos.append(s)
        for p in final.glob(f"{name}-{s['name']}.{file_format}-*"):
          shutil.copy2(p, tmp / p.name)
      # Other files beside the shards (a writer's sidecars, e.g. damvla_jax.sim.demos') stay.
      ours = {"features.json", "dataset_info.json"}
      for p in final.iterdir():
        if p.is_file() and p.name not in ours and not (tmp / p.name).exists() and \
            not p.name.startswith(f"{name}-{split}.{file_format}-"):
          shutil.copy2(p, tmp / p.name)
    features.save_config(os.fspath(tmp))
    (tmp / "dataset_info.json").write_text(
        json.dumps(_dataset_info(name, version, file_format,
                                 sorted(split_infos, key=lambda s: s["name"])), indent=2))
    _swap_in(tmp, final)
  except BaseException:
    shutil.rmtree(tmp, ignore_errors=True)
    raise
  return final



def _swap_in(tmp: Path, final: Path) -> None:
  """Moves the finished `tmp` directory to `final`, replacing any old one, by renames only."""
  if final.exists():
    trash = final.parent / f".{final.name}.old-{uuid.uuid4().hex[:8]}"
    os.rename(final, trash)
    os.rename(tmp, final)
    shutil.rmtree(trash, ignore_errors=True)
  else:
    os.rename(tmp, final)

# ----------------------------------------------------------------------------------------
# TFRecord -> ArrayRecord conversion (what `tfds convert_format` does, without TF or Beam).
# ----------------------------------------------------------------------------------------
def convert_to_array_record(src_dir: str | os.PathLike, out_root: str | os.PathLike,
                            splits: Sequence[str] | None = None) -> Path:
  """Copies every record of a TFRecord RLDS directory into ArrayRecord shards (group_size 1).

  `src_dir` is `<root>/<name>/<version>`; the result is `<out_root>/<name>/<version>` with the
  same features.json, the same shard count and names with `.array_record-`, and dataset_info.json
  with `"fileFormat": "array_record"`. Records are copied byte for byte (CRCs checked), so the
  decoded episodes are identical. Atomic like `write_rlds_dataset`.
  """
  src_dir = Path(src_dir)
  info = json.loads((src_dir / "dataset_info.json").read_text())
  if info.get("fileFormat", "tfrecord") != "tfrecord":
    raise ValueError(f"{src_dir}: fileFormat is {info.get('fileFormat')!r}, expected 'tfrecord'")
  name, version = info.get("name", src_dir.parent.name), info.get("version", src_dir.name)
  final = Path(out_root) / name / version
  final.parent.mkdir(parents=True, exist_ok=True)
  tmp = Path(tempfile.mkdtemp(prefix=f".{version}.tmp-", dir=final.parent))
  try:
    new_splits = []
    for s in info["splits"]:
      if splits is not None and s["name"] not in splits:
        continue
      ds = rlds.open_rlds(src_dir, name, s["name"])
      source = ds.source
      num_bytes = 0
      n = len(ds.shard_paths)
      start = 0
      for i, length in enumerate(ds.shard_lengths):
        recs = (source[start + j] for j in range(length))
        num_bytes += write_array_record_file(
            tmp / shard_filename(name, s["name"], "array_record", i, n), recs)
        start += length
      new_splits.append(dict(s, numBytes=str(num_bytes)))
    shutil.copy2(src_dir / "features.json", tmp / "features.json")
    (tmp / "dataset_info.json").write_text(
        json.dumps(dict(info, fileFormat="array_record", splits=new_splits), indent=2))
    _swap_in(tmp, final)
  except BaseException:
    shutil.rmtree(tmp, ignore_errors=True)
    raise
  return final
