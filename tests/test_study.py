"""The simulation study's bookkeeping (damvla_jax/research/study.py): variant configs, the router
diagnostics, the seed summary and its table. (Training and evaluation themselves are the
code of tests/test_train.py and tests/test_in_loop_eval.py.)"""

import xml.etree.ElementTree as ET

import numpy as np
import pytest

from damvla_jax import plots
from damvla_jax.research import study


def test_variant_configs_change_only_their_switch():
  full = study.variant_config("sim_study", [], "full", 0)
  assert full.ablation.dam and full.ablation.tw and full.ablation.acw and full.seed == 0
  for name, key in (("dam_off", "dam"), ("tw_off", "tw"), ("acw_off", "acw"), ("dl_off", "dl")):
    c = study.variant_config("sim_study", ["--config.num_steps=7"], name, 1)
    assert not c.ablation[key] and c.seed == 1 and c.num_steps == 7
    assert {k for k, v in c.ablation.items() if v != full.ablation[k]} == {key}
  scratch = study.variant_config("sim_study", ["--config.init_from=/towers"], "scratch", 0)
  assert scratch.init_from == "" and study.variant_config("sim_study", ["--config.init_from=/towers"],
                                                          "full", 0).init_from == "/towers"
  # the study's data and model: renders at the model's size, decoded once into memory, EMA
  assert full.data.mjx_image_size == full.model.image_size and full.data.in_memory
  assert full.optim.ema_decay > 0 and full.data.mjx_dart_noise > 0
  with pytest.raises(KeyError, match="unknown variant"):
    study.variant_config("sim_study", [], "vt_off", 0)


def test_router_report_counts_against_labels():
  # two episodes: labels 0 0 1 1 | 0 1; router weights right except frame 3 and frame 4
  labels = np.array([0, 0, 1, 1, 0, 1])
  w = np.array([0.1, 0.2, 0.9, 0.4, 0.7, 0.8])
  frames = {"router_label": labels, "traj_weight": np.array([0.1, 0.3, 1.0, 0.6, 0.2, 1.0])}
  rep = study.router_report(w, frames, np.array([0, 0, 0, 0, 1, 1]), traces=1)
  assert rep["frames"] == 6 and rep["gripper_label_fraction"] == pytest.approx(0.5)
  assert rep["accuracy"] == pytest.approx(4 / 6)
  assert rep["accuracy_gripper_frames"] == pytest.approx(2 / 3)   # frames 2, 3, 5
  assert rep["accuracy_arm_frames"] == pytest.approx(2 / 3)       # frames 0, 1, 4
  assert rep["mean_weight_gripper_frames"] == pytest.approx((0.9 + 0.4 + 0.8) / 3)
  (tr,) = rep["traces"]
  assert tr["episode"] == 0 and tr["label"] == [0, 0, 1, 1] and tr["router_weight"] == [0.1, 0.2, 0.9, 0.4]
  svg = plots.router_traces_svg(rep["traces"], "t")
  root = ET.fromstring(svg)  # well-formed
  assert len(root.findall("{http://www.w3.org/2000/svg}polyline")) == 2
  assert len(root.findall("{http://www.w3.org/2000/svg}rect")) == 2  # one bar per gripper frame


def _run(variant, seed, avg, tasks, acc=None, r2=None, episodes=None):
  r = {"variant": variant, "seed": seed,
       "eval": {"average": avg, "tasks": {k: {"success": v, "grasped": v, "closed_on_nothing": 0.0,
                                              "dropped": 0.0} for k, v in tasks.items()}}}
  if episodes is not None:
    r["eval"]["episodes"] = {"success": list(episodes)}
  if acc is not None:
    r["router"] = {"accuracy": acc}
  if r2 is not None:  # arm R^2: held-out, train (one sample), held-out, train (mean of samples)
    keys = ("imitation", "imitation_train", "imitation_mean", "imitation_train_mean")
    r.update({k: {"arm_r2_step0": x, "translation_r2_step0": x + 0.1} for k, x in zip(keys, r2)})
  return r


def test_intervals_over_seeds_and_over_episodes():
  from scipy import stats
  t = study.t_interval([0.5, 0.7, 0.6])
  assert t["mean"] == pytest.approx(0.6) and t["n"] == 3
  assert t["half_width"] == pytest.approx(stats.t.ppf(0.975, 2) * 0.1 / np.sqrt(3))
  assert study.t_interval([0.4])["half_width"] is None
  e = study.episode_interval(np.array([1, 0, 1, 1] * 25))
  assert e["mean"] == 0.75 and e["n"] == 100
  assert e["half_width"] == pytest.approx(1.959964 * np.std([1, 0, 1, 1] * 25, ddof=1) / 10)


