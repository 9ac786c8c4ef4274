"""The simulation study (docs/results.md): DAM-VLA against the single-head baseline and the
ablations on the MJX suite, with 95% confidence intervals.

  python -m damvla_jax.research.study --config=sim_study --workdir=runs/study --pretrain-vision \
      --variants=state,full,dam_off --seeds=0,1,2,3 --time-budget-s=540

Once per study: the demonstrations (the config's train split, DART noise; a clean held-out
"val" split) and, with --pretrain-vision, the towers pretrained on renders
(damvla_jax.research.vision_pretrain, WORKDIR/vision_init), which every image variant but
`scratch` starts from. Then for each seed, for each variant: `damvla_jax.train.train` (the real training
loop, same data, steps and seed across variants) -> `Policy.from_checkpoint` (the EMA params) ->
`damvla_jax.evaluate.evaluate` on the same initial poses for every run (--eval-seed), with the
adaptive ensemble and, for the first seed, without it -> the router's weight along the held-out
demonstrations, the executed action's imitation R^2 on held-out and training frames, and a
frozen read-out probe of the trained towers. `state` is the privileged-state policy
(damvla_jax.research.state_policy), the suite's ceiling.

Results are written atomically after every run; a rerun resumes (finished runs are reused when
the setup matches). With --time-budget-s a run's training stops in time to be evaluated later:
it is checkpointed, and the next call resumes it. Every run records its card, jax version and
date. Each image run's final checkpoint re-evaluates alone: `python -m damvla_jax.evaluate
--checkpoint=WORKDIR/<variant>_seed<k> --seed=<eval seed> --episodes=N --image-size=224`.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np

import jax

from damvla_jax import config as config_lib
from damvla_jax import fileio, plots

VARIANTS: dict[str, dict[str, Any]] = {
    "full": {},
    "dam_off": {"ablation.dam": False},   # one head, no router: the CogACT baseline
    "tw_off": {"ablation.tw": False},     # no trajectory-level weights
    "acw_off": {"ablation.acw": False},   # no chunk-level decay (gamma = 1)
    "dl_off": {"ablation.dl": False},     # the router reads the last layer (f_cog), not f_rea
    "scratch": {"init_from": ""},         # full DAM-VLA with towers trained from scratch
    "state": {},                          # the privileged-state policy (state_policy): the ceiling
}
EVAL_SEED = 2026   # default evaluation poses: the same for every variant and training seed
VAL_SEED = 7777    # held-out demonstrations for the router diagnostics
PROBE_SEED = 4242  # renders of the towers' read-out probe
TRAIN_REPORT_EPISODES = 32  # training episodes scored like the held-out ones (imitation_train)
MEAN_SAMPLES = 4  # diffusion samples averaged per frame for the *_mean imitation reports
# A run's imitation reports (one diffusion sample, and the mean of MEAN_SAMPLES; held-out and
# training frames) -> the summary key of their pooled arm R^2, in the table's column order.
IMITATION_R2 = {"imitation": "heldout_arm_r2", "imitation_train": "train_arm_r2",
                "imitation_mean": "heldout_arm_r2_mean", "imitation_train_mean": "train_arm_r2_mean"}


def variant_config(base_name: str, overrides: Sequence[str], variant: str, seed: int,
                   replicas: int = 1):
  """The config of `variant` at `seed`; with replicas > 1 the runs of seeds seed..seed+replicas-1
  trained side by side in one program (config.replicas)."""
  if variant not in VARIANTS:
    raise KeyError(f"unknown variant {variant!r}; known: {', '.join(VARIANTS)}")
  extra = [f"--config.{k}={v}" for k, v in VARIANTS[variant].items()] + [f"--config.seed={seed}"]
  if replicas > 1:
    extra.append(f"--config.replicas={replicas}")
  return config_lib.load_config(base_name, list(overrides) + extra)


def seed_groups(seeds: Sequence[int], replicas: int) -> list[list[int]]:
  """The seeds in groups trained together: runs of up to `replicas` consecutive seeds."""
  groups: list[list[int]] = []
  for s in seeds:
    if groups and len(groups[-1]) < replicas and s == groups[-1][-1] + 1:
      groups[-1].append(s)
    else:
      groups.append([s])
  return groups


# ----------------------------------------------------------------------------------------
# Held-out demonstrations and the router diagnostics.
# ----------------------------------------------------------------------------------------
def study_setup(base_name: str, overrides: Sequence[str]) -> dict[str, Any]:
  """The resolved config every run of a study shares (the variants' and seeds' switches
  reset), as stored in its results file: a rerun reuses runs only when this matches."""
  c = variant_config(base_name, overrides, "full", 0).to_dict()
  return json.loads(json.dumps(c, sort_keys=True, default=str))


def _setup_matches(prev: Any, cur: Any, default: Any) -> bool:
  """prev == cur, except that a key prev lacks (a config field added since) matches when cur
  holds the config's default for it (an added field defaults to the old behaviour)."""
  if isinstance(prev, dict) and isinstance(cur, dict):
    default = default if isinstance(default, dict) else {}
    if set(prev) - set(cur):
      return False  # a field was removed or renamed: not the same code
    return all(_setup_matches(prev[k], cur[k], default.get(k)) if k in prev else cur[k] == default.get(k)
               for k in cur)
  return prev == cur


