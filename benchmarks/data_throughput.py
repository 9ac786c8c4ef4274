"""Data pipeline throughput: samples/s and peak RSS against worker count (SPEC §2).

Runs the full pipeline (read + parse + standardise + chunk + weights + tokens + window shuffle +
JPEG decode + resize + augment + batch) on the real Bridge shard repeated, at the model's image
size (224 by default), for each worker count.

  python benchmarks/data_throughput.py --data-dir ../shared/data/oxe_debug --workers 0,1,2 \
      --seconds 20 [--image-size 224] [--batch-size 32]

The tf.data comparison (Octo/OpenVLA's RLDS pipeline, `run_tf_data`) runs only if `tensorflow`
is importable (`pip install -e '.[tfdata]'`); it is not a dependency and is skipped otherwise.
tf.data uses every core (AUTOTUNE); compare it with our best worker count, and per core.
"""

from __future__ import annotations

import argparse
import json
import os
import threading
import time


def _rss_mib_of_tree() -> float:
  """Current RSS of this process and its children (workers), MiB, from /proc."""
  pids, todo = [], [os.getpid()]
  while todo:  # the whole process tree (Grain workers are children, maybe of other threads)
    pid = todo.pop()
    pids.append(pid)
    try:
      for task in os.listdir(f"/proc/{pid}/task"):
        todo += [int(k) for k in open(f"/proc/{pid}/task/{task}/children").read().split()]
    except OSError:
      pass
  total = 0
  for p in pids:
    try:
      for line in open(f"/proc/{p}/status"):
        if line.startswith("VmRSS:"):
          total += int(line.split()[1])
    except OSError:
      pass
  return total / 1024.0


def upscaled_copy(data_dir: str, size: int, out_root: str) -> str:
  """The real Bridge shard with every image resized to size x size (the full release's 256 px
  JPEGs cost more to decode than the debug shard's 64 px), written once through our RLDS
  writer; returns the data dir to benchmark."""
  import numpy as np
  from damvla_jax.data import images, rlds, rlds_writer
  target = os.path.join(out_root, f"bridge_{size}px")
  if os.path.exists(os.path.join(target, "bridge_dataset", "1.0.0", "features.json")):
    return target
  ds = rlds.open_rlds(data_dir, "bridge_dataset", "train")
  eps = []
  for i in range(len(ds)):
    ep = ds[i]
    obs = ep["steps"]["observation"]
    for k in ("image_0", "image_1", "image_2", "image_3"):
      obs[k] = np.stack([images.resize(images.decode_jpeg(b), size, "bicubic") for b in obs[k]])
    ep["steps"]["language_instruction"] = [t.decode() if isinstance(t, bytes) else str(t)
                                           for t in ep["steps"]["language_instruction"]]
    eps.append(ep)
  rlds_writer.write_rlds_dataset(target, "bridge_dataset", eps, features="bridge_dataset",
                                 image_size=(size, size))
  return target


def run_ours(args, workers: int) -> dict:
  from damvla_jax import config as cfg
  from damvla_jax.data import pipeline
  c = cfg.get_config(args.config)
  c.unlock()
  c.batch_size = args.batch_size
  c.model.image_size = args.image_size
  c.data.data_dir = args.data_dir
  c.data.name = args.dataset
  c.data.shuffle_buffer = args.shuffle_buffer
  c.data.augment = True
  c.data.num_workers = workers
  if args.cache_dir:
    c.data.cache_dir = args.cache_dir
  c.lock()
  peak = [0.0]
  trace: list[tuple[float, float]] = []  # (seconds, RSS MiB) every ~5 s
  stop = threading.Event()
  t_start = time.time()

  def sample():
    last = -1e9
    while not stop.is_set():
      rss = _rss_mib_of_tree()
      peak[0] = max(peak[0], rss)
      if time.time() - last >= 5.0:
        last = time.time()
        trace.append((round(last - t_start, 1), round(rss, 1)))
      time.sleep(0.2)

  th = threading.Thread(target=sample, daemon=True)
  th.start()
  it = pipeline.make_dataset(c, seed=0)
  t0 = time.time()
  next(it)  # warm up (workers start, first window fills)
  warm = time.time() - t0
  n, t0 = 0, time.time()
  rss_start = _rss_mib_of_tree()
  while time.time() - t0 < args.seconds:
    n += len(next(it)["image"])
  dt = time.time() - t0
  rss_end = _rss_mib_of_tree()
  stop.set()
  th.join()
  del it
  return {"workers": workers, "samples_per_s": n / dt, "samples": n, "seconds": dt,
          "first_batch_s": warm, "rss_start_mib": rss_start, "rss_end_mib": rss_end,
          "peak_rss_mib": peak[0], "rss_trace": trace}