def test_paired_difference_by_seed_and_by_episode():
  # the same poses: episode i of each seed; dam_off loses episode 0 of seed 0 and 1 of seed 1
  runs = [_run("full", 0, 0.75, {"a": 0.75}, episodes=[1, 1, 1, 0]),
          _run("full", 1, 0.5, {"a": 0.5}, episodes=[1, 1, 0, 0]),
          _run("dam_off", 0, 0.5, {"a": 0.5}, episodes=[0, 1, 1, 0]),
          _run("dam_off", 1, 0.25, {"a": 0.25}, episodes=[1, 0, 0, 0]),
          _run("dam_off", 2, 0.9, {"a": 0.9}, episodes=[1, 1, 1, 1])]  # no full seed 2: unpaired
  d = study.paired_difference(runs, "dam_off")
  assert d["seeds"] == [0, 1]
  assert d["by_seed"]["values"] == [-0.25, -0.25] and d["by_seed"]["half_width"] == 0.0
  diffs = np.array([-1, 0, 0, 0, 0, -1, 0, 0])
  assert d["by_episode"]["mean"] == pytest.approx(diffs.mean())
  assert d["by_episode"]["half_width"] == pytest.approx(1.959964 * diffs.std(ddof=1) / np.sqrt(8))
  assert study.paired_difference(runs, "tw_off") is None


def test_summary_and_table():
  runs = [dict(_run("full", 0, 0.7, {"a": 0.6, "b": 0.8}, 0.9, episodes=[1, 0, 1, 1]), device="gpu:H100"),
          _run("full", 1, 0.5, {"a": 0.4, "b": 0.6}, 0.8, r2=(0.2, 0.5, 0.3, 0.6), episodes=[1, 0, 0, 1]),
          _run("dam_off", 0, 0.3, {"a": 0.2, "b": 0.4}, episodes=[0, 0, 1, 0]),
          {"variant": "tw_off", "seed": 0}]
  s = study.summarize(runs)
  assert set(s) == {"full", "dam_off"}  # a run without an evaluation is not summarised
  full = s["full"]
  assert full["average"]["mean"] == pytest.approx(0.6) and full["average"]["half_range"] == pytest.approx(0.1)
  assert full["average"]["std"] == pytest.approx(np.std([0.7, 0.5], ddof=1))
  assert full["average"]["half_width"] == pytest.approx(study.t_interval([0.7, 0.5])["half_width"])
  assert full["tasks"]["b"]["values"] == [0.8, 0.6]
  assert full["average_by_episode"]["mean"] == pytest.approx(5 / 8)
  assert full["router_accuracy"]["mean"] == pytest.approx(0.85) and full["grasped"]["mean"] == pytest.approx(0.6)
  assert "router_accuracy" not in s["dam_off"] and s["dam_off"]["average"]["half_width"] is None
  assert s["dam_off"]["minus_full"]["by_seed"]["values"] == [pytest.approx(-0.4)]
  assert "minus_full" not in full
  assert full["devices"] == ["gpu:H100"] and s["dam_off"]["devices"] == []
  assert full["heldout_arm_r2"]["values"] == [0.2] and full["train_arm_r2"]["mean"] == 0.5
  assert full["heldout_translation_r2"]["mean"] == pytest.approx(0.3)
  table = study.markdown_table(s).splitlines()
  assert table[0].startswith("| variant | seeds | a | b | average | minus full")
  hw = 100 * full["average"]["half_width"]
  assert table[2].startswith(f"| full | 2 | 50.0 ± {100 * full['tasks']['a']['half_width']:.1f} |")
  assert f"| **60.0 ± {hw:.1f}** | — |" in table[2]
  assert table[2].endswith("| 0.200 | 0.300 | 0.600 |")
  # one seed: the episode-level interval in brackets; the paired difference by seed and episode
  ep = study.episode_interval(np.array([0, 0, 1, 0]))
  d = s["dam_off"]["minus_full"]["by_episode"]
  assert (f"| **30.0** ({100 * ep['mean']:.1f} ± {100 * ep['half_width']:.1f}) | -40.0; "
          f"{100 * d['mean']:.1f} ± {100 * d['half_width']:.1f} |") in table[3]


