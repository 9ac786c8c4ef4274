"""Policy inference (SPEC §1.7): shapes, un-normalisation, routing, batching, compile count,
the adaptive action ensemble, the MJX policy interface and the checkpoint round trip.

One debug config throughout; every Policy of that config shares its programs
(program.inference_fn's cache). The accelerator path (unrolled, staged, packed) is checked on
this CPU by making program_for return it (`on_accelerator`).
"""

import math

import numpy as np
import pytest

import jax
import jax.numpy as jnp

from damvla_jax import checkpoints as ckpt_lib, config as C, step as step_lib, sharding
from damvla_jax.inference import actions as A, layout as L, policy as P, program
from damvla_jax import tokenizer as tok_lib
from damvla_jax.data import transforms

INSTRUCTIONS = ("put the spoon on the towel", "put carrot on plate",
                "stack the green block on the yellow block", "put eggplant into yellow basket")
Q01 = [-0.02, -0.04, 0.0, -0.1, -0.2, -0.3, 0.0]
Q99 = [0.02, 0.04, 0.08, 0.1, 0.2, 0.5, 1.0]
STATS = {"bridge_dataset": {"action": {"q01": Q01, "q99": Q99}, "num_transitions": 10}}


@pytest.fixture(scope="module")
def tokenizer_path(tmp_path_factory):
  path = tmp_path_factory.mktemp("tok") / "tokenizer.model"
  tok_lib.Tokenizer.train_from_corpus(INSTRUCTIONS, 256, path)
  return path


@pytest.fixture
def on_accelerator(monkeypatch):
  """Policies built in the test take the accelerator program (program_for's non-CPU path)."""
  monkeypatch.setattr(P, "program_for", lambda platform, llm_width=0: L.ACCELERATED)


@pytest.fixture(scope="module")
def setup(tokenizer_path):
  cfg = C.load_config("debug")
  params = P.init_params(cfg, jax.random.key(0))
  pol = P.Policy(cfg, params, STATS, tokenizer_path)
  return cfg, params, pol


def _image(seed, h=60, w=80):
  return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def _with_router_bias(params, bias):
  p = jax.tree.map(lambda x: x, params)
  fc = p["router"]["fc"]["dense"]
  fc["kernel"] = jnp.zeros_like(fc["kernel"])
  fc["bias"] = jnp.full_like(fc["bias"], bias)
  return p


def test_postprocess_matches_hand_computation():
  q01 = np.array([-1, -2, 0, 0, 0, -0.5, 0], np.float32)
  q99 = np.array([1, 2, 4, 1, 1, 0.5, 1], np.float32)
  norm = np.array([[0.0, 0.5, -1.0, 1.0, 0.2, 0.0, 0.49],
                   [-1.0, -1.0, 1.0, -1.0, -0.2, 1.0, 0.5],
                   [0.3, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0]], np.float32)
  # a = 0.5 (a + 1) (q99 - q01) + q01 per arm dim; gripper < 0.5 -> 0 else 1.
  expected = np.array([[0.0, 1.0, 0.0, 1.0, 0.6, 0.0, 0.0],
                       [-1.0, -2.0, 4.0, 0.0, 0.4, 0.5, 1.0],
                       [0.3, 0.0, 2.0, 0.5, 0.5, 0.0, 0.0]], np.float32)
  got = np.asarray(A.postprocess_actions(norm, q01, q99))
  np.testing.assert_allclose(got, expected, atol=1e-6)
  # Same arm formula as the data side's inverse of its normalisation.
  np.testing.assert_allclose(got[:, :6], transforms.unnormalize_actions(norm, q01, q99)[:, :6], atol=1e-6)
  # Statistics marked "normalised" leave the arm dims as they are; the gripper is still binarised.
  ident = np.asarray(A.postprocess_actions(norm, q01, q99, True))
  np.testing.assert_allclose(ident[:, :6], norm[:, :6])
  np.testing.assert_array_equal(ident[:, 6], [0, 1, 0])


def test_act_shapes_unnormalisation_and_no_recompile(setup):
  cfg, params, pol = setup
  out = pol.act(_image(0), INSTRUCTIONS[0])
  assert out["actions"].shape == (16, 7) and out["actions"].dtype == np.float32
  assert out["action"].shape == (7,)
  assert isinstance(out["router_weight"], float) and 0.0 < out["router_weight"] < 1.0
  assert out["head"] in ("arm", "gripper")
  n = out["normalized_actions"]
  assert np.all(np.abs(n) <= 1.0)
  q01, q99 = np.array(Q01), np.array(Q99)
  np.testing.assert_allclose(out["actions"][:, :6], 0.5 * (n[:, :6] + 1) * (q99[:6] - q01[:6]) + q01[:6],
                             rtol=1e-5, atol=1e-7)
  np.testing.assert_array_equal(out["actions"][:, 6], (n[:, 6] >= 0.5).astype(np.float32))
  np.testing.assert_array_equal(out["action"], out["actions"][0])  # no ensemble
  compiles = pol.trace_count
  assert compiles >= 1
  out2 = pol.act(_image(1), INSTRUCTIONS[1])  # new image, new instruction: same program
  assert pol.trace_count == compiles
  assert not np.allclose(out2["normalized_actions"], n)  # new noise per call


