"""Client of `python -m damvla_jax.serve`, and the wire format both sides share.

Wire format: every websocket message is one binary msgpack document. numpy arrays travel as
msgpack extension type 1 whose payload is the msgpack array [dtype.str, shape, raw bytes]
(C order), e.g. [b"|u1", [224, 224, 3], <150528 bytes>]; numpy scalars become Python numbers.
Only bool / integer / float / complex dtypes are accepted (never object arrays).

Protocol (one request at a time per connection; open several connections for concurrency):
  server -> client on connect:  {"type": "metadata", "protocol": 1, ...policy metadata...}
  client -> server:             {"image": uint8[H, W, 3], "instruction": str, "id": any (optional)}
  server -> client:             {"type": "result", "actions": float32[16, 7], "router_weight": float,
                                 "head": "arm" | "gripper", "id": ..., "timing": {...}}
                             or {"type": "error", "error": str, "id": ...}
  HTTP GET /healthz -> 200 "ok" (plain HTTP, no websocket upgrade).

A server started with a shared secret (--api-key or $DAMVLA_API_KEY) refuses handshakes
without `Authorization: Bearer <key>`: PolicyClient sends its api_key, by default
$DAMVLA_API_KEY.

This module needs only numpy, msgpack and websockets (no JAX), so a robot computer can use it.
"""

from __future__ import annotations

import json
import os
import urllib.request
from typing import Any

import msgpack
import numpy as np

NDARRAY_EXT = 1
PROTOCOL_VERSION = 1
API_KEY_ENV = "DAMVLA_API_KEY"  # the shared secret of server and client
_KINDS = set("biufc")  # bool, int, uint, float, complex


class WireError(ValueError):
  """A message that is not valid msgpack-numpy."""


def _default(obj):
  if isinstance(obj, np.ndarray):
    if obj.dtype.kind not in _KINDS:
      raise TypeError(f"cannot send a numpy array of dtype {obj.dtype} (only numeric/bool)")
    arr = np.ascontiguousarray(obj)
    return msgpack.ExtType(NDARRAY_EXT, msgpack.packb([arr.dtype.str, list(arr.shape), arr.tobytes()]))
  if isinstance(obj, np.generic):
    return obj.item()
  raise TypeError(f"cannot serialise {type(obj).__name__}")


def _ext_hook(code: int, data: bytes):
  if code != NDARRAY_EXT:
    raise WireError(f"unknown msgpack extension type {code}")
  try:
    dtype_str, shape, buf = msgpack.unpackb(data, raw=False)
    dtype = np.dtype(dtype_str)
    shape = tuple(int(s) for s in shape)
  except Exception as e:
    raise WireError(f"bad ndarray extension payload: {e}") from None
  if dtype.kind not in _KINDS:
    raise WireError(f"ndarray dtype {dtype} is not allowed (only numeric/bool)")
  if any(s < 0 for s in shape) or int(np.prod(shape, dtype=np.int64)) * dtype.itemsize != len(buf):
    raise WireError(f"ndarray of shape {list(shape)} and dtype {dtype} needs "
                    f"{int(np.prod(shape, dtype=np.int64)) * dtype.itemsize} bytes, got {len(buf)}")
  return np.frombuffer(buf, dtype=dtype).reshape(shape)


def packb(obj: Any) -> bytes:
  """Python/numpy object -> msgpack bytes (numpy arrays as extension type 1)."""
  return msgpack.packb(obj, default=_default, use_bin_type=True)


def unpackb(data: bytes) -> Any:
  """msgpack bytes -> object; raises WireError on anything malformed."""
  try:
    return msgpack.unpackb(data, ext_hook=_ext_hook, raw=False, strict_map_key=False)
  except WireError:
    raise
  except Exception as e:
    raise WireError(f"not a msgpack-numpy message: {type(e).__name__}: {e}") from None


class ServerError(RuntimeError):
  """The server answered a request with an error reply."""


class PolicyClient:
  """Synchronous websocket client: `metadata` after connecting, `act(image, instruction)`.

    with PolicyClient("localhost", 8000) as c:
      out = c.act(image_uint8_hw3, "put carrot on plate")   # out["actions"]: float32[16, 7]
    PolicyClient("wss://robot-policy.example.org")  # a full URI, e.g. behind a TLS proxy

  api_key: the server's shared secret (default: $DAMVLA_API_KEY; none when unset). A refused
  handshake raises ServerError with the server's reason.
  """

  def __init__(self, host: str = "localhost", port: int = 8000, *, timeout: float = 60.0,
               max_size: int | None = 64 * 2**20, api_key: str | None = None):
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect
    self.uri = host if "://" in host else f"ws://{host}:{port}"
    key = api_key if api_key is not None else os.environ.get(API_KEY_ENV)
    headers = {"Authorization": f"Bearer {key}"} if key else None
    try:
      # Entered at once (websockets >= 17.1 deprecates un-entered connections); close() exits.
      self._ws = connect(self.uri, max_size=max_size, compression=None, open_timeout=timeout,
                         additional_headers=headers).__enter__()
    except InvalidStatus as e:
      reason = e.response.body.decode(errors="replace").strip() if e.response.body else ""
      raise ServerError(f"{self.uri}: the server refused the connection: HTTP "
                        f"{e.response.status_code} {reason}") from None
    self.timeout = timeout
    self.metadata = unpackb(self._ws.recv(timeout=timeout))
    if not isinstance(self.metadata, dict) or self.metadata.get("type") != "metadata":
      raise ServerError(f"{self.uri}: expected a metadata handshake, got {self.metadata!r}")

  def request(self, payload: Any) -> dict:
    """Sends one message (any msgpack-numpy object, or raw bytes) and returns the reply."""
    self._ws.send(payload if isinstance(payload, (bytes, bytearray)) else packb(payload))
    return unpackb(self._ws.recv(timeout=self.timeout))

  def act(self, image: np.ndarray, instruction: str, **extra) -> dict:
    """image uint8[H, W, 3] -> {"actions": float32[16, 7], "router_weight", "head", ...}."""
    reply = self.request({"image": np.asarray(image), "instruction": instruction, **extra})
    if reply.get("type") == "error":
      raise ServerError(reply["error"])
    return reply

  def close(self) -> None:
    self._ws.close()

  def __enter__(self):
    return self

  def __exit__(self, *exc):
    self.close()


def health(host: str = "localhost", port: int = 8000, timeout: float = 5.0) -> dict:
  """GET /healthz -> the server's JSON status (raises on anything but 200)."""
  with urllib.request.urlopen(f"http://{host}:{port}/healthz", timeout=timeout) as r:
    return json.loads(r.read().decode())
