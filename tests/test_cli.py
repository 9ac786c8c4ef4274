"""Bad input to the entry points is one line naming what was wrong, exit status 2."""

import pytest

from damvla_jax.convert import __main__ as convert_main
from damvla_jax.data import stats


def _one_line_error(capsys, main, argv) -> str:
  with pytest.raises(SystemExit) as e:
    main(argv)
  assert e.value.code == 2
  err = capsys.readouterr().err.strip()
  assert len(err.splitlines()) == 1 and "Traceback" not in err, err
  return err


@pytest.mark.parametrize("argv,names", [
    (["--data-dir", "/nonexistent", "--dataset", "bridge_orig", "--out", "x.json"], "/nonexistent"),
    (["--data-dir", "/nonexistent", "--dataset", "nope", "--out", "x.json"], "'nope'"),
])
def test_stats_cli_bad_input_is_one_line(capsys, tmp_path, argv, names):
  err = _one_line_error(capsys, stats.main, argv[:-1] + [str(tmp_path / argv[-1])])
  assert err.startswith("python -m damvla_jax.data.stats: error: ") and names in err
  assert not (tmp_path / "x.json").exists()


@pytest.mark.parametrize("argv,names", [
    (["--config=nope"], "'nope'"),
    (["--config=debug", "--config.model.nope=1"], "model.nope"),
    (["--config=debug", "--dinov2=/nonexistent"], "/nonexistent"),
])
def test_convert_cli_bad_input_is_one_line(capsys, tmp_path, argv, names):
  err = _one_line_error(capsys, convert_main.main, argv + [f"--out={tmp_path / 'w'}"])
  assert err.startswith("python -m damvla_jax.convert: error: ") and names in err
  assert not (tmp_path / "w").exists()
