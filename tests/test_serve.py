"""The policy server: msgpack-numpy wire format, handshake, health, malformed
requests, concurrent clients batched, and the real CLI in a subprocess. Servers listen on
localhost on free ports."""

import contextlib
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

from damvla_jax import checkpoints as ckpt_lib, client as client_lib, config as C, lru
from damvla_jax import serve, sharding, step as step_lib
from damvla_jax.inference import policy as P
from damvla_jax import tokenizer as tok_lib
from damvla_jax.sim import tasks as sim_tasks

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
LIMIT = 64 * 1024  # soft request limit in these tests (the hard websocket limit is 4x)


STATS = {"bridge_dataset": {"action": {"q01": [-0.1] * 6 + [0.0], "q99": [0.1] * 6 + [1.0]}}}


@pytest.fixture(scope="module")
def tokenizer_path(tmp_path_factory):
  path = tmp_path_factory.mktemp("tok") / "tokenizer.model"
  tok_lib.Tokenizer.train_from_corpus(sim_tasks.INSTRUCTIONS, 256, path)
  return path


@pytest.fixture(scope="module")
def debug_params():
  cfg = C.load_config("debug")
  return cfg, P.init_params(cfg, jax.random.key(0))


@pytest.fixture(scope="module")
def server(tokenizer_path, debug_params):
  cfg, params = debug_params
  pol = P.Policy(cfg, params, STATS, tokenizer_path)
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


@pytest.mark.slow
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


@pytest.mark.slow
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


@pytest.mark.slow
def test_warmup_compiles_every_batch_and_text_width(tmp_path):
  """serve.warmup compiles each batch bucket times each text width prompts are cut to
  (Policy.text_widths), so no request pays a compile."""
  tok = tok_lib.Tokenizer.train_from_corpus(sim_tasks.INSTRUCTIONS, 256, tmp_path / "tok.model")
  cfg = C.load_config("debug")
  cfg.model.head.depth = 1  # a config of its own: a fresh program cache to count traces in
  pol = P.Policy(cfg, P.init_params(cfg, jax.random.key(0)), None, tok)
  assert sorted(pol.text_widths) == [14, 30, 46]
  before = pol.trace_count
  serve.warmup(pol, (1, 2))
  assert pol.trace_count - before == 2 * 3  # batch 1 and 2 x widths 14, 30 and 46
  for texts in (["put carrot on plate"], sim_tasks.INSTRUCTIONS[:2]):
    pol.act_batch(np.stack([_image(i) for i in range(len(texts))]), list(texts))
  assert pol.trace_count - before == 6


def _instruction_of(tok, n_min, n_max):
  """An instruction whose prompt is n_min..n_max tokens (BOS included) for this tokenizer."""
  words = "put the carrot on plate and stack green block yellow towel spoon".split()
  text = ""
  for i in range(200):
    text = (text + " " + words[i % len(words)]).strip()
    n = len(tok.encode_prompt(text))
    if n_min <= n <= n_max:
      return text
  raise AssertionError(f"no instruction of {n_min}..{n_max} tokens")


