"""damvla_jax.data.rlds_writer: TFDS-prepared RLDS directories written without TensorFlow."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import grain
import simplejpeg
import tensorflow_datasets as tfds
from tensorflow_datasets.core import example_parser

from damvla_jax.data import rlds_writer, tfrecord

OXE_DEBUG = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "oxe_debug"
BRIDGE_DIR = OXE_DEBUG / "bridge_dataset" / "1.0.0"


def synthetic_bridge_episode(rng: np.random.Generator, length: int = 7, size=(16, 16),
                             instruction: str = "Put the spoon on the towel") -> dict:
  state = np.cumsum(rng.normal(0, 0.01, size=(length, 7)), axis=0).astype(np.float32)
  action = rng.normal(0, 0.01, size=(length, 7)).astype(np.float32)
  action[:, 6] = (np.arange(length) < length // 2).astype(np.float32)
  return {
      "steps": {
          "observation": {"image_0": rng.integers(0, 256, size=(length, *size, 3), dtype=np.uint8),
                          "state": state},
          "action": action,
          "language_instruction": [instruction] * length,
      },
  }


def _parse_all(path: Path, features) -> list[dict]:
  parser = example_parser.ExampleParserNp(features.get_serialized_info())
  return [parser.parse_example(r) for r in grain.experimental.TFRecordIterDataset(str(path))]


def test_tfrecord_framing_reproduces_a_real_shard_byte_for_byte():
  if not BRIDGE_DIR.exists():
    pytest.skip(f"real Bridge debug shard not found at {BRIDGE_DIR}")
  raw = (BRIDGE_DIR / "bridge_dataset-train.tfrecord-00000-of-00001").read_bytes()
  records = list(grain.experimental.TFRecordIterDataset(
      str(BRIDGE_DIR / "bridge_dataset-train.tfrecord-00000-of-00001")))
  # TensorFlow wrote this file: our framing (crc32c masking included) must give the same bytes.
  assert b"".join(tfrecord.tfrecord_frame(r) for r in records) == raw


def test_write_bridge_layout_reads_back_through_tfds_and_grain(tmp_path):
  rng = np.random.default_rng(0)
  eps = [synthetic_bridge_episode(rng, length=5 + i) for i in range(5)]
  out = rlds_writer.write_rlds_dataset(tmp_path, "bridge_dataset", eps, image_size=(16, 16),
                                       num_shards=2)
  assert out == tmp_path / "bridge_dataset" / "1.0.0"
  names = sorted(p.name for p in out.iterdir())
  assert names == ["bridge_dataset-train.tfrecord-00000-of-00002",
                   "bridge_dataset-train.tfrecord-00001-of-00002",
                   "dataset_info.json", "features.json"]
  assert not [p for p in out.parent.iterdir() if p.name.startswith(".")], "temp dir left behind"
  builder = tfds.builder_from_directory(str(out))
  assert builder.info.splits["train"].num_examples == 5
  assert builder.info.splits["train"].num_shards == 2
  # Same feature tree as the real Bridge release (images at the requested size).
  real = tfds.builder_from_directory(str(BRIDGE_DIR)).info.features if BRIDGE_DIR.exists() else None
  if real is not None:
    assert (sorted(builder.info.features.get_serialized_info()["steps"]["observation"])
            == sorted(real.get_serialized_info()["steps"]["observation"]))
    assert (sorted(builder.info.features.get_serialized_info()["steps"])
            == sorted(real.get_serialized_info()["steps"]))
  records = _parse_all(out / names[0], builder.info.features) + _parse_all(out / names[1], builder.info.features)
  by_len = {len(r["steps"]["action"]): r for r in records}
  for ep in eps:
    got = by_len[len(ep["steps"]["action"])]
    np.testing.assert_array_equal(got["steps"]["action"], ep["steps"]["action"])
    np.testing.assert_array_equal(got["steps"]["observation"]["state"], ep["steps"]["observation"]["state"])
    assert [s.decode() for s in got["steps"]["language_instruction"]] == ep["steps"]["language_instruction"]
    img = simplejpeg.decode_jpeg(got["steps"]["observation"]["image_0"][2])
    assert img.shape == (16, 16, 3)
    assert np.abs(img.astype(int) - ep["steps"]["observation"]["image_0"][2]).mean() < 12  # JPEG q95
    zero = simplejpeg.decode_jpeg(got["steps"]["observation"]["image_3"][0])
    assert zero.max() <= 2  # missing cameras are zeros
    t = len(ep["steps"]["action"])
    np.testing.assert_array_equal(got["steps"]["is_first"], np.arange(t) == 0)
    np.testing.assert_array_equal(got["steps"]["is_last"], np.arange(t) == t - 1)
    assert bool(got["episode_metadata"]["has_image_0"]) and not bool(got["episode_metadata"]["has_image_1"])


def test_write_array_record_random_access_and_second_split(tmp_path):
  rng = np.random.default_rng(1)
  eps = [synthetic_bridge_episode(rng, length=6) for _ in range(3)]
  out = rlds_writer.write_rlds_dataset(tmp_path, "bridge_dataset", eps, image_size=(16, 16),
                                       file_format="array_record")
  rlds_writer.write_rlds_dataset(tmp_path, "bridge_dataset", eps[:1], split="val",
                                 image_size=(16, 16), file_format="array_record")
  builder = tfds.builder_from_directory(str(out))
  assert builder.info.splits["train"].num_examples == 3
  assert builder.info.splits["val"].num_examples == 1
  src = builder.as_data_source("train")
  ep = src[2]  # random access, decoded by TFDS with numpy only
  steps = ep["steps"]
  assert len(steps) == 6
  np.testing.assert_array_equal(steps[4]["action"], eps[2]["steps"]["action"][4])
  assert steps[0]["observation"]["image_0"].shape == (16, 16, 3)


def test_real_bridge_shard_round_trips(tmp_path):
  if not BRIDGE_DIR.exists():
    pytest.skip(f"real Bridge debug shard not found at {BRIDGE_DIR}")
  features = tfds.builder_from_directory(str(BRIDGE_DIR)).info.features
  src = _parse_all(BRIDGE_DIR / "bridge_dataset-train.tfrecord-00000-of-00001", features)[:4]
  for ep in src:  # keep the JPEG bytes as they are
    for k in range(4):
      ep["steps"]["observation"][f"image_{k}"] = list(ep["steps"]["observation"][f"image_{k}"])
  out = rlds_writer.write_rlds_dataset(tmp_path, "bridge_dataset", src, image_size=(64, 64))
  back = _parse_all(out / "bridge_dataset-train.tfrecord-00000-of-00001", features)
  for a, b in zip(src, back):
    np.testing.assert_array_equal(a["steps"]["observation"]["state"], b["steps"]["observation"]["state"])
    np.testing.assert_array_equal(a["steps"]["language_embedding"], b["steps"]["language_embedding"])
    assert list(a["steps"]["observation"]["image_1"]) == list(b["steps"]["observation"]["image_1"])
    assert a["episode_metadata"]["file_path"] == b["episode_metadata"]["file_path"]


def test_writer_errors_name_episode_and_key(tmp_path):
  rng = np.random.default_rng(2)
  ep = synthetic_bridge_episode(rng)
  del ep["steps"]["observation"]["state"]
  with pytest.raises(KeyError, match=r"episode 0.*steps/observation/state"):
    rlds_writer.write_rlds_dataset(tmp_path, "bridge_dataset", [ep], image_size=(16, 16))
  ep = synthetic_bridge_episode(rng, size=(8, 8))
  with pytest.raises(ValueError, match=r"episode 0.*image_0.*16, 16, 3"):
    rlds_writer.write_rlds_dataset(tmp_path, "bridge_dataset", [ep], image_size=(16, 16))
  ep = synthetic_bridge_episode(rng)
  ep["steps"]["observation"]["depth"] = np.zeros((7, 4))
  with pytest.raises(KeyError, match="steps/observation/depth"):
    rlds_writer.write_rlds_dataset(tmp_path, "bridge_dataset", [ep], image_size=(16, 16))
  with pytest.raises(ValueError, match="no episodes"):
    rlds_writer.write_rlds_dataset(tmp_path, "bridge_dataset", [], image_size=(16, 16))
  assert not (tmp_path / "bridge_dataset" / "1.0.0").exists()  # nothing half written
