"""Policy server: `python -m damvla_jax.serve --checkpoint=DIR --port=P` (SPEC §1.7 inference).

A websocket server (the `websockets` package) speaking msgpack-numpy (see damvla_jax/client.py
for the wire format and protocol): a metadata handshake on connect, one reply per request,
HTTP GET /healthz. Every image is resized on the host to the model's input size (bicubic, as
the evaluation data path does: data.images), off the event loop, so the programs the server
runs are fixed before it listens: one per batch bucket and text width the policy cuts prompts
to (Policy.text_widths), all compiled at start-up (`warmup`). No request can trigger a compile,
whatever its image size. Requests from all connections go through a batching queue: the first
request waits at most `--batch-wait-ms` for others, up to `--max-batch` are grouped into one
`Policy.act_batch` call, padded to a power-of-two bucket (log2(max_batch) + 1 batch sizes). The
model runs in a worker thread, so the event loop keeps accepting connections and answering
health checks meanwhile; a request without a result within --request-timeout-s gets an error
reply. A checkpoint without a tokenizer is refused at start-up.

Malformed requests (garbage bytes, text frames, wrong image shape / dtype, missing instruction,
an instruction whose prompt overflows the model's text field, payloads over --max-request-mb)
get {"type": "error"} replies and the connection stays open; frames over the hard websocket
limit (4x that) close only that connection (code 1009).

It binds 127.0.0.1 unless --host says otherwise; any other interface needs a shared secret
(--api-key, or the environment variable DAMVLA_API_KEY) that every websocket handshake must
carry (HTTP 401 / 403 with the reason otherwise). Idle connections (--idle-timeout-s),
half-open ones (--ping-interval-s, --ping-timeout-s) and unfinished handshakes
(--handshake-timeout-s) are closed. Beyond one machine, put a TLS-terminating proxy in front
(docs/inference.md, "Serving beyond localhost").

  python -m damvla_jax.serve --checkpoint=WORKDIR --port=8000 [--unnorm-key=bridge_orig]
      [--param-dtype=bfloat16] [--quantize=fp8] [--config.model.attention=xla]  # overrides of its config
  DAMVLA_API_KEY=... python -m damvla_jax.serve --checkpoint=WORKDIR --host=0.0.0.0 --port=8000
  python -m damvla_jax.serve --config=debug --random-init --port=8000     # tests, benchmarks
"""

from __future__ import annotations

import argparse
import asyncio
import concurrent.futures
import dataclasses
import hmac
import ipaddress
import json
import os
import sys
import threading
import time
from http import HTTPStatus
from typing import Any, Sequence

import numpy as np

from damvla_jax.client import API_KEY_ENV, PROTOCOL_VERSION, WireError, packb, unpackb
from damvla_jax.data import images as image_lib

MAX_IMAGE_SIDE = 2048
# An instruction longer than this many characters per token of the model's text field is
# refused before it is tokenised (the token count is the real limit: Tokenizer.check_prompt).
CHARS_PER_TOKEN = 16
DEFAULT_HOST = "127.0.0.1"


