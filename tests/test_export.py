"""`python -m damvla_jax.export`: the CogACT-layout file reads back through the importer bit for
bit (both heads and the router included), the HF backbones load in `transformers` and give our
features (float32, max abs error <= 1e-4), and the command works on a real checkpoint of two
replicas (tiny models as in test_convert.py)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import warnings

import numpy as np
import pytest

torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")

from flax import struct  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from damvla_jax import export  # noqa: E402
from damvla_jax.convert import links, store, weights  # noqa: E402
from damvla_jax.model import damvla, llm, params as params_lib  # noqa: E402
from test_convert import RefDiT, images, record, tiny_config, to_nchw, tower_apply  # noqa: E402
from train_harness import REPO  # noqa: E402


def random_params(cfg, seed=0) -> dict[str, np.ndarray]:
  """Every leaf of the model random (norm scales around 1), flat {path: float32 array}."""
  rng = np.random.default_rng(seed)
  out = {}
  for k, a in store.flatten_tree(params_lib.abstract_params(cfg)).items():
    x = 0.1 * rng.normal(size=a.shape)
    out[k] = (1.0 + x if k.endswith("/scale") else x).astype(np.float32)
  return out


def export_to(cfg, flat, out_dir, dtype="stored") -> str:
  return export.write_export(cfg, store.unflatten(flat), str(out_dir), {"test": True}, dtype)


def assert_same_leaves(got: dict, want: dict, keys) -> None:
  for k in keys:
    assert got[k].dtype == want[k].dtype, k
    np.testing.assert_array_equal(got[k], want[k], err_msg=k)


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
  cfg = tiny_config()
  flat = random_params(cfg)
  return cfg, flat, export_to(cfg, flat, tmp_path_factory.mktemp("export") / "out")


# ------------------------------------------------------------------------------------------
# (a) import(export(params)) == params.
# ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("overrides", [[], ["--config.ablation.dam=false"],
                                       ["--config.ablation.vt=false", "--config.model.router_layernorm=true"]])
def test_cogact_layout_round_trips_every_leaf_bit_for_bit(overrides, tmp_path):
  cfg = tiny_config(overrides)
  flat = random_params(cfg, seed=len(overrides))
  out = export_to(cfg, flat, tmp_path / "out")
  assert sorted(os.listdir(out)) == ["damvla.pt", "dinov2", "export.json", "llama", "siglip"]
  back, info = weights.convert_params(cfg, cogact=os.path.join(out, export.COGACT_FILE))
  assert info["not_converted"] == [] and sorted(back) == sorted(flat)
  assert_same_leaves(back, flat, flat)
  sd = torch.load(os.path.join(out, export.COGACT_FILE), weights_only=True)["model"]
  heads = {"action_model", "gripper_action_model"} if cfg.ablation.dam else {"action_model"}
  assert set(sd) == {"vision_backbone", "projector", "llm_backbone", "router"} | heads
  assert sd["action_model"]["net.positional_embedding"].shape == (1 + cfg.model.horizon, cfg.model.head.width)
  assert ("net.v_embedder.linear.weight" in sd["action_model"]) == cfg.ablation.vt


def test_hf_dirs_round_trip_their_backbones(exported):
  """The three HF folders read back through --dinov2/--siglip/--llama: the towers and the LLM
  exactly; cognition_token is not in a LlamaModel (the importer starts it from EOS)."""
  cfg, flat, out = exported
  back, info = weights.convert_params(cfg, **{k: os.path.join(out, k) for k in export.HF_DIRS})
  keys = [k for k in back if k != "llm/cognition_token"]
  assert sorted(keys) == sorted(k for k in flat if k.startswith(("vision/dino/", "vision/siglip/", "llm/"))
                                and k not in links.LLM_TOKENS.values())
  assert_same_leaves(back, flat, keys)


def test_dtype_casts_every_tensor(tmp_path):
  import ml_dtypes
  cfg = tiny_config()
  flat = random_params(cfg, seed=5)
  out = export_to(cfg, flat, tmp_path / "bf16", dtype="bfloat16")
  sd = torch.load(os.path.join(out, export.COGACT_FILE), weights_only=True)["model"]
  assert {v.dtype for part in sd.values() for v in part.values()} == {torch.bfloat16}
  for d in export.HF_DIRS:
    assert json.loads(open(os.path.join(out, d, "config.json")).read())["dtype"] == "bfloat16"
  back, _ = weights.convert_params(cfg, cogact=os.path.join(out, export.COGACT_FILE))
  for k, v in flat.items():
    np.testing.assert_array_equal(back[k].astype(np.float32),
                                  v.astype(ml_dtypes.bfloat16).astype(np.float32), err_msg=k)


# ------------------------------------------------------------------------------------------
# (b) The exported files in PyTorch reproduce our features.
# ------------------------------------------------------------------------------------------
def _load(cls, path):
  with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    model, info = cls.from_pretrained(path, output_loading_info=True, attn_implementation="eager")
  assert not any(info[k] for k in ("missing_keys", "unexpected_keys", "mismatched_keys")), info
  return model.eval()


def test_hf_backbones_load_in_transformers_and_match_our_features(exported):
  cfg, flat, out = exported
  x = images(7)
  dino = _load(transformers.Dinov2WithRegistersModel, os.path.join(out, "dinov2"))
  sig = _load(transformers.SiglipVisionModel, os.path.join(out, "siglip"))
  lm = _load(transformers.LlamaModel, os.path.join(out, "llama"))
  with torch.no_grad():
    hd = dino(pixel_values=to_nchw(x), output_hidden_states=True).hidden_states
    hs = sig(pixel_values=to_nchw(x), output_hidden_states=True).hidden_states
  ours = tower_apply(cfg, "dino", flat, x)
  np.testing.assert_array_equal(hd[-1].numpy(), hd[-2].numpy())  # the zero last block: identity
  record("export dinov2 CLS", ours["cls"], hd[-2][:, 0].numpy())
  record("export dinov2 registers", ours["registers"], hd[-2][:, 1:5].numpy())
  record("export dinov2 patches", ours["patches"], hd[-2][:, 5:].numpy())
  record("export siglip patches", tower_apply(cfg, "siglip", flat, x)["patches"], hs[-2].numpy())
  tokens = np.random.default_rng(3).integers(0, cfg.model.llm.vocab_size, (2, 9))
  lparams = store.unflatten({k[4:]: jnp.asarray(v) for k, v in flat.items() if k.startswith("llm/")})
  h, _ = llm.make_llm(cfg.model).apply({"params": lparams}, jnp.asarray(tokens))
  with torch.no_grad():
    record("export llama hidden", h, lm(torch.from_numpy(tokens)).last_hidden_state.numpy())


def test_cogact_dit_loads_an_exported_head_and_matches_our_denoiser(tmp_path):
  """With the visual tokens off a head is CogACT's DiT: the reference DiT of test_convert (from
  CogACT's published forward) loads `action_model` / `gripper_action_model` and gives our eps."""
  cfg = tiny_config(["--config.ablation.vt=false"])
  flat = random_params(cfg, seed=4)
  out = export_to(cfg, flat, tmp_path / "out")
  sd = torch.load(os.path.join(out, export.COGACT_FILE), weights_only=True)["model"]
  m = cfg.model
  rng = np.random.default_rng(6)
  xt = rng.normal(size=(3, m.horizon, m.action_dim)).astype(np.float32)
  t, z = np.array([0, 37, 99]), rng.normal(size=(3, m.llm.width)).astype(np.float32)
  drop = np.array([False, True, False])
  model, params = damvla.build_model(cfg), store.unflatten({k: jnp.asarray(v) for k, v in flat.items()})
  for head, key in (("arm", "action_model"), ("gripper", "gripper_action_model")):
    ref = RefDiT(m.head.width, m.head.depth, m.head.heads, m.llm.width)
    missing, unexpected = ref.load_state_dict({k[4:]: v for k, v in sd[key].items()}, strict=False)
    assert unexpected == [] and all(k.startswith("history_embedder.") for k in missing), missing
    ours = model.apply({"params": params}, head, jnp.asarray(xt), jnp.asarray(t), jnp.asarray(z),
                       None, jnp.asarray(drop), method=damvla.DAMVLA.denoise)
    with torch.no_grad():
      theirs = ref(torch.from_numpy(xt), torch.from_numpy(t), torch.from_numpy(z)[:, None],
                   torch.from_numpy(drop)).numpy()
    record(f"export DiT {head}", ours, theirs)