def same_setup(prev: dict, base_name: str, overrides: Sequence[str]) -> bool:
  """Whether a results file's runs were made with this config. Files that store their resolved
  setup are compared by it (fields added to the code since match at their defaults); older ones
  by config name and the exact override list (a default may have changed since, so an
  equivalent but differently spelled command does not match)."""
  if "setup" in prev:
    return _setup_matches(prev["setup"], study_setup(base_name, overrides), study_setup(base_name, []))
  return prev.get("config") == base_name and list(prev.get("overrides", [])) == list(overrides)


PROVENANCE = ("device", "jax", "date")  # stored per run: a resumed study mixes calls and cards


def reusable_runs(prev: dict, base_name: str, overrides: Sequence[str]) -> dict[tuple[str, int], dict]:
  """A results file's finished runs, keyed by (variant, seed), if they used this config (else
  none). Runs from files that stored the device, jax version and date only once, for the whole
  file, inherit those values, so a study resumed on another card keeps each run's own."""
  if not prev or not same_setup(prev, base_name, overrides):
    return {}
  return {(r["variant"], r["seed"]): {**{k: prev.get(k) for k in PROVENANCE}, **r}
          for r in prev.get("runs", []) if "eval" in r}


def ensure_val_split(config, episodes_per_task: int) -> None:
  """Adds a "val" split of clean scripted episodes (another seed, no DART noise) to the
  embedded dataset."""
  from damvla_jax.sim import demos
  d = config.data
  demos.ensure_dataset(d.data_dir, episodes_per_task, d.mjx_image_size, split="val",
                       batch_size=d.mjx_record_batch or None, noise=0.0, seed=VAL_SEED,
                       max_steps=int(d.mjx_max_steps),
                       expert_max_step=float(d.mjx_expert_max_step) or None)


def split_frames(config, tokenizer, split: str, episodes: int | None = None
                 ) -> tuple[dict[str, np.ndarray], np.ndarray]:
  """Frames of one split through the training transform (router labels, weights, tokens,
  images) and the episode index of each frame: every episode, or `episodes` of them spread
  evenly over the split (the splits are recorded task by task)."""
  from damvla_jax.data import pipeline
  (h,) = pipeline.open_datasets(config, split)
  n = h.ds.num_episodes
  chosen = range(n) if episodes is None or episodes >= n else np.linspace(0, n - 1, episodes).astype(int)
  ep = h.step_index()[:, 0]
  return pipeline.load_frames(h, tokenizer, config, chosen), ep[np.isin(ep, chosen)]


def val_frames(config, tokenizer) -> tuple[dict[str, np.ndarray], np.ndarray]:
  """Every frame of the held-out "val" split (split_frames)."""
  return split_frames(config, tokenizer, "val")


def padded_batches(frames: dict[str, np.ndarray], batch: int = 256):
  """Yields (images, tokens, token_mask, m): consecutive frames in fixed-size batches (the
  last padded by repeating its final frame, so every call has one shape: one compile), m =
  how many rows are real."""
  n = len(frames["image"])
  for s in range(0, n, batch):
    sl = [frames[k][s:s + batch] for k in ("image", "tokens", "token_mask")]
    m = len(sl[0])
    yield (*(np.concatenate([v, np.repeat(v[-1:], batch - m, 0)]) for v in sl), m)


def router_weights(policy, frames: dict[str, np.ndarray], batch: int = 256) -> np.ndarray:
  """sigmoid(router logit) of the trained model on each frame (Policy.router_weight)."""
  return np.concatenate([np.asarray(policy.router_weight(img, tok, mask))[:m]
                         for img, tok, mask, m in padded_batches(frames, batch)])


def router_report(w: np.ndarray, frames: dict[str, np.ndarray], episode: np.ndarray,
                  traces: int = 4) -> dict[str, Any]:
  """Router accuracy against the labels (overall, on gripper / arm frames, near flips) and a
  few per-episode traces (router weight, label, trajectory weight)."""
  y = frames["router_label"].astype(np.int32)
  pred = (w >= 0.5).astype(np.int32)
  tw = frames["traj_weight"]
  tw = tw[:, 0] if tw.ndim > 1 else tw  # the chunk's weights: entry 0 is this step's w_t
  grip = y == 1
  out = {"frames": int(len(y)), "gripper_label_fraction": float(grip.mean()),
         "accuracy": float((pred == y).mean()),
         "accuracy_gripper_frames": float((pred[grip] == 1).mean()) if grip.any() else None,
         "accuracy_arm_frames": float((pred[~grip] == 0).mean()) if (~grip).any() else None,
         "mean_weight_gripper_frames": float(w[grip].mean()) if grip.any() else None,
         "mean_weight_arm_frames": float(w[~grip].mean()) if (~grip).any() else None,
         "traces": []}
  for e in np.unique(episode)[:traces]:
    sel = episode == e
    out["traces"].append({"episode": int(e), "router_weight": np.round(w[sel], 4).tolist(),
                          "label": y[sel].tolist(),
                          "traj_weight": np.round(tw[sel], 4).tolist()})
  return out


