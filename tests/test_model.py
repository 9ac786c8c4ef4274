"""Model structure, latents, routing and the ablation switches (SPEC §1.1-1.4, §1.9)."""

import dataclasses

import numpy as np
import pytest

import jax
import jax.extend
import jax.numpy as jnp
import flax
import flax.linen as nn

from damvla_jax import batch as B, config as C, losses
from damvla_jax.model import damvla, llm, params as params_lib, router
from damvla_jax.model.layout import Layout


def make(overrides=()):
  cfg = C.load_config("debug", list(overrides))
  model = damvla.build_model(cfg)
  params = nn.meta.unbox(model.init(jax.random.key(0), *damvla.init_inputs(cfg, 1))["params"])
  return cfg, model, params


@pytest.fixture(scope="module")
def debug():
  return make()


def test_bridge_config_has_the_papers_parameter_counts():
  counts = params_lib.param_counts(C.get_config("bridge"))
  print({k: f"{v / 1e6:.1f}M" for k, v in counts.items()})
  # LLaMA-2-7B without the LM head, vocab padded to 32064: 6.607B.
  assert counts["llm"] == 32064 * 4096 + 32 * (4 * 4096 * 4096 + 3 * 4096 * 11008 + 2 * 4096) + 4096 + 2 * 4096
  # DINOv2-L/14-reg4 (23 of 24 blocks used: features from the second-to-last block)
  assert 290e6 < counts["vision/dino"] < 292e6
  # SigLIP So400m/14 (26 of 27 blocks)
  assert 396e6 < counts["vision/siglip"] < 399e6
  assert counts["vision/projector"] == 2176 * 8704 + 8704 + 8704 * 4096 + 4096 + 4096 * 4096 + 4096
  assert counts["arm_head"] == counts["gripper_head"] - 3 * 768  # 1 vs 4 visual-token positions
  assert 89e6 < counts["arm_head"] < 91e6  # DiT-B
  assert 7.5e9 < counts["total"] < 7.6e9


def test_latent_shapes_and_visual_tokens(debug):
  cfg, model, params = debug
  batch = B.fake_batch(cfg, batch_size=3)
  lat = model.apply({"params": params}, batch["image"], batch["tokens"], batch["token_mask"],
                    method=damvla.DAMVLA.encode)
  d, dv = cfg.model.llm.width, cfg.model.dino.width
  assert lat["f_rea"].shape == (3, d) and lat["f_cog"].shape == (3, d)
  assert lat["f_cls"].shape == (3, 1, dv) and lat["f_reg"].shape == (3, 4, dv)
  assert lat["router_logit"].shape == (3,)
  # The arm head is conditioned on f_cls (1 token), the gripper head on f_reg (4 tokens).
  assert params["arm_head"]["pos_embed"].shape[1] == 1 + 1 + 16
  assert params["gripper_head"]["pos_embed"].shape[1] == 1 + 4 + 16


def test_latents_gathered_at_each_examples_own_position(debug):
  """Right padding: an example's latents do not depend on its padding or its batch mates."""
  cfg, model, params = debug
  batch = B.fake_batch(cfg, batch_size=4, seed=3)
  enc = lambda b: model.apply({"params": params}, b["image"], b["tokens"], b["token_mask"],
                              method=damvla.DAMVLA.encode)
  full = enc(batch)
  n0 = int(batch["token_mask"][0].sum())
  single = {k: v[:1, :n0 + 1] if k in ("tokens", "token_mask") else v[:1] for k, v in batch.items()}
  one = enc(single)
  for k in ("f_rea", "f_cog", "router_logit"):
    np.testing.assert_allclose(np.asarray(full[k][0]), np.asarray(one[k][0]), atol=2e-5, rtol=2e-5)


def test_multimodal_sequence_positions():
  text = jnp.arange(2 * 5 * 1, dtype=jnp.float32).reshape(2, 5, 1) + 100
  mask = jnp.array([[1, 1, 1, 0, 0], [1, 1, 1, 1, 1]], bool)
  vis = jnp.zeros((2, 3, 1))
  seq, p_rea, p_cog = llm.multimodal_sequence(text, mask, vis, jnp.array([-1.0]), jnp.array([-2.0]))
  assert seq.shape == (2, 1 + 3 + 4 + 2, 1)
  np.testing.assert_array_equal(p_rea, [6, 8])
  np.testing.assert_array_equal(p_cog, [7, 9])
  np.testing.assert_array_equal(seq[0, :, 0], [100, 0, 0, 0, 101, 102, -1, -2, 0, 0])
  np.testing.assert_array_equal(seq[1, :, 0], [105, 0, 0, 0, 106, 107, 108, 109, -1, -2])


