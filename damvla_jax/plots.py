"""Dependency-free SVG plots of what the router does, for a browser or a notebook: the study's
held-out demonstrations and the rollouts evaluate records (router_trace: the weight the policy
gave the gripper head at each step against the phase the paper's labeller (SPEC §1.5) assigns
that step of the executed trajectory)."""

from __future__ import annotations

from typing import Sequence

import numpy as np

from damvla_jax import weighting


def router_trace(episode: int, router_weight, gripper, sigma_l: float = 6.0,
                 sigma_r: float = 2.0) -> dict:
  """One row of router_traces_svg from a rollout: the router weight per step and the phase
  labels of the executed gripper commands gripper [T] (1 open, 0 closed), labelled as the
  training data is (weighting.trajectory_weights -> router_labels)."""
  w = weighting.trajectory_weights(np.asarray(gripper) >= 0.5, sigma_l, sigma_r)
  weight = np.round(np.asarray(router_weight, np.float64), 4)
  return {"episode": int(episode), "router_weight": weight.tolist(),
          "label": weighting.router_labels(w).tolist(), "traj_weight": np.round(w, 4).tolist()}


def router_traces_svg(traces: Sequence[dict], title: str, width: int = 720, row_h: int = 120) -> str:
  """A small SVG: per episode, the router weight (blue line) over the gripper label (grey
  bars) and the trajectory weight w_t (orange line), against the step.

  traces: [{"episode": id, "router_weight": [T], "label": [T] 0/1, "traj_weight": [T]}]."""
  h = row_h * len(traces) + 30
  parts = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{h}" '
           f'font-family="sans-serif" font-size="11">',
           f'<text x="8" y="16" font-size="13">{title}</text>']
  for r, tr in enumerate(traces):
    y0, T = 30 + r * row_h, len(tr["label"])
    x = lambda t: 50 + (width - 70) * t / max(T - 1, 1)
    y = lambda v: y0 + (row_h - 25) * (1.0 - v)
    bw = (width - 70) / max(T, 1)
    parts.append(f'<text x="4" y="{y0 + 10}">ep {tr["episode"]}</text>')
    parts.append(f'<line x1="50" y1="{y(0.5):.1f}" x2="{width - 20}" y2="{y(0.5):.1f}" '
                 f'stroke="#999" stroke-dasharray="3,3"/>')
    for t, lab in enumerate(tr["label"]):
      if lab:
        parts.append(f'<rect x="{x(t) - bw / 2:.1f}" y="{y(1):.1f}" width="{bw:.1f}" '
                     f'height="{y(0) - y(1):.1f}" fill="#ddd"/>')
    for key, color in (("traj_weight", "#e08000"), ("router_weight", "#1f5fbf")):
      pts = " ".join(f"{x(t):.1f},{y(v):.1f}" for t, v in enumerate(tr[key]))
      parts.append(f'<polyline points="{pts}" fill="none" stroke="{color}" stroke-width="1.6"/>')
    parts.append(f'<text x="{width - 18}" y="{y(0) + 12:.1f}" text-anchor="end">step {T - 1}</text>')
  parts.append(f'<text x="50" y="{h - 4}">grey: gripper label (w_t &gt; 0.5); orange: w_t; '
               f'blue: router weight sigmoid(logit)</text></svg>')
  return "\n".join(parts)
