"""Data pipeline throughput: samples/s, samples per CPU-second and RSS (SPEC §2).

Runs the full pipeline (read + parse + standardise + chunk + weights + tokens + window shuffle +
JPEG decode + resize + augment + batch) on the real Bridge shard repeated, at the model's image
size (224 by default), for each worker count, and the tf.data pipeline Octo / OpenVLA build
(`make_tf_data`) in the same process. Every iterator is kept alive and they are measured in
turn, `--rounds` times: on a shared machine only the same round's numbers compare.

  python benchmarks/data_throughput.py --workers 0,1,2 --seconds 12 --rounds 3 [--source-image-size 256]
  python benchmarks/data_throughput.py --workers -1 --memory --seconds 600   # RSS over time
  python benchmarks/data_throughput.py --stages [--source-image-size 256]    # per-stage profile

`--workers -1` is one worker per available core (`data.num_workers = -1`). Samples per
CPU-second count the user + system time of this process and its workers, so they give what one
core does whatever else runs on the machine. The tf.data comparison runs only if `tensorflow`
is importable (`pip install -e '.[tfdata]'`); it is not a dependency and is skipped otherwise.
"""

from __future__ import annotations

import argparse
import json
import os
import threading
import time


def _tree_pids() -> list[int]:
  pids, todo = [], [os.getpid()]
  while todo:  # the whole process tree (Grain workers are children, maybe of other threads)
    pid = todo.pop()
    pids.append(pid)
    try:
      for task in os.listdir(f"/proc/{pid}/task"):
        todo += [int(k) for k in open(f"/proc/{pid}/task/{task}/children").read().split()]
    except OSError:
      pass
  return pids


def _rss_mib_of_tree() -> float:
  """Current RSS of this process and its children (workers), MiB, from /proc."""
  total = 0
  for p in _tree_pids():
    try:
      for line in open(f"/proc/{p}/status"):
        if line.startswith("VmRSS:"):
          total += int(line.split()[1])
    except OSError:
      pass
  return total / 1024.0


def _cpu_s_of_tree() -> float:
  """CPU seconds (user + system) used so far by this process and its live children."""
  tick = os.sysconf("SC_CLK_TCK")
  total = 0.0
  for pid in _tree_pids():
    try:
      fields = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
      total += (int(fields[11]) + int(fields[12])) / tick  # utime, stime
    except (OSError, IndexError, ValueError):
      pass
  return total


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


def ours_config(args, workers: int):
  from damvla_jax import config as cfg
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
  return c


def make_ours(args, workers: int):
  """Our pipeline's iterator (`data.num_workers = workers`; -1 = one per available core)."""
  from damvla_jax.data import pipeline
  return pipeline.make_dataset(ours_config(args, workers), seed=0)


class RSSMonitor:
  """Peak and a trace (every ~5 s) of the process tree's RSS, from a thread."""

  def __init__(self):
    self.peak, self.trace = 0.0, []
    self._stop = threading.Event()
    self._t0 = time.time()
    self._th = threading.Thread(target=self._run, daemon=True)
    self._th.start()

  def _run(self):
    last = -1e9
    while not self._stop.is_set():
      rss = _rss_mib_of_tree()
      self.peak = max(self.peak, rss)
      if time.time() - last >= 5.0:
        last = time.time()
        self.trace.append((round(last - self._t0, 1), round(rss, 1)))
      time.sleep(0.2)

  def stop(self):
    self._stop.set()
    self._th.join()


def measure(it, seconds: float, drain: int = 2, pause: float = 0.0) -> dict:
  """samples/s of `it` over `seconds`, and samples per CPU-second of the process tree. First
  `pause` seconds idle (the other pipelines' workers finish refilling their buffers: their CPU
  is not counted here), then `drain` batches (what this pipeline's buffers hold: not counted)."""
  time.sleep(pause)
  for _ in range(drain):
    next(it)
  n, t0, cpu0 = 0, time.time(), _cpu_s_of_tree()
  while time.time() - t0 < seconds:
    n += int(next(it)["image"].shape[0])
  dt = time.time() - t0
  cpu = _cpu_s_of_tree() - cpu0
  return {"samples_per_s": n / dt, "samples": n, "seconds": dt, "cpu_s": cpu,
          "samples_per_cpu_s": n / max(cpu, 1e-9)}


