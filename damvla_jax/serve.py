"""Policy server: `python -m damvla_jax.serve --checkpoint=DIR --port=P` (SPEC §1.7 inference).

A websocket server (the `websockets` package) speaking msgpack-numpy (see damvla_jax/client.py
for the wire format and protocol): a metadata handshake on connect, one reply per request,
HTTP GET /healthz. Requests from all connections go through a batching queue: the first
request waits at most `--batch-wait-ms` for others, up to `--max-batch` are grouped (by image
shape) into one `Policy.act_batch` call, padded to a power-of-two bucket so only
log2(max_batch) + 1 batch sizes are ever compiled (each once per text width the policy cuts
prompts to: --warmup compiles them all). The model runs in a worker thread, so the
event loop keeps accepting connections and answering health checks meanwhile.

Malformed requests (garbage bytes, text frames, wrong image shape / dtype, missing instruction,
payloads over --max-request-mb) get {"type": "error"} replies and the connection stays open;
frames over the hard websocket limit (4x that) close only that connection (code 1009).

  python -m damvla_jax.serve --checkpoint=WORKDIR --port=8000 [--unnorm-key=bridge_orig]
      [--param-dtype=bfloat16] [--quantize=fp8] [--config.model.attention=xla]  # overrides of its config
  python -m damvla_jax.serve --config=debug --random-init --port=8000     # tests, benchmarks
"""

from __future__ import annotations

import argparse
import asyncio
import concurrent.futures
import dataclasses
import json
import sys
import threading
import time
from http import HTTPStatus
from typing import Any, Sequence

import numpy as np

from damvla_jax.client import PROTOCOL_VERSION, WireError, packb, unpackb

MAX_IMAGE_SIDE = 2048


@dataclasses.dataclass
class _Request:
  image: np.ndarray
  instruction: str
  future: asyncio.Future
  t_enqueue: float


def power_of_two_buckets(max_batch: int) -> tuple[int, ...]:
  """(1, 2, 4, ..., max_batch): the batch sizes the server compiles."""
  out, b = [], 1
  while b < max_batch:
    out.append(b)
    b *= 2
  return tuple(out) + (int(max_batch),)


def bucket_size(n: int, buckets: Sequence[int]) -> int:
  """The smallest bucket >= n (n <= max(buckets))."""
  return min(b for b in buckets if b >= n)


def validate_request(req: Any, max_image_side: int = MAX_IMAGE_SIDE) -> tuple[np.ndarray, str]:
  """-> (image uint8[H, W, 3], instruction); ValueError naming the bad field otherwise."""
  if not isinstance(req, dict):
    raise ValueError(f"request: expected a map with 'image' and 'instruction', got {type(req).__name__}")
  if "image" not in req:
    raise ValueError("request: missing field 'image' (uint8[H, W, 3] ndarray)")
  if "instruction" not in req:
    raise ValueError("request: missing field 'instruction' (string)")
  image, instruction = req["image"], req["instruction"]
  if not isinstance(image, np.ndarray):
    raise ValueError(f"image: expected a uint8[H, W, 3] ndarray, got {type(image).__name__}")
  if image.ndim != 3 or image.shape[-1] != 3:
    raise ValueError(f"image: expected shape [H, W, 3], got {list(image.shape)}")
  if image.dtype != np.uint8:
    raise ValueError(f"image: expected dtype uint8, got {image.dtype}")
  if not (1 <= image.shape[0] <= max_image_side and 1 <= image.shape[1] <= max_image_side):
    raise ValueError(f"image: sides must be in 1..{max_image_side}, got {list(image.shape)}")
  if not isinstance(instruction, str) or not instruction.strip():
    raise ValueError("instruction: expected a non-empty string")
  return image, instruction