def predict_chunks(policy, frames: dict[str, np.ndarray], batch: int = 256) -> dict[str, np.ndarray]:
  """The trained policy's full inference (VLM, router, routed head's DDIM with CFG) on each
  frame: normalized_actions [N, H, A], head [N]."""
  outs = [(policy.act_tokens(img, tok, mask), m) for img, tok, mask, m in padded_batches(frames, batch)]
  return {k: np.concatenate([o[k][:m] for o, m in outs]) for k in ("normalized_actions", "head")}


def sample_predictions(policy, frames: dict[str, np.ndarray], samples: int, batch: int = 256
                       ) -> tuple[np.ndarray, np.ndarray]:
  """`samples` independent inference passes over `frames` (fresh diffusion noise each; the
  VLM and router are deterministic): (the first pass's chunks, their mean) [N, H, A]."""
  preds = [predict_chunks(policy, frames, batch)["normalized_actions"] for _ in range(max(1, samples))]
  return preds[0], np.mean(preds, axis=0)


def action_report(pred: np.ndarray, frames: dict[str, np.ndarray], scale: np.ndarray) -> dict[str, Any]:
  """Offline imitation quality on held-out demonstrations: the predicted chunk `pred`
  [N, H, A] (normalised, as sampled at inference) against the labels frames["actions"].
  `scale` [A-1]: action units per normalised unit of each arm dim ((q99 - q01) / 2).

  arm_r2_step0: 1 - SSE / SST of the arm dims of the action executed now (per dim and pooled);
  translation_r2_step0: the same pooled over x, y, z alone (roll and pitch labels are small IK
  corrections the image cannot show);
  translation_err_mm_step0: median / mean |dxyz| error of that action; gripper_acc_step0:
  the binarised gripper against the label; *_on_{arm,gripper}_frames: the same split by the
  router label. A low R^2 means the policy does not imitate (under-fitting or poor
  generalisation); a high one with low closed-loop success points at compounding errors."""
  y = np.asarray(frames["actions"], np.float32)
  p = np.asarray(pred, np.float32)
  a_arm = y.shape[-1] - 1
  lab = np.asarray(frames["router_label"]).astype(bool)

  def r2(sel):
    yy, pp = y[sel, 0, :a_arm], p[sel, 0, :a_arm]
    sse = ((pp - yy) ** 2).sum(0)
    sst = ((yy - yy.mean(0)) ** 2).sum(0)
    return 1.0 - sse / np.maximum(sst, 1e-12), 1.0 - sse.sum() / max(sst.sum(), 1e-12)

  per_dim, pooled = r2(slice(None))
  y0, p0 = y[:, 0, :3], p[:, 0, :3]
  translation_r2 = 1.0 - ((p0 - y0) ** 2).sum() / max(((y0 - y0.mean(0)) ** 2).sum(), 1e-12)
  dxyz = (p[:, 0, :3] - y[:, 0, :3]) * np.asarray(scale, np.float32)[:3]
  err_mm = 1000.0 * np.linalg.norm(dxyz, axis=-1)
  grip_ok = (p[:, 0, a_arm] >= 0.5) == (y[:, 0, a_arm] >= 0.5)
  out = {"frames": int(len(y)), "arm_r2_step0": float(pooled),
         "translation_r2_step0": float(translation_r2),
         "arm_r2_step0_per_dim": [float(v) for v in per_dim],
         "arm_rmse_chunk": float(np.sqrt(((p[..., :a_arm] - y[..., :a_arm]) ** 2).mean())),
         "translation_err_mm_step0": {"median": float(np.median(err_mm)), "mean": float(err_mm.mean())},
         "gripper_acc_step0": float(grip_ok.mean())}
  for name, sel in (("arm", ~lab), ("gripper", lab)):
    if sel.sum() > 1:
      out[f"arm_r2_step0_on_{name}_frames"] = float(r2(sel)[1])
      out[f"gripper_acc_step0_on_{name}_frames"] = float(grip_ok[sel].mean())
  return out


def label_shares(config, split: str | None = None) -> dict[str, Any]:
  """How the paper's trajectory labeller (SPEC §1.5: sigma_l, sigma_r around the gripper
  flips, w_hat = w_t > 0.5) splits a dataset's frames: the share labelled "gripper" (the
  manipulation head's), episode lengths and the step of the first close. The same standardised
  trajectories as training (`transforms` specs), for any dataset the config names."""
  from damvla_jax import weighting
  from damvla_jax.data import pipeline
  handles = pipeline.open_datasets(config, split)
  lengths, labelled, first_close = [], [], []
  for h in handles:
    for i in range(h.ds.num_episodes):
      traj = h.spec.standardize(h.ds[i], h.ds.where(i))
      g = traj.actions[:, -1]
      w = weighting.trajectory_weights(g, config.weights.sigma_l, config.weights.sigma_r)
      lengths.append(len(g))
      labelled.append(int(weighting.router_labels(w).sum()))
      closes = np.nonzero((g[1:] < 0.5) & (g[:-1] >= 0.5))[0]
      if len(closes):
        first_close.append(int(closes[0]) + 1)
  lengths = np.asarray(lengths)
  return {"episodes": int(len(lengths)), "frames": int(lengths.sum()),
          "gripper_label_fraction": float(np.sum(labelled) / max(lengths.sum(), 1)),
          "episode_length": {"median": float(np.median(lengths)), "mean": float(lengths.mean()),
                             "min": int(lengths.min()), "max": int(lengths.max())},
          "first_close_step_median": float(np.median(first_close)) if first_close else None,
          "episodes_with_a_close": int(len(first_close)),
          "sigma_l": float(config.weights.sigma_l), "sigma_r": float(config.weights.sigma_r)}


