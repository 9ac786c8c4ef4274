"""The RLDS -> Grain pipeline on the real Bridge shard and on synthetic Fractal data (SPEC §2)."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

import tensorflow_datasets as tfds

from damvla_jax import batch as batch_lib
from damvla_jax import config as cfg
from damvla_jax import weighting
from damvla_jax.data import pipeline, rlds, rlds_writer, stats as stats_lib, transforms
from damvla_jax.tokenizer import format_prompt

OXE_DEBUG = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "oxe_debug"
BRIDGE_DIR = OXE_DEBUG / "bridge_dataset" / "1.0.0"

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")


def _need_bridge():
  if not (BRIDGE_DIR / "features.json").exists():
    pytest.skip(f"real Bridge debug shard not found at {BRIDGE_DIR}")


def debug_config(data_dir, cache_dir, name="bridge", **data):
  c = cfg.get_config("debug")
  c.unlock()
  c.data.data_dir = str(data_dir)
  c.data.cache_dir = str(cache_dir)
  c.data.name = name
  c.data.shuffle_buffer = 64
  for k, v in data.items():
    c.data[k] = v
  c.lock()
  return c


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
  return tmp_path_factory.mktemp("cache")


@pytest.fixture(scope="module")
def bridge(cache):
  _need_bridge()
  ds = rlds.open_rlds(OXE_DEBUG, "bridge_dataset", "train")
  st, lengths, texts = stats_lib.load_or_compute(ds, transforms.BRIDGE, cache)
  return ds, st, lengths, texts


# ----------------------------------------------------------------------------------------
# Standardisation on the real shard.
# ----------------------------------------------------------------------------------------
def test_bridge_relabelled_actions_are_state_differences_and_gripper_binary(bridge):
  ds, st, lengths, _ = bridge
  assert ds.num_episodes == 25 and ds.file_format == "tfrecord"
  for i in range(ds.num_episodes):
    ep = ds[i]
    state = ep["steps"]["observation"]["state"]
    traj = transforms.standardize_bridge(ep, ds.where(i))
    T = state.shape[0]
    assert len(traj) == T - 2 == lengths[i]  # step 0 and the last step dropped
    np.testing.assert_allclose(traj.actions[:, :6], state[2:, :6] - state[1:-1, :6], atol=0)
    assert set(np.unique(traj.actions[:, 6])) <= {0.0, 1.0}
    raw = ep["steps"]["action"][1:-1, 6]
    settled = (raw > 0.95) | (raw < 0.05)
    np.testing.assert_array_equal(traj.actions[settled, 6], (raw[settled] > 0.95).astype(np.float32))
    assert traj.instruction == ep["steps"]["language_instruction"][0].decode()
  assert st["num_transitions"] == int(lengths.sum()) == 200
  assert st["num_trajectories"] == 25


def test_binarize_gripper_in_between_takes_next_settled_value():
  g = np.array([1.0, 0.5, 0.3, 0.01, 0.02, 0.6, 0.99, 0.7])
  np.testing.assert_array_equal(transforms.binarize_gripper(g), [1, 0, 0, 0, 0, 1, 1, 1])


def test_stats_cli_writes_issue_layout_and_caches(bridge, cache, tmp_path):
  out = tmp_path / "bridge_stats.json"
  assert stats_lib.main(["--data-dir", str(OXE_DEBUG), "--dataset", "bridge_orig", "--split", "train",
                         "--out", str(out), "--cache-dir", str(cache)]) == 0
  s = json.loads(out.read_text())
  assert set(s) == {"action", "num_transitions", "num_trajectories"}
  assert set(s["action"]) == {"q01", "q99", "mean", "std", "min", "max"}
  assert all(len(v) == 7 for v in s["action"].values())
  assert s["num_transitions"] == 200 and s["num_trajectories"] == 25
  ds, st, _, _ = bridge
  assert s == st
  acts = np.concatenate([transforms.standardize_bridge(ds[i], "").actions for i in range(25)])
  np.testing.assert_allclose(s["action"]["q01"], np.quantile(acts.astype(np.float64), 0.01, axis=0))
  # The cache key changes with the dataset identity (split) and the transform.
  val = rlds.open_rlds(OXE_DEBUG, "bridge_dataset", "val")
  assert stats_lib.dataset_hash(val, transforms.BRIDGE) != stats_lib.dataset_hash(ds, transforms.BRIDGE)
  assert stats_lib.dataset_hash(ds, transforms.FRACTAL) != stats_lib.dataset_hash(ds, transforms.BRIDGE)


def test_stats_cache_is_keyed_by_the_shard_files(tmp_path, capsys):
  """A shard changed after its statistics were cached is read again (here: one flipped byte
  in a record's payload, same size, fails its checksum), not answered from the cache."""
  import os
  import shutil
  _need_bridge()
  src = OXE_DEBUG / "bridge_dataset" / "1.0.0"
  dst = tmp_path / "data" / "bridge_dataset" / "1.0.0"
  shutil.copytree(src, dst)
  os.chmod(dst, 0o755)
  for f in dst.iterdir():
    os.chmod(f, 0o644)
  args = ["--data-dir", str(tmp_path / "data"), "--dataset", "bridge_orig", "--split", "train",
          "--out", str(tmp_path / "s.json"), "--cache-dir", str(tmp_path / "cache")]
  assert stats_lib.main(args) == 0
  shard = dst / "bridge_dataset-train.tfrecord-00000-of-00001"
  data = bytearray(shard.read_bytes())
  data[len(data) // 2] ^= 0xFF
  shard.write_bytes(bytes(data))
  with pytest.raises(SystemExit) as e:  # one line naming the shard and the record, exit 2
    stats_lib.main(args)
  assert e.value.code == 2
  err = capsys.readouterr().err
  assert "checksum mismatch in record" in err and shard.name in err and len(err.splitlines()) == 1


def test_frames_chunks_pad_weights_and_instruction(bridge, cache):
  ds, st, _, texts = bridge
  c = debug_config(OXE_DEBUG, cache)
  handles = pipeline.open_datasets(c)
  tok = pipeline.make_tokenizer(c, handles)
  tf = pipeline.EpisodeToFrames(handles[0], tok, horizon=16, max_text_len=32, sigma_l=6.0, sigma_r=2.0)
  q01, q99 = np.array(st["action"]["q01"]), np.array(st["action"]["q99"])
  zero_arm = transforms.normalize_actions(np.zeros((1, 7)), q01, q99)[0, :6]
  saw_flip = False
  for i in range(ds.num_episodes):
    traj = transforms.standardize_bridge(ds[i], "")
    frames = tf.flat_map(i)
    T = len(traj)
    assert len(frames) == T
    norm = transforms.normalize_actions(traj.actions, q01, q99)
    assert np.all(np.abs(norm[:, :6]) <= 1.0)
    w = weighting.trajectory_weights(traj.actions[:, 6], 6.0, 2.0)
    for t, f in enumerate(frames):
      j = np.arange(16)
      np.testing.assert_array_equal(f["action_pad"], t + j >= T)
      real = ~f["action_pad"]
      np.testing.assert_array_equal(f["actions"][real], norm[t:t + real.sum()])
      np.testing.assert_allclose(f["actions"][~real, :6], np.broadcast_to(zero_arm, (int((~real).sum()), 6)))
      np.testing.assert_array_equal(f["actions"][~real, 6], norm[-1, 6])  # gripper repeats
      np.testing.assert_allclose(f["traj_weight"], w[np.minimum(t + j, T - 1)])
      assert f["router_label"] == int(w[t] > 0.5)
      n = int(f["token_mask"].sum())
      assert tok.decode(f["tokens"][:n]) == format_prompt(traj.instruction)  # text survives
    for u in weighting.gripper_transitions(traj.actions[:, 6]):
      saw_flip = True
      assert frames[u]["traj_weight"][0] == pytest.approx(1.0)  # weights peak at the flip
      assert frames[u]["router_label"] == 1
      assert w.argmax() in weighting.gripper_transitions(traj.actions[:, 6])
  assert saw_flip, "the real shard has gripper flips"


# ----------------------------------------------------------------------------------------
# The full pipeline.
# ----------------------------------------------------------------------------------------
def test_batches_validate_and_iterator_state_round_trips(bridge, cache):
  c = debug_config(OXE_DEBUG, cache)
  it = pipeline.make_dataset(c, split="train", seed=3)
  b = next(it)
  batch_lib.validate(b, c)
  assert np.all(np.abs(b["actions"][..., :6]) <= 1.0)
  assert set(np.unique(b["actions"][..., 6])) <= {0.0, 1.0}
  assert b["tokens"][:, 0].tolist() == [1] * 8 and b["token_mask"][:, 0].all()
  for _ in range(4):
    next(it)
  state = it.get_state()
  json.dumps(state)  # small and JSON-able: goes into the checkpoint
  expected = [next(it) for _ in range(5)]  # crosses a shuffle window and an epoch
  resumed = pipeline.make_dataset(c, split="train", seed=3)
  resumed.set_state(state)
  for a, r in zip(expected, (next(resumed) for _ in range(5))):
    for k in batch_lib.KEYS:
      np.testing.assert_array_equal(a[k], r[k], err_msg=k)
  other = next(pipeline.make_dataset(c, split="train", seed=4))
  assert not np.array_equal(other["image"], b["image"])


def test_in_memory_frames_match_streaming_and_state_round_trips(bridge, cache):
  """data.in_memory on the real shard: the same frames as the streaming pipeline (same
  per-episode transform), a per-host share, and a resumable iterator."""
  c = debug_config(OXE_DEBUG, cache, in_memory=True, augment=False)
  ds, st, lengths, _ = bridge
  handles = pipeline.open_datasets(c)
  tok = pipeline.make_tokenizer(c, handles)
  table = pipeline.load_frames(handles[0], tok, c, range(ds.num_episodes))
  assert len(table["image"]) == st["num_transitions"] == int(np.sum(lengths))
  assert table["image"].shape[1:] == (64, 64, 3) and table["image"].dtype == np.uint8
  it = pipeline.make_dataset(c, split="train", seed=3, handles=handles, tokenizer=tok)
  b = next(it)
  batch_lib.validate(b, c)
  # every in-memory example is a frame of the streaming pipeline (actions + tokens equal)
  stream = pipeline.make_dataset(debug_config(OXE_DEBUG, cache, augment=False), split="train", seed=0)
  seen = set()
  for _ in range(60):
    sb = next(stream)
    seen |= {np.concatenate([sb["actions"][i].ravel(), sb["tokens"][i]]).tobytes()
             for i in range(len(sb["actions"]))}
  rows = [np.concatenate([b["actions"][i].ravel(), b["tokens"][i]]).tobytes() for i in range(8)]
  assert sum(r in seen for r in rows) >= 6  # 480 of ~1.1k frames streamed: most rows seen
  for _ in range(3):
    next(it)
  state = it.get_state()
  json.dumps(state)
  expected = [next(it) for _ in range(3)]
  resumed = pipeline.make_dataset(c, split="train", seed=3, handles=handles, tokenizer=tok)
  resumed.set_state(state)
  for a, r in zip(expected, (next(resumed) for _ in range(3))):
    for k in batch_lib.KEYS:
      np.testing.assert_array_equal(a[k], r[k], err_msg=k)
  with pytest.raises(ValueError, match="in_memory"):
    resumed.set_state({"epoch": 0})
  half = pipeline.make_in_memory_dataset(c, process_index=1, process_count=2, handles=handles, tokenizer=tok)
  assert half.batch_size == 4 and half.n == int(np.sum(lengths[1::2]))


def _jitter_float32(image, rng):
  """The colour jitter of images' module doc, step by step in float32 on [0, 1]: the
  formulation `images.jitter_matrix` folds into one affine map."""
  x = image.astype(np.float32) * (1.0 / 255.0)
  x += rng.uniform(-0.2, 0.2)
  c = rng.uniform(0.8, 1.2)
  x = (x - x.mean()) * c + x.mean()
  s = rng.uniform(0.8, 1.2)
  theta = rng.uniform(-0.05, 0.05) * 2.0 * np.pi
  yiq = np.array([[0.299, 0.587, 0.114], [0.595716, -0.274453, -0.321263],
                  [0.211456, -0.522591, 0.311135]], np.float32)
  chroma = np.array([[1, 0, 0], [0, s * np.cos(theta), -s * np.sin(theta)],
                     [0, s * np.sin(theta), s * np.cos(theta)]], np.float32)
  x = x @ (np.linalg.inv(yiq) @ chroma @ yiq).T
  return (np.clip(x, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def test_color_jitter_is_the_float_formulation_to_one_level(bridge):
  """images.color_jitter (one affine map per pixel in PIL) against the float32 step-by-step
  formulation, on real frames resized to 224 and on noise (colours clipped at both ends):
  the same random draws, the same rounding, values differ by at most 1 in a few pixels
  (float32 rounding of the folded matrix)."""
  from damvla_jax.data import images
  ds = bridge[0]
  rng = np.random.default_rng(0)
  tests = [images.resize(images.decode_jpeg(j), 224, "lanczos")
           for i in (0, 9, 18) for j in ds[i]["steps"]["observation"]["image_0"][::10]]
  tests += [rng.integers(0, 256, (37, 53, 3), dtype=np.uint8) for _ in range(8)]
  differ = total = 0
  for k, im in enumerate(tests):
    for strength in range(3):  # the same seed: the same draws on both sides
      r1, r2 = np.random.default_rng((k, strength)), np.random.default_rng((k, strength))
      ours, ref = images.color_jitter(im, r1), _jitter_float32(im, r2)
      assert r1.bit_generator.state == r2.bit_generator.state  # four draws each, same order
      assert ours.shape == im.shape and ours.dtype == np.uint8
      d = np.abs(ours.astype(np.int16) - ref)
      assert d.max() <= 1, (k, strength, d.max())
      differ, total = differ + int((d > 0).sum()), total + d.size
  assert differ / total < 1e-3, differ / total
  assert any(np.any(images.color_jitter(im, np.random.default_rng(1)) != im) for im in tests)
  # preprocess (augment) = random crop box -> lanczos resize -> jitter, one rng in that order
  img = images.decode_jpeg(ds[3]["steps"]["observation"]["image_0"][5])
  r1, r2 = np.random.default_rng(7), np.random.default_rng(7)
  box = images.random_crop_box(64, 64, r2)
  np.testing.assert_array_equal(images.preprocess_decoded(img, 224, r1, augment=True),
                                images.color_jitter(images.resize(img, 224, "lanczos", box=box), r2))


def test_resolve_num_workers_counts_available_cores(monkeypatch):
  assert pipeline.resolve_num_workers(0) == 0 and pipeline.resolve_num_workers(3) == 3
  monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 5, 7}, raising=False)
  assert pipeline.resolve_num_workers(-1) == 3  # the cores this process may use, not cpu_count
  monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {4}, raising=False)
  assert pipeline.resolve_num_workers(-1) == 0  # one core: decode in process
  with pytest.raises(ValueError, match="num_workers=-2"):
    pipeline.resolve_num_workers(-2)


def test_per_host_shards_are_disjoint_and_local_batch(bridge, cache):
  c = debug_config(OXE_DEBUG, cache, shuffle_buffer=0, augment=False)
  seen = []
  for p in range(2):
    it = pipeline.make_dataset(c, process_index=p, process_count=2, seed=0)
    b = next(it)
    assert b["image"].shape[0] == 4  # batch_size // process_count
    hs = pipeline.open_datasets(c)
    eps = grain_episode_order(hs[0], p, 2)
    seen.append(set(eps))
  assert seen[0].isdisjoint(seen[1]) and len(seen[0] | seen[1]) == 25


def grain_episode_order(handle, p, n):
  import grain
  return list(grain.MapDataset.range(handle.ds.num_episodes)[p::n])


def test_global_batch_assembles_sharded_arrays(bridge, cache):
  import jax
  c = debug_config(OXE_DEBUG, cache, shuffle_buffer=0)
  b = next(pipeline.make_dataset(c, seed=0))
  n = min(len(jax.devices()), 8)
  mesh = jax.make_mesh((n,), ("data",), axis_types=(jax.sharding.AxisType.Auto,))
  g = pipeline.global_batch(b, mesh)
  assert g["image"].shape == b["image"].shape and len(g["image"].sharding.device_set) == n
  np.testing.assert_array_equal(np.asarray(g["actions"]), b["actions"])


def test_array_record_conversion_gives_identical_episodes_and_tfds_reads_it(bridge, cache, tmp_path):
  out = rlds_writer.convert_to_array_record(BRIDGE_DIR, tmp_path)
  ar = rlds.open_rlds(tmp_path, "bridge_dataset", "train")
  tr = rlds.open_rlds(OXE_DEBUG, "bridge_dataset", "train")
  assert ar.file_format == "array_record" and len(ar) == len(tr) == 25
  for i in (0, 7, 24):
    assert ar.source[i] == tr.source[i]
  src = tfds.builder_from_directory(str(out)).as_data_source("train")
  step = src[7]["steps"][3]
  np.testing.assert_array_equal(step["observation"]["state"], tr[7]["steps"]["observation"]["state"][3])
  c = debug_config(tmp_path, cache)
  batch_lib.validate(next(pipeline.make_dataset(c, seed=0)), c)


# ----------------------------------------------------------------------------------------
# Synthetic Fractal in the real layout, and the bridge_rt_1 mixture.
# ----------------------------------------------------------------------------------------
def fractal_episode(rng, cmd, size=(16, 20), text="pick coke can"):
  T = len(cmd)
  return {"steps": {
      "observation": {"image": rng.integers(0, 256, (T, *size, 3), dtype=np.uint8),
                      "natural_language_instruction": [text] * T,
                      "base_pose_tool_reached": rng.normal(size=(T, 7)).astype(np.float32),
                      "gripper_closed": np.zeros((T, 1), np.float32)},
      "action": {"world_vector": rng.normal(0, 0.1, (T, 3)).astype(np.float32),
                 "rotation_delta": rng.normal(0, 0.1, (T, 3)).astype(np.float32),
                 "gripper_closedness_action": np.asarray(cmd, np.float32)[:, None],
                 "terminate_episode": np.zeros((T, 3), np.int32)},
  }}


def test_fractal_relative_gripper_becomes_absolute(tmp_path):
  rng = np.random.default_rng(0)
  cmds = [[0, 0, 0.5, 0, 0.05, -0.6, 0, 0],  # close at 2, open at 5; starts open
          [0, -1, 0, 1, 1, 0],  # first command opens: starts closed
          [0, 0.05, -0.05, 0]]  # no command above threshold: open throughout
  expect = [[1, 1, 0, 0, 0, 1, 1, 1], [0, 1, 1, 0, 0, 0], [1, 1, 1, 1]]
  eps = [fractal_episode(rng, c) for c in cmds]
  root = rlds_writer.write_rlds_dataset(tmp_path, "fractal20220817_data", eps, version="0.1.0",
                                        image_size=(16, 20))
  ds = rlds.open_rlds(tmp_path, "fractal20220817_data", "train")
  assert ds.image_keys()["steps/observation/image"] == (16, 20, 3)
  for i, (ep, want) in enumerate(zip(eps, expect)):
    traj = transforms.standardize_fractal(ds[i], ds.where(i))
    np.testing.assert_array_equal(traj.actions[:, 6], want)
    np.testing.assert_array_equal(traj.actions[:, :3], ep["steps"]["action"]["world_vector"])
    np.testing.assert_array_equal(traj.actions[:, 3:6], ep["steps"]["action"]["rotation_delta"])
    assert traj.instruction == "pick coke can"
  assert root.name == "0.1.0"


def test_bridge_rt_1_mixture_samples_both_by_transitions(bridge, cache, tmp_path):
  rng = np.random.default_rng(1)
  data = tmp_path / "oxe"
  (data / "bridge_dataset").mkdir(parents=True)
  os.symlink(BRIDGE_DIR, data / "bridge_dataset" / "1.0.0")
  eps = [fractal_episode(rng, [0, 0.5, 0, 0, -0.5, 0, 0, 0, 0, 0] * 2, text="open drawer") for _ in range(10)]
  rlds_writer.write_rlds_dataset(data, "fractal20220817_data", eps, version="0.1.0", image_size=(16, 20))
  c = debug_config(data, cache, name="bridge_rt_1", shuffle_buffer=0, augment=False)
  handles = pipeline.open_datasets(c)
  assert [h.spec.name for h in handles] == ["bridge_dataset", "fractal20220817_data"]
  assert [h.num_transitions for h in handles] == [200, 200]
  tok = pipeline.make_tokenizer(c, handles)
  it = pipeline.make_dataset(c, seed=0, handles=handles, tokenizer=tok)
  texts = []
  for _ in range(10):
    b = next(it)
    batch_lib.validate(b, c)
    texts += [tok.decode(t[m]) for t, m in zip(b["tokens"], b["token_mask"])]
  frac = sum("open drawer" in t for t in texts) / len(texts)
  assert 0.35 <= frac <= 0.65  # equal transitions, equal weights: about half each


# ----------------------------------------------------------------------------------------
# Corrupt and mismatched input.
# ----------------------------------------------------------------------------------------
def _copy_bridge(tmp_path) -> Path:
  _need_bridge()
  d = tmp_path / "bridge_dataset" / "1.0.0"
  shutil.copytree(BRIDGE_DIR, d)
  for p in d.iterdir():
    p.chmod(0o644)
  return d


def test_empty_directory_is_an_error_naming_it(tmp_path):
  with pytest.raises(rlds.RLDSError, match=f"{tmp_path}.*bridge_dataset"):
    rlds.open_rlds(tmp_path, "bridge_dataset", "train")


def test_truncated_shard_names_the_file(tmp_path):
  d = _copy_bridge(tmp_path)
  shard = d / "bridge_dataset-train.tfrecord-00000-of-00001"
  shard.write_bytes(shard.read_bytes()[:-1000])
  with pytest.raises(rlds.RLDSError, match=r"bridge_dataset-train.tfrecord-00000-of-00001.*truncated"):
    rlds.open_rlds(tmp_path, "bridge_dataset", "train").source
  (d / "bridge_dataset-val.tfrecord-00000-of-00001").unlink()
  with pytest.raises(rlds.RLDSError, match="bridge_dataset-val.tfrecord-00000-of-00001.*missing"):
    rlds.open_rlds(tmp_path, "bridge_dataset", "val")


def test_missing_feature_key_names_file_and_key(tmp_path, cache):
  rng = np.random.default_rng(0)
  f = rlds_writer.bridge_features((16, 16))
  steps = dict(f["steps"].feature.items())
  steps.pop("language_instruction")
  feats = tfds.features.FeaturesDict({"steps": tfds.features.Dataset(steps),
                                      "episode_metadata": f["episode_metadata"]})
  T = 5
  ep = {"steps": {"observation": {"image_0": rng.integers(0, 255, (T, 16, 16, 3), dtype=np.uint8),
                                  "state": rng.normal(size=(T, 7)).astype(np.float32)},
                  "action": rng.normal(size=(T, 7)).astype(np.float32)}}
  rlds_writer.write_rlds_dataset(tmp_path, "bridge_dataset", [ep], features=feats)
  ds = rlds.open_rlds(tmp_path, "bridge_dataset", "train")
  with pytest.raises(rlds.RLDSError, match=r"bridge_dataset-train.tfrecord-00000-of-00001 \(episode 0\).*steps/language_instruction"):
    stats_lib.compute_stats(ds, transforms.BRIDGE)


def test_wrong_image_shape_names_file_and_key(tmp_path, cache):
  rng = np.random.default_rng(0)
  ep = {"steps": {"observation": {"image_0": rng.integers(0, 255, (6, 16, 16, 3), dtype=np.uint8),
                                  "state": rng.normal(size=(6, 7)).astype(np.float32)},
                  "action": rng.normal(size=(6, 7)).astype(np.float32),
                  "language_instruction": ["x"] * 6}}
  d = rlds_writer.write_rlds_dataset(tmp_path, "bridge_dataset", [ep] * 2, image_size=(16, 16))
  fj = d / "features.json"
  fj.write_text(fj.read_text().replace('"16"', '"32"'))  # features.json now claims 32x32
  c = debug_config(tmp_path, cache, shuffle_buffer=0)
  with pytest.raises(ValueError, match=r"bridge_dataset-train.tfrecord-00000-of-00001 \(episode \d\) steps/observation/image_0.*\[16, 16, 3\].*\[32, 32, 3\]"):
    next(pipeline.make_dataset(c, seed=0))
