"""Data pipeline throughput: samples/s and peak RSS against worker count (issue 3, SPEC §2).

Runs the full pipeline (read + parse + standardise + chunk + weights + tokens + window shuffle +
JPEG decode + resize + augment + batch) on the real Bridge shard repeated, at the model's image
size (224 by default), for each worker count.

  python benchmarks/data_throughput.py --data-dir ../shared/data/oxe_debug --workers 0,1,2 \
      --seconds 20 [--image-size 224] [--batch-size 32]

The tf.data comparison (Octo/OpenVLA's RLDS pipeline) runs only if `tensorflow` is importable;
it is not a dependency of this project and is skipped otherwise.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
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
  stop = threading.Event()

  def sample():
    while not stop.is_set():
      peak[0] = max(peak[0], _rss_mib_of_tree())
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
          "peak_rss_mib": peak[0]}


def run_tf_data(args) -> dict | None:
  """Octo-style tf.data pipeline, only when TensorFlow is installed (it is optional)."""
  try:
    import tensorflow as tf  # noqa: F401
  except ImportError:
    return None
  import tensorflow_datasets as tfds
  builder = tfds.builder_from_directory(os.path.join(args.data_dir, "bridge_dataset", "1.0.0"))
  ds = builder.as_dataset("train").repeat()

  def traj(ep):
    steps = ep["steps"]
    return tf.data.Dataset.from_tensor_slices({"image": steps["observation"]["image_0"],
                                               "action": steps["action"]})

  size = args.image_size
  ds = ds.flat_map(traj).shuffle(args.shuffle_buffer)

  def frame(x):
    img = tf.image.resize(x["image"], (size, size), antialias=True)
    img = tf.image.random_brightness(img / 255.0, 0.2)
    img = tf.image.random_contrast(img, 0.8, 1.2)
    img = tf.image.random_saturation(img, 0.8, 1.2)
    img = tf.image.random_hue(img, 0.05)
    return {"image": tf.cast(tf.clip_by_value(img, 0, 1) * 255, tf.uint8), "action": x["action"]}

  ds = ds.map(frame, num_parallel_calls=tf.data.AUTOTUNE).batch(args.batch_size).prefetch(2)
  it = iter(ds)
  next(it)
  n, t0 = 0, time.time()
  while time.time() - t0 < args.seconds:
    n += int(next(it)["image"].shape[0])
  return {"tf_data_samples_per_s": n / (time.time() - t0)}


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
  a = p.parse_args(argv)
  a.data_dir = os.path.abspath(a.data_dir)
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
    print(f"tf.data: {tfd['tf_data_samples_per_s']:.0f} samples/s; ours / tf.data = "
          f"{best / tfd['tf_data_samples_per_s']:.2f}")
  if a.json:
    with open(a.json, "w") as f:
      json.dump({"ours": results, "tf_data": tfd, "args": vars(a)}, f, indent=2)


if __name__ == "__main__":
  main()