def test_routing_follows_router_bias_without_recompiling(setup):
  cfg, params, pol = setup
  compiles = pol.trace_count
  for bias, head in ((-4.0, "arm"), (4.0, "gripper")):
    p = P.Policy(cfg, _with_router_bias(params, bias), STATS, pol.tokenizer)
    out = p.act(_image(2), INSTRUCTIONS[2])
    assert out["head"] == head
    assert math.isclose(out["router_weight"], 1 / (1 + math.exp(-bias)), rel_tol=1e-5)
  assert pol.trace_count == compiles  # params are arguments; the config's program is shared


def _with_random_router(params, seed=3):
  """A router that reads f_rea (random kernel, zero bias): random images split between heads."""
  p = jax.tree.map(lambda x: x, params)
  fc = p["router"]["fc"]["dense"]
  fc["kernel"] = jax.random.normal(jax.random.key(seed), fc["kernel"].shape, fc["kernel"].dtype)
  return p


ROUTERS = {"mixed": _with_random_router, "arm": lambda p: _with_router_bias(p, -4.0),
           "gripper": lambda p: _with_router_bias(p, 4.0)}


def test_batched_equals_single_for_mixed_all_arm_and_all_gripper_batches(setup):
  """Each example of a batch runs only its routed head (the batch split by head into
  static-size groups) on noise from its own key: chunk, router weight and head equal a batch
  of one's, in float32, whatever the routes, with one program per batch size (routes are data)."""
  cfg, params, pol = setup
  b = 6  # group sizes 0, 2, 3, 5, 6: the mixed batch's groups are padded
  images = np.stack([_image(10 + i) for i in range(b)])
  keys = jax.random.split(jax.random.key(7), b)
  instr = [INSTRUCTIONS[i % 2] for i in range(b)]  # two prompts of one text width
  traces = None
  for routes, make_params in ROUTERS.items():
    p = P.Policy(cfg, make_params(params), STATS, pol.tokenizer)
    batched = p.act_batch(images, instr, keys=keys)
    assert batched["actions"].shape == (b, 16, 7) and len(batched["head"]) == b
    heads = set(batched["head"])
    assert heads == ({"arm", "gripper"} if routes == "mixed" else {routes}), batched["head"]
    if routes == "mixed":
      n_grip = batched["head"].count("gripper")
      assert n_grip not in (0, 2, 3, 5, 6) or b - n_grip not in (0, 2, 3, 5, 6)  # a padded group
    for i in range(b):
      single = p.act_batch(images[i:i + 1], [instr[i]], keys=keys[i:i + 1])
      np.testing.assert_allclose(batched["normalized_actions"][i], single["normalized_actions"][0],
                                 rtol=0, atol=1e-6)
      np.testing.assert_allclose(batched["actions"][i], single["actions"][0], rtol=1e-6, atol=1e-6)
      # the router's logit reduces over the width at another batch shape: float32 rounding
      np.testing.assert_allclose(batched["router_weight"][i], single["router_weight"][0], atol=1e-5)
      assert batched["head"][i] == single["head"][0]
    if traces is None:
      traces = p.trace_count
    assert p.trace_count == traces  # the second and third router reuse both programs


def test_one_program_per_backend():
  assert L.program_for("cpu") == L.SCANNED == L.Program(unrolled=False, staged=False, packed=False)
  for platform in ("gpu", "cuda", "tpu"):
    assert L.program_for(platform) == L.ACCELERATED == L.Program(unrolled=True, staged=True, packed=True)
    assert L.program_for(platform, llm_width=4096) == L.ACCELERATED
    assert L.program_for(platform, llm_width=256) == L.SCANNED  # the sim study's model


