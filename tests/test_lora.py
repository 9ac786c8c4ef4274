"""LoRA fine-tuning (damvla_jax/lora.py, config.lora): the adapted model, merging, what the
train state holds, checkpoints, resume and policies of merged and unmerged runs."""

import shutil

import numpy as np
import pytest

import jax
import jax.numpy as jnp

from damvla_jax import config as C
from damvla_jax import batch as batch_lib, checkpoints as ckpt_lib, lora, sharding, step as step_lib
from damvla_jax.model import damvla, params as params_lib
from damvla_jax.tree_paths import path_str

from train_harness import losses, run_train

TOWERS = r"^(llm|vision/(dino|siglip))/.*/(attn/(q|k|v|o)|mlp/(gate|up|down))/dense/kernel$"


def lora_config(*overrides):
  return C.load_config("debug", ["--config.lora.rank=4", "--config.lora.alpha=8.0", *overrides])


def leaves(tree) -> dict:
  return {path_str(p): x for p, x in jax.tree_util.tree_leaves_with_path(tree)}


def test_config_names_what_it_expects():
  assert C.base_config().lora.rank == 0  # off by default
  cfg = C.load_config("finetune_lora")
  assert cfg.lora.rank == 32 and cfg.batch_size >= 8 and cfg.optim.freeze == ""
  with pytest.raises(ValueError, match=r"optim.freeze.*lora.train"):
    lora_config("--config.optim.freeze=^vision/")
  with pytest.raises(ValueError, match=r"lora.rank=-1"):
    C.load_config("debug", ["--config.lora.rank=-1"])
  with pytest.raises(ValueError, match=r"lora.targets.*regex"):
    lora_config("--config.lora.targets=(")
  with pytest.raises(ValueError, match=r"matches vision/projector/fc1/dense/kernel.*attn"):
    lora.targets(lora_config("--config.lora.targets=^vision/projector/fc1/dense/kernel$"))
  with pytest.raises(ValueError, match=r"matches no projection"):
    lora.targets(lora_config("--config.lora.targets=^nothing$"))
  assert lora.targets(lora_config()) == ("llm/attn/k", "llm/attn/o", "llm/attn/q", "llm/attn/v",
                                         "llm/mlp/down", "llm/mlp/gate", "llm/mlp/up")
  assert {t.split("/")[0] for t in lora.targets(lora_config(f"--config.lora.targets={TOWERS}"))} == {
      "llm", "dino", "siglip"}


@pytest.mark.slow
def test_merged_params_run_the_adapted_model_to_1e_5():
  """The adapted train model (random non-zero adapters, LLM and towers) and the ordinary model
  on merge_lora's params give the same latents and eps (float32), and a zero B is the base."""
  cfg = lora_config(f"--config.lora.targets={TOWERS}")
  adapted = damvla.build_model(cfg, lora.train_layout(cfg))
  plain = damvla.build_model(cfg)
  params = jax.jit(params_lib.model_init(adapted, cfg))(jax.random.key(0))
  adapters, base = lora.split_adapters(params)
  assert set(leaves(base)) == set(leaves(params_lib.abstract_params(cfg)))  # the checkpoint layout
  a = leaves(adapters)
  assert all(np.all(np.asarray(v) == 0) for k, v in a.items() if "lora_b" in k)  # B starts at 0
  inputs = damvla.init_inputs(cfg, 2)
  image = jax.random.randint(jax.random.key(1), inputs[0].shape, 0, 256).astype(jnp.uint8)
  tokens = jax.random.randint(jax.random.key(2), inputs[1].shape, 1, 100)
  mask = jnp.arange(inputs[1].shape[1])[None] < jnp.asarray([[9], [5]])
  program = lambda model: jax.jit(lambda p: model.apply({"params": p}, image, tokens, mask))
  programs = {id(adapted): program(adapted), id(plain): program(plain)}
  run = lambda model, p: programs[id(model)](p)
  lat0, _ = run(adapted, params)
  np.testing.assert_allclose(lat0["f_cog"], run(plain, base)[0]["f_cog"], atol=1e-6)
  keys = jax.random.split(jax.random.key(3), len(a))
  noisy = {k: 0.05 * jax.random.normal(key, v.shape) for key, (k, v) in zip(keys, sorted(a.items()))}
  adapters = jax.tree_util.tree_map_with_path(lambda p, _: noisy[path_str(p)], adapters)
  lat, eps = run(adapted, lora.combine(base, adapters))
  merged = lora.merge_lora(base, adapters, cfg)
  lat_m, eps_m = run(plain, merged)
  assert float(jnp.max(jnp.abs(lat["f_cog"] - lat0["f_cog"]))) > 1e-2  # the adapters do something
  close = lambda x, y: float(jnp.max(jnp.abs(x - y))) <= 1e-5 * max(1.0, float(jnp.max(jnp.abs(y))))
  for k in ("f_rea", "f_cog", "f_cls", "f_reg", "router_logit"):
    assert close(lat[k], lat_m[k]), k
  for h in eps:
    assert close(eps[h], eps_m[h]), h
  with pytest.raises(ValueError, match="no \\['nope'\\]"):
    lora.merge_lora(base, {"nope": adapters["llm"]}, cfg)