def test_no_request_compiles_whatever_its_image_size_or_instruction(server):
  """Images of any size are resized on the host to the model's, and every batch bucket x text
  width was compiled before the server listened: requests of new image sizes, instruction
  lengths and batch sizes trace nothing and compile nothing (jax's compile events)."""
  pol = server.policy
  compiles = []

  def on_event(name, *args, **kwargs):
    if name == "/jax/core/compile/backend_compile_duration":
      compiles.append(name)

  sizes = [(1, 1), (20, 100), (48, 64), (56, 56), (97, 31), (140, 140), (57, 55)]
  texts = [sim_tasks.INSTRUCTIONS[1], _instruction_of(pol.tokenizer, 31, pol.max_text_len)]
  assert {pol.text_width(len(pol.tokenizer.encode_prompt(t))) for t in texts} == {30, 46}
  before = pol.trace_count
  jax.monitoring.register_event_duration_secs_listener(on_event)
  try:
    with client_lib.PolicyClient("127.0.0.1", server.port) as c:
      for i, (h, w) in enumerate(sizes):
        out = c.act(_image(40 + i, h, w), texts[i % 2])
        assert out["actions"].shape == (16, 7) and out["timing"]["bucket"] in (1, 3)
    barrier = threading.Barrier(3)
    errors = []

    def burst(i):  # three at once: batches of 2 and 3 padded to bucket 3, mixed widths
      try:
        with client_lib.PolicyClient("127.0.0.1", server.port, timeout=120) as c:
          barrier.wait()
          c.act(_image(60 + i, *sizes[i]), texts[i % 2])
      except Exception as e:  # reported below
        errors.append(repr(e))

    threads = [threading.Thread(target=burst, args=(i,)) for i in range(3)]
    for t in threads:
      t.start()
    for t in threads:
      t.join(120)
    assert not errors, errors
  finally:
    jax.monitoring.unregister_event_duration_listener(on_event)
  assert pol.trace_count == before and not compiles, (pol.trace_count - before, len(compiles))
  assert client_lib.health("127.0.0.1", server.port)["compiles_since_start"] == 0


def test_lru_cache_keeps_the_most_recently_used():
  cache = lru.LRUCache(2)
  cache["a"], cache["b"] = 1, 2
  assert cache.get("a") == 1  # "a" is now the most recent
  cache["c"] = 3
  assert "b" not in cache and cache.get("a") == 1 and cache.get("c") == 3 and len(cache) == 2
  with pytest.raises(ValueError, match="maxsize must be >= 1"):
    lru.LRUCache(0)


def test_instructions_past_the_text_field_are_refused_and_the_prompt_memo_is_bounded(server):
  """An instruction whose prompt overflows the model's text field, or far longer than it in
  characters, is an error reply naming the field and the limit (not a silently cut prompt);
  a stream of distinct instructions keeps at most the memo's size of them."""
  pol = server.policy
  field = pol.max_text_len
  image = _image(3)
  with client_lib.PolicyClient("127.0.0.1", server.port) as c:
    assert c.metadata["max_instruction_chars"] == server.max_instruction_chars
    too_many_tokens = " and ".join(sim_tasks.INSTRUCTIONS)
    assert len(too_many_tokens) <= server.max_instruction_chars
    reply = c.request({"image": image, "instruction": too_many_tokens})
    assert reply["type"] == "error" and "\n" not in reply["error"], reply
    assert re.search(rf"instruction: \d+ tokens .* text field of {field} tokens "
                     r"\(config.data.max_text_len\)", reply["error"]), reply["error"]
    reply = c.request({"image": image, "instruction": "x" * (server.max_instruction_chars + 1)})
    assert reply["type"] == "error", reply
    assert re.search(rf"instruction: \d+ characters, over the limit of {server.max_instruction_chars}",
                     reply["error"]), reply["error"]
    assert c.act(image, sim_tasks.INSTRUCTIONS[0])["type"] == "result"  # same connection
    size = pol._token_cache.maxsize
    pol._token_cache.maxsize = 4
    try:
      texts = [f"put carrot on plate {i}" for i in range(7)]
      for text in texts:
        assert c.act(image, text)["type"] == "result"
      assert len(pol._token_cache) == 4
      assert texts[-1] in pol._token_cache and texts[0] not in pol._token_cache
    finally:
      pol._token_cache.maxsize = size


@contextlib.contextmanager
def _another_server(server, **kwargs):
  """A second server around the fixture's policy, with the same buckets (its programs are
  compiled already: the warm-up compiles nothing)."""
  srv, stop = serve.start_in_thread(server.policy, port=0, buckets=server.queue.buckets, **kwargs)
  try:
    yield srv
  finally:
    stop()