@pytest.mark.slow
def test_accelerator_program_acts_like_the_cpu_program(setup, on_accelerator):
  """The accelerator path (program_for): layer stacks and DDIM unrolled with the params
  re-laid out (unstack_layers) and q / k / v fused, four programs dispatched back to back on
  disjoint param subtrees, small leaves packed into one buffer per dtype. It gives the CPU
  program's chunks, router weights and heads at batch 1 and batched, compiled once per batch."""
  from damvla_jax.model import damvla
  import flax.linen as nn
  cfg, params, pol = setup
  assert pol.program == L.SCANNED  # this machine's own path (program_for("cpu"))
  fast = P.Policy(cfg, params, STATS, pol.tokenizer)
  assert fast.program == L.ACCELERATED
  layout = fast._fn.layout
  assert not layout.scan_layers and layout.ddim_unroll and layout.fused_qkv and not layout.scan_unroll
  assert isinstance(fast.params, L.PackedParams)
  tree = jax.jit(fast._fn.model_params)(fast.params)  # unpacked inside a program: leaf for leaf
  want = jax.eval_shape(lambda r: nn.meta.unbox(fast.model.init(r, *damvla.init_inputs(cfg, 1))["params"]),
                        jax.random.key(0))
  assert jax.tree.structure(tree) == jax.tree.structure(want)
  stack = tree["llm"]["layers"]
  assert sorted(stack) == ["layers_0", "layers_1", "layers_2"]
  np.testing.assert_array_equal(  # the debug LLM has grouped-query attention: q / k / v apart
      stack["layers_1"]["block"]["attn"]["q"]["dense"]["kernel"],
      np.asarray(pol.params["llm"]["layers"]["layers"]["block"]["attn"]["q"]["dense"]["kernel"][1]))
  assert "qkv" in tree["arm_head"]["blocks"]["layers_0"]["block"]["attn"]
  assert "qkv" in tree["vision"]["dino"]["blocks"]["layers_0"]["block"]["attn"]
  # packed: the small leaves (biases, norm scales, ...) of each dtype in one 1-D buffer
  leaves = jax.tree.leaves(tree)
  n_small = sum(x.size <= L.PACK_MAX_SIZE for x in leaves)
  dtypes = {x.dtype for x in leaves if x.size <= L.PACK_MAX_SIZE}
  assert n_small > 50 and len(jax.tree.leaves(fast.params)) == len(leaves) - n_small + len(dtypes)
  assert L.pack_params(fast.params) is fast.params  # packing twice is a no-op
  # staged: the DINOv2 tower; SigLIP and the projector; the LLM and the router; the heads.
  # Every big leaf in exactly one program, none copied.
  stages = fast.program_params
  assert len(stages) == len(L.STAGES) == 4 and all(isinstance(t, L.PackedParams) for t in stages)
  parts = [jax.jit(fast._fn.model_params)(t) for t in stages]
  assert list(parts[0]["vision"]) == ["dino"] and sorted(parts[1]["vision"]) == ["projector", "siglip"]
  assert sorted(parts[2]) == ["llm", "router"] and sorted(parts[3]) == ["arm_head", "gripper_head"]
  assert sorted(id(x) for t in stages for x in t.big) == sorted(id(x) for x in fast.params.big)
  images = np.stack([_image(30 + i) for i in range(3)])
  keys = jax.random.split(jax.random.key(11), 3)
  for b in (1, 3):
    want = pol.act_batch(images[:b], list(INSTRUCTIONS[:b]), keys=keys[:b])
    got = fast.act_batch(images[:b], list(INSTRUCTIONS[:b]), keys=keys[:b])
    np.testing.assert_allclose(got["normalized_actions"], want["normalized_actions"], atol=2e-5)
    np.testing.assert_allclose(got["actions"], want["actions"], atol=2e-5)
    np.testing.assert_allclose(got["router_weight"], want["router_weight"], atol=1e-6)
    assert list(got["head"]) == list(want["head"])
  traces = fast.trace_count
  fast.act(images[0], INSTRUCTIONS[0])
  # a batch split between the heads (the staged head program's sorted groups: 2 rows padded to
  # 2, 1 to 1) equals its examples' batch-1 calls. The router's bias is set between the
  # examples' logits, read from the staged programs' latents.
  instr = [INSTRUCTIONS[0]] * 3
  toks, mask = fast.trim_tokens(*fast.tokenize(instr))
  dino_fn, vision_fn, llm_fn, _ = fast._fn.staged_jitted
  p_dino, p_vision, p_llm, _ = fast.program_params
  x, dino = dino_fn(p_dino, images)
  f_rea = np.asarray(llm_fn(p_llm, vision_fn(p_vision, x, dino), toks, mask)["f_rea"], np.float64)
  routed = _with_random_router(params)
  z = np.sort(f_rea @ np.asarray(routed["router"]["fc"]["dense"]["kernel"], np.float64)[:, 0])
  routed["router"]["fc"]["dense"]["bias"] = jnp.full((1,), -(z[0] + z[1]) / 2, jnp.float32)
  mixed = P.Policy(cfg, routed, STATS, pol.tokenizer)
  got = mixed.act_batch(images, instr, keys=keys)
  assert sorted(got["head"]) == ["arm", "gripper", "gripper"], got["head"]
  for i in range(3):
    one = mixed.act_batch(images[i:i + 1], instr[:1], keys=keys[i:i + 1])
    np.testing.assert_allclose(got["normalized_actions"][i], one["normalized_actions"][0], atol=1e-6)
    assert got["head"][i] == one["head"][0]
  assert fast.trace_count == traces
  toks, mask = fast.tokenize(list(INSTRUCTIONS[:1]))
  np.testing.assert_allclose(fast.router_weight(images[:1], toks, mask),
                             pol.router_weight(images[:1], toks, mask), atol=1e-6)
  with pytest.raises(ValueError, match="vision/dino"):
    L.split_stages({"llm": {}})
  # the bf16 inference layout keeps two dtypes (the router and heads stay fp32): two buffers
  bf16 = L.pack_params(L.cast_params(params, "bfloat16"))
  assert sorted(b.dtype.name for b in bf16.buffers.values()) == ["bfloat16", "float32"]