def _with_router_bias(params, bias):
  p = jax.tree.map(lambda x: x, params)
  p["router"]["fc"]["dense"]["kernel"] = jnp.zeros_like(p["router"]["fc"]["dense"]["kernel"])
  p["router"]["fc"]["dense"]["bias"] = jnp.full_like(p["router"]["fc"]["dense"]["bias"], bias)
  return p


@pytest.mark.parametrize("batch_size", [1, 3])
def test_router_sends_w_below_half_to_arm_head(debug, batch_size):
  cfg, model, params = debug
  batch = B.fake_batch(cfg, batch_size=batch_size)
  keys = jax.random.split(jax.random.key(5), batch_size)
  obs = (batch["image"], batch["tokens"], batch["token_mask"])
  for bias, head, expected in ((-2.0, damvla.ARM_HEAD, router.ARM), (2.0, damvla.GRIPPER_HEAD, router.GRIPPER)):
    p = _with_router_bias(params, bias)
    # Make the heads distinguishable: give each a different final projection bias.
    p["arm_head"]["final_proj"]["dense"]["bias"] = jnp.full((7,), 0.1)
    p["gripper_head"]["final_proj"]["dense"]["bias"] = jnp.full((7,), -0.1)
    out = jax.jit(lambda p, k: damvla.predict(model, p, *obs, k, cfg))(p, keys)
    w = np.asarray(out["router_weight"])
    assert np.all((w < 0.5) == (bias < 0))
    np.testing.assert_array_equal(np.asarray(out["head"]), expected)
    lat = model.apply({"params": p}, *obs, method=damvla.DAMVLA.encode)
    x_init = jnp.concatenate([jax.random.normal(k, (1, 16, 7)) for k in keys])  # one key each
    ref = damvla.sample_head(model, p, head, lat, None, cfg, x_init=x_init)
    np.testing.assert_allclose(np.asarray(out["actions"]), np.asarray(ref), atol=1e-5)
    assert np.all(np.abs(np.asarray(out["actions"])) <= 1.0)


def test_route_groups_sort_by_head_and_pick_the_smallest_size_that_holds_each_group():
  assert damvla.route_group_sizes(32) == (0, 8, 16, 24, 32)
  assert damvla.route_group_sizes(6) == (0, 2, 3, 5, 6)
  assert damvla.route_group_sizes(3) == (0, 1, 2, 3) and damvla.route_group_sizes(2) == (0, 1, 2)
  route = jnp.asarray([1, 0, 0, 1, 0, 0], jnp.int32)  # 4 arm, 2 gripper
  order, n_gripper, arm_index, gripper_index = jax.jit(damvla.route_groups)(route)
  np.testing.assert_array_equal(order, [1, 2, 4, 5, 0, 3])  # arm first, each group in order
  assert int(n_gripper) == 2
  sizes = damvla.route_group_sizes(6)
  assert sizes[int(arm_index)] == 5 and sizes[int(gripper_index)] == 2  # 7 rows, not 12
  for route, arm, gripper in (([0] * 6, 6, 0), ([1] * 6, 0, 6), ([0] * 3 + [1] * 3, 3, 3)):
    _, _, a, g = damvla.route_groups(jnp.asarray(route, jnp.int32))
    assert (sizes[int(a)], sizes[int(g)]) == (arm, gripper)  # a head with no example: 0 rows


def _loss(cfg, model, params, batch):
  return jax.jit(lambda p: losses.compute_loss(model, p, batch, jax.random.key(1), cfg))(params)


def test_ablation_vt_removes_visual_tokens():
  cfg, model, params = make(["--config.ablation.vt=false"])
  assert "vis_proj" not in params["arm_head"] and "vis_proj" not in params["gripper_head"]
  assert params["arm_head"]["pos_embed"].shape[1] == 1 + 16
  _, _, full = make()
  assert "vis_proj" in full["arm_head"]
  # Everything outside the heads is untouched.
  assert jax.tree.structure(params["llm"]) == jax.tree.structure(full["llm"])