def is_loopback(host: str) -> bool:
  """Whether binding `host` accepts connections from this machine only."""
  if host == "localhost":
    return True
  try:
    return ipaddress.ip_address(host).is_loopback
  except ValueError:  # a host name, or "" (every interface)
    return False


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

  async def submit(self, image: np.ndarray, instruction: str, timeout_s: float | None = None) -> dict:
    """The request's result; TimeoutError when it has none within timeout_s (queued or running:
    a queued request is then dropped, a running one's result discarded)."""
    fut = asyncio.get_running_loop().create_future()
    await self._queue.put(_Request(image, instruction, fut, time.perf_counter()))
    try:
      return await asyncio.wait_for(fut, timeout_s)
    except TimeoutError:
      raise TimeoutError(f"request: no result within {timeout_s:g} s (--request-timeout-s); the "
                         f"server is busy or the model is stuck") from None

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
      items = [r for r in items if not r.future.done()]  # past their deadline: dropped
      if items:  # every image has the model's size (PolicyServer resizes them): one batch
        await self._run_group(loop, items)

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
  """The websocket server around a Policy (see the module docstring).

  host: the loopback interface unless given; any other needs `api_key`, the shared secret
  every websocket handshake must carry as `Authorization: Bearer <key>` (GET /healthz needs
  none). idle_timeout_s: a connection that sends no request for that long is closed;
  ping_interval_s / ping_timeout_s: websocket pings that find a half-open connection (a peer
  that went away without closing); handshake_timeout_s: a connection that has not finished
  its handshake by then is dropped; max_connections: handshakes past it are refused (503);
  request_timeout_s: a request without a result by then gets an error reply.
  The policy must have a tokenizer (ValueError otherwise: no request could be answered).
  """

  def __init__(self, policy, *, host: str = DEFAULT_HOST, port: int = 8000, max_batch: int = 8,
               batch_wait_ms: float = 2.0, max_request_bytes: int = 16 * 2**20,
               buckets: Sequence[int] | None = None, api_key: str | None = None,
               idle_timeout_s: float = 300.0, ping_interval_s: float = 20.0,
               ping_timeout_s: float = 20.0, handshake_timeout_s: float = 10.0,
               max_connections: int = 64, request_timeout_s: float = 10.0):
    if policy.tokenizer is None:
      raise ValueError("the policy has no tokenizer, so no instruction could be tokenised: pass "
                       "--tokenizer=PATH (the SentencePiece model it was trained with)")
    if not is_loopback(host) and not api_key:
      raise ValueError(f"host={host!r} accepts connections from other machines: it needs a shared "
                       f"secret (api_key=, --api-key or ${API_KEY_ENV})")
    self.policy, self.host, self.port = policy, host, int(port)
    self.api_key = api_key or None
    self.idle_timeout_s, self.handshake_timeout_s = float(idle_timeout_s), float(handshake_timeout_s)
    self.ping_interval_s, self.ping_timeout_s = float(ping_interval_s), float(ping_timeout_s)
    self.max_connections = int(max_connections)
    self.request_timeout_s = float(request_timeout_s)
    self.max_request_bytes = int(max_request_bytes)
    self.queue = BatchingQueue(policy, max_batch=max_batch, max_wait_ms=batch_wait_ms, buckets=buckets)
    self.max_instruction_chars = CHARS_PER_TOKEN * int(policy.max_text_len)
    self.metadata = dict(type="metadata", protocol=PROTOCOL_VERSION, max_batch=self.queue.max_batch,
                         max_request_bytes=self.max_request_bytes,
                         max_instruction_chars=self.max_instruction_chars, **policy.metadata())
    self.requests_served = 0
    self.errors = 0
    self.refused = 0  # handshakes refused: a missing or wrong key, too many connections
    self.connections = 0
    self._server = None
    # image resizing, off the event loop and apart from the model's thread
    self._prep = concurrent.futures.ThreadPoolExecutor(2, thread_name_prefix="damvla-resize")
    self.traces_at_start: int | None = None  # the policy's trace count once warm

  # -- handlers -------------------------------------------------------------------------
  def _process_request(self, connection, request):
    if request.path.split("?")[0] == "/healthz":
      body = json.dumps(dict(status="ok", served=self.requests_served, errors=self.errors,
                             refused=self.refused, connections=self.connections,
                             compiles_since_start=self.compiles_since_start(),
                             config=self.metadata["config"])) + "\n"
      return connection.respond(HTTPStatus.OK, body)
    refusal = self._refusal(request.headers.get("Authorization"))
    if refusal is not None:
      self.refused += 1
      return connection.respond(*refusal)
    return None  # the websocket handshake

  def _refusal(self, authorization: str | None) -> tuple[HTTPStatus, str] | None:
    """(status, one-line reason) when a handshake is refused, else None."""
    if self.api_key is not None:
      if not authorization:
        return HTTPStatus.UNAUTHORIZED, ("missing API key: send the header 'Authorization: Bearer "
                                         f"<key>' (PolicyClient(api_key=) or ${API_KEY_ENV})\n")
      scheme, _, key = authorization.partition(" ")
      if scheme.lower() != "bearer" or not hmac.compare_digest(key.strip().encode(), self.api_key.encode()):
        return HTTPStatus.FORBIDDEN, "wrong API key in the Authorization header\n"
    if self.connections >= self.max_connections:
      return HTTPStatus.SERVICE_UNAVAILABLE, (f"the server has its limit of {self.max_connections} "
                                              f"connections open (--max-connections)\n")
    return None

  async def _handler(self, ws) -> None:
    from websockets.exceptions import ConnectionClosed
    self.connections += 1
    try:
      await ws.send(packb(self.metadata))
      while True:
        try:
          message = await asyncio.wait_for(ws.recv(), self.idle_timeout_s)
        except asyncio.TimeoutError:
          await ws.close(1000, f"idle for {self.idle_timeout_s:g} s (--idle-timeout-s)")
          return
        reply = await self._answer(message)
        if reply.get("type") == "error":
          self.errors += 1
        else:
          self.requests_served += 1
        await ws.send(packb(reply))
    except ConnectionClosed:
      return
    finally:
      self.connections -= 1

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
      self._check_instruction(instruction)
      out = await self.queue.submit(await self._model_size(image), instruction, self.request_timeout_s)
      return dict(type="result", id=rid, **out)
    except Exception as e:  # every failure is a reply, never a dropped connection
      return dict(type="error", id=rid, error=f"{type(e).__name__}: {e}")

  def _check_instruction(self, instruction: str) -> None:
    """ValueError unless the instruction's prompt fits the model's text field (the policy would
    cut it); a string past max_instruction_chars is refused before it is tokenised."""
    n_text = int(self.policy.max_text_len)
    if len(instruction) > self.max_instruction_chars:
      raise ValueError(f"instruction: {len(instruction)} characters, over the limit of "
                       f"{self.max_instruction_chars} ({CHARS_PER_TOKEN} per token of the model's "
                       f"{n_text}-token text field)")
    self.policy.tokenizer.check_prompt(instruction, n_text)

  async def _model_size(self, image: np.ndarray) -> np.ndarray:
    """uint8[H, W, 3] -> uint8[S, S, 3], S = the model's image size (resized in a thread)."""
    s = int(self.policy.image_size)
    if image.shape[:2] == (s, s):
      return image
    return await asyncio.get_running_loop().run_in_executor(
        self._prep, image_lib.resize, image, s, "bicubic")

  def compiles_since_start(self) -> int | None:
    """Inference programs traced since the warm-up (0 unless something is wrong)."""
    return None if self.traces_at_start is None else self.policy.trace_count - self.traces_at_start

  # -- running --------------------------------------------------------------------------
  async def serve(self, ready: threading.Event | None = None, stop: asyncio.Event | None = None) -> None:
    from websockets.asyncio.server import serve
    t0 = time.perf_counter()
    before = self.policy.trace_count
    warmup(self.policy, self.queue.buckets)
    self.traces_at_start = self.policy.trace_count
    print(f"[serve] {self.traces_at_start - before} programs compiled in {time.perf_counter() - t0:.1f} s "
          f"(batch buckets {list(self.queue.buckets)} x text widths {sorted(self.policy.text_widths)}, "
          f"images resized to {self.policy.image_size} px)", file=sys.stderr, flush=True)
    self.queue.start()
    # max_queue: frames buffered per connection before reading pauses (a client that pipelines
    # requests holds at most that many in the server's memory)
    async with serve(self._handler, self.host, self.port, process_request=self._process_request,
                     max_size=4 * self.max_request_bytes, max_queue=4, compression=None,
                     ping_interval=self.ping_interval_s, ping_timeout=self.ping_timeout_s,
                     open_timeout=self.handshake_timeout_s) as server:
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
        self._prep.shutdown(wait=True)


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
  if not ready.wait(900):  # the warm-up compiles every program first
    raise TimeoutError("the policy server did not start listening within 900 s")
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
    from damvla_jax import checkpoints as ckpt_lib
    if args.tokenizer is None and ckpt_lib.load_assets(args.checkpoint, step=args.step)["tokenizer"] is None:
      raise ValueError(f"--checkpoint={args.checkpoint} carries no tokenizer, so no instruction "
                       f"could be tokenised: pass --tokenizer=PATH (the SentencePiece model it "
                       f"was trained with)")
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