def test_adaptive_ensemble_hand_values():
  # K = 3 chunks of H = 4 two-dim actions, index 0 newest. Entry i of chunk i is its guess for now.
  hist = np.zeros((3, 4, 2), np.float32)
  hist[0, 0] = [2.0, 0.0]   # newest: reference, cos = 1
  hist[1, 1] = [0.0, 3.0]   # cos = 0
  hist[2, 2] = [-1.0, 0.0]  # cos = -1
  hist[1, 0] = hist[2, 0] = hist[2, 1] = [100.0, 100.0]  # entries that must not be used
  e1, e0, em1 = math.exp(0.1), 1.0, math.exp(-0.1)
  want = (e1 * np.array([2.0, 0.0]) + e0 * np.array([0.0, 3.0]) + em1 * np.array([-1.0, 0.0])) / (e1 + e0 + em1)
  np.testing.assert_allclose(A.adaptive_ensemble(hist, 3, 0.1), want, rtol=1e-6)
  np.testing.assert_allclose(A.adaptive_ensemble(hist, 1, 0.1), [2.0, 0.0])  # only the newest is valid
  np.testing.assert_allclose(A.adaptive_ensemble(hist, 2, 0.0), [1.0, 1.5])  # alpha 0: plain mean
  batched = A.adaptive_ensemble(np.stack([hist, hist]), 3, 0.1)  # leading env axis
  np.testing.assert_allclose(batched, np.stack([want, want]), rtol=1e-6)
  pushed = A.push_chunk(jnp.asarray(hist), jnp.full((4, 2), 9.0))
  np.testing.assert_array_equal(pushed[0], np.full((4, 2), 9.0))
  np.testing.assert_array_equal(pushed[1:], hist[:2])


def test_ensembler_matches_cogact_history_rule():
  """ActionEnsembler over a stream of chunks == the rule written out with a plain list."""
  rng = np.random.default_rng(0)
  chunks = rng.normal(size=(9, 16, 7)).astype(np.float32)
  ens = A.ActionEnsembler(horizon=7, alpha=0.1)
  history = []
  for t, c in enumerate(chunks):
    history.append(c)
    history = history[-7:]
    n = len(history)
    preds = np.stack([history[n - 1 - i][i] for i in range(n)])  # chunk from i steps ago, entry i
    ref = preds[0]
    cos = preds @ ref / (np.linalg.norm(preds, axis=1) * np.linalg.norm(ref) + 1e-7)
    w = np.exp(0.1 * cos)
    w /= w.sum()
    want = (w[:, None] * preds).sum(0)
    want[6] = float(want[6] >= 0.5)  # the executed gripper command is binarised again
    np.testing.assert_allclose(ens(c), want, rtol=1e-5, atol=1e-6)
  ens.reset()
  want = chunks[0][0].copy()
  want[6] = float(want[6] >= 0.5)
  np.testing.assert_allclose(ens(chunks[0]), want)


def test_act_with_ensemble_uses_the_previous_chunk(setup):
  cfg, params, pol = setup
  p = P.Policy(cfg, params, STATS, pol.tokenizer, ensemble_horizon=2, ensemble_alpha=0.1)
  first = p.act(_image(3), INSTRUCTIONS[0])
  np.testing.assert_allclose(first["action"], first["actions"][0])
  second = p.act(_image(4), INSTRUCTIONS[0])
  a0, a1 = second["actions"][0], first["actions"][1]
  cos = a1 @ a0 / (np.linalg.norm(a1) * np.linalg.norm(a0) + 1e-7)
  w0, w1 = math.exp(0.1), math.exp(0.1 * cos)
  want = (w0 * a0 + w1 * a1) / (w0 + w1)
  np.testing.assert_allclose(second["action"][:6], want[:6], rtol=1e-5, atol=1e-6)
  assert second["action"][6] == float(want[6] >= 0.5)
  p.reset()
  third = p.act(_image(5), INSTRUCTIONS[0])
  np.testing.assert_allclose(third["action"], third["actions"][0])