def test_action_report_r2_translation_and_gripper():
  rng = np.random.default_rng(0)
  n, h = 200, 4
  y = rng.uniform(-1, 1, (n, h, 7)).astype(np.float32)
  y[..., 6] = (rng.uniform(size=(n, h)) > 0.5)
  labels = (np.arange(n) % 2).astype(np.int32)
  frames = {"actions": y, "router_label": labels}
  scale = np.full(6, 0.01, np.float32)  # 1 normalised unit = 1 cm
  perfect = study.action_report(y.copy(), frames, scale)
  assert perfect["arm_r2_step0"] == pytest.approx(1.0)
  assert perfect["translation_err_mm_step0"]["mean"] == pytest.approx(0.0, abs=1e-6)
  assert perfect["gripper_acc_step0"] == 1.0
  # predicting the label mean scores R^2 = 0; an x error of 0.5 normalised units is 5 mm
  mean = np.broadcast_to(y.mean(0, keepdims=True), y.shape).copy()
  mean[..., 6] = y[..., 6]
  assert study.action_report(mean, frames, scale)["arm_r2_step0"] == pytest.approx(0.0, abs=1e-5)
  off = y.copy()
  off[:, 0, 0] += 0.5
  off[labels == 1, 0, 6] = 1 - off[labels == 1, 0, 6]  # gripper wrong on every "gripper" frame
  rep = study.action_report(off, frames, scale)
  assert rep["translation_err_mm_step0"]["median"] == pytest.approx(5.0, rel=1e-4)
  assert rep["gripper_acc_step0"] == pytest.approx(0.5)
  assert rep["gripper_acc_step0_on_arm_frames"] == 1.0 and rep["gripper_acc_step0_on_gripper_frames"] == 0.0
  assert rep["arm_r2_step0_per_dim"][1] == pytest.approx(1.0) and rep["arm_r2_step0_per_dim"][0] < 1.0


def test_padded_batches_cover_every_frame_once_with_one_shape():
  frames = {"image": np.arange(10)[:, None], "tokens": np.arange(10)[:, None] * 2,
            "token_mask": np.ones((10, 1), bool)}
  got = list(study.padded_batches(frames, batch=4))
  assert [m for *_, m in got] == [4, 4, 2]
  assert all(img.shape == (4, 1) for img, *_ in got)
  real = np.concatenate([img[:m, 0] for img, _, _, m in got])
  assert real.tolist() == list(range(10))
  assert got[-1][0][:, 0].tolist() == [8, 9, 9, 9] and got[-1][1][:, 0].tolist() == [16, 18, 18, 18]


def test_split_frames_spreads_chosen_episodes_over_the_split(oxe_debug_dir, tmp_path):
  """study.split_frames on the real Bridge shard: `episodes` of them spread from the first to
  the last, every frame of each, and the episode index matching the frames."""
  from damvla_jax import config as cfg
  from damvla_jax.data import pipeline
  c = cfg.get_config("debug")
  c.unlock()
  c.data.update(name="bridge", data_dir=str(oxe_debug_dir), cache_dir=str(tmp_path))
  handles = pipeline.open_datasets(c)
  tok = pipeline.make_tokenizer(c, handles)
  lengths = np.asarray(handles[0].episode_lengths)
  frames, ep = study.split_frames(c, tok, "train", episodes=4)
  chosen = np.linspace(0, len(lengths) - 1, 4).astype(int)
  assert chosen[0] == 0 and chosen[-1] == len(lengths) - 1
  np.testing.assert_array_equal(np.unique(ep), chosen)
  assert len(frames["image"]) == len(ep) == lengths[chosen].sum()
  for e in chosen:  # each chosen episode's frames are contiguous, in step order
    assert (ep == e).sum() == lengths[e]
  whole, ep_all = study.split_frames(c, tok, "train", episodes=None)
  assert len(ep_all) == lengths.sum() and len(whole["actions"]) == lengths.sum()
  first = ep_all == chosen[1]
  np.testing.assert_array_equal(whole["actions"][first], frames["actions"][ep == chosen[1]])


def test_results_are_reused_only_for_the_same_setup():
  """A rerun reuses a results file's runs only when their resolved config is this one's."""
  setup = study.study_setup("sim_study", ["--config.num_steps=7"])
  assert setup == study.study_setup("sim_study", ["--config.num_steps=7", "--config.seed=3"])  # seeds reset
  prev = {"config": "sim_study", "overrides": ["--config.num_steps=7"], "setup": setup}
  assert study.same_setup(prev, "sim_study", ["--config.num_steps=7"])
  # the same config spelled differently matches by the stored setup ...
  patch = study.variant_config("sim_study", [], "full", 0).model.dino.patch_size
  assert study.same_setup(prev, "sim_study", ["--config.num_steps=7", f"--config.model.dino.patch_size={patch}"])
  assert not study.same_setup(prev, "sim_study", ["--config.num_steps=8"])
  assert not study.same_setup(prev, "sim", ["--config.num_steps=7"])
  # a field added to the code since the file was written matches at its default only
  import copy
  older = copy.deepcopy(prev)
  del older["setup"]["model"]["head"]["mlp_ratio"]  # as if the file predates model.head.mlp_ratio
  assert study.same_setup(older, "sim_study", ["--config.num_steps=7"])
  assert not study.same_setup(older, "sim_study", ["--config.num_steps=7", "--config.model.head.mlp_ratio=2"])
  renamed = copy.deepcopy(prev)
  renamed["setup"]["model"]["head"]["old_field"] = 1  # a field the code no longer has
  assert not study.same_setup(renamed, "sim_study", ["--config.num_steps=7"])
  # ... files without one (older) need the exact name and overrides
  old = {"config": "sim_study", "overrides": ["--config.num_steps=7"]}
  assert study.same_setup(old, "sim_study", ["--config.num_steps=7"])
  assert not study.same_setup(old, "sim_study", ["--config.num_steps=7", f"--config.model.dino.patch_size={patch}"])