def test_loopback_by_default_and_a_shared_secret_in_the_handshake(server, monkeypatch):
  monkeypatch.delenv(client_lib.API_KEY_ENV, raising=False)
  assert serve.PolicyServer(server.policy).host == "127.0.0.1"
  with pytest.raises(ValueError, match=r"host='0.0.0.0' accepts connections from other machines"):
    serve.PolicyServer(server.policy, host="0.0.0.0")
  with _another_server(server, api_key="s3cret") as srv:
    with pytest.raises(client_lib.ServerError, match="refused the connection: HTTP 401 missing API key"):
      client_lib.PolicyClient("127.0.0.1", srv.port)
    with pytest.raises(client_lib.ServerError, match="HTTP 403 wrong API key"):
      client_lib.PolicyClient("127.0.0.1", srv.port, api_key="guess")
    with client_lib.PolicyClient("127.0.0.1", srv.port, api_key="s3cret") as c:
      assert c.act(_image(7), sim_tasks.INSTRUCTIONS[0])["type"] == "result"
    monkeypatch.setenv(client_lib.API_KEY_ENV, "s3cret")  # the client's default
    with client_lib.PolicyClient(f"ws://127.0.0.1:{srv.port}") as c:
      assert c.metadata["type"] == "metadata"
    h = client_lib.health("127.0.0.1", srv.port)  # health checks need no key
    assert h["status"] == "ok" and h["refused"] == 2


def test_cli_help_shows_defaults_and_other_hosts_need_a_key():
  env = {k: v for k, v in os.environ.items() if k != client_lib.API_KEY_ENV}
  run = lambda *a: subprocess.run([sys.executable, "-m", "damvla_jax.serve", *a], cwd=REPO, env=env,
                                  capture_output=True, text=True, timeout=300)
  out = run("--help")
  assert out.returncode == 0, out.stderr
  text = " ".join(out.stdout.split())  # argparse wraps lines
  for flag, default in [("--host", "127.0.0.1"), ("--idle-timeout-s", "300.0"),
                        ("--ping-interval-s", "20.0"), ("--ping-timeout-s", "20.0"),
                        ("--handshake-timeout-s", "10.0"), ("--max-connections", "64")]:
    assert re.search(rf"{flag} \S+ .*?\(default: {re.escape(default)}\)", text), flag
  assert "DAMVLA_API_KEY" in text
  refused = run("--config=debug", "--random-init", "--host=0.0.0.0", "--port=0")
  lines = refused.stderr.strip().splitlines()
  assert refused.returncode == 2 and len(lines) == 1, refused.stderr
  assert re.search(r"--host=0.0.0.0 accepts connections from other machines: set a shared secret "
                   r"with \$DAMVLA_API_KEY \(or --api-key=KEY\)", lines[0]), lines


_UPGRADE = ("GET / HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
            "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n")


def _read_until_closed(sock, limit_s=30.0):
  """-> (bytes received, seconds until the server closed the connection)."""
  t0, data = time.monotonic(), b""
  sock.settimeout(limit_s)
  while chunk := sock.recv(65536):
    data += chunk
  return data, time.monotonic() - t0


def test_idle_half_open_and_unfinished_handshakes_are_closed(server):
  from websockets.exceptions import ConnectionClosed
  with _another_server(server, idle_timeout_s=2, ping_interval_s=0.3, ping_timeout_s=0.3,
                       handshake_timeout_s=1) as srv:
    # idle: a client that answers pings but sends no request is closed, with the reason
    with client_lib.PolicyClient("127.0.0.1", srv.port) as c:
      t0 = time.monotonic()
      with pytest.raises(ConnectionClosed) as info:
        c._ws.recv(timeout=30)
      assert info.value.rcvd.code == 1000 and info.value.rcvd.reason == "idle for 2 s (--idle-timeout-s)"
      assert 1.5 < time.monotonic() - t0 < 15
    # half-open: a handshake, then silence (no pong, nothing sent): the keepalive closes it
    with socket.create_connection(("127.0.0.1", srv.port)) as sock:
      sock.sendall(_UPGRADE.encode())
      data, seconds = _read_until_closed(sock)
      assert b"101 Switching Protocols" in data and b"keepalive ping timeout" in data, data[-200:]
    # a TCP connection that never starts its handshake
    with socket.create_connection(("127.0.0.1", srv.port)) as sock:
      data, seconds = _read_until_closed(sock)
      assert seconds < 15, seconds
    assert client_lib.health("127.0.0.1", srv.port)["connections"] == 0