def test_bad_inputs_name_the_problem(setup):
  cfg, params, pol = setup
  with pytest.raises(ValueError, match="uint8"):
    pol.act(_image(0).astype(np.float32), "x")
  with pytest.raises(ValueError, match=r"\[H, W, 3\]"):
    pol.act(_image(0)[..., :2], "x")
  with pytest.raises(ValueError, match="string"):
    pol.act(_image(0), None)
  with pytest.raises(ValueError, match="2 strings"):
    pol.act_batch(np.stack([_image(0)] * 2), ["only one"])
  two = {"bridge_dataset": STATS["bridge_dataset"], "fractal20220817_data": STATS["bridge_dataset"]}
  with pytest.raises(ValueError, match="unnorm_key"):
    A.resolve_stats(two, None, 7)
  assert A.resolve_stats(two, "bridge_orig", 7)[0] == "bridge_dataset"  # the alias works
  with pytest.raises(KeyError, match="no statistics"):
    A.resolve_stats(two, "nope", 7)
  with pytest.raises(ValueError, match=r"q01/q99 have shapes"):
    A.resolve_stats({"d": {"action": {"q01": [0] * 6, "q99": [1] * 6}}}, None, 7)
  with pytest.raises(ValueError, match="no tokenizer"):
    P.Policy(cfg, params, STATS).act(_image(0), "x")


def test_sim_policy_step_matches_act_and_ensembles(setup):
  cfg, params, pol = setup
  sim = P.make_sim_policy(pol, INSTRUCTIONS, ensemble_horizon=2)
  tid = jnp.asarray([2, 0, 1], jnp.int32)
  images = np.stack([_image(20 + i, 56, 56) for i in range(3)])
  step = jax.jit(sim.step)
  state = sim.init(3)
  key0, key1 = jax.random.key(1), jax.random.key(2)
  state, a0 = step(state, {"image": images, "task_id": tid, "step": jnp.int32(0)}, key0)
  state, a1 = step(state, {"image": images[::-1].copy(), "task_id": tid, "step": jnp.int32(1)}, key1)
  assert a0.shape == (3, 7) and a1.shape == (3, 7) and int(state["count"]) == 2
  tokens, mask = pol.tokenize([INSTRUCTIONS[i] for i in np.asarray(tid)])
  c0 = pol.act_tokens(images, tokens, mask, keys=jax.random.split(key0, 3))["actions"]
  c1 = pol.act_tokens(images[::-1].copy(), tokens, mask, keys=jax.random.split(key1, 3))["actions"]
  np.testing.assert_allclose(a0, c0[:, 0], atol=2e-5)
  want = np.asarray(A.adaptive_ensemble(np.stack([c1, c0], axis=1), 2, 0.1))
  np.testing.assert_allclose(a1[:, :6], want[:, :6], atol=2e-5)
  np.testing.assert_array_equal(a1[:, 6], (want[:, 6] >= 0.5).astype(np.float32))  # re-binarised


