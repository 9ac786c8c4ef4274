"""The training loop's in-loop validation with a learned policy: the evaluator train.py builds
runs the debug DAM-VLA in the suite's rollout (here on the CPU: the C MuJoCo backend, the
policy jitted and vmapped) and returns per-task success rates."""

import numpy as np
import pytest

import jax

from damvla_jax import config as config_lib, logging_utils, train
from damvla_jax import tokenizer as tok_lib
from damvla_jax.inference import policy as policy_lib
from damvla_jax.sim import tasks as sim_tasks

pytestmark = pytest.mark.slow  # whole rollouts of a learned policy


def test_in_loop_evaluator_runs_the_learned_policy_in_the_sim(tmp_path):
  config = config_lib.load_config("debug", ["--config.eval_every=1", "--config.eval_episodes=1",
                                            "--config.eval_max_steps=3"])
  tok_path = tmp_path / "sim.model"
  tok_lib.Tokenizer.train_from_corpus(sim_tasks.INSTRUCTIONS, 256, tok_path)
  q01 = [-0.02, -0.03, -0.02, -0.1, -0.1, -0.2, 0.0]
  q99 = [0.02, 0.03, 0.02, 0.1, 0.1, 0.2, 1.0]
  stats = {"mjx_widowx": {"action": {"q01": q01, "q99": q99, "mean": [0.0] * 7, "std": [1.0] * 7,
                                     "min": q01, "max": q99},
                          "num_transitions": 10, "num_trajectories": 1}}
  log = logging_utils.MetricsLogger(str(tmp_path), num_steps=1, start_step=0)
  evaluator = train.make_evaluator(config, stats, str(tok_path), log)
  assert evaluator is not None, "the MJX evaluation and the policy are importable here"
  params = policy_lib.init_params(config, jax.random.key(0))
  out = evaluator(params, 1, out=str(tmp_path / "eval" / "1.json"), video_dir=str(tmp_path / "videos"))
  log.close()
  assert set(out) == {"success"} | {f"{t.name}/success" for t in sim_tasks.TASKS}
  assert np.isfinite(list(out.values())).all()
  # Three random-policy steps cannot finish a pick-and-place: nothing succeeds.
  assert all(v == 0.0 for v in out.values())
  # The final evaluation's files: the evaluate --out schema, one video per task, the summary.
  import json
  written = json.loads((tmp_path / "eval" / "1.json").read_text())
  assert written["step"] == 1 and written["average"] == out["success"]
  assert set(written["tasks"]) == {t.name for t in sim_tasks.TASKS}
  assert sorted(written["episode_task"]) == sorted(t.name for t in sim_tasks.TASKS)  # one each
  assert all(len(v) == len(sim_tasks.TASKS) for v in written["episodes"].values())
  videos = sorted(p.name for p in (tmp_path / "videos").iterdir() if p.suffix != ".svg")
  assert [v.split("_0.")[0] for v in videos] == sorted(t.name for t in sim_tasks.TASKS), videos
  assert all((tmp_path / "videos" / v).stat().st_size > 0 for v in videos)
  # The router weight along each recorded rollout, over the executed trajectory's phase labels.
  import xml.etree.ElementTree as ET
  plots = sorted((tmp_path / "videos").glob("*_router.svg"))
  assert [p.name[:-len("_router.svg")] for p in plots] == sorted(t.name for t in sim_tasks.TASKS)
  lines = ET.parse(plots[0]).getroot().findall("{http://www.w3.org/2000/svg}polyline")
  assert len(lines) == 2 and all(len(l.get("points").split()) == 3 for l in lines)  # 3 steps
  text = train.summary(str(tmp_path), config, 1, out)
  assert "average success 0.00" in text and "videos/" in text and "eval/" in text
  assert f"python -m damvla_jax.evaluate --checkpoint={tmp_path}" in text


def test_evaluate_renders_at_the_size_the_checkpoint_was_trained_on():
  """The camera size defaults to the training images': the recorded sim demonstrations' for
  the embedded sim data (not the model's input size), the model's input size otherwise."""
  from damvla_jax import config as config_lib, evaluate
  sim = config_lib.load_config("sim")
  assert evaluate.trained_image_size(sim) == sim.data.mjx_image_size
  other = config_lib.load_config("sim", ["--config.data.mjx_image_size=96"])
  assert evaluate.trained_image_size(other) == 96
  bridge = config_lib.load_config("bridge")
  assert evaluate.trained_image_size(bridge) == bridge.model.image_size == 224