# ------------------------------------------------------------------------------------------
# (c) The command on a real checkpoint; bad input.
# ------------------------------------------------------------------------------------------
@struct.dataclass
class Saved:
  """What Checkpointer.save reads of a TrainState: `stored` (the state item) and eval_params."""
  eval_params: dict

  @property
  def stored(self):
    return self


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
  """A checkpoint of two replicas (config.replicas=2: params with a leading replica axis) of
  the tiny model, written by the trainer's Checkpointer as train.py writes it."""
  from damvla_jax import checkpoints as ckpt_lib
  cfg = tiny_config(["--config.replicas=2"])
  runs = [random_params(cfg, seed) for seed in (10, 11)]
  params = store.unflatten({k: np.stack([r[k] for r in runs]) for k in runs[0]})
  wd = str(tmp_path_factory.mktemp("wd"))
  ckpt = ckpt_lib.Checkpointer(wd, keep=1)
  ckpt.save(3, Saved(eval_params=params), data_state={"kind": "test"},
            assets=ckpt_lib.make_assets(cfg.to_dict(), None))
  ckpt.close()
  return wd, runs


def test_cli_exports_the_chosen_replica_atomically(checkpoint, tmp_path, capsys):
  wd, runs = checkpoint
  out = tmp_path / "export"
  assert export.main([f"--checkpoint={wd}", f"--out={out}", "--replica=1"]) == 0
  assert "damvla.pt" in capsys.readouterr().out
  assert not [p for p in os.listdir(tmp_path) if ".tmp-" in p]
  info = json.loads((out / export.EXPORT_JSON).read_text())
  assert (info["step"], info["replica"], info["config"]["replicas"]) == (3, 1, 2)
  back, _ = weights.convert_params(tiny_config(), cogact=str(out / export.COGACT_FILE))
  assert_same_leaves(back, runs[1], runs[1])
  with pytest.raises(SystemExit) as e:  # an existing --out is left alone
    export.main([f"--checkpoint={wd}", f"--out={out}"])
  assert e.value.code == 2
  assert capsys.readouterr().err.strip() == f"python -m damvla_jax.export: error: --out={out} exists (pass --overwrite)"
  with pytest.raises(SystemExit) as e:
    export.main([f"--checkpoint={wd}", f"--out={tmp_path / 'r2'}", "--replica=2"])
  err = capsys.readouterr().err.strip().splitlines()
  assert e.value.code == 2 and len(err) == 1 and "replica 2 asked for, but the checkpoint holds 2 runs" in err[0]
  assert not (tmp_path / "r2").exists()