def run_ours(args, workers: int) -> dict:
  """One pipeline alone for args.seconds, with RSS (the memory run)."""
  mon = RSSMonitor()
  t0 = time.time()
  it = make_ours(args, workers)
  next(it)  # warm up (workers start, first window fills)
  warm = time.time() - t0
  rss_start = _rss_mib_of_tree()
  r = measure(it, args.seconds, drain=0)
  rss_end = _rss_mib_of_tree()
  mon.stop()
  del it
  return dict(r, workers=workers, first_batch_s=warm, rss_start_mib=rss_start, rss_end_mib=rss_end,
              peak_rss_mib=mon.peak, rss_trace=mon.trace)


def make_tf_data(args):
  """The equivalent tf.data pipeline as Octo / OpenVLA build it, only when TensorFlow is
  installed (`pip install -e '.[tfdata]'`): RLDS episodes (images not decoded) -> trajectory
  transforms (Bridge relabel: state differences + gripper; 16-step action chunks with the
  index clamped at the end) -> flatten to frames -> shuffle -> decode -> random 90%-area crop
  -> resize -> brightness / contrast / saturation / hue -> batch, every map AUTOTUNE-parallel."""
  import tensorflow as tf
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
  return iter(ds)


def profile_stages(args) -> dict:
  """µs per sample of each stage, run one after another in this process on every frame of the
  shard (`--stage-passes` passes), plus the parent's CPU per sample with workers (the transfer
  from the workers: queue, shared memory, unpickling the state). Stages are timed one by one,
  not through Grain, so their sum is a little below the in-process pipeline's cost."""
  import numpy as np
  import grain
  from damvla_jax import weighting
  from damvla_jax.data import images, pipeline, transforms
  c = ours_config(args, 0)
  handles = pipeline.open_datasets(c)
  h = handles[0]
  tok = pipeline.make_tokenizer(c, handles)
  e2f = pipeline.EpisodeToFrames(h, tok, horizon=c.model.horizon, max_text_len=c.data.max_text_len,
                                 sigma_l=c.weights.sigma_l, sigma_r=c.weights.sigma_r)
  names = ["read", "parse", "standardise", "chunk + weights", "tokenize", "emit frames", "shuffle",
           "JPEG decode", "crop + resize", "augment (colour jitter)", "batch"]
  t = dict.fromkeys(names, 0.0)
  clock = time.process_time  # CPU time: a shared machine slows the wall clock, not this
  frames = []
  for _ in range(args.stage_passes):
    for i in range(h.ds.num_episodes):
      t0 = clock()
      raw = h.ds.source[i]
      t1 = clock()
      ep = h.ds.parse(raw, i)
      t2 = clock()
      transforms.check_episode(ep, h.spec, "")
      traj = h.spec.standardize(ep, "")
      t3 = clock()
      norm = transforms.normalize_actions(traj.actions, e2f.q01, e2f.q99)
      chunks, pad, idx = transforms.make_chunks(norm, c.model.horizon, e2f.pad_arm)
      w = weighting.trajectory_weights(traj.actions[:, 6], c.weights.sigma_l, c.weights.sigma_r)
      weighting.router_labels(w)
      t4 = clock()
      tok.tokenize_batch([traj.instruction], c.data.max_text_len)
      t5 = clock()
      fr = e2f.flat_map(i)  # all of the above again, then the frame dicts: emit = rest
      t6 = clock()
      t["read"] += t1 - t0
      t["parse"] += t2 - t1
      t["standardise"] += t3 - t2
      t["chunk + weights"] += t4 - t3
      t["tokenize"] += t5 - t4
      t["emit frames"] += max(0.0, (t6 - t5) - (t5 - t0))
      frames += fr
  n = len(frames)

  def drain(ds):
    t0 = clock()
    for _ in ds:
      pass
    return clock() - t0

  plain = drain(grain.MapDataset.source(frames).to_iter_dataset())
  t["shuffle"] = drain(grain.experimental.WindowShuffleIterDataset(
      grain.MapDataset.source(frames).to_iter_dataset(), window_size=args.shuffle_buffer, seed=1)) - plain
  rng = np.random.default_rng(0)
  size = args.image_size
  examples = []
  for f in frames:
    t0 = clock()
    img = images.decode_jpeg(f["jpeg"], f["where"], f["image_shape"])
    t1 = clock()
    box = images.random_crop_box(img.shape[0], img.shape[1], rng)
    im = images.Image.fromarray(img).resize((size, size), images.Image.LANCZOS, box=box)
    t2 = clock()
    out = np.asarray(images._jitter_pil(im, rng))
    t3 = clock()
    t["JPEG decode"] += t1 - t0
    t["crop + resize"] += t2 - t1
    t["augment (colour jitter)"] += t3 - t2
    examples.append(dict({k: v for k, v in f.items() if k not in ("jpeg", "where", "image_shape")},
                         image=out))
  plain = drain(grain.MapDataset.source(examples).to_iter_dataset())
  t["batch"] = drain(grain.MapDataset.source(examples).to_iter_dataset().batch(
      args.batch_size, drop_remainder=True)) - plain
  us = {k: 1e6 * v / n for k, v in t.items()}
  # The transfer: the parent's CPU per sample while workers do everything else.
  workers = max(1, _workers(args.stage_workers))
  it = make_ours(args, workers)
  measure(it, 5.0)
  c0, w0 = time.process_time(), time.time()
  r = measure(it, args.seconds, drain=0)
  us[f"transfer to the parent ({workers} workers)"] = 1e6 * (time.process_time() - c0) / r["samples"]
  del it
  # The in-process pipeline end to end, for the sum.
  it = make_ours(args, 0)
  measure(it, 5.0)
  us["(in-process pipeline through Grain, CPU per sample)"] = 1e6 / measure(it, args.seconds)["samples_per_cpu_s"]
  return {"us_per_sample": us, "frames": n, "load": os.getloadavg()}