class BatchingQueue:
  """Groups concurrent requests into `act_batch` calls (one worker thread runs the model)."""

  def __init__(self, policy, *, max_batch: int = 8, max_wait_ms: float = 2.0,
               buckets: Sequence[int] | None = None):
    self.buckets = tuple(sorted(set(int(b) for b in buckets))) if buckets else power_of_two_buckets(max_batch)
    if self.buckets[0] < 1:
      raise ValueError(f"batch buckets must be >= 1, got {self.buckets}")
    self.policy, self.max_batch, self.max_wait = policy, self.buckets[-1], max_wait_ms / 1000.0
    self._queue: asyncio.Queue[_Request] | None = None
    self._executor = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="damvla-policy")
    self.batches: list[int] = []  # sizes of the batches run (real requests, before padding)
    self._task = None

  def start(self) -> None:
    self._queue = asyncio.Queue()
    self._task = asyncio.get_running_loop().create_task(self._run())

  async def stop(self) -> None:
    if self._task is not None:
      self._task.cancel()
      try:
        await self._task
      except asyncio.CancelledError:
        pass
    self._executor.shutdown(wait=True)

  async def submit(self, image: np.ndarray, instruction: str) -> dict:
    fut = asyncio.get_running_loop().create_future()
    await self._queue.put(_Request(image, instruction, fut, time.perf_counter()))
    return await fut

  async def _run(self) -> None:
    loop = asyncio.get_running_loop()
    while True:
      items = [await self._queue.get()]
      deadline = loop.time() + self.max_wait
      while len(items) < self.max_batch:
        timeout = deadline - loop.time()
        if timeout <= 0:
          break
        try:
          items.append(await asyncio.wait_for(self._queue.get(), timeout))
        except asyncio.TimeoutError:
          break
      groups: dict[tuple, list[_Request]] = {}
      for r in items:
        groups.setdefault(r.image.shape, []).append(r)
      for group in groups.values():
        await self._run_group(loop, group)

  async def _run_group(self, loop, group: list[_Request]) -> None:
    n = len(group)
    b = bucket_size(n, self.buckets)
    images = np.stack([r.image for r in group] + [group[-1].image] * (b - n))
    instr = [r.instruction for r in group] + [group[-1].instruction] * (b - n)
    t0 = time.perf_counter()
    try:
      out = await loop.run_in_executor(self._executor, self.policy.act_batch, images, instr)
    except Exception as e:  # a failure of this batch answers its requests, the server goes on
      for r in group:
        if not r.future.done():
          r.future.set_exception(e)
      return
    infer_ms = (time.perf_counter() - t0) * 1e3
    self.batches.append(n)
    for i, r in enumerate(group):
      if not r.future.done():
        r.future.set_result(dict(
            actions=out["actions"][i], router_weight=float(out["router_weight"][i]), head=out["head"][i],
            timing=dict(infer_ms=infer_ms, queue_ms=(t0 - r.t_enqueue) * 1e3, batch=n, bucket=b)))


class PolicyServer:
  """The websocket server around a Policy (see the module docstring)."""

  def __init__(self, policy, *, host: str = "0.0.0.0", port: int = 8000, max_batch: int = 8,
               batch_wait_ms: float = 2.0, max_request_bytes: int = 16 * 2**20,
               buckets: Sequence[int] | None = None):
    self.policy, self.host, self.port = policy, host, int(port)
    self.max_request_bytes = int(max_request_bytes)
    self.queue = BatchingQueue(policy, max_batch=max_batch, max_wait_ms=batch_wait_ms, buckets=buckets)
    self.metadata = dict(type="metadata", protocol=PROTOCOL_VERSION, max_batch=self.queue.max_batch,
                         max_request_bytes=self.max_request_bytes, **policy.metadata())
    self.requests_served = 0
    self.errors = 0
    self._server = None

  # -- handlers -------------------------------------------------------------------------
  def _process_request(self, connection, request):
    if request.path.split("?")[0] == "/healthz":
      body = json.dumps(dict(status="ok", served=self.requests_served, errors=self.errors,
                             config=self.metadata["config"])) + "\n"
      return connection.respond(HTTPStatus.OK, body)
    return None  # anything else: the websocket handshake

  async def _handler(self, ws) -> None:
    await ws.send(packb(self.metadata))
    async for message in ws:
      reply = await self._answer(message)
      if reply.get("type") == "error":
        self.errors += 1
      else:
        self.requests_served += 1
      await ws.send(packb(reply))

  async def _answer(self, message) -> dict:
    rid = None
    try:
      if isinstance(message, str):
        raise ValueError("expected a binary msgpack frame, got a text frame")
      if len(message) > self.max_request_bytes:
        raise ValueError(f"payload of {len(message)} bytes exceeds the server's limit of "
                         f"{self.max_request_bytes} bytes (--max-request-mb)")
      try:
        req = unpackb(message)
      except WireError as e:
        raise ValueError(str(e)) from None
      rid = req.get("id") if isinstance(req, dict) else None
      image, instruction = validate_request(req)
      out = await self.queue.submit(image, instruction)
      return dict(type="result", id=rid, **out)
    except Exception as e:  # every failure is a reply, never a dropped connection
      return dict(type="error", id=rid, error=f"{type(e).__name__}: {e}")

  # -- running --------------------------------------------------------------------------
  async def serve(self, ready: threading.Event | None = None, stop: asyncio.Event | None = None) -> None:
    from websockets.asyncio.server import serve
    self.queue.start()
    async with serve(self._handler, self.host, self.port, process_request=self._process_request,
                     max_size=4 * self.max_request_bytes, compression=None, ping_interval=None) as server:
      self._server = server
      self.port = server.sockets[0].getsockname()[1]
      if ready is not None:
        ready.set()
      print(f"[serve] listening on ws://{self.host}:{self.port} (healthz: http://{self.host}:{self.port}/healthz)",
            file=sys.stderr, flush=True)
      try:
        await (stop.wait() if stop is not None else asyncio.get_running_loop().create_future())
      finally:
        await self.queue.stop()