@pytest.mark.slow  # a train() run: the train step of the tiny model compiles
def test_cli_exports_what_train_wrote(tmp_path):
  """train() for one step with replicas=2, then the command: the file reads back into the
  params inference loads of that replica."""
  from damvla_jax import checkpoints as ckpt_lib, train as train_lib
  cfg = tiny_config(["--config.data.name=synthetic", "--config.replicas=2", "--config.num_steps=1",
                     "--config.checkpoint_every=1", "--config.batch_size=8"])
  wd = str(tmp_path / "wd")
  train_lib.train(cfg, wd)
  out = tmp_path / "export"
  assert export.main([f"--checkpoint={wd}", f"--out={out}", "--replica=1"]) == 0
  want = {k: np.asarray(v) for k, v in store.flatten_tree(ckpt_lib.load_inference_params(wd, replica=1)).items()}
  back, _ = weights.convert_params(tiny_config(), cogact=str(out / export.COGACT_FILE))
  assert_same_leaves(back, want, want)


def test_cli_bad_checkpoint_is_one_line(tmp_path):
  p = subprocess.run([sys.executable, "-m", "damvla_jax.export", f"--checkpoint={tmp_path / 'nope'}",
                      f"--out={tmp_path / 'out'}"], cwd=REPO, capture_output=True, text=True, timeout=120)
  lines = p.stderr.strip().splitlines()
  assert p.returncode == 2 and len(lines) == 1, p.stderr[-2000:]
  assert lines[0] == (f"python -m damvla_jax.export: error: {tmp_path / 'nope'}: not a damvla-jax "
                      "workdir or checkpoint directory")
  assert not (tmp_path / "out").exists()