def _workers(x) -> int:
  from damvla_jax.data import pipeline
  return pipeline.resolve_num_workers(int(x))


def _ratios(row: dict) -> dict:
  """ours (best worker count) / tf.data in one round: by wall-clock samples/s, and by samples
  per CPU-second of the process tree (what a core gives, whatever else runs on the machine)."""
  if "tf.data" not in row:
    return {}
  ours = [r for n, r in row.items() if n.startswith("ours")]
  return {"wall": max(r["samples_per_s"] for r in ours) / row["tf.data"]["samples_per_s"],
          "CPU": max(r["samples_per_cpu_s"] for r in ours) / row["tf.data"]["samples_per_cpu_s"]}


def _load() -> str:
  return "load %.1f %.1f %.1f" % os.getloadavg()


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  p.add_argument("--data-dir", default=os.path.join(os.path.dirname(__file__), "..", "..", "shared", "data", "oxe_debug"))
  p.add_argument("--dataset", default="bridge")
  p.add_argument("--config", default="debug")
  p.add_argument("--workers", default="0,1,2", help="worker counts to compare; -1 = one per available core")
  p.add_argument("--seconds", type=float, default=20.0, help="per measurement")
  p.add_argument("--rounds", type=int, default=3,
                 help="each pipeline (ours per worker count, tf.data) is measured this many times, "
                      "interleaved, every iterator kept alive: on a shared machine the ratio of the "
                      "same round is what compares")
  p.add_argument("--image-size", type=int, default=224)
  p.add_argument("--batch-size", type=int, default=32)
  p.add_argument("--shuffle-buffer", type=int, default=2000)
  p.add_argument("--cache-dir", default="")
  p.add_argument("--no-tf", action="store_true", help="skip the tf.data comparison")
  p.add_argument("--memory", action="store_true",
                 help="one pipeline (the first --workers value) alone for --seconds: RSS over time")
  p.add_argument("--stages", action="store_true", help="the per-stage profile (profile_stages)")
  p.add_argument("--stage-passes", type=int, default=3)
  p.add_argument("--stage-workers", default="-1")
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
  print(f"{os.cpu_count()} CPUs, {len(os.sched_getaffinity(0))} available; {_load()}", flush=True)
  out: dict = {"args": vars(a)}
  if a.stages:
    st = profile_stages(a)
    out["stages"] = st
    total = sum(v for k, v in st["us_per_sample"].items() if not k.startswith("("))
    print(f"per-stage cost, µs per sample ({st['frames']} frames, {a.image_size} px out), {_load()}:")
    for k, v in st["us_per_sample"].items():
      share = "" if k.startswith("(") else f"{100 * v / total:5.1f}%"
      print(f"  {k:40s} {v:8.1f}  {share}")
    print(f"  {'sum':40s} {total:8.1f}  = {1e6 / total:.0f} samples/s on one core")
  elif a.memory:
    w = [int(x) for x in a.workers.split(",") if x != ""][0]
    r = run_ours(a, w)
    out["memory"] = r
    tr = [rss for t, rss in r["rss_trace"] if t >= 60]
    print(f"workers={_workers(w)}: {r['samples_per_s']:.0f} samples/s ({r['samples']} in {r['seconds']:.0f}s), "
          f"RSS {r['rss_start_mib']:.0f} -> {r['rss_end_mib']:.0f} MiB, peak {r['peak_rss_mib']:.0f}; "
          f"from 60 s on {min(tr, default=0):.0f}-{max(tr, default=0):.0f} MiB; {_load()}")
  else:
    its = {}
    for w in [int(x) for x in a.workers.split(",") if x != ""]:
      its[f"ours, {_workers(w)} workers"] = make_ours(a, w)
    if not a.no_tf:
      try:
        its["tf.data"] = make_tf_data(a)
      except ImportError:
        print("tf.data comparison skipped: tensorflow is not installed (optional; not a dependency)")
    for it in its.values():
      next(it)  # warm up: workers start, first shuffle window fills
    rounds = []
    for k in range(a.rounds):
      row = {name: measure(it, a.seconds, pause=3.0) for name, it in its.items()}
      rounds.append(dict(row, load=os.getloadavg()[0]))
      print(f"round {k}: " + "; ".join(f"{n} {r['samples_per_s']:.0f}/s ({r['samples_per_cpu_s']:.0f} per "
                                       f"CPU-second)" for n, r in row.items())
            + "".join(f"; {what} ours (best) / tf.data = {x:.2f}" for what, x in _ratios(row).items())
            + f"; load {rounds[-1]['load']:.1f}", flush=True)
    out["rounds"] = rounds
    import statistics
    for key, what in (("samples_per_s", "samples/s"), ("samples_per_cpu_s", "per CPU-second")):
      med = {n: statistics.median(r[n][key] for r in rounds) for n in its}
      print(f"median {what}: " + ", ".join(f"{n} {v:.0f}" for n, v in med.items()))
    if "tf.data" in its:
      for what in ("wall", "CPU"):
        xs = [_ratios(r)[what] for r in rounds]
        print(f"ours (best) / tf.data, {what}, per round: {', '.join(f'{x:.2f}' for x in xs)}; "
              f"median {statistics.median(xs):.2f}")
  if a.json:
    with open(a.json, "w") as f:
      json.dump(out, f, indent=2, default=str)


if __name__ == "__main__":
  main()