def start_in_thread(policy, **kwargs) -> tuple[PolicyServer, Any]:
  """Starts a PolicyServer (port=0: a free port) on a daemon thread; returns (server, stop())."""
  server = PolicyServer(policy, **kwargs)
  ready = threading.Event()
  loop = asyncio.new_event_loop()
  stop_event: list[asyncio.Event] = []
  error: list[BaseException] = []

  def run():
    asyncio.set_event_loop(loop)
    stop_event.append(asyncio.Event())
    try:
      loop.run_until_complete(server.serve(ready, stop_event[0]))
    except BaseException as e:  # surfaced by the caller's wait below
      error.append(e)
      ready.set()

  thread = threading.Thread(target=run, daemon=True, name="damvla-serve")
  thread.start()
  ready.wait(60)
  if error:
    raise error[0]

  def stop():
    loop.call_soon_threadsafe(stop_event[0].set)
    thread.join(30)
  return server, stop


# ----------------------------------------------------------------------------------------
# CLI.
# ----------------------------------------------------------------------------------------
def make_policy(args, overrides: Sequence[str]):
  from damvla_jax.inference import policy as policy_lib
  kw = dict(unnorm_key=args.unnorm_key, param_dtype=args.param_dtype, quantize=args.quantize)
  if args.checkpoint:
    # --config.* overrides change the checkpoint's config for inference (e.g. the attention)
    return policy_lib.Policy.from_checkpoint(args.checkpoint, step=args.step, tokenizer=args.tokenizer,
                                             overrides=overrides, **kw)
  import jax
  from damvla_jax import config as config_lib
  config = config_lib.load_config(args.config, overrides)
  # random weights in the layout training writes (quantized at load with --quantize)
  params = policy_lib.init_params(config, jax.random.key(args.seed), param_dtype=args.param_dtype)
  tokenizer = args.tokenizer
  if tokenizer is None:  # a random model: any tokenizer will do; train one on the sim's strings
    import tempfile
    from damvla_jax import tokenizer as tok_lib
    from damvla_jax.sim import tasks as sim_tasks
    path = f"{tempfile.mkdtemp(prefix='damvla-serve-')}/tokenizer.model"
    tokenizer = tok_lib.Tokenizer.train_from_corpus(sim_tasks.INSTRUCTIONS, 256, path)
  return policy_lib.Policy(config, params, None, tokenizer, **kw)


def warmup(policy, buckets: Sequence[int], image_shape: tuple[int, int, int]) -> None:
  """Compiles every program a request can need before the first one arrives: each batch
  bucket, times each text width the policy cuts prompts to (Policy.text_widths; staged, only
  the LLM's program depends on it)."""
  width = policy.max_text_len
  for b in buckets:
    images = np.zeros((b,) + tuple(image_shape), np.uint8)
    for longest in policy.text_widths.values():
      mask = np.broadcast_to(np.arange(width) < longest, (b, width))
      policy.act_tokens(images, np.ones((b, width), np.int32), mask)


def main(argv: Sequence[str] | None = None) -> None:
  from damvla_jax import config as config_lib
  name, overrides, rest = config_lib.split_argv(sys.argv[1:] if argv is None else list(argv))
  p = argparse.ArgumentParser(prog="python -m damvla_jax.serve", description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--checkpoint", default=None, help="WORKDIR, WORKDIR/checkpoints or .../<step>")
  p.add_argument("--step", type=int, default=None)
  p.add_argument("--random-init", action="store_true", help="random weights of --config=NAME")
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--tokenizer", default=None, help="SentencePiece model (overrides the checkpoint's)")
  p.add_argument("--unnorm-key", default=None, help="dataset whose statistics un-normalise actions")
  p.add_argument("--param-dtype", default=None, help="e.g. bfloat16 (heads and router stay fp32)")
  p.add_argument("--host", default="0.0.0.0")
  p.add_argument("--port", type=int, default=8000)
  p.add_argument("--max-batch", type=int, default=8)
  p.add_argument("--buckets", default="", help="batch sizes to compile, e.g. 1,4,8 (default: powers of 2)")
  p.add_argument("--batch-wait-ms", type=float, default=2.0)
  p.add_argument("--max-request-mb", type=float, default=16.0)
  p.add_argument("--warmup", default="", help="HxW to compile every batch bucket for at start, e.g. 224x224")
  p.add_argument("--quantize", default=None, choices=("fp8",), help="fp8: the LLM's GEMMs in FP8, "
                 "the weights quantized at load (Policy(quantize=); effect on task success unmeasured)")
  args = p.parse_args(rest)
  args.config = name
  if bool(args.checkpoint) == bool(args.random_init):
    p.error("give exactly one of --checkpoint=DIR or --config=NAME --random-init")
  if args.random_init and not name:
    p.error(f"--random-init needs --config=NAME; available: {', '.join(config_lib.available_configs())}")
  buckets = tuple(int(b) for b in args.buckets.split(",") if b.strip()) or None
  policy = make_policy(args, overrides)
  server = PolicyServer(policy, host=args.host, port=args.port, max_batch=args.max_batch,
                        batch_wait_ms=args.batch_wait_ms, buckets=buckets,
                        max_request_bytes=int(args.max_request_mb * 2**20))
  if args.warmup:
    h, w = (int(v) for v in args.warmup.lower().split("x"))
    warmup(policy, server.queue.buckets, (h, w, 3))
  try:
    asyncio.run(server.serve())
  except KeyboardInterrupt:
    pass


if __name__ == "__main__":
  main()