@pytest.mark.slow
def test_from_checkpoint_round_trip(setup, tokenizer_path, tmp_path):
  """A real orbax checkpoint written by the training code's save path (Trainer init +
  Checkpointer.save with make_assets, as train.py does), loaded without the optimizer."""
  cfg, _, pol = setup
  mesh = sharding.make_mesh(cfg.mesh, jax.devices()[:1])
  trainer = step_lib.Trainer(cfg, mesh)
  state = trainer.init(jax.random.key(3))
  ckpt = ckpt_lib.Checkpointer(str(tmp_path), keep=1)
  ckpt.save(5, state, data_state={"kind": "test"},
            assets=ckpt_lib.make_assets(cfg.to_dict(), STATS, str(tokenizer_path)))
  ckpt.close()
  compiles = pol.trace_count
  loaded = P.Policy.from_checkpoint(str(tmp_path))
  assert loaded.checkpoint_step == 5 and loaded.unnorm_key == "bridge_dataset"
  assert loaded.tokenizer is not None  # from the assets item
  jax.tree.map(lambda a, b: np.testing.assert_array_equal(np.asarray(a), np.asarray(b)),
               loaded.params, state.params)
  in_memory = P.Policy.from_params(cfg, state.params, STATS, tokenizer_path)
  key = jax.random.key(11)
  a = loaded.act(_image(6), INSTRUCTIONS[1], key=key)
  b = in_memory.act(_image(6), INSTRUCTIONS[1], key=key)
  np.testing.assert_allclose(a["actions"], b["actions"], atol=1e-6)
  assert a["head"] == b["head"]
  assert pol.trace_count == compiles  # the checkpoint's config is the same config: no recompile
  bf16 = P.Policy.from_checkpoint(str(tmp_path), param_dtype="bfloat16")
  assert bf16.params["llm"]["embed"]["embedding"].dtype == jnp.bfloat16
  assert bf16.params["arm_head"]["final_proj"]["dense"]["bias"].dtype == jnp.float32
  with pytest.raises(FileNotFoundError, match="no checkpoint for step 7"):
    P.Policy.from_checkpoint(str(tmp_path), step=7)
  # FP8 LLM GEMMs for inference: the checkpoint's (float) params restored, quantized at load
  fp8 = P.Policy.from_checkpoint(str(tmp_path), param_dtype="bfloat16", quantize="fp8")
  assert fp8.quantize == "fp8" and fp8._fn.layout.llm_matmul == "fp8"
  mlp = fp8.params["llm"]["layers"]["layers"]["block"]["mlp"]
  dense = mlp["down"]["dense"]
  assert dense["kernel_fp8"].dtype == jnp.float8_e4m3fn and dense["kernel_scale"].dtype == jnp.float32
  assert "kernel" not in dense and fp8.params["llm"]["embed"]["embedding"].dtype == jnp.bfloat16
  # gate and up joined at load (inference_layout: fp8 fuses them), so XLA's dot merger has no
  # fp8 weights to concatenate per call; the debug LLM's GQA keeps q / k / v apart
  assert sorted(mlp) == ["down", "gate_up"] and fp8._fn.layout.fused_gate_up
  assert mlp["gate_up"]["dense"]["kernel_fp8"].shape[1] == 2 * cfg.model.llm.mlp_dim
  assert "q" in fp8.params["llm"]["layers"]["layers"]["block"]["attn"]
  a8 = fp8.act(_image(6), INSTRUCTIONS[1], key=key)
  ab = bf16.act(_image(6), INSTRUCTIONS[1], key=key)
  assert a8["actions"].shape == (16, 7) and np.all(np.isfinite(a8["actions"]))
  assert abs(a8["router_weight"] - ab["router_weight"]) < 0.05  # f_rea after 2 fp8 layers
  with pytest.raises(ValueError, match="quantize='int4'"):
    P.Policy.from_checkpoint(str(tmp_path), quantize="int4")
  with pytest.raises(KeyError, match="Unknown config key 'model.attentionn'"):
    P.Policy.from_checkpoint(str(tmp_path), overrides=["--config.model.attentionn=xla"])
  # a checkpoint whose config.json holds fields since removed (config.REMOVED_KEYS) still loads
  old = cfg.to_dict()
  old["model"].update(kernel_shadow=False, routed_head="select", fused_qkv=False)
  old["model"]["llm"].update(matmul="", prune_tail="cond", scan_unroll=False, fused_gate_up=False)
  old["model"]["head"].update(kernel="pallas", attention="reduce", fused_qkv=False)
  old["model"]["diffusion"]["ddim_unroll"] = False
  ckpt = ckpt_lib.Checkpointer(str(tmp_path), keep=2)
  ckpt.save(6, state, data_state={"kind": "test"},
            assets=ckpt_lib.make_assets(old, STATS, str(tokenizer_path)))
  ckpt.close()
  compiles = pol.trace_count
  legacy = P.Policy.from_checkpoint(str(tmp_path), step=6)
  assert "routed_head" not in legacy.config.model and "matmul" not in legacy.config.model.llm
  c = legacy.act(_image(6), INSTRUCTIONS[1], key=key)
  np.testing.assert_array_equal(c["actions"], a["actions"])
  assert pol.trace_count == compiles  # the same config once the removed fields are gone


