"""Policy server under load, with and without a hostile client (loopback only).

  python benchmarks/serve_load.py --clients=4 --rate-hz=2 --duration-s=30 --out=serve_load.json
  python benchmarks/serve_load.py --connect=127.0.0.1:8000 ...   # a server already running

Starts `python -m damvla_jax.serve --config=debug --random-init` on 127.0.0.1 (a free port;
--server-args adds flags) unless --connect names one, and waits until it listens. Then, per
round, two phases of --duration-s each:
  quiet    --clients well-behaved clients, each on its own connection, sending one request
           every 1/--rate-hz s (a fixed schedule: a late reply delays the next send, never
           skips it) with a camera-sized image (--image) and a task instruction;
  hostile  the same clients, plus one client at --hostile-rate-hz that cycles image sizes
           (1x1 to 1023x719) and instruction lengths (short, the longest the text field
           holds, past its tokens, past its characters: the last two are refused).
--warmup-s of quiet traffic come first, unrecorded. Latency is from a request's send to its
reply, per well-behaved request. Printed and written to --out: p50 / p99 / max and error
counts per phase, the hostile client's replies, the server's compiles since start-up
(/healthz), and whether the well-behaved p99 (the median over rounds of each phase's) moved
by more than --threshold (20%) from the quiet phases to the hostile ones. Bounded: at most
duration x rate requests per client and phase, and the whole run stops at --deadline-s.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.error

import numpy as np

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)

from damvla_jax import client as client_lib  # noqa: E402

_T0 = time.perf_counter()
INSTRUCTIONS = ("put the spoon on the towel", "put carrot on plate",
                "stack the green block on the yellow block", "put eggplant into yellow basket")
HOSTILE_SIZES = ((1, 1), (16, 16), (37, 91), (64, 64), (97, 131), (160, 120), (240, 320),
                 (480, 640), (719, 1023))


def log(msg: str) -> None:
  print(f"[serve_load {time.perf_counter() - _T0:7.1f}s] {msg}", file=sys.stderr, flush=True)


def hostile_instructions(max_text_len: int, max_chars: int) -> list[str]:
  """Short, long (near the text field's limit in words), past its tokens, past its characters."""
  words = "put the carrot on plate and stack green block yellow towel spoon".split()
  near = " ".join(words[i % len(words)] for i in range(max(1, max_text_len // 2 - 8)))
  past_tokens = " ".join(words[i % len(words)] for i in range(2 * max_text_len))
  return [INSTRUCTIONS[1], near, past_tokens, "x" * (max_chars + 1), "\u00e9\u4e2d" * 40]


class Client(threading.Thread):
  """One connection: a request every `period_s` until `stop_at`, at most `max_requests`."""

  def __init__(self, port: int, host: str, api_key: str | None, requests, period_s: float,
               stop_at: float, max_requests: int):
    super().__init__(daemon=True)
    self.port, self.host, self.api_key = port, host, api_key
    self.requests, self.period_s, self.stop_at = requests, period_s, stop_at
    self.max_requests = max_requests
    self.latencies: list[float] = []
    self.errors: list[str] = []
    self.failure: str | None = None

  def run(self) -> None:
    try:
      with client_lib.PolicyClient(self.host, self.port, timeout=60, api_key=self.api_key) as c:
        t_next = time.perf_counter()
        for i in range(self.max_requests):
          now = time.perf_counter()
          if now >= self.stop_at:
            break
          if t_next > now:
            time.sleep(t_next - now)
          t_next += self.period_s
          image, instruction = self.requests(i)
          t0 = time.perf_counter()
          reply = c.request({"image": image, "instruction": instruction})
          self.latencies.append(time.perf_counter() - t0)
          if reply.get("type") != "result":
            self.errors.append(str(reply.get("error"))[:200])
    except Exception as e:  # reported in the phase's row
      self.failure = f"{type(e).__name__}: {e}"


def stats_ms(latencies: list[float]) -> dict:
  if not latencies:
    return dict(n=0)
  ms = np.asarray(latencies) * 1e3
  return dict(n=int(ms.size), p50_ms=float(np.percentile(ms, 50)), p99_ms=float(np.percentile(ms, 99)),
              max_ms=float(ms.max()))


def run_phase(name: str, args, host: str, port: int, meta: dict, hostile: bool,
              duration_s: float | None = None) -> dict:
  s = int(meta["image_size"])
  h, w = (int(v) for v in args.image.lower().split("x")) if args.image else (s, s)
  rng = np.random.default_rng(0)
  frames = [rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for _ in range(4)]
  duration_s = args.duration_s if duration_s is None else duration_s
  stop_at = time.perf_counter() + duration_s
  n_max = int(duration_s * args.rate_hz) + 1
  good = [Client(port, host, args.api_key, lambda i, k=k: (frames[(i + k) % 4], INSTRUCTIONS[k % 4]),
                 1.0 / args.rate_hz, stop_at, n_max) for k in range(args.clients)]
  bad = None
  if hostile:
    texts = hostile_instructions(int(meta["max_text_len"]), int(meta["max_instruction_chars"]))
    sizes = HOSTILE_SIZES

    def hostile_request(i):
      hh, ww = sizes[i % len(sizes)]
      return rng.integers(0, 256, (hh, ww, 3), dtype=np.uint8), texts[i % len(texts)]
    bad = Client(port, host, args.api_key, hostile_request, 1.0 / args.hostile_rate_hz, stop_at,
                 int(duration_s * args.hostile_rate_hz) + 1)
  threads = good + ([bad] if bad else [])
  for t in threads:
    t.start()
  for t in threads:
    t.join(duration_s + 120)
  row = dict(phase=name, clients=args.clients, rate_hz=args.rate_hz, duration_s=duration_s,
             image=f"{h}x{w}", **stats_ms([x for t in good for x in t.latencies]),
             errors=sum(len(t.errors) for t in good),
             failures=[t.failure for t in good if t.failure],
             error_samples=sorted({e for t in good for e in t.errors})[:3])
  if bad:
    row["hostile"] = dict(rate_hz=args.hostile_rate_hz, sent=len(bad.latencies),
                          error_replies=len(bad.errors), failure=bad.failure,
                          **{k: v for k, v in stats_ms(bad.latencies).items() if k != "n"})
  log(f"{name}: " + json.dumps({k: v for k, v in row.items() if k != "error_samples"}))
  return row


def free_port() -> int:
  with socket.socket() as sock:
    sock.bind(("127.0.0.1", 0))
    return sock.getsockname()[1]


def wait_healthy(host: str, port: int, proc, deadline: float) -> dict:
  while True:
    if proc is not None and proc.poll() is not None:
      raise RuntimeError(f"the server exited with {proc.returncode} before listening")
    try:
      return client_lib.health(host, port, timeout=2)
    except (urllib.error.URLError, ConnectionError, OSError):
      if time.perf_counter() > deadline:
        raise TimeoutError("the server did not start listening before --deadline-s")
      time.sleep(0.5)


def main(argv=None) -> None:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--clients", type=int, default=4, help="well-behaved clients")
  p.add_argument("--rate-hz", type=float, default=2.0, help="requests per second per client")
  p.add_argument("--hostile-rate-hz", type=float, default=2.0, help="the hostile client's rate")
  p.add_argument("--duration-s", type=float, default=30.0, help="seconds per phase")
  p.add_argument("--rounds", type=int, default=2, help="quiet + hostile pairs (p99: their median)")
  p.add_argument("--warmup-s", type=float, default=5.0, help="unrecorded quiet traffic first")
  p.add_argument("--image", default="128x128", help="well-behaved image HxW (empty: the model's)")
  p.add_argument("--threshold", type=float, default=0.2, help="p99 change that counts as moved")
  p.add_argument("--connect", default="", help="HOST:PORT of a running server (loopback)")
  p.add_argument("--api-key", default=None, help="the server's key (default: $DAMVLA_API_KEY)")
  p.add_argument("--server-args", default="--max-batch=8",
                 help="extra flags of the server this script starts")
  p.add_argument("--deadline-s", type=float, default=1800.0, help="the whole run's limit")
  p.add_argument("--out", default="", help="JSON with every phase")
  args = p.parse_args(argv)
  deadline = time.perf_counter() + args.deadline_s
  proc, log_file = None, None
  if args.connect:
    host, port = args.connect.rsplit(":", 1)
    port = int(port)
    if host not in ("127.0.0.1", "localhost", "::1"):
      p.error("--connect: loopback only (this is a load generator)")
  else:
    host, port = "127.0.0.1", free_port()
    cmd = [sys.executable, "-m", "damvla_jax.serve", "--config=debug", "--random-init",
           f"--host={host}", f"--port={port}", *shlex.split(args.server_args)]
    log_file = tempfile.NamedTemporaryFile("w+", prefix="serve_load-", suffix=".log", delete=False)
    log(f"starting: {shlex.join(cmd)} (log: {log_file.name})")
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=log_file, stderr=subprocess.STDOUT)
  try:
    t0 = time.perf_counter()
    wait_healthy(host, port, proc, deadline)
    start_s = time.perf_counter() - t0
    with client_lib.PolicyClient(host, port, api_key=args.api_key) as c:
      meta = c.metadata
    meta.setdefault("max_instruction_chars", 16 * int(meta["max_text_len"]))  # older servers
    log(f"listening after {start_s:.1f} s; config {meta['config']}, image size {meta['image_size']}")
    if args.warmup_s > 0:
      run_phase("warm-up (not recorded)", args, host, port, meta, False, args.warmup_s)
    rows = []
    for r in range(args.rounds):
      for name, hostile in (("quiet", False), ("hostile", True)):
        if time.perf_counter() + args.duration_s > deadline:
          log("--deadline-s reached: stopping")
          break
        rows.append(dict(round=r, **run_phase(name, args, host, port, meta, hostile)))
    health = client_lib.health(host, port)
  finally:
    if proc is not None:
      proc.terminate()
      proc.wait(30)
  quiet = [x["p99_ms"] for x in rows if x["phase"] == "quiet" and x.get("n")]
  loud = [x["p99_ms"] for x in rows if x["phase"] == "hostile" and x.get("n")]
  summary = dict(server_start_s=start_s, compiles_since_start=health.get("compiles_since_start"),
                 served=health.get("served"), errors=health.get("errors"))
  if quiet and loud:
    change = float(np.median(loud)) / float(np.median(quiet)) - 1.0
    summary.update(p99_quiet_ms=float(np.median(quiet)), p99_hostile_ms=float(np.median(loud)),
                   p99_change=change, moved=abs(change) > args.threshold, threshold=args.threshold)
  print("| round | phase | requests | p50 ms | p99 ms | max ms | errors | hostile sent / refused |")
  print("|---|---|---|---|---|---|---|---|")
  for x in rows:
    hs = x.get("hostile")
    print(f"| {x['round']} | {x['phase']} | {x.get('n', 0)} | {x.get('p50_ms', float('nan')):.1f} | "
          f"{x.get('p99_ms', float('nan')):.1f} | {x.get('max_ms', float('nan')):.1f} | {x['errors']} | "
          + (f"{hs['sent']} / {hs['error_replies']} |" if hs else "- |"))
  print(json.dumps(summary))
  if args.out:
    with open(args.out, "w") as f:
      json.dump(dict(argv=sys.argv, machine=dict(platform=platform.platform(), cpus=os.cpu_count()),
                     metadata={k: v for k, v in meta.items() if k != "type"}, rows=rows,
                     summary=summary), f, indent=1, default=str)


if __name__ == "__main__":
  main()
