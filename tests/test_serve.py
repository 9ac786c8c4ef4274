"""The policy server (issue 7 §3): msgpack-numpy wire format, handshake, health, malformed
requests, concurrent clients batched, and the real CLI in a subprocess. Servers listen on
localhost on free ports."""

import os
import re
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request

import msgpack
import numpy as np
import pytest

import jax

from damvla_jax import client as client_lib, config as C, serve
from damvla_jax.inference import policy as P
from damvla_jax import tokenizer as tok_lib
from damvla_jax.sim import tasks as sim_tasks

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
LIMIT = 64 * 1024  # soft request limit in these tests (the hard websocket limit is 4x)


@pytest.fixture(scope="module")
def server(tmp_path_factory):
  path = tmp_path_factory.mktemp("tok") / "tokenizer.model"
  tok = tok_lib.Tokenizer.train_from_corpus(sim_tasks.INSTRUCTIONS, 256, path)
  cfg = C.load_config("debug")
  stats = {"bridge_dataset": {"action": {"q01": [-0.1] * 6 + [0.0], "q99": [0.1] * 6 + [1.0]}}}
  pol = P.Policy(cfg, P.init_params(cfg, jax.random.key(0)), stats, tok)
  srv, stop = serve.start_in_thread(pol, host="127.0.0.1", port=0, buckets=(1, 3), batch_wait_ms=100,
                                    max_request_bytes=LIMIT)
  yield srv
  stop()


def _image(seed, h=56, w=56):
  return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def test_wire_format_round_trip_and_rejects_bad_payloads():
  obj = {"image": _image(0), "f": np.arange(6, dtype=np.float32).reshape(2, 3), "b": np.array([True, False]),
         "scalar": np.float32(1.5), "i": np.int64(3), "nested": [np.zeros((0, 4), np.int16)], "s": "x"}
  back = client_lib.unpackb(client_lib.packb(obj))
  for k in ("image", "f", "b"):
    assert back[k].dtype == obj[k].dtype and back[k].shape == obj[k].shape
    np.testing.assert_array_equal(back[k], obj[k])
  assert back["scalar"] == 1.5 and back["i"] == 3 and back["nested"][0].shape == (0, 4) and back["s"] == "x"
  assert np.asarray(client_lib.unpackb(client_lib.packb(np.ones((3, 2)).T))).shape == (2, 3)  # non-contiguous
  with pytest.raises(TypeError, match="dtype object"):
    client_lib.packb(np.array([None, 1], object))
  with pytest.raises(client_lib.WireError, match="not a msgpack"):
    client_lib.unpackb(b"\xc1\xff garbage")
  short = msgpack.ExtType(1, msgpack.packb(["<f4", [4], b"\0" * 8]))  # 4 floats need 16 bytes
  with pytest.raises(client_lib.WireError, match="needs 16 bytes, got 8"):
    client_lib.unpackb(msgpack.packb(short))
  obj_ext = msgpack.ExtType(1, msgpack.packb(["|O", [1], b"\0" * 8]))
  with pytest.raises(client_lib.WireError, match="not allowed"):
    client_lib.unpackb(msgpack.packb(obj_ext))
  with pytest.raises(client_lib.WireError, match="unknown msgpack extension"):
    client_lib.unpackb(msgpack.packb(msgpack.ExtType(9, b"")))


def test_bucket_sizes():
  assert serve.power_of_two_buckets(8) == (1, 2, 4, 8)
  assert serve.power_of_two_buckets(6) == (1, 2, 4, 6)
  assert [serve.bucket_size(n, (1, 2, 4, 8)) for n in (1, 2, 3, 5, 8)] == [1, 2, 4, 8, 8]


def test_handshake_act_and_health(server):
  with client_lib.PolicyClient("127.0.0.1", server.port) as c:
    meta = c.metadata
    assert meta["type"] == "metadata" and meta["protocol"] == client_lib.PROTOCOL_VERSION
    assert meta["config"] == "debug" and meta["horizon"] == 16 and meta["action_dim"] == 7
    assert meta["image_size"] == 56 and meta["unnorm_key"] == "bridge_dataset" and meta["max_batch"] == 3
    out = c.act(_image(1, 48, 64), "put carrot on plate", id="req-1")
    assert out["type"] == "result" and out["id"] == "req-1"
    assert out["actions"].shape == (16, 7) and out["actions"].dtype == np.float32
    assert np.all(np.abs(out["actions"][:, :6]) <= 0.1 + 1e-6)  # un-normalised into [q01, q99]
    assert set(np.unique(out["actions"][:, 6])) <= {0.0, 1.0}
    assert out["head"] in ("arm", "gripper") and 0 < out["router_weight"] < 1
  h = client_lib.health("127.0.0.1", server.port)
  assert h["status"] == "ok" and h["served"] >= 1
  with pytest.raises(urllib.error.HTTPError):  # plain HTTP elsewhere: the websocket handshake refuses
    urllib.request.urlopen(f"http://127.0.0.1:{server.port}/other", timeout=5)