def warmup(policy, buckets: Sequence[int]) -> None:
  """Compiles every program a request can need before the first one arrives: each batch
  bucket, times each text width the policy cuts prompts to (Policy.text_widths; staged, only
  the LLM's program depends on it), at the model's image size (the server resizes to it)."""
  width, s = policy.max_text_len, int(policy.image_size)
  for b in buckets:
    images = np.zeros((b, s, s, 3), np.uint8)
    for longest in policy.text_widths.values():
      mask = np.broadcast_to(np.arange(width) < longest, (b, width))
      policy.act_tokens(images, np.ones((b, width), np.int32), mask)


class _HelpFormatter(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
  """The module docstring as written, and each flag's default after its help."""


def main(argv: Sequence[str] | None = None) -> None:
  from damvla_jax import config as config_lib
  name, overrides, rest = config_lib.split_argv(sys.argv[1:] if argv is None else list(argv))
  p = argparse.ArgumentParser(prog="python -m damvla_jax.serve", description=__doc__,
                              formatter_class=_HelpFormatter)
  config_lib.add_config_argument(p, required=False)
  p.add_argument("--checkpoint", default=None, help="WORKDIR, WORKDIR/checkpoints or .../<step>")
  p.add_argument("--step", type=int, default=None, help="checkpoint step (None: the latest)")
  p.add_argument("--random-init", action="store_true", help="random weights of --config=NAME")
  p.add_argument("--seed", type=int, default=0, help="seed of --random-init and of the diffusion noise")
  p.add_argument("--tokenizer", default=None, help="SentencePiece model (overrides the checkpoint's)")
  p.add_argument("--unnorm-key", default=None, help="dataset whose statistics un-normalise actions")
  p.add_argument("--param-dtype", default=None, help="e.g. bfloat16 (heads and router stay fp32)")
  p.add_argument("--host", default=DEFAULT_HOST, help="interface to bind; any but loopback needs "
                 f"--api-key or ${API_KEY_ENV}")
  p.add_argument("--port", type=int, default=8000, help="TCP port (0: a free one)")
  p.add_argument("--api-key", default=argparse.SUPPRESS, help="shared secret every websocket "
                 f"handshake must carry ('Authorization: Bearer <key>'; default: ${API_KEY_ENV}, "
                 "which keeps it out of the process list; unset: no key on loopback)")
  p.add_argument("--idle-timeout-s", type=float, default=300.0,
                 help="close a connection that sends no request for this long")
  p.add_argument("--ping-interval-s", type=float, default=20.0,
                 help="websocket ping period, to find half-open connections")
  p.add_argument("--ping-timeout-s", type=float, default=20.0,
                 help="close a connection whose pong is this late")
  p.add_argument("--handshake-timeout-s", type=float, default=10.0,
                 help="drop a connection that has not finished its handshake by then")
  p.add_argument("--max-connections", type=int, default=64, help="handshakes past it get HTTP 503")
  p.add_argument("--request-timeout-s", type=float, default=10.0,
                 help="a request without a result by then (queued or running) gets an error reply")
  p.add_argument("--max-batch", type=int, default=8, help="most requests per model call")
  p.add_argument("--buckets", default="", help="batch sizes to compile, e.g. 1,4,8 (empty: powers "
                 "of 2 up to --max-batch)")
  p.add_argument("--batch-wait-ms", type=float, default=2.0,
                 help="how long a batch's first request waits for others")
  p.add_argument("--max-request-mb", type=float, default=16.0,
                 help="larger requests get an error reply; 4x this closes the connection")
  p.add_argument("--quantize", default=None, choices=("fp8",), help="fp8: the LLM's GEMMs in FP8, "
                 "the weights quantized at load (Policy(quantize=); effect on task success unmeasured)")
  args = p.parse_args(rest)
  args.config = name
  if bool(args.checkpoint) == bool(args.random_init):
    p.error("give exactly one of --checkpoint=DIR or --config=NAME --random-init")
  if args.random_init and not name:
    p.error(f"--random-init needs --config=NAME; available: {', '.join(config_lib.available_configs())}")
  api_key = getattr(args, "api_key", None) or os.environ.get(API_KEY_ENV) or None
  if not is_loopback(args.host) and not api_key:
    p.exit(2, f"{p.prog}: error: --host={args.host} accepts connections from other machines: set "
              f"a shared secret with ${API_KEY_ENV} (or --api-key=KEY); clients send it with "
              f"PolicyClient(api_key=) or ${API_KEY_ENV}\n")
  buckets = tuple(int(b) for b in args.buckets.split(",") if b.strip()) or None
  from damvla_jax import compile_cache
  compile_cache.enable()  # a restart loads the warm-up's programs instead of compiling them
  try:  # a checkpoint the server cannot answer with is refused here, in one line
    policy = make_policy(args, overrides)
    server = PolicyServer(policy, host=args.host, port=args.port, max_batch=args.max_batch,
                          batch_wait_ms=args.batch_wait_ms, buckets=buckets,
                          max_request_bytes=int(args.max_request_mb * 2**20), api_key=api_key,
                          idle_timeout_s=args.idle_timeout_s, ping_interval_s=args.ping_interval_s,
                          ping_timeout_s=args.ping_timeout_s,
                          handshake_timeout_s=args.handshake_timeout_s,
                          max_connections=args.max_connections,
                          request_timeout_s=args.request_timeout_s)
  except (ValueError, KeyError, FileNotFoundError) as e:
    p.exit(2, f"{p.prog}: error: {e.args[0] if isinstance(e, KeyError) and e.args else e}\n")
  try:
    asyncio.run(server.serve())
  except KeyboardInterrupt:
    pass


if __name__ == "__main__":
  main()