def test_inference_runs_off_the_event_loop_and_a_late_request_gets_an_error(server):
  """While a batch runs (here one held for as long as the test says), health checks and new
  connections are answered at once; a request with no result within the deadline gets an
  error reply, and the connection serves again once the model is back."""
  pol = server.policy
  gate = threading.Event()
  act_batch = pol.act_batch

  def held(images, instructions, keys=None):  # the real batch, once the test lets it go
    gate.wait(60)
    return act_batch(images, instructions, keys)

  request = {"image": _image(9), "instruction": sim_tasks.INSTRUCTIONS[2], "id": "late"}
  with _another_server(server, request_timeout_s=1.5) as srv:
    pol.act_batch = held  # an instance attribute in front of the method
    try:
      with client_lib.PolicyClient("127.0.0.1", srv.port) as c:
        t0 = time.monotonic()
        c._ws.send(client_lib.packb(request))
        time.sleep(0.3)  # the batch has started and holds the model's thread
        t = time.monotonic()
        assert client_lib.health("127.0.0.1", srv.port)["status"] == "ok"
        with client_lib.PolicyClient("127.0.0.1", srv.port) as c2:
          assert c2.metadata["type"] == "metadata"
        assert time.monotonic() - t < 2.0
        reply = client_lib.unpackb(c._ws.recv(timeout=30))
        waited = time.monotonic() - t0
        assert reply["type"] == "error" and reply["id"] == "late", reply
        assert reply["error"] == ("TimeoutError: request: no result within 1.5 s (--request-timeout-s); "
                                  "the server is busy or the model is stuck"), reply["error"]
        assert 1.4 < waited < 10, waited
        gate.set()
        assert c.act(request["image"], request["instruction"])["type"] == "result"
    finally:
      gate.set()
      del pol.act_batch


def test_a_checkpoint_without_a_tokenizer_is_refused_at_start_up(debug_params, tmp_path):
  """A real checkpoint of the debug config without a tokenizer (as synthetic-data training
  writes it): the CLI exits with one line before loading the params, and PolicyServer refuses
  such a policy, instead of an error reply to every request."""
  cfg, params = debug_params
  trainer = step_lib.Trainer(cfg, sharding.make_mesh(cfg.mesh, jax.devices()[:1]))
  ckpt = ckpt_lib.Checkpointer(str(tmp_path), keep=1)
  ckpt.save(1, trainer.init(jax.random.key(1)), data_state={"kind": "test"},
            assets=ckpt_lib.make_assets(cfg.to_dict(), STATS))
  ckpt.close()
  out = subprocess.run([sys.executable, "-m", "damvla_jax.serve", f"--checkpoint={tmp_path}",
                        f"--port={_free_port()}"], cwd=REPO, capture_output=True, text=True, timeout=300)
  lines = out.stderr.strip().splitlines()
  assert out.returncode == 2 and len(lines) == 1, out.stderr[-2000:]
  assert lines[0] == (f"python -m damvla_jax.serve: error: --checkpoint={tmp_path} carries no tokenizer, "
                      "so no instruction could be tokenised: pass --tokenizer=PATH (the SentencePiece "
                      "model it was trained with)"), lines
  with pytest.raises(ValueError, match="the policy has no tokenizer.*--tokenizer=PATH"):
    serve.PolicyServer(P.Policy(cfg, params, STATS, None))