def test_bf16_policy_casts_bf16_heads_without_changing_a_bit(tokenizer_path):
  """With model.dtype bfloat16 the heads already compute in bf16, so param_dtype="bfloat16"
  stores them in bf16 too (half the bytes per DDIM step) and every chunk stays bit for bit the
  one of fp32-stored heads; the router stays fp32."""
  cfg = C.load_config("debug", ["--config.model.dtype=bfloat16"])
  params = P.init_params(cfg, jax.random.key(1))
  # A trained head's output projection is not zero (init's is: every chunk would be the noise).
  proj = params["arm_head"]["final_proj"]["dense"]
  proj["kernel"] = 0.05 * jax.random.normal(jax.random.key(2), proj["kernel"].shape)
  grip = params["gripper_head"]["final_proj"]["dense"]
  grip["kernel"] = 0.05 * jax.random.normal(jax.random.key(3), grip["kernel"].shape)
  assert L.fp32_subtrees(cfg, "bfloat16") == ("router",)
  assert L.fp32_subtrees(C.load_config("debug"), "bfloat16") == L.FP32_SUBTREES  # fp32 compute
  for bias in (-4.0, 4.0):  # both heads
    p = _with_router_bias(params, bias)
    narrow = P.Policy(cfg, p, STATS, tokenizer_path, param_dtype="bfloat16")
    wide = P.Policy(cfg, L.cast_params(p, "bfloat16", L.FP32_SUBTREES), STATS, tokenizer_path)
    assert narrow.params["arm_head"]["final_proj"]["dense"]["kernel"].dtype == jnp.bfloat16
    assert wide.params["arm_head"]["final_proj"]["dense"]["kernel"].dtype == jnp.float32
    assert narrow.params["router"]["fc"]["dense"]["kernel"].dtype == jnp.float32
    key = jax.random.key(4)
    a = narrow.act(_image(2), INSTRUCTIONS[0], key=key)
    b = wide.act(_image(2), INSTRUCTIONS[0], key=key)
    assert a["head"] == b["head"] == ("gripper" if bias > 0 else "arm")
    np.testing.assert_array_equal(a["normalized_actions"], b["normalized_actions"])
    assert np.abs(a["normalized_actions"] - narrow.act(_image(2), INSTRUCTIONS[0], key=jax.random.key(5))[
        "normalized_actions"]).max() > 1e-3  # the chunk depends on the noise: not a constant


def test_study_sample_predictions_average_fresh_noise(setup):
  """study.sample_predictions: the first pass is one draw, the second output the mean of
  `samples` draws with fresh diffusion noise (a second Policy of the same seed replays them)."""
  from damvla_jax.research import study
  cfg, params, pol = setup
  n, s = 3, cfg.model.image_size
  tokens, mask = pol.tokenize(INSTRUCTIONS[:n])
  frames = {"image": np.stack([_image(i, s, s) for i in range(n)]), "tokens": tokens, "token_mask": mask}
  a = P.Policy(cfg, params, STATS, pol.tokenizer, seed=5)
  first, mean = study.sample_predictions(a, frames, samples=3, batch=n)
  b = P.Policy(cfg, params, STATS, pol.tokenizer, seed=5)
  draws = [study.predict_chunks(b, frames, batch=n)["normalized_actions"] for _ in range(3)]
  np.testing.assert_allclose(first, draws[0], atol=1e-6)
  np.testing.assert_allclose(mean, np.mean(draws, 0), atol=1e-6)
  assert np.abs(draws[1] - draws[0]).max() > 1e-3  # each pass draws new noise
  one, same = study.sample_predictions(a, frames, samples=1, batch=n)
  np.testing.assert_array_equal(one, same)


def test_compiler_options_reach_the_inference_program(setup, tokenizer_path):
  """Policy(compiler_options=) compiles its own programs with those XLA options: a bad value
  fails at the first call naming the option, a valid one (here a GPU-only option, which the
  CPU compiler parses and ignores) acts exactly like the default policy, from its own cache.
  (A long-lived int option, not the command-buffer mode whose enum names XLA renames.)"""
  cfg, params, pol = setup
  mode = "xla_gpu_autotune_level"
  bad = P.Policy(cfg, params, STATS, tokenizer_path, compiler_options={mode: "high"})
  with pytest.raises(Exception, match=mode):
    bad.act(_image(3), INSTRUCTIONS[0], key=jax.random.key(5))
  mine = P.Policy(cfg, params, STATS, tokenizer_path, compiler_options={mode: 0})
  assert mine._fn is not pol._fn and mine._fn.compiler_options == {mode: 0}
  a = mine.act(_image(3), INSTRUCTIONS[0], key=jax.random.key(5))
  b = pol.act(_image(3), INSTRUCTIONS[0], key=jax.random.key(5))
  np.testing.assert_array_equal(a["actions"], b["actions"])
  assert a["head"] == b["head"]


def test_the_training_lowering_does_not_reach_the_inference_program(setup):
  """A config trained with every scan unrolled (model.scan_unroll, bridge's default) runs the
  same CPU program as the scanned one: inference_layout rolls the scans (the unrolled one is a
  long compile for nothing on a CPU), and the chunks and routes are the same."""
  cfg, params, pol = setup
  c = P.as_config(cfg.to_dict())
  c.model.scan_unroll = True
  assert L.inference_layout(c, L.SCANNED) == L.inference_layout(cfg, L.SCANNED)
  rolled = P.Policy(c, params, STATS, pol.tokenizer)
  assert jax.tree.structure(rolled.params) == jax.tree.structure(pol.params)  # stacked
  images = np.stack([_image(40 + i) for i in range(2)])
  keys = jax.random.split(jax.random.key(12), 2)
  tokens, mask = pol.trim_tokens(*pol.tokenize(list(INSTRUCTIONS[:2])))
  args = lambda p: (p.params, images, tokens, mask, jax.random.key_data(keys), p.q01, p.q99, p.identity)
  whiles = lambda p: p._infer.lower(*args(p)).compile().as_text().count(" while(")
  assert whiles(rolled) == whiles(pol) > 0
  want = pol.act_batch(images, list(INSTRUCTIONS[:2]), keys=keys)
  got = rolled.act_batch(images, list(INSTRUCTIONS[:2]), keys=keys)
  np.testing.assert_array_equal(got["normalized_actions"], want["normalized_actions"])
  assert list(got["head"]) == list(want["head"])