# ----------------------------------------------------------------------------------------
# Summary: means with 95% confidence intervals, and paired differences to full DAM-VLA.
# ----------------------------------------------------------------------------------------
def t_interval(values: Sequence[float]) -> dict[str, Any]:
  """Mean and 95% t-interval half-width over independent values (seeds); half_width None
  below two values."""
  from scipy import stats
  a = np.asarray(values, np.float64)
  out = {"mean": float(a.mean()), "n": int(len(a)), "values": a.tolist(), "half_width": None,
         "std": float(a.std(ddof=1)) if len(a) > 1 else 0.0}
  if len(a) > 1:
    out["half_width"] = float(stats.t.ppf(0.975, len(a) - 1) * a.std(ddof=1) / np.sqrt(len(a)))
  return out


def episode_interval(success: np.ndarray) -> dict[str, Any]:
  """Mean and 95% normal-approximation half-width over episodes (0/1 outcomes, or per-episode
  differences of paired outcomes): the evaluation's sampling error alone, training seed fixed."""
  a = np.asarray(success, np.float64)
  hw = 1.959964 * a.std(ddof=1) / np.sqrt(len(a)) if len(a) > 1 else None
  return {"mean": float(a.mean()), "n": int(len(a)), "half_width": None if hw is None else float(hw)}


def _successes(run: dict) -> np.ndarray | None:
  ep = run.get("eval", {}).get("episodes")
  return None if not ep else np.asarray(ep["success"], np.float64)


def paired_difference(runs: Sequence[dict], variant: str, reference: str = "full") -> dict | None:
  """`variant` minus `reference`, paired by seed (and by episode: the same initial poses):
  the t-interval over the per-seed differences of average success, and the normal interval
  over every (seed, episode) pair. None without a shared seed."""
  ref = {r["seed"]: r for r in runs if r["variant"] == reference and "eval" in r}
  var = {r["seed"]: r for r in runs if r["variant"] == variant and "eval" in r}
  seeds = sorted(set(ref) & set(var))
  if not seeds:
    return None
  out = {"seeds": seeds, "by_seed": t_interval([var[s]["eval"]["average"] - ref[s]["eval"]["average"]
                                                for s in seeds])}
  pairs = [(_successes(var[s]), _successes(ref[s])) for s in seeds]
  if all(a is not None and b is not None and len(a) == len(b) for a, b in pairs):
    out["by_episode"] = episode_interval(np.concatenate([a - b for a, b in pairs]))
  return out


def summarize(runs: Sequence[dict]) -> dict[str, Any]:
  """Per variant: the average success and each task's, as t_interval over seeds (plus the
  spread), the episode-level interval of the pooled episodes, the difference to full DAM-VLA
  (paired_difference), failure rates, router accuracy and imitation R^2."""
  out: dict[str, Any] = {}
  for v in dict.fromkeys(r["variant"] for r in runs):
    rs = [r for r in runs if r["variant"] == v and "eval" in r]
    if not rs:
      continue
    avg = np.asarray([r["eval"]["average"] for r in rs])
    tasks = {t: np.asarray([r["eval"]["tasks"][t]["success"] for r in rs])
             for t in rs[0]["eval"]["tasks"]}
    stat = lambda a: dict(t_interval(a), half_range=float((a.max() - a.min()) / 2))
    out[v] = {"seeds": [r["seed"] for r in rs], "average": stat(avg),
              "tasks": {t: stat(a) for t, a in tasks.items()},
              "devices": sorted({r["device"] for r in rs if r.get("device")})}
    succ = [_successes(r) for r in rs]
    if all(x is not None for x in succ):
      out[v]["average_by_episode"] = episode_interval(np.concatenate(succ))
    for rate in ("grasped", "closed_on_nothing", "dropped"):
      vals = [np.mean([t[rate] for t in r["eval"]["tasks"].values()]) for r in rs
              if all(rate in t for t in r["eval"]["tasks"].values())]
      if vals:
        out[v][rate] = stat(np.asarray(vals))
    if v != "full":
      diff = paired_difference(runs, v)
      if diff:
        out[v]["minus_full"] = diff
    acc = [r["router"]["accuracy"] for r in rs if r.get("router")]
    if acc:
      out[v]["router_accuracy"] = stat(np.asarray(acc))
    for key, name in IMITATION_R2.items():
      r2 = [r[key]["arm_r2_step0"] for r in rs if r.get(key)]
      if r2:
        out[v][name] = stat(np.asarray(r2))
      tr2 = [r[key]["translation_r2_step0"] for r in rs if r.get(key, {}).get("translation_r2_step0") is not None]
      if tr2:
        out[v][name.replace("arm_r2", "translation_r2")] = stat(np.asarray(tr2))
  return out