def test_malformed_requests_get_error_replies_and_the_server_keeps_serving(server):
  good = {"image": _image(2), "instruction": "put the spoon on the towel"}
  bad = [
      (b"\xc1 definitely not msgpack", "not a msgpack"),
      (client_lib.packb([1, 2, 3]), "expected a map"),
      (client_lib.packb({"image": _image(2)}), "missing field 'instruction'"),
      (client_lib.packb({"instruction": "x"}), "missing field 'image'"),
      (client_lib.packb({**good, "image": _image(2).astype(np.float32)}), "dtype uint8"),
      (client_lib.packb({**good, "image": _image(2)[..., :1]}), r"shape \[H, W, 3\]"),
      (client_lib.packb({**good, "image": _image(2)[None]}), r"shape \[H, W, 3\]"),
      (client_lib.packb({**good, "image": "pixels"}), "ndarray"),
      (client_lib.packb({**good, "instruction": 7}), "non-empty string"),
      (client_lib.packb({**good, "instruction": "  "}), "non-empty string"),
      # 77 KB: over the 64 KB request limit, under the 256 KB frame limit -> an error reply
      (client_lib.packb({**good, "image": _image(3, 160, 160)}), "exceeds the server's limit"),
  ]
  with client_lib.PolicyClient("127.0.0.1", server.port) as c:
    for payload, message in bad:
      reply = c.request(payload)
      assert reply["type"] == "error", (message, reply)
      assert re.search(message, reply["error"]), (message, reply["error"])
    c._ws.send("a text frame")
    reply = client_lib.unpackb(c._ws.recv(timeout=30))
    assert reply["type"] == "error" and "text frame" in reply["error"]
    assert c.act(good["image"], good["instruction"])["actions"].shape == (16, 7)  # same connection
  # Over the hard frame limit: only that connection is closed (1009); the server goes on.
  c = client_lib.PolicyClient("127.0.0.1", server.port, max_size=None)
  from websockets.exceptions import ConnectionClosed
  with pytest.raises(ConnectionClosed) as info:
    c.request(b"\0" * (4 * LIMIT + 1))
  assert info.value.rcvd is not None and info.value.rcvd.code == 1009
  with client_lib.PolicyClient("127.0.0.1", server.port) as c2:
    assert c2.act(good["image"], good["instruction"])["type"] == "result"


def test_concurrent_clients_are_batched_and_none_dropped(server):
  n_clients, per_client = 6, 2
  results, errors = {}, []
  barrier = threading.Barrier(n_clients)
  before = len(server.queue.batches)

  def worker(i):
    try:
      with client_lib.PolicyClient("127.0.0.1", server.port, timeout=120) as c:
        barrier.wait()
        for j in range(per_client):
          out = c.act(_image(100 + i), sim_tasks.INSTRUCTIONS[i % 4], id=[i, j])
          results[(i, j)] = out
    except Exception as e:  # reported below
      errors.append(repr(e))

  threads = [threading.Thread(target=worker, args=(i,)) for i in range(n_clients)]
  for t in threads:
    t.start()
  for t in threads:
    t.join(300)
  assert not errors, errors
  assert sorted(results) == [(i, j) for i in range(n_clients) for j in range(per_client)]
  assert all(r["id"] == list(k) and r["actions"].shape == (16, 7) for k, r in results.items())
  sizes = server.queue.batches[before:]
  assert sum(sizes) == n_clients * per_client and max(sizes) > 1, sizes


def _free_port():
  with socket.socket() as s:
    s.bind(("127.0.0.1", 0))
    return s.getsockname()[1]


def test_cli_serves_random_init_debug_model():
  """The CLI with its one opt-in, fp8 LLM GEMMs (--quantize=fp8), and a config override; the
  handshake names the program this backend runs and the text widths prompts are cut to."""
  port = _free_port()
  cmd = [sys.executable, "-m", "damvla_jax.serve", "--config=debug", "--random-init", "--host=127.0.0.1",
         f"--port={port}", "--buckets=1", "--config.model.head.depth=1", "--quantize=fp8"]
  proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
  try:
    deadline = time.time() + 240
    while True:
      assert proc.poll() is None, proc.stdout.read()
      try:
        assert client_lib.health("127.0.0.1", port, timeout=2)["status"] == "ok"
        break
      except (urllib.error.URLError, ConnectionError, OSError):
        assert time.time() < deadline, "server did not come up"
        time.sleep(0.5)
    with client_lib.PolicyClient("127.0.0.1", port, timeout=240) as c:
      assert c.metadata["config"] == "debug" and c.metadata["unnorm_key"] is None
      assert c.metadata["text_widths"] == [14, 30, 46]  # 16 vision tokens + 2 latents: 32, 48, 64
      assert c.metadata["quantize"] == "fp8"
      assert c.metadata["program"] == dict(unrolled=False, staged=False, packed=False)  # CPU
      out = c.act(_image(5, 64, 64), "put eggplant into yellow basket")
      assert out["actions"].shape == (16, 7) and np.all(np.abs(out["actions"]) <= 1.0)
  finally:
    proc.terminate()
    proc.wait(30)


def test_warmup_compiles_every_batch_and_text_width(tmp_path):
  """serve.warmup compiles each batch bucket times each text width prompts are cut to
  (Policy.text_widths), so no request pays a compile."""
  tok = tok_lib.Tokenizer.train_from_corpus(sim_tasks.INSTRUCTIONS, 256, tmp_path / "tok.model")
  cfg = C.load_config("debug")
  cfg.model.head.depth = 1  # a config of its own: a fresh program cache to count traces in
  pol = P.Policy(cfg, P.init_params(cfg, jax.random.key(0)), None, tok)
  assert sorted(pol.text_widths) == [14, 30, 46]
  before = pol.trace_count
  serve.warmup(pol, (1, 2), (56, 56, 3))
  assert pol.trace_count - before == 2 * 3  # batch 1 and 2 x widths 14, 30 and 46
  for texts in (["put carrot on plate"], sim_tasks.INSTRUCTIONS[:2]):
    pol.act_batch(np.stack([_image(i) for i in range(len(texts))]), list(texts))
  assert pol.trace_count - before == 6