@pytest.mark.slow
def test_state_trains_adapters_heads_and_router_only():
  """bf16 compute: the frozen base is stored once in bf16, the optimizer state covers only what
  trains, and steps move the adapters and heads while the frozen params stay put."""
  cfg = lora_config("--config.model.dtype=bfloat16", "--config.batch_size=2")
  mesh = sharding.make_mesh(cfg.mesh, jax.devices()[:1])
  trainer = step_lib.Trainer(cfg, mesh)
  state = trainer.init(step_lib.seed_keys(cfg))
  trained, frozen = leaves(state.params), leaves(state.frozen)
  assert {k.split("/")[0] for k in frozen} == {"vision", "llm"}
  assert any(k.startswith("vision/projector/") for k in trained)
  assert {"llm/reasoning_token", "llm/cognition_token", "router/fc/dense/kernel"} <= set(trained)
  assert not any(lora.is_adapter(k) for k in frozen)
  assert not any(k.startswith("llm/") and not lora.is_adapter(k) and "token" not in k for k in trained)
  assert all(v.dtype == jnp.bfloat16 for v in frozen.values())
  assert all(v.dtype == jnp.float32 for v in trained.values())
  # Adam's moments (and the kernel shadow) hold nothing of the frozen params' size.
  n_trained = step_lib.count_params(state.params)
  assert step_lib.count_params(state.opt_state) <= 3 * n_trained + 2
  assert step_lib.count_params(state.frozen) > 2 * n_trained
  before = jax.tree.map(np.asarray, (state.params, state.frozen))
  batch = trainer.put_batch(batch_lib.fake_batch(cfg, seed=0))
  for _ in range(2):
    state, metrics = trainer.train_step(state, batch)
    assert np.isfinite(float(metrics["loss"]))
  after = leaves(state.params)
  moved = lambda k: not np.array_equal(np.asarray(after[k]), leaves(before[0])[k])
  assert all(moved(k) for k in trained if "lora_b" in k)
  assert moved("arm_head/final_proj/dense/kernel") and moved("router/fc/dense/kernel")
  same = jax.tree.map(lambda x, y: bool(np.array_equal(np.asarray(x), y)), state.frozen, before[1])
  assert all(jax.tree.leaves(same))
  # In-loop evaluation runs the merged params: the checkpoint layout's tree, float32 kernels.
  merged = leaves(trainer.policy_params(state))
  assert set(merged) == set(leaves(params_lib.abstract_params(cfg)))
  assert merged["llm/layers/layers/block/attn/q/dense/kernel"].dtype == jnp.float32


def test_a_lora_run_refuses_another_base_on_resume():
  from damvla_jax import train as train_lib
  old = lora_config("--config.init_from=/weights/a").to_dict()
  new = lora_config("--config.init_from=/weights/b").to_dict()
  assert train_lib.config_differences(old, new) == ["init_from"]
  full = lambda path: C.load_config("debug", [f"--config.init_from={path}"]).to_dict()
  assert train_lib.config_differences(full("/weights/a"), full("/weights/b")) == []