def _pct(s: dict | None) -> str:
  if not s:
    return "—"
  hw = s.get("half_width")
  return f"{100 * s['mean']:.1f}" + (f" ± {100 * hw:.1f}" if hw is not None else "")


def markdown_table(summary: dict[str, Any]) -> str:
  """Success (mean ± 95% CI over seeds; with one seed, the episode-level CI in brackets), the
  paired difference to full DAM-VLA, failure rates, router accuracy and imitation R^2."""
  if not summary:
    return "(no finished runs)"
  tasks = list(next(iter(summary.values()))["tasks"])
  lines = ["| variant | seeds | " + " | ".join(tasks)
           + " | average | minus full (by seed; by episode) | grasped | closed on nothing | dropped"
           " | router acc. | held-out arm R² | held-out translation R² | train translation R² |",
           "|---" * (len(tasks) + 11) + "|"]
  for v, s in summary.items():
    avg = f"**{_pct(s['average'])}**"
    if s["average"].get("half_width") is None and s.get("average_by_episode"):
      avg += f" ({_pct(s['average_by_episode'])})"
    d = s.get("minus_full")
    diff = "—" if not d else (_pct(d["by_seed"]) + ("; " + _pct(d["by_episode"]) if d.get("by_episode") else ""))
    r2 = lambda k: f"{s[k]['mean']:.3f}" if k in s else "—"
    lines.append(f"| {v} | {len(s['seeds'])} | " + " | ".join(_pct(s["tasks"][t]) for t in tasks)
                 + f" | {avg} | {diff} | {_pct(s.get('grasped'))} | {_pct(s.get('closed_on_nothing'))}"
                 f" | {_pct(s.get('dropped'))} | {_pct(s.get('router_accuracy'))} | {r2('heldout_arm_r2')}"
                 f" | {r2('heldout_translation_r2')} | {r2('train_translation_r2')} |")
  return "\n".join(lines)


# ----------------------------------------------------------------------------------------
# The study.
# ----------------------------------------------------------------------------------------
PROBE_FRAMES = (4096, 1024)  # renders (fit, test) for the towers' frozen read-out of every run


def _probe_set(config) -> tuple[dict, dict]:
  from damvla_jax.research import vision_pretrain
  n_fit, n_test = PROBE_FRAMES
  s = config.model.image_size
  return (vision_pretrain.render_scenes(n_fit, s, seed=PROBE_SEED),
          vision_pretrain.render_scenes(n_test, s, seed=PROBE_SEED + 1))


def ensure_vision_init(config, directory: Path, *, frames: int, steps: int, log) -> dict:
  """The pretrained towers (damvla_jax.research.vision_pretrain) in `directory`, made there first if
  missing; returns their report."""
  from damvla_jax.research import vision_pretrain
  report_file = directory / "report.json"
  if report_file.exists():
    return json.loads(report_file.read_text())
  t0 = time.time()
  s = config.model.image_size
  train = vision_pretrain.render_scenes(frames, s, seed=0, verbose=True)
  test = vision_pretrain.render_scenes(2048, s, seed=10_000)
  t_render = time.time() - t0
  towers, report = vision_pretrain.pretrain(config, train, test, steps=steps, batch=256, lr=1e-3)
  report.update(render_seconds=t_render, device=jax.devices()[0].device_kind, jax=jax.__version__,
                date=time.strftime("%Y-%m-%d"))
  vision_pretrain.save_towers(towers, str(directory), config, report)
  fileio.atomic_write_json(report_file, report, indent=1)
  log(f"vision towers pretrained in {time.time() - t0:.0f}s (render {t_render:.0f}s): "
      f"dino read-out object xy R2 {report['readout_dino']['group/object_xy']:.3f}, "
      f"{report['readout_dino']['object_xy_mm']:.1f} mm")
  return report


def run_state_variant(config, seed: int, episodes: int, eval_seed: int, batch: int | None) -> dict:
  """The privileged-state policy (damvla_jax.research.state_policy) trained on the same
  demonstrations and evaluated on the same poses, with the ensemble and without it."""
  from damvla_jax import evaluate as eval_lib
  from damvla_jax.research import state_policy
  t0 = time.time()
  run = state_policy.train_state_policy(config, seed=seed)
  t_train = time.time() - t0
  ev = eval_lib.evaluate(run.sim_policy(), "all", episodes, eval_seed, config.model.image_size,
                         config.eval_max_steps, batch_size=batch, render_images=False)
  plain = eval_lib.evaluate(run.sim_policy(ensemble_horizon=None), "all", episodes, eval_seed,
                            config.model.image_size, config.eval_max_steps, batch_size=batch,
                            render_images=False)
  return {"train": run.report, "eval": ev, "eval_no_ensemble": plain,
          "seconds": {"train": t_train, "total": time.time() - t0}}


