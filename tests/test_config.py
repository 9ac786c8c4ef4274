"""Configs by name with typed, locked command-line overrides."""

import pytest

from damvla_jax import config as C


def test_configs_load_by_name():
  names = C.available_configs()
  for n in ("debug", "bridge", "vla_1b"):
    assert n in names
    assert C.get_config(n).name == n


def test_overrides_are_typed():
  c = C.load_config("debug", ["--config.batch_size=4", "--config.optim.lr=3e-4",
                              "--config.ablation.dam=false", "--config.mesh.fsdp=2",
                              "--config.model.remat=dots", "--config.model.projector_hidden=(8,4)"])
  assert c.batch_size == 4 and isinstance(c.batch_size, int)
  assert c.optim.lr == pytest.approx(3e-4)
  assert c.ablation.dam is False
  assert c.mesh.fsdp == 2
  assert c.model.remat == "dots"
  assert tuple(c.model.projector_hidden) == (8, 4)


def test_unknown_key_is_an_error_naming_it():
  with pytest.raises(KeyError, match="batchsize"):
    C.load_config("debug", ["--config.batchsize=4"])
  with pytest.raises(KeyError, match="optim.lrr"):
    C.load_config("debug", ["--config.optim.lrr=1"])
  with pytest.raises(ValueError, match="expected an int"):
    C.load_config("debug", ["--config.batch_size=four"])
  with pytest.raises(ValueError, match="Unknown config 'nope'"):
    C.get_config("nope")


def test_the_big_configs_default_to_the_measured_best_train_step():
  for name in ("bridge", "vla_1b"):
    c = C.get_config(name)
    assert (c.model.remat, c.model.scan_unroll, c.optim.mu_dtype) == (
        "dots_attention_norms", True, "bfloat16"), name


def test_a_stored_config_loads_without_removed_fields_and_with_new_ones():
  """A checkpoint's config.json from before fields were removed (REMOVED_KEYS) or added:
  removed ones are dropped, missing ones take base_config()'s defaults, JSON lists of tuple
  fields come back as tuples."""
  import json
  c = C.load_config("debug")
  stored = json.loads(json.dumps(c.to_dict()))
  stored["model"].update(kernel_shadow=True, cast_kernels_once=False, routed_head="select",
                         fused_qkv=True)
  stored["model"]["llm"].update(matmul="", prune_tail="cond", scan_unroll=True, fused_gate_up=False)
  stored["model"]["head"].update(kernel="pallas", attention="reduce", fused_qkv=True)
  stored["model"]["diffusion"]["ddim_unroll"] = True
  del stored["model"]["scan_unroll"], stored["optim"]["ema_decay"]  # added after it was written
  got = C.stored_config(stored)
  assert json.dumps(got.to_dict(), sort_keys=True) == json.dumps(c.to_dict(), sort_keys=True)
  assert got.model.projector_hidden == (96, 64) and got.model.scan_unroll is False
  for key in C.REMOVED_KEYS:
    node = got
    *path, leaf = key.split(".")
    for part in path:
      node = node[part]
    assert leaf not in node, key
  assert C.drop_removed_keys({"model": {"routed_head": "cond", "dtype": "float32"}}) == {
      "model": {"dtype": "float32"}}


def test_split_argv():
  name, ov, rest = C.split_argv(["--config=debug", "--config.seed=3", "--workdir=/tmp/x"])
  assert name == "debug" and ov == ["--config.seed=3"] and rest == ["--workdir=/tmp/x"]