@pytest.mark.slow
def test_ablation_dam_is_the_single_head_baseline():
  cfg, model, params = make(["--config.ablation.dam=false"])
  assert "action_head" in params and "arm_head" not in params and "gripper_head" not in params
  assert params["action_head"]["pos_embed"].shape[1] == 1 + 5 + 16  # f_cls + f_reg with VT on
  _, metrics = _loss(cfg, model, params, B.fake_batch(cfg))
  assert "loss_class" not in metrics and "loss_mani" not in metrics
  np.testing.assert_allclose(metrics["loss"], metrics["loss_move"], rtol=1e-6)
  # inference: the one head for every example, each on noise from its own key
  batch = B.fake_batch(cfg, batch_size=2)
  obs = (batch["image"], batch["tokens"], batch["token_mask"])
  keys = jax.random.split(jax.random.key(2), 2)
  predict = jax.jit(lambda o, k: damvla.predict(model, params, *o, k, cfg))
  out = predict(obs, keys)
  np.testing.assert_array_equal(out["head"], [0, 0])
  for i in range(2):
    one = predict(jax.tree.map(lambda x: x[i:i + 1], obs), keys[i:i + 1])
    np.testing.assert_allclose(out["actions"][i], one["actions"][0], atol=1e-6)


def test_ablation_acw_and_tw_change_only_the_weights():
  base = C.load_config("debug")
  batch = {k: jnp.asarray(v) for k, v in B.fake_batch(base).items()}
  w = losses.head_loss_weights(batch, base)
  w_a = 0.8 ** np.arange(16)
  np.testing.assert_allclose(w["arm"], (1 - batch["traj_weight"]) * w_a, rtol=1e-6)
  np.testing.assert_allclose(w["gripper"], batch["traj_weight"] * w_a, rtol=1e-6)
  acw = losses.head_loss_weights(batch, C.load_config("debug", ["--config.ablation.acw=false"]))
  np.testing.assert_allclose(acw["arm"], 1 - batch["traj_weight"], rtol=1e-6)
  np.testing.assert_allclose(acw["gripper"], batch["traj_weight"], rtol=1e-6)
  tw = losses.head_loss_weights(batch, C.load_config("debug", ["--config.ablation.tw=false"]))
  np.testing.assert_allclose(tw["arm"], np.broadcast_to(w_a, (8, 16)), rtol=1e-6)
  np.testing.assert_allclose(tw["gripper"], np.broadcast_to(w_a, (8, 16)), rtol=1e-6)


def test_ablation_dl_router_reads_cognition_latent(debug):
  cfg, model, params = debug
  batch = B.fake_batch(cfg, batch_size=2)
  obs = (batch["image"], batch["tokens"], batch["token_mask"])
  cfg_dl = C.load_config("debug", ["--config.ablation.dl=false"])
  model_dl = damvla.build_model(cfg_dl)
  p = jax.tree.map(lambda x: x, params)
  p["router"]["fc"]["dense"]["kernel"] = jax.random.normal(jax.random.key(2), p["router"]["fc"]["dense"]["kernel"].shape)
  lat = model.apply({"params": p}, *obs, method=damvla.DAMVLA.encode)
  lat_dl = model_dl.apply({"params": p}, *obs, method=damvla.DAMVLA.encode)
  r = router.Router()
  np.testing.assert_allclose(lat["router_logit"], r.apply({"params": p["router"]}, lat["f_rea"]), rtol=1e-5)
  np.testing.assert_allclose(lat_dl["router_logit"], r.apply({"params": p["router"]}, lat["f_cog"]), rtol=1e-5)
  np.testing.assert_allclose(lat_dl["f_cog"], lat["f_cog"])  # nothing else moved


def test_reasoning_latent_is_taken_after_the_configured_layer():
  cfg2, model2, params = make(["--config.model.llm.reasoning_layer=2"])
  cfg3 = C.load_config("debug", ["--config.model.llm.reasoning_layer=3"])
  model3 = damvla.build_model(cfg3)
  batch = B.fake_batch(cfg2, batch_size=2)
  obs = (batch["image"], batch["tokens"], batch["token_mask"])
  l2 = model2.apply({"params": params}, *obs, method=damvla.DAMVLA.encode)
  l3 = model3.apply({"params": params}, *obs, method=damvla.DAMVLA.encode)
  assert not np.allclose(l2["f_rea"], l3["f_rea"])
  np.testing.assert_allclose(l2["f_cog"], l3["f_cog"])
  with pytest.raises(ValueError, match="reasoning_layer"):
    cfg9 = C.load_config("debug", ["--config.model.llm.reasoning_layer=9"])
    damvla.build_model(cfg9).apply({"params": params}, *obs, method=damvla.DAMVLA.encode)