def run_study(base_name: str, overrides: Sequence[str], *, variants: Sequence[str],
              seeds: Sequence[int], workdir: str, out: str, episodes: int | None = None,
              val_episodes: int = 8, time_budget_s: float | None = None,
              eval_reserve_s: float = 150.0, no_ensemble_eval: bool = True,
              pretrain_vision: bool = False, pretrain_frames: int = 32768,
              pretrain_steps: int = 4000, eval_seed: int = EVAL_SEED,
              eval_unfinished: bool = False, replicas: int = 1) -> dict[str, Any]:
  from damvla_jax import evaluate as eval_lib
  from damvla_jax.inference import policy as policy_lib
  from damvla_jax import train as train_lib
  from damvla_jax.research import vision_pretrain

  t_start = time.time()
  deadline = None if time_budget_s is None else t_start + time_budget_s
  root = Path(os.path.abspath(os.path.expanduser(workdir)))
  out_path = Path(out)
  jax.config.update("jax_compilation_cache_dir", str(root / "jax_cache"))
  jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
  dev = jax.devices()[0]
  vision_dir = root / "vision_init"
  if pretrain_vision:
    overrides = list(overrides) + [f"--config.init_from={vision_dir}"]
  base = variant_config(base_name, overrides, "full", seeds[0])
  episodes = int(episodes or base.eval_episodes)
  eval_batch = int(base.data.mjx_record_batch or 0) or None
  results: dict[str, Any] = {
      "config": base_name, "overrides": list(overrides), "variants": list(variants),
      "seeds": list(seeds), "episodes_per_task": episodes, "max_steps": int(base.eval_max_steps),
      "eval_seed": int(eval_seed),
      "device": f"{dev.platform}:{getattr(dev, 'device_kind', '')}", "jax": jax.__version__,
      "date": time.strftime("%Y-%m-%d"), "runs": [], "skipped": [], "unfinished": [], "timing": {}}
  results["setup"] = study_setup(base_name, overrides)
  prev = json.loads(out_path.read_text()) if out_path.exists() else {}
  log = lambda msg: print(f"[study {time.time() - t_start:6.1f}s] {msg}", file=sys.stderr, flush=True)
  same = bool(prev) and same_setup(prev, base_name, overrides) and (
      prev.get("eval_seed", EVAL_SEED) == eval_seed and prev.get("episodes_per_task") == episodes)
  done = reusable_runs(prev, base_name, overrides) if same else {}
  if prev and not same:
    log(f"{out_path}: its runs used another config, overrides, evaluation seed or episode count; "
        f"they are not reused (theirs: {prev.get('config')} {prev.get('overrides')})")
  for k in ("vision_pretrain", "probe_reference"):
    if same and k in prev:
      results[k] = prev[k]

  def save():
    results["summary"] = summarize(results["runs"])
    results["timing"]["elapsed_s"] = time.time() - t_start
    fileio.atomic_write_json(out_path, results, indent=1, default=float)

  # The demonstrations (train split, as train.py would record them) and the held-out split.
  from damvla_jax.sim import demos
  t1 = time.time()
  demos.ensure_for_config(base.data)
  results["timing"]["record_train_s"] = time.time() - t1
  t1 = time.time()
  ensure_val_split(base, val_episodes)
  results["timing"]["record_val_s"] = time.time() - t1
  log(f"data ready: {results['timing']}")
  if pretrain_vision:
    results["vision_pretrain"] = ensure_vision_init(base, vision_dir, frames=pretrain_frames,
                                                    steps=pretrain_steps, log=log)
  probe_set = None
  val = None  # the held-out frames, loaded at the first run (the same for every run)
  train_frames = None  # as many training episodes, for the same report on fitted data
  def evaluate_run(v: str, seed: int, config, run_dir: Path, replica: int, last: dict,
                   t_train: float, prov: dict) -> dict:
    """Success, router, imitation and tower reports of one trained run (one replica)."""
    nonlocal val, train_frames, probe_set
    t0 = time.time()
    policy = policy_lib.Policy.from_checkpoint(str(run_dir), replica=replica)
    eval_times: dict[str, float] = {}
    ev = eval_lib.evaluate(policy, "all", episodes, eval_seed, config.model.image_size,
                           config.eval_max_steps, batch_size=eval_batch, timings=eval_times)
    t_eval = time.time() - t0
    train_row = dict(last, loss=last.get(f"loss_r{replica}", last.get("loss")))
    run = {"variant": v, "seed": seed, **prov, "train": train_row, "eval": ev,
           "seconds": {"train": t_train, "eval": t_eval, "eval_breakdown": eval_times}}
    if config.replicas > 1:
      run["trained_with"] = {"replicas": int(config.replicas), "replica": replica,
                             "workdir": run_dir.name}
    if seed == seeds[0] and no_ensemble_eval:  # execute chunk[0], re-plan every step
      run["eval_no_ensemble"] = eval_lib.evaluate(
          policy_lib.make_sim_policy(policy, ensemble_horizon=None), "all", episodes, eval_seed,
          config.model.image_size, config.eval_max_steps, batch_size=eval_batch)
    if val is None:
      val = val_frames(config, policy.tokenizer)
    if config.ablation.dam:
      run["router"] = router_report(router_weights(policy, val[0]), *val)
    n_arm = config.model.action_dim - 1
    scale = np.where(np.asarray(policy.identity), 1.0,
                     0.5 * (np.asarray(policy.q99) - np.asarray(policy.q01))[:n_arm])
    # Held-out and training demonstrations: generalising against fitting. The executed action
    # is one diffusion sample; the mean of MEAN_SAMPLES samples estimates the policy's
    # conditional mean, so the gap between those two reports is sampling noise.
    if train_frames is None:
      train_frames = split_frames(config, policy.tokenizer, config.data.split, TRAIN_REPORT_EPISODES)[0]
    for name, frames in (("imitation", val[0]), ("imitation_train", train_frames)):
      one, mean = sample_predictions(policy, frames, MEAN_SAMPLES)
      run[name] = action_report(one, frames, scale)
      run[name + "_mean"] = dict(action_report(mean, frames, scale), samples=MEAN_SAMPLES)
    # What the trained towers read (frozen features, ridge read-out on renders).
    if probe_set is None:
      probe_set = _probe_set(config)
    from damvla_jax import checkpoints as ckpt_lib
    trained = ckpt_lib.load_inference_params(str(run_dir), replica=replica)["vision"]
    run["tower_probe"] = vision_pretrain.probe(config, trained, *probe_set)
    if "probe_reference" not in results:
      from damvla_jax.model import damvla
      import flax.linen as nn
      rand = nn.meta.unbox(jax.jit(lambda r: damvla.build_model(config).init(
          r, *damvla.init_inputs(config, 1)))(jax.random.key(seed))["params"])
      results["probe_reference"] = {"random_init": vision_pretrain.probe(config, rand["vision"], *probe_set)}
      if pretrain_vision:
        towers = vision_pretrain.load_towers(str(vision_dir))
        results["probe_reference"]["pretrained"] = vision_pretrain.probe(config, towers, *probe_set)
    run["seconds"]["total"] = t_train + time.time() - t0
    per_task = ", ".join(f"{k} {r['success']:.2f}" for k, r in ev["tasks"].items())
    log(f"{v} seed {seed}: success {ev['average']:.3f} ({per_task}); "
        f"no ensemble {run.get('eval_no_ensemble', {}).get('average', float('nan')):.3f}; "
        f"router acc {run.get('router', {}).get('accuracy', float('nan')):.3f}; "
        f"arm R2 held-out {run['imitation']['arm_r2_step0']:.3f} "
        f"(mean of {MEAN_SAMPLES}: {run['imitation_mean']['arm_r2_step0']:.3f}) / "
        f"train {run['imitation_train']['arm_r2_step0']:.3f}; translation R2 held-out "
        f"{run['imitation']['translation_r2_step0']:.3f}; tower probe object xy "
        f"{run['tower_probe']['group/object_xy']:.3f}; train {t_train:.0f}s eval {t_eval:.0f}s")
    return run

  # The headline comparison first (the first two variants, every seed), then the rest, so a
  # cut-off study still has seeds for DAM-VLA against the baseline. Consecutive seeds of a
  # learned variant train together, up to `replicas` in one program.
  groups = seed_groups(seeds, replicas)
  split = lambda v, g: [[x] for x in g] if v == "state" else [g]  # the state policy: one by one
  jobs = ([(v, g) for group in groups for v in variants[:2] for g in split(v, group)] +
          [(v, g) for group in groups for v in variants[2:] for g in split(v, group)])
  for v, group in jobs:
    if all((v, s) in done for s in group):
      results["runs"].extend(done[(v, s)] for s in group)
      continue
    if deadline is not None and time.time() + eval_reserve_s > deadline:
      log(f"skipping {v} seeds {group}: out of time (budget {time_budget_s:.0f}s)")
      results["skipped"].extend({"variant": v, "seed": s} for s in group)
      continue
    t0 = time.time()
    seed = group[0]
    config = variant_config(base_name, overrides, v, seed, replicas=len(group))
    prov = {k: results[k] for k in PROVENANCE}
    if v == "state":
      log(f"state policy seed {seed}")
      run = {"variant": v, "seed": seed, **prov,
             **run_state_variant(config, seed, episodes, eval_seed, eval_batch)}
      results["runs"].append(run)
      save()
      log(f"state seed {seed}: success {run['eval']['average']:.3f} "
          f"(no ensemble {run['eval_no_ensemble']['average']:.3f})")
      continue
    run_dir = root / (f"{v}_seed{seed}" if len(group) == 1 else f"{v}_seeds{group[0]}-{group[-1]}")
    log(f"train {v} seed{'s' if len(group) > 1 else ''} {','.join(map(str, group))} -> {run_dir}")
    stop_at = None if deadline is None else deadline - eval_reserve_s
    last = train_lib.train(config, str(run_dir), stop_at=stop_at)
    t_train = time.time() - t0
    if not last.get("finished", True):
      log(f"{v} seeds {group}: stopped at step {last['step']} of {config.num_steps} (time "
          "budget); the next call resumes it")
      entry = {"variant": v, "seed": seed, "seeds": list(group), "step": last["step"], **prov,
               "train": last}
      if eval_unfinished:  # where it stands (first replica, with the ensemble only); not summarised
        policy = policy_lib.Policy.from_checkpoint(str(run_dir), replica=0)
        entry["eval"] = eval_lib.evaluate(policy, "all", episodes, eval_seed, config.model.image_size,
                                          config.eval_max_steps, batch_size=eval_batch)
        log(f"{v} seed {seed} at step {last['step']}: success {entry['eval']['average']:.3f}")
      results["unfinished"].append(entry)
      save()
      break
    if "loss" not in last:  # a finished workdir: nothing trained now; report its last logged step
      from damvla_jax import logging_utils
      rows = [r for r in logging_utils.read_metrics(str(run_dir)) if "loss" in r]
      last = rows[-1] if rows else {}
    for r, s in enumerate(group):
      if (v, s) in done:
        results["runs"].append(done[(v, s)])
        continue
      results["runs"].append(evaluate_run(v, s, config, run_dir, r, last, t_train, prov))
      save()
  save()
  plain = [dict(r, eval=r["eval_no_ensemble"]) for r in results["runs"] if "eval_no_ensemble" in r]
  if plain:
    results["summary_no_ensemble"] = summarize(plain)
  fileio.atomic_write_json(out_path, results, indent=1, default=float)
  table = markdown_table(results["summary"])
  if plain:
    table += ("\n\nWithout the action ensemble (chunk[0] executed, a new chunk every step; "
              "first seed only):\n\n" + markdown_table(results["summary_no_ensemble"]))
  out_path.with_suffix(".md").write_text(table + "\n")
  full = [r for r in results["runs"] if r["variant"] == "full" and r.get("router")]
  if full:
    out_path.with_name(out_path.stem + "_router.svg").write_text(
        plots.router_traces_svg(full[0]["router"]["traces"], f"router weight along held-out demonstrations "
                   f"(full, seed {full[0]['seed']})"))
  print(table)
  return results


