"""Training logs: a tqdm bar (steps/s, ETA), TensorBoard events (tensorboardX, no TF) and
WORKDIR/metrics.jsonl with one JSON object per logged step. Only process 0 writes.

metrics.jsonl rows: {"step", "loss", "loss_move", "loss_mani", "loss_class", "router_acc",
"grad_norm", "lr", "samples_per_sec", ...}; validation rows carry "eval/..." keys.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from typing import Mapping

import tqdm


def _clean(v):
  v = float(v)
  return v if math.isfinite(v) else str(v)  # JSON has no NaN/Inf


class MetricsLogger:
  """Writes metrics of process 0; a no-op elsewhere. `start_step` = the step resumed from."""

  def __init__(self, workdir: str, *, num_steps: int, start_step: int, enabled: bool = True):
    self.enabled = enabled
    self.path = os.path.join(workdir, "metrics.jsonl")
    self.writer = None
    self.bar = None
    if not enabled:
      return
    dropped = _truncate_after(self.path, start_step)  # rows past the restored step are replayed
    if dropped:
      print(f"{self.path}: dropped {dropped}", file=sys.stderr)
    from tensorboardX import SummaryWriter
    self.writer = SummaryWriter(os.path.join(workdir, "tensorboard"), purge_step=start_step + 1)
    # Redraw often on a terminal, every 30 s into a log file (cluster jobs).
    interval = float(os.environ.get("TQDM_MININTERVAL", 0.1 if sys.stderr.isatty() else 30))
    self._bar_args = dict(total=num_steps, initial=start_step, desc="train", unit="step",
                          dynamic_ncols=True, file=sys.stderr, smoothing=0.1, mininterval=interval)
    self._file = open(self.path, "a")

  def log(self, step: int, metrics: Mapping[str, float]) -> None:
    if not self.enabled:
      return
    row = {"step": int(step), **{k: _clean(v) for k, v in sorted(metrics.items())}}
    self._file.write(json.dumps(row) + "\n")
    self._file.flush()
    for k, v in metrics.items():
      self.writer.add_scalar(k if "/" in k else f"train/{k}", float(v), step)
    self.writer.flush()
    if "loss" in metrics and self.bar is not None:
      self.bar.set_postfix(loss=f"{float(metrics['loss']):.4f}", refresh=False)

  def advance(self, n: int = 1) -> None:
    if self.enabled:
      if self.bar is None:  # created at the first step, so set-up errors end the output
        self.bar = tqdm.tqdm(**self._bar_args)
      self.bar.update(n)

  def info(self, message: str) -> None:
    """A line that does not break the progress bar (printed by process 0 only)."""
    if self.enabled:
      tqdm.tqdm.write(message, file=sys.stderr)

  def close(self) -> None:
    if self.enabled:
      if self.bar is not None:
        self.bar.close()
      self.writer.close()
      self._file.close()


def _truncate_after(path: str, step: int) -> str:
  """Drops metrics.jsonl rows with step > `step` (written before a crash, replayed on resume)
  and a torn last line (a crash mid-write). Returns what was dropped, in words ("" if nothing).
  A damaged line before the last one is an error naming the file and line."""
  if not os.path.exists(path):
    return ""
  with open(path) as f:
    lines = [line for line in f if line.strip()]
  rows, torn = [], False
  for i, line in enumerate(lines):
    try:
      rows.append((line if line.endswith("\n") else line + "\n", json.loads(line)))
    except json.JSONDecodeError:
      if i != len(lines) - 1:
        raise ValueError(f"{path}: line {i + 1} is not JSON ({line[:60]!r}); the metrics log is "
                         "damaged before its last line") from None
      torn = True
  keep = [line for line, r in rows if r.get("step", 0) <= step]
  if len(keep) != len(lines):
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
      f.writelines(keep)
    os.replace(tmp, path)
  parts = (["a torn last line"] if torn else []) + (
      [f"{len(rows) - len(keep)} rows past step {step}"] if len(keep) != len(rows) else [])
  return " and ".join(parts)


class Throughput:
  """samples/s and steps/s over the window since the last call."""

  def __init__(self, batch_size: int):
    self.batch_size = batch_size
    self.t, self.steps = time.perf_counter(), 0

  def tick(self) -> None:
    self.steps += 1

  def rate(self) -> dict[str, float]:
    now = time.perf_counter()
    dt = max(now - self.t, 1e-9)
    out = {"steps_per_sec": self.steps / dt, "samples_per_sec": self.steps * self.batch_size / dt}
    self.t, self.steps = now, 0
    return out


def read_metrics(workdir: str) -> list[dict]:
  """All rows of WORKDIR/metrics.jsonl (for tests and notebooks)."""
  with open(os.path.join(workdir, "metrics.jsonl")) as f:
    return [json.loads(line) for line in f if line.strip()]