def run_tf_data(args) -> dict | None:
  """The equivalent tf.data pipeline as Octo / OpenVLA build it, only when TensorFlow is
  installed (`pip install -e '.[tfdata]'`): RLDS episodes (images not decoded) -> trajectory
  transforms (Bridge relabel: state differences + gripper; 16-step action chunks with the
  index clamped at the end) -> flatten to frames -> shuffle -> decode -> random 90%-area crop
  -> resize -> brightness / contrast / saturation / hue -> batch, every map AUTOTUNE-parallel."""
  try:
    import tensorflow as tf
  except ImportError:
    return None
  import tensorflow_datasets as tfds
  tf.random.set_seed(0)
  builder = tfds.builder_from_directory(os.path.join(args.data_dir, "bridge_dataset", "1.0.0"))
  decoders = {"steps": {"observation": {f"image_{i}": tfds.decode.SkipDecoding() for i in range(4)}}}
  ds = builder.as_dataset("train", decoders=decoders, shuffle_files=True).repeat()
  horizon, size = 16, args.image_size

  def traj(ep):
    steps = ep["steps"].batch(100_000).get_single_element()  # RLDS steps dataset -> tensors
    state, action = steps["observation"]["state"], steps["action"]
    t = tf.range(1, tf.shape(state)[0] - 1)
    arm = tf.gather(state, t + 1)[:, :6] - tf.gather(state, t)[:, :6]
    grip = tf.cast(tf.gather(action, t)[:, 6:] > 0.5, tf.float32)
    acts = tf.concat([arm, grip], axis=1)
    n = tf.shape(acts)[0]
    idx = tf.minimum(tf.range(n)[:, None] + tf.range(horizon)[None], n - 1)
    return tf.data.Dataset.from_tensor_slices({
        "jpeg": tf.gather(steps["observation"]["image_0"], t),
        "actions": tf.gather(acts, idx),
        "language_instruction": tf.gather(steps["language_instruction"], t)})

  ds = ds.flat_map(traj).shuffle(args.shuffle_buffer)

  def frame(x):
    img = tf.image.convert_image_dtype(tf.io.decode_jpeg(x["jpeg"], channels=3), tf.float32)
    side = tf.cast(tf.cast(tf.shape(img)[0], tf.float32) * (0.9 ** 0.5), tf.int32)
    img = tf.image.random_crop(img, tf.stack([side, side, 3]))
    img = tf.image.resize(img, (size, size), method="lanczos3", antialias=True)
    img = tf.image.random_brightness(img, 0.2)
    img = tf.image.random_contrast(img, 0.8, 1.2)
    img = tf.image.random_saturation(img, 0.8, 1.2)
    img = tf.image.random_hue(img, 0.05)
    img = tf.cast(tf.clip_by_value(img, 0.0, 1.0) * 255.0 + 0.5, tf.uint8)
    return {"image": img, "actions": x["actions"], "language_instruction": x["language_instruction"]}

  ds = ds.map(frame, num_parallel_calls=tf.data.AUTOTUNE).batch(args.batch_size).prefetch(2)
  it = iter(ds)
  next(it)
  rss_start = _rss_mib_of_tree()
  n, t0 = 0, time.time()
  while time.time() - t0 < args.seconds:
    n += int(next(it)["image"].shape[0])
  return {"tf_data_samples_per_s": n / (time.time() - t0), "tf_version": tf.__version__,
          "rss_start_mib": rss_start, "rss_end_mib": _rss_mib_of_tree()}


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  p.add_argument("--data-dir", default=os.path.join(os.path.dirname(__file__), "..", "..", "shared", "data", "oxe_debug"))
  p.add_argument("--dataset", default="bridge")
  p.add_argument("--config", default="debug")
  p.add_argument("--workers", default="0,1,2")
  p.add_argument("--seconds", type=float, default=20.0)
  p.add_argument("--image-size", type=int, default=224)
  p.add_argument("--batch-size", type=int, default=32)
  p.add_argument("--shuffle-buffer", type=int, default=2000)
  p.add_argument("--cache-dir", default="")
  p.add_argument("--json", default="", help="also write the results here")
  p.add_argument("--source-image-size", type=int, default=0,
                 help="benchmark a copy of the shard with its images resized to this size "
                      "(256 = the full Bridge release), written once under --cache-dir")
  a = p.parse_args(argv)
  a.data_dir = os.path.abspath(a.data_dir)
  if a.source_image_size:
    a.data_dir = upscaled_copy(a.data_dir, a.source_image_size,
                               a.cache_dir or os.path.expanduser("~/.cache/damvla_jax/bench"))
    print(f"benchmarking {a.data_dir} ({a.source_image_size} px source images)")
  results = []
  for w in [int(x) for x in a.workers.split(",") if x != ""]:
    r = run_ours(a, w)
    results.append(r)
    print(f"workers={w}: {r['samples_per_s']:.0f} samples/s ({r['samples']} in {r['seconds']:.1f}s), "
          f"first batch {r['first_batch_s']:.1f}s, RSS {r['rss_start_mib']:.0f}->{r['rss_end_mib']:.0f} MiB, "
          f"peak {r['peak_rss_mib']:.0f} MiB", flush=True)
  tfd = run_tf_data(a)
  if tfd is None:
    print("tf.data comparison skipped: tensorflow is not installed (optional; not a dependency)")
  else:
    best = max(r["samples_per_s"] for r in results)
    print(f"tf.data (TF {tfd['tf_version']}): {tfd['tf_data_samples_per_s']:.0f} samples/s, RSS "
          f"{tfd['rss_start_mib']:.0f}->{tfd['rss_end_mib']:.0f} MiB; ours (best) / tf.data = "
          f"{best / tfd['tf_data_samples_per_s']:.2f}")
  if a.json:
    with open(a.json, "w") as f:
      json.dump({"ours": results, "tf_data": tfd, "args": vars(a)}, f, indent=2)


if __name__ == "__main__":
  main()