def main(argv: Sequence[str] | None = None) -> dict:
  name, overrides, rest = config_lib.split_argv(sys.argv[1:] if argv is None else argv)
  p = argparse.ArgumentParser(prog="python -m damvla_jax.research.study", description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  config_lib.add_config_argument(p, required=False)
  p.add_argument("--workdir", required=True, help="one training workdir per run, the JAX cache")
  p.add_argument("--out", default=None, help="results JSON (default WORKDIR/results.json); "
                 "a .md table and a _router.svg plot are written next to it")
  p.add_argument("--variants", default="full,dam_off,tw_off,acw_off,dl_off",
                 help=f"comma list of {', '.join(VARIANTS)}")
  p.add_argument("--seeds", default="0,1")
  p.add_argument("--episodes", type=int, default=None, help="per task (default config.eval_episodes)")
  p.add_argument("--val-episodes", "--val_episodes", type=int, default=8,
                 help="held-out demonstrations per task for the router diagnostics")
  p.add_argument("--time-budget-s", "--time_budget_s", type=float, default=None,
                 help="start no run that would end past this many seconds")
  p.add_argument("--eval-reserve-s", "--eval_reserve_s", type=float, default=150.0,
                 help="with --time-budget-s: a run's training stops (checkpointed, resumed by the "
                      "next call) this long before the budget ends, to leave time to evaluate it")
  p.add_argument("--skip-no-ensemble-eval", action="store_true",
                 help="evaluate the first seed's runs with the ensemble only")
  p.add_argument("--eval-seed", "--eval_seed", type=int, default=EVAL_SEED,
                 help="seed of the evaluation poses (the same for every run of a study)")
  p.add_argument("--pretrain-vision", action="store_true",
                 help="pretrain the towers on renders first (WORKDIR/vision_init, made once) and "
                      "start every variant but 'scratch' from them (--config.init_from)")
  p.add_argument("--eval-unfinished", action="store_true",
                 help="evaluate a run the time budget stopped (recorded under 'unfinished')")
  p.add_argument("--replicas", type=int, default=1,
                 help="train up to this many consecutive seeds of a variant side by side in one "
                      "program (config.replicas); each is evaluated as its own run")
  p.add_argument("--pretrain-frames", type=int, default=32768)
  p.add_argument("--pretrain-steps", type=int, default=4000)
  a = p.parse_args(rest)
  # checked first
  config_lib.load_config_for_cli("damvla_jax.research.study", name or "sim_study", overrides)
  variants = [v for v in a.variants.split(",") if v]
  for v in variants:
    if v not in VARIANTS:
      p.error(f"--variants: unknown variant {v!r}; known: {', '.join(VARIANTS)}")
  res = run_study(name or "sim_study", overrides, variants=variants,
                  seeds=[int(s) for s in a.seeds.split(",") if s], workdir=a.workdir,
                  out=a.out or os.path.join(a.workdir, "results.json"), episodes=a.episodes,
                  val_episodes=a.val_episodes, time_budget_s=a.time_budget_s,
                  eval_reserve_s=a.eval_reserve_s, no_ensemble_eval=not a.skip_no_ensemble_eval,
                  pretrain_vision=a.pretrain_vision, pretrain_frames=a.pretrain_frames,
                  pretrain_steps=a.pretrain_steps, eval_seed=a.eval_seed,
                  eval_unfinished=a.eval_unfinished, replicas=a.replicas)
  return res


if __name__ == "__main__":
  main()
