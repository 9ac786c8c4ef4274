"""damvla_jax.fileio: the one atomic write every small output file goes through."""

import json
import os
import stat

import pytest

from damvla_jax import fileio


def test_atomic_write_creates_folder_and_leaves_only_the_target(tmp_path):
  target = tmp_path / "a" / "b" / "stats.json"
  assert fileio.atomic_write(target, "héllo") == target
  assert target.read_bytes() == "héllo".encode()
  fileio.atomic_write(str(target), b"\x00\x01")  # str paths and bytes too; overwrites
  assert target.read_bytes() == b"\x00\x01"
  assert os.listdir(target.parent) == ["stats.json"]


def test_atomic_write_uses_the_umask_not_mkstemps_0600(tmp_path):
  old = os.umask(0o022)
  try:
    target = fileio.atomic_write(tmp_path / "config.json", "{}")
  finally:
    os.umask(old)
  assert stat.S_IMODE(target.stat().st_mode) == 0o644


def test_unencodable_json_leaves_the_old_file_and_no_temporary(tmp_path):
  target = tmp_path / "results.json"
  fileio.atomic_write_json(target, {"rows": [1, 2]}, indent=2)
  assert json.loads(target.read_text()) == {"rows": [1, 2]}
  with pytest.raises(TypeError, match="not JSON serializable"):
    fileio.atomic_write_json(target, {"rows": [object()]})
  assert json.loads(target.read_text()) == {"rows": [1, 2]}
  assert os.listdir(tmp_path) == ["results.json"]
  # `default=` reaches json.dumps (study.py writes numpy floats this way)
  fileio.atomic_write_json(target, {"x": complex(1, 2)}, default=lambda v: v.real)
  assert json.loads(target.read_text()) == {"x": 1.0}


def test_a_write_that_fails_midway_removes_its_temporary(tmp_path):
  target = tmp_path / "model.spm"
  target.write_bytes(b"old")
  with pytest.raises(TypeError):
    fileio.atomic_write(target, 12345)  # not str / bytes: fails inside the open temporary
  assert target.read_bytes() == b"old"
  assert os.listdir(tmp_path) == ["model.spm"]