def test_router_program_computes_only_the_llm_layers_up_to_f_rea(setup, on_accelerator):
  """Policy.router_weight's program (XLA drops what its output does not need) runs the LLM only
  up to llm.reasoning_layer, where the router reads f_rea: it is not the whole VLM. Timed as "the
  VLM alone", it would miss 30 of the 7B LLM's 32 layers."""
  from damvla_jax.model import damvla
  import re
  cfg, params, pol = setup
  images = np.stack([_image(60)])
  tokens, mask = pol.trim_tokens(*pol.tokenize([INSTRUCTIONS[0]]))
  dots = lambda compiled: len(re.findall(r"= \S+ dot\(", compiled.as_text()))
  missing = {}
  for layer in (1, 2):
    c = P.as_config(cfg.to_dict())
    c.model.llm.reasoning_layer = layer
    p = P.Policy(c, params, STATS, pol.tokenizer)  # unrolled: one dot per op and layer
    vlm = jax.jit(lambda q, im, t, m: p.model.apply(
        {"params": p._fn.model_params(q)}, program.resize_images(im, p.image_size), t, m,
        method=damvla.DAMVLA.encode))
    whole = dots(vlm.lower(p.params, images, tokens, mask).compile())
    router = dots(p._fn.router_jitted.lower(p.params, images, tokens, mask).compile())
    missing[layer] = whole - router
    lat = vlm(p.params, images, tokens, mask)  # the same router weight either way
    np.testing.assert_allclose(p.router_weight(images, tokens, mask),
                               jax.nn.sigmoid(lat["router_logit"].astype(jnp.float32)), atol=1e-6)
  depth = cfg.model.llm.depth  # 3: layers 2-3 are dropped after layer 1, layer 3 after layer 2
  per_layer = missing[2] // (depth - 2)
  assert per_layer >= 7  # at least q, k, v, o, gate, up, down
  assert missing == {1: (depth - 1) * per_layer, 2: (depth - 2) * per_layer}


@pytest.mark.slow
def test_text_field_is_cut_to_a_multiple_of_16_llm_positions(setup):
  """act_tokens cuts (or pads) the text field to the width that makes the LLM's sequence the
  next multiple of 16 holding the batch's longest prompt (debug: 16 vision tokens + 2 latents).
  The padding sits after the latents under causal attention, so chunks and routes are those of
  the full field; each width compiles once."""
  cfg, params, pol = setup
  assert pol.max_text_len == 32 and pol.text_widths == {14: 14, 30: 30, 46: 32}
  assert all((w + 16 + 2) % 16 == 0 for w in pol.text_widths)
  images = np.stack([_image(70 + i) for i in range(2)])
  keys = jax.random.split(jax.random.key(21), 2)
  full = lambda t, m: jax.tree.map(np.asarray, pol._infer(  # the untrimmed 32-token field
      pol.program_params, images, t, m, jax.random.key_data(keys), pol.q01, pol.q99, pol.identity))
  tokens, mask = pol.tokenize([INSTRUCTIONS[1], INSTRUCTIONS[2]])  # 19 and 23 tokens
  short = mask & (np.arange(32) < 10)  # the same prompts cut to 10 tokens
  every = np.ones_like(mask)  # 32 tokens: padded to 46
  for m, width in ((mask, 30), (short, 14), (every, 46)):
    got_tokens, got_mask = pol.trim_tokens(tokens, m)
    assert got_tokens.shape == got_mask.shape == (2, width)
    assert not got_mask[:, 32:].any() and not got_tokens[:, 32:].any()
    got, want = pol.act_tokens(images, tokens, m, keys=keys), full(tokens, m)
    np.testing.assert_allclose(got["normalized_actions"], want["normalized_actions"], atol=1e-5)
    np.testing.assert_allclose(got["router_weight"], want["router_weight"], atol=1e-6)
    np.testing.assert_array_equal(got["head"], want["head"])
  traces = pol.trace_count
  pol.act_tokens(images, tokens, short, keys=keys)  # a width already compiled
  assert pol.trace_count == traces
  with pytest.raises(ValueError, match="right padding"):
    pol.trim_tokens(tokens, np.roll(mask, 5, axis=1))