def test_reused_runs_keep_the_card_and_date_they_ran_on():
  """A resumed study can mix cards: each reused run carries its own device, jax and date, and
  runs from files that stored those once, for the whole file, inherit the file's values."""
  prev = {"config": "sim_study", "overrides": [], "setup": study.study_setup("sim_study", []),
          "device": "gpu:NVIDIA H100 80GB HBM3", "jax": "0.11.2", "date": "2026-12-13",
          "runs": [{"variant": "full", "seed": 0, "eval": {}},  # written before per-run fields
                   {"variant": "tw_off", "seed": 0, "eval": {}, "device": "gpu:NVIDIA H200",
                    "jax": "0.11.2", "date": "2026-12-14"},
                   {"variant": "acw_off", "seed": 0}]}  # never evaluated: trained again
  done = study.reusable_runs(prev, "sim_study", [])
  assert set(done) == {("full", 0), ("tw_off", 0)}
  assert done[("full", 0)]["device"] == "gpu:NVIDIA H100 80GB HBM3"
  assert done[("full", 0)]["date"] == "2026-12-13"
  assert done[("tw_off", 0)]["device"] == "gpu:NVIDIA H200" and done[("tw_off", 0)]["date"] == "2026-12-14"
  assert study.reusable_runs(prev, "sim_study", ["--config.num_steps=7"]) == {}  # another setup
  assert study.reusable_runs({}, "sim_study", []) == {}


def test_label_shares_on_the_real_bridge_shard(oxe_debug_dir, tmp_path):
  """study.label_shares reads the real shard through the training standardisation and counts
  the paper's labeller's "gripper" frames; wider windows label more of them."""
  from damvla_jax import config as cfg, weighting
  from damvla_jax.data import pipeline
  c = cfg.get_config("debug")
  c.unlock()
  c.data.update(name="bridge", data_dir=str(oxe_debug_dir), cache_dir=str(tmp_path))
  r = study.label_shares(c)
  (h,) = pipeline.open_datasets(c)
  assert r["episodes"] == h.ds.num_episodes and r["frames"] == int(np.sum(h.episode_lengths))
  n = sum(int(weighting.router_labels(weighting.trajectory_weights(
      h.spec.standardize(h.ds[i], "").actions[:, -1], 6.0, 2.0)).sum()) for i in range(h.ds.num_episodes))
  assert r["gripper_label_fraction"] == pytest.approx(n / r["frames"])
  assert 0.0 < r["gripper_label_fraction"] < 1.0 and r["episodes_with_a_close"] > 0
  c.weights.sigma_l = 20.0
  assert study.label_shares(c)["gripper_label_fraction"] >= r["gripper_label_fraction"]


def test_slow_suite_variant_only_slows_the_expert():
  fast, slow = study.variant_config("sim_study", [], "full", 0), study.variant_config("sim_study_slow", [], "full", 0)
  assert slow.data.mjx_expert_max_step == 0.015 and fast.data.mjx_expert_max_step == 0.0
  assert slow.data.mjx_max_steps > fast.data.mjx_max_steps and slow.data.data_dir != fast.data.data_dir
  diff = {k for k in slow.data.keys() if slow.data[k] != fast.data[k]}
  assert diff == {"data_dir", "mjx_expert_max_step", "mjx_max_steps", "mjx_dart_noise"}
  assert slow.model.to_dict() == fast.model.to_dict() and slow.optim.to_dict() == fast.optim.to_dict()
  assert slow.eval_max_steps > fast.eval_max_steps


def test_consecutive_seeds_train_together_up_to_the_replica_count():
  from damvla_jax.research import study
  assert study.seed_groups([0, 1, 2, 3], 4) == [[0, 1, 2, 3]]
  assert study.seed_groups([0, 1, 2, 3, 4], 2) == [[0, 1], [2, 3], [4]]
  assert study.seed_groups([0, 2, 3], 4) == [[0], [2, 3]]  # replica r is seed + r: gaps split
  assert study.seed_groups([0, 1], 1) == [[0], [1]]
  c = study.variant_config("sim", [], "dam_off", 2, replicas=2)
  assert (c.seed, c.replicas, c.ablation.dam) == (2, 2, False)