def test_cfg_dropout_uses_the_null_vector(debug):
  cfg, model, params = debug
  x = jax.random.normal(jax.random.key(0), (2, 16, 7))
  t = jnp.array([3, 50])
  f_cog = jax.random.normal(jax.random.key(1), (2, cfg.model.llm.width))
  vis = jax.random.normal(jax.random.key(2), (2, 1, cfg.model.dino.width))
  p = jax.tree.map(lambda a: a, params)
  p["arm_head"]["final_proj"]["dense"]["kernel"] = jax.random.normal(jax.random.key(3), p["arm_head"]["final_proj"]["dense"]["kernel"].shape)
  run = lambda f, drop: model.apply({"params": p}, "arm", x, t, f, vis, drop, method=damvla.DAMVLA.denoise)
  dropped = run(f_cog, jnp.array([True, True]))
  null = jnp.broadcast_to(p["arm_head"]["null_cond"], f_cog.shape)
  np.testing.assert_allclose(dropped, run(null, jnp.array([False, False])), rtol=1e-5, atol=1e-6)
  assert not np.allclose(dropped, run(f_cog, jnp.array([False, False])))


def test_fused_qkv_dit_equals_separate_projections():
  """Layout.fused_qkv in a head: one [E, 3, N, H] projection per layer; quant.fuse_qkv maps the
  separate q / k / v params onto it (here the scanned training layout, the one Policy converts
  before unstacking) and the output is the same."""
  from damvla_jax.model import dit, quant
  kw = dict(width=32, depth=2, heads=4, num_vis_tokens=2, scan=True)
  sep, fused = dit.DiT(**kw), dit.DiT(**kw, fused_qkv=True)
  rng = np.random.default_rng(0)
  x = jnp.asarray(rng.standard_normal((3, 16, 7)), jnp.float32)
  t = jnp.asarray([0, 5, 99])
  f = jnp.asarray(rng.standard_normal((3, 24)), jnp.float32)
  vis = jnp.asarray(rng.standard_normal((3, 2, 40)), jnp.float32)
  params = flax.core.unfreeze(nn.meta.unbox(sep.init(jax.random.key(0), x, t, f, vis)["params"]))
  params["final_proj"]["dense"]["kernel"] = jnp.asarray(rng.standard_normal((32, 7)) * 0.1, jnp.float32)
  converted = quant.fuse_qkv(params)
  shapes = jax.tree.map(jnp.shape, nn.meta.unbox(fused.init(jax.random.key(1), x, t, f, vis)["params"]))
  assert jax.tree.map(jnp.shape, converted) == shapes  # exactly the fused module's layout
  a = sep.apply({"params": params}, x, t, f, vis)
  b = fused.apply({"params": converted}, x, t, f, vis)
  assert float(jnp.abs(a).max()) > 1e-2
  np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-5)
  assert quant.fuse_qkv(converted) == converted  # already fused: unchanged


def test_fused_qkv_llm_and_towers_equal_separate_projections():
  """Layout.fused_qkv (the unrolled inference layout): the LLM without grouped-query attention,
  the vision towers and the heads read one q/k/v projection per layer; fuse_qkv maps the
  trained params onto it and the whole VLM's latents are the same. GQA LLMs keep theirs."""
  from damvla_jax.model import quant
  cfg = C.load_config("debug", ["--config.model.llm.kv_heads=4", "--config.model.scan_layers=false"])
  flat, fused_layout = Layout(scan_layers=False), Layout(scan_layers=False, fused_qkv=True)
  assert llm.fuses_qkv(cfg.model, fused_layout) and not llm.fuses_qkv(cfg.model, flat)
  assert not llm.fuses_qkv(C.load_config("debug").model, fused_layout)  # GQA
  assert llm.fuses_qkv(cfg.model, Layout(fused_qkv=True, llm_matmul="fp8"))
  sep, fused = damvla.build_model(cfg), damvla.build_model(cfg, fused_layout)
  inputs = damvla.init_inputs(cfg, 2)
  params = nn.meta.unbox(sep.init(jax.random.key(0), *inputs)["params"])
  converted = {k: quant.fuse_qkv(v) for k, v in params.items()}
  want = jax.tree.map(jnp.shape, nn.meta.unbox(jax.eval_shape(fused.init, jax.random.key(1), *inputs)["params"]))
  assert jax.tree.map(jnp.shape, converted) == want
  assert "qkv" in converted["llm"]["layers"]["layers_0"]["block"]["attn"]
  assert "qkv" in converted["vision"]["dino"]["blocks"]["layers_0"]["block"]["attn"]
  assert "qkv" in converted["arm_head"]["blocks"]["layers_0"]["block"]["attn"]
  rng = np.random.default_rng(0)
  images = jnp.asarray(rng.integers(0, 256, inputs[0].shape), jnp.uint8)
  tokens = jnp.asarray(rng.integers(3, 500, inputs[1].shape), jnp.int32)
  mask = jnp.ones(inputs[1].shape, bool)
  a = sep.apply({"params": params}, images, tokens, mask, method=damvla.DAMVLA.encode)
  b = fused.apply({"params": converted}, images, tokens, mask, method=damvla.DAMVLA.encode)
  for k in ("f_cog", "f_rea", "f_cls", "f_reg"):
    assert float(jnp.abs(a[k]).max()) > 1e-3, k
    np.testing.assert_allclose(np.asarray(a[k]), np.asarray(b[k]), atol=1e-4, rtol=1e-4, err_msg=k)