@pytest.fixture(scope="module")
def lora_run(tmp_path_factory):
  """A LoRA run of the debug config (random base: init_from "") for 2 steps, checkpoint at 2."""
  wd = tmp_path_factory.mktemp("lora_run")
  run_train(wd, "--config.lora.rank=4", "--config.lora.alpha=8.0", "--config.num_steps=2",
            "--config.checkpoint_every=2")
  return wd


@pytest.mark.slow
def test_lora_resume_is_bit_identical_and_checkpoints_hold_only_what_trains(lora_run, tmp_path):
  resumed = tmp_path / "resumed"
  shutil.copytree(lora_run, resumed)
  args = ("--config.lora.rank=4", "--config.lora.alpha=8.0", "--config.checkpoint_every=2")
  p = run_train(resumed, "--config.num_steps=4", *args)
  assert "resumed from" in p.stderr and "frozen" in p.stderr
  straight = tmp_path / "straight"
  run_train(straight, "--config.num_steps=4", *args)
  assert losses(straight) == losses(resumed)  # exact: the frozen base is re-drawn identically
  cfg = lora_config()
  stored = leaves(ckpt_lib.load_inference_params(straight))
  assert set(stored) == set(leaves(lora.abstract_trained(cfg)))
  assert not any(k.startswith("vision/dino") for k in stored)
  # The state item (resume) holds no frozen param either: no tower, no LLM base kernel.
  meta = ckpt_lib.ocp.StandardCheckpointer().metadata(str(straight / "checkpoints" / "4" / "state"))
  state_paths = [path_str(p) for p, _ in jax.tree_util.tree_leaves_with_path(
      getattr(meta, "item_metadata", meta))]
  assert state_paths and not any("dino" in k or "siglip" in k for k in state_paths)
  assert not any("llm/layers" in k and k.endswith("/dense/kernel") for k in state_paths)
  assert any("llm/layers" in k and lora.is_adapter(k) for k in state_paths)


@pytest.mark.slow
def test_policy_loads_merged_and_unmerged_checkpoints_alike(lora_run, tmp_path):
  """Policy.from_checkpoint of the LoRA run (merged with its base at load) and of the merged
  checkpoint lora.write_merged wrote give the same chunks to 1e-5 (float32)."""
  from damvla_jax import tokenizer as tok_lib
  from damvla_jax.inference import policy as P
  from damvla_jax.sim import tasks as sim_tasks
  merged_dir = lora.write_merged(str(lora_run), str(tmp_path / "merged"))
  assert ckpt_lib.load_assets(merged_dir)["config"]["lora"]["rank"] == 0
  tok = tmp_path / "tok.model"
  tok_lib.Tokenizer.train_from_corpus(sim_tasks.INSTRUCTIONS, 256, tok)
  unmerged = P.Policy.from_checkpoint(str(lora_run), tokenizer=str(tok))
  merged = P.Policy.from_checkpoint(str(tmp_path / "merged"), tokenizer=str(tok))
  image = np.random.default_rng(0).integers(0, 256, (56, 56, 3), dtype=np.uint8)
  key = jax.random.key(7)
  a, b = unmerged.act(image, "put the eggplant in the basket", key), merged.act(image, "put the eggplant in the basket", key)
  np.testing.assert_allclose(a["normalized_actions"], b["normalized_actions"], atol=1e-5)
  np.testing.assert_allclose(a["actions"], b["actions"], atol=1e-5)
  # The adapters trained: the merged LLM differs from the seed's random base.
  cfg = lora_config()
  base = params_lib.init_params(cfg, jax.random.key(cfg.seed))
  q = lambda p: np.asarray(p["llm"]["layers"]["layers"]["block"]["attn"]["q"]["dense"]["kernel"])
  assert np.max(np.abs(q(lora.load_merged(str(lora_run), cfg)) - q(base))) > 1e-6