@pytest.mark.parametrize("t,s,n,k,causal", [(21, 21, 4, 4, False),   # the gripper head's 21
                                            (261 // 29, 261 // 29, 4, 2, False),  # odd, GQA
                                            (7, 6, 2, 2, False),     # odd queries, even keys
                                            (6, 7, 2, 2, False),     # even queries, odd keys
                                            (9, 9, 4, 2, True)])     # causal self-attention
def test_even_length_attention_pads_odd_lengths_without_changing_the_result(t, s, n, k, causal,
                                                                           monkeypatch):
  """The padding that lets cuDNN take odd lengths (attention.even_length_attention), run through
  XLA here: the same outputs and the same gradients as the unpadded attention."""
  from damvla_jax.model import attention
  rng = np.random.default_rng(t * 100 + s)
  q, kk, v = (jnp.asarray(rng.normal(size=sh), jnp.float32)
              for sh in ((2, t, n, 8), (2, s, k, 8), (2, s, k, 8)))
  ref = lambda q, kk, v: jax.nn.dot_product_attention(q, kk, v, is_causal=causal, implementation="xla")
  pad = lambda q, kk, v: attention.even_length_attention(q, kk, v, causal=causal, implementation="xla")
  seen = []  # what reaches the attention kernel: even lengths only
  real = jax.nn.dot_product_attention
  spy = lambda q, k, v, **kw: seen.append((q.shape[1], k.shape[1])) or real(q, k, v, **kw)
  monkeypatch.setattr(jax.nn, "dot_product_attention", spy)
  np.testing.assert_allclose(pad(q, kk, v), ref(q, kk, v), atol=1e-6)
  assert seen[0] == ((t + t % 2,) * 2 if causal else (t + t % 2, s + s % 2))
  w = jnp.asarray(rng.normal(size=(2, t, n, 8)), jnp.float32)  # a loss that weighs every output
  loss = lambda f: (lambda *a: jnp.sum(f(*a) * w))
  for got, want in zip(jax.grad(loss(pad), argnums=(0, 1, 2))(q, kk, v),
                       jax.grad(loss(ref), argnums=(0, 1, 2))(q, kk, v)):
    np.testing.assert_allclose(got, want, atol=1e-5)


def test_fp8_matmul_is_one_product_of_row_and_column_scaled_fp8_operands():
  """quant.fp8_matmul: exactly (x_q * s_row) @ (w_q * s_col)^T, each e4m3 value within its
  rounding (2^-4 relative) of the input, and one outlier token leaves the others' precision."""
  from damvla_jax.model import quant
  rng = np.random.default_rng(0)
  x = rng.normal(size=(2, 24, 64)).astype(np.float32)
  x[0, 0] *= 1000.0  # a BOS-like massive activation: per-tensor scaling would flush the rest
  w = (rng.normal(size=(64, 4, 8)) * 0.02).astype(np.float32)  # [K, *features] like q's kernel
  q, s = quant.fp8_kernel(jnp.asarray(w), 0, 32)
  assert q.dtype == jnp.float8_e4m3fn and q.shape == (32, 64) and s.shape == (32,)
  w_deq = np.asarray(q, np.float64) * np.asarray(s, np.float64)[:, None]  # [F, K]
  w2 = w.reshape(64, 32).T
  assert np.all(np.abs(w_deq - w2) <= np.abs(w2) * 2.0 ** -4 + np.abs(w2).max(1, keepdims=True) * 2.0 ** -9)
  y = np.asarray(quant.fp8_matmul(jnp.asarray(x), q, s, 1, jnp.float32), np.float64)
  xq, xs = quant.fp8_quantize(jnp.asarray(x.reshape(2, 24, 64)), axis=-1)
  x_deq = np.asarray(xq, np.float64) * np.asarray(xs, np.float64)
  np.testing.assert_allclose(y, x_deq @ w_deq.T, rtol=1e-5, atol=1e-6)
  exact = x.astype(np.float64) @ w2.T
  err = np.linalg.norm(y - exact, axis=-1) / np.linalg.norm(exact, axis=-1)
  assert err.max() < 0.08 and np.median(err) < 0.05, err  # every token, the outlier's neighbours too
  # a stacked o-projection kernel [L, heads, head_dim, E] (two contracted axes)
  wo = jnp.asarray(rng.normal(size=(3, 4, 8, 16)), jnp.float32)
  qo, so = quant.fp8_kernel(wo, 1, 16)
  assert qo.shape == (3, 16, 32) and so.shape == (3, 16)
  back = np.asarray(qo, np.float32) * np.asarray(so)[..., None]
  np.testing.assert_allclose(np.swapaxes(back, 1, 2).reshape(wo.shape), wo, rtol=0.07, atol=0.02)


def test_fp8_llm_runs_fp8_products_on_converted_params_and_fails_clearly_otherwise():
  """Layout.llm_matmul=fp8: every decoder projection is a float8 x float8 dot_general on params
  quant.quantize_fp8 converts; outputs stay near the float model's; unconverted params fail."""
  from damvla_jax.model import quant
  cfg = C.load_config("debug")
  m, m8 = llm.make_llm(cfg.model), llm.make_llm(cfg.model, layout=Layout(llm_matmul="fp8"))
  tok = jax.random.randint(jax.random.key(1), (2, 12), 0, 1000)
  p = nn.meta.unbox(m.init(jax.random.key(0), tok)["params"])
  target = nn.meta.unbox(jax.eval_shape(lambda: m8.init(jax.random.key(0), tok)["params"]))
  p8 = quant.quantize_fp8(p, target)
  attn = p8["layers"]["layers"]["block"]["attn"]
  assert attn["q"]["dense"]["kernel_fp8"].dtype == jnp.float8_e4m3fn
  assert attn["o"]["dense"]["kernel_fp8"].shape == (3, 64, 64)  # [L, E, heads * head_dim]
  assert attn["k"]["dense"]["kernel_scale"].shape == (3, 32)  # GQA: 2 kv heads x 16
  assert p8["embed"]["embedding"] is p["embed"]["embedding"]  # only the decoder layers' projections are converted
  h = np.asarray(m.apply({"params": p}, tok)[0], np.float64)
  h8 = np.asarray(m8.apply({"params": p8}, tok)[0], np.float64)
  cos = np.sum(h * h8, -1) / np.linalg.norm(h, axis=-1) / np.linalg.norm(h8, axis=-1)
  assert cos.min() > 0.95, cos.min()  # 0.978 measured: fp8's ~4% per product, 3 random layers
  text = jax.jit(lambda p_, t: m8.apply({"params": p_}, t)).lower(p8, tok).as_text()
  f8_dots = [l for l in text.splitlines() if "dot_general" in l and "xf8E4M3FN>, tensor" in l]
  assert len(f8_dots) == 7, f8_dots  # q k v o gate up down, once in the scanned layer body
  with pytest.raises(ValueError, match="quantize_fp8"):
    m8.apply({"params": p}, tok)
  broken = jax.tree.map(lambda x: x, p)
  del broken["layers"]["layers"]["block"]["mlp"]["up"]["dense"]["kernel"]
  with pytest.raises(ValueError, match="layers/layers/block/mlp/up/dense has no 'kernel'"):
    quant.quantize_fp8(broken, target)


def test_fused_projections_equal_separate_ones_float_and_fp8():
  """Layout.fused_gate_up and fused q/k/v, in float and fp8: quant.fuse_gate_up / fuse_qkv map
  separate projections (fp8: quantized kernels and their column scales, joined without
  requantizing) onto one projection each, and the LLM's output is the same. The fp8 layer body
  then holds 4 fp8 products (qkv, o, gate_up, down), not 7: nothing left for XLA's dot merger
  to concatenate on every call. Projections of different shapes (GQA) do not fuse."""
  from damvla_jax.model import quant
  mha = C.load_config("debug", ["--config.model.llm.kv_heads=4"]).model
  fuse = dict(fused_qkv=True, fused_gate_up=True)
  make = lambda **kw: llm.make_llm(mha, layout=Layout(**kw))
  m, mf, m8, m8f = make(), make(**fuse), make(llm_matmul="fp8"), make(llm_matmul="fp8", **fuse)
  tok = jax.random.randint(jax.random.key(1), (2, 12), 0, 1000)
  shapes = lambda mod: nn.meta.unbox(jax.eval_shape(lambda: mod.init(jax.random.key(0), tok)["params"]))
  p = nn.meta.unbox(m.init(jax.random.key(0), tok)["params"])
  fuse_all = lambda t: quant.fuse_gate_up(quant.fuse_qkv(t))
  pf = fuse_all(p)
  block = pf["layers"]["layers"]["block"]
  assert sorted(block["mlp"]) == ["down", "gate_up"] and sorted(block["attn"]) == ["o", "qkv"]
  assert block["mlp"]["gate_up"]["dense"]["kernel"].shape == (3, 64, 2, 160)  # [L, E, 2, F]
  np.testing.assert_array_equal(block["mlp"]["gate_up"]["dense"]["kernel"][:, :, 1],
                                p["layers"]["layers"]["block"]["mlp"]["up"]["dense"]["kernel"])
  assert jax.tree.map(jnp.shape, pf) == jax.tree.map(jnp.shape, shapes(mf))
  h = np.asarray(m.apply({"params": p}, tok)[0])
  np.testing.assert_allclose(np.asarray(mf.apply({"params": pf}, tok)[0]), h, atol=2e-5, rtol=1e-5)
  p8 = quant.quantize_fp8(p, shapes(m8))
  p8f = fuse_all(p8)
  g8 = p8f["layers"]["layers"]["block"]["mlp"]["gate_up"]["dense"]
  assert g8["kernel_fp8"].dtype == jnp.float8_e4m3fn and g8["kernel_fp8"].shape == (3, 320, 64)
  sep = p8["layers"]["layers"]["block"]["mlp"]
  np.testing.assert_array_equal(g8["kernel_scale"][:, 160:], sep["up"]["dense"]["kernel_scale"])
  assert jax.tree.map(lambda x: (x.shape, x.dtype), p8f) == jax.tree.map(
      lambda x: (x.shape, x.dtype), shapes(m8f))
  h8 = np.asarray(m8.apply({"params": p8}, tok)[0])
  assert float(np.abs(h8 - h).max()) > 1e-3  # fp8 is not the float model...
  np.testing.assert_allclose(np.asarray(m8f.apply({"params": p8f}, tok)[0]), h8, atol=2e-5, rtol=1e-5)
  text = jax.jit(lambda p_, t: m8f.apply({"params": p_}, t)).lower(p8f, tok).as_text()
  f8_dots = [l for l in text.splitlines() if "dot_general" in l and "xf8E4M3FN>, tensor" in l]
  assert len(f8_dots) == 4, f8_dots  # qkv o gate_up down, once in the scanned layer body
  gqa = nn.meta.unbox(llm.make_llm(C.load_config("debug").model).init(jax.random.key(0), tok)["params"])
  with pytest.raises(ValueError, match="grouped-query attention"):
    quant.fuse_qkv(gqa)


def _count_eqns(jaxpr, pred) -> int:
  """Equations satisfying `pred` in a closed jaxpr and every jaxpr nested in it."""
  n = 0
  for e in jaxpr.eqns:
    n += bool(pred(e))
    for sub in jax.extend.core.jaxprs_in_params(e.params):
      n += _count_eqns(sub, pred)
  return n


def test_remat_dots_attention_norms_saves_norm_statistics_and_keeps_values():
  """model.remat=dots_attention_norms: the same loss and gradients as `dots` bit for bit, and
  the backward no longer recomputes each norm's reduction over the width: as many such
  reductions as with no remat at all, fewer than under `dots`."""
  tok = jax.random.randint(jax.random.key(1), (2, 12), 0, 1000)
  out, reductions = {}, {}
  for pol in ("none", "dots", "dots_attention_norms"):
    cfg = C.load_config("debug", ["--config.model.dtype=bfloat16", f"--config.model.remat={pol}"])
    lm = llm.make_llm(cfg.model)
    p = nn.meta.unbox(lm.init(jax.random.key(0), tok)["params"])
    f = lambda q: jnp.sum(jnp.square(lm.apply({"params": q}, tok)[0].astype(jnp.float32)))
    width = cfg.model.llm.width
    reductions[pol] = _count_eqns(jax.make_jaxpr(jax.grad(f))(p).jaxpr, lambda e: (
        e.primitive.name == "reduce_sum" and e.invars[0].aval.shape[-1] == width
        and tuple(e.params["axes"]) == (e.invars[0].aval.ndim - 1,)))
    out[pol] = jax.jit(jax.value_and_grad(f))(p)
  assert reductions["dots_attention_norms"] == reductions["none"] < reductions["dots"]
  (la, ga), (lb, gb) = out["dots"], out["dots_attention_norms"]
  assert float(la) == float(lb)
  jax.tree.map(lambda a, b: np.testing.assert_array_equal(np.asarray(a), np.asarray(b)), ga, gb)


def test_remat_dots_attention_runs_the_cudnn_attention_forward_once(monkeypatch):
  """Under `dots` a training step runs cuDNN's flash-attention forward twice (again in the
  rematerialised backward, for the output and softmax statistics); `dots_attention` keeps them.
  Traced with jax's real cuDNN primitives; only the cuDNN version probe, which needs a GPU, is
  answered, and nothing is compiled or run."""
  from jax._src.cudnn import fused_attention_stablehlo as fa
  from damvla_jax.model import attention, stack
  monkeypatch.setattr(fa, "check_cudnn_version", lambda: 91000)
  q = k = v = jnp.ones((2, 16, 4, 64), jnp.bfloat16)

  def f(q, k, v):
    return jnp.sum(jnp.tanh(jax.nn.dot_product_attention(q, k, v, implementation="cudnn")
                            .astype(jnp.float32)))
  counts = {}
  for pol in ("dots", "dots_attention", "dots_attention_norms"):
    g = jax.grad(jax.checkpoint(f, policy=stack.REMAT_POLICIES[pol]), argnums=(0, 1, 2))
    jaxpr = jax.make_jaxpr(g)(q, k, v).jaxpr
    counts[pol] = tuple(_count_eqns(jaxpr, lambda e, s=s: e.primitive.name.startswith(
        f"dot_product_attention_{s}")) for s in ("fwd", "bwd"))
  assert counts == {"dots": (2, 1), "dots_attention": (1, 1), "dots_attention_norms": (1, 1)}
  assert {fa._dot_product_attention_fwd_p.name,
          fa._dot_product_attention_fwd_p_wrapper.name} <= attention.ATTENTION_FWD_PRIMITIVES


@pytest.mark.parametrize("overrides", [
    # scanned and rematerialised, f_rea from the pruned layer itself
    ["--config.model.llm.reasoning_layer=3", "--config.model.remat=dots"],
    ["--config.model.scan_layers=false"],  # unrolled, f_rea from layer 2
    # every scan unrolled and q / k / v fused (Layout.fused_qkv)
    ["--config.model.scan_unroll=true", "--config.model.remat=dots_attention_norms",
     "--config.model.llm.kv_heads=4", "fused_qkv"],
])
def test_pruned_last_llm_layer_gives_the_same_latents_and_gradients(overrides):
  """llm.prune_last_layer (the default): the last decoder layer computes only f_rea's and f_cog's
  rows past its keys and values. Examples of different text lengths (so different latent rows),
  scanned and unrolled layers, remat on and off, fused q/k/v: the latents and every gradient
  are those of the full last layer (to float32 reassociation), with fewer dot FLOPs."""
  from damvla_jax import flops
  fused = "fused_qkv" in overrides
  overrides = [o for o in overrides if o != "fused_qkv"]
  cfg = C.load_config("debug", overrides)
  layout = dataclasses.replace(Layout.of(cfg.model), fused_qkv=fused)
  pruned = llm.make_llm(cfg.model, layout=layout)
  full = llm.make_llm(C.load_config("debug", overrides + ["--config.model.llm.prune_last_layer=false"]).model,
                      layout=layout)
  b, n, d = 3, 7, cfg.model.llm.width
  vis = jax.random.normal(jax.random.key(1), (b, 5, d))
  tokens = jax.random.randint(jax.random.key(2), (b, n), 0, 1000)
  mask = jnp.arange(n)[None] < jnp.array([[7], [4], [2]])  # latents at rows 12/13, 9/10, 7/8
  params = jax.jit(lambda k: pruned.init(k, vis, tokens, mask, method=llm.Llama.latents))(
      jax.random.key(0))["params"]

  def run(m):
    f = lambda p: m.apply({"params": p}, vis, tokens, mask, method=llm.Llama.latents)
    loss = lambda p: (sum(jnp.sum(jnp.sin(3 * x)) for x in f(p)), f(p))
    (_, lat), grads = jax.jit(jax.value_and_grad(loss, has_aux=True))(params)
    return lat, grads, flops.jaxpr_matmul_flops(f, params)
  (lat_a, ga, fa), (lat_b, gb, fb) = run(pruned), run(full)
  for name, a, c in zip(("f_rea", "f_cog"), lat_a, lat_b):
    np.testing.assert_allclose(a, c, rtol=1e-5, atol=1e-6, err_msg=name)
  rel = jax.tree.map(lambda a, c: float(jnp.max(jnp.abs(a - c)) / (jnp.max(jnp.abs(c)) + 1e-12)), ga, gb)
  assert max(jax.tree.leaves(rel)) < 1e-5, rel
  assert fa < fb
