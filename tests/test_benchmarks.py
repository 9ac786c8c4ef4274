"""benchmarks/run.py: a tiny CPU row through the real driver, the rows it plans, and its train
table's MFU and ours / reference ratios (synced and pipelined)."""

import json
import os
import re
import subprocess
import sys

import pytest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(REPO, "benchmarks"))
import run  # noqa: E402  (benchmarks/run.py)


@pytest.mark.slow
def test_a_cpu_row_runs_through_the_driver_and_lands_in_a_record(tmp_path):
  out = tmp_path / "bench"
  proc = subprocess.run([sys.executable, "benchmarks/run.py", "--rows=infer:debug", "--iters=2",
                         f"--out={out}"], cwd=REPO, capture_output=True, text=True, timeout=600,
                        env={**os.environ, "JAX_PLATFORMS": "cpu"})
  assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
  rec = json.loads((out / "infer_debug.json").read_text())
  assert json.loads((out / "results.json").read_text()) == [rec]
  assert rec["row"] == "infer:debug" and rec["kind"] == "infer" and rec["status"] == "ok"
  assert rec["card"]["kind"] == "cpu" and rec["card"]["name"]
  assert rec["software"]["python"] and rec["software"]["jax"]
  assert re.fullmatch(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\dZ", rec["date"])
  assert rec["command"].startswith("python benchmarks/inference_latency.py --configs=debug")
  assert rec["driver_command"] == f"python benchmarks/run.py --rows=infer:debug --iters=2 --out={out}"
  h = rec["headline"]
  assert h["median_ms"] > 0 and h["p99_ms"] >= h["median_ms"] and h["compile_s"] > 0
  assert rec["wall_s"] > h["compile_s"] and rec["result"]["iters"] == 2
  assert "######## " in (out / "log.txt").read_text()


def test_presets_expand_to_rows_and_base_infer_rows_share_one_process():
  values = dict(batch=32, steps=2, warmup=1, iters=3)
  rows = run.select("train,infer,aot,aot_lora,cpu", ["mine=train:--config.model.remat=dots",
                                            "tiny=train!:--config=debug --batch 4 X_FLAG+=b"])
  assert [n for n, _ in rows][-2:] == ["mine", "tiny"] and len(rows) == len(run.ROWS) + 2
  procs = run.plan(rows, values)
  infer = next(g for g in procs if g[0][0] == "infer:defaults")
  assert [n for n, _ in infer] == run.PRESETS["infer"]  # one init for every bridge policy row
  argv, env, out = run.process_argv(infer, values, "/o", profile=False)
  assert argv[1] == "benchmarks/inference_latency.py" and out == "/o/infer_defaults.inference_latency.json"
  assert "--variant=fp8=--quantize=fp8" in argv and "--iters=3" in argv and not env
  by_name = {g[0][0]: g for g in procs}
  argv, env, _ = run.process_argv(by_name["aot:train_h200_b64"], values, "/o", profile=False)
  assert argv[argv.index("--batch") + 1] == "64" and "--gpu-target=h200" in argv
  argv, env, _ = run.process_argv(by_name["aot:lora_h100_rolled"], values, "/o", profile=False)
  assert "--config=finetune_lora" in argv and argv[argv.index("--batch") + 1] == "8"
  assert "--config=bridge" not in argv and "--config.model.scan_unroll=false" in argv
  assert run.resolve_env(env)["XLA_FLAGS"].endswith("--xla_gpu_enable_triton_gemm=false")
  argv, env, _ = run.process_argv(by_name["tiny"], values, "/o", profile=True)
  assert argv[2:5] == ["--config=debug", "--batch", "4"] and "--config.model.llm.depth=8" not in argv
  assert any(a.startswith("--profile=") for a in argv)
  os.environ.pop("X_FLAG", None)
  assert run.resolve_env(env) == {"X_FLAG": "b"}


COMMON = dict(config="bridge", batch=32, overrides=["--config.model.llm.depth=8"], status="ok",
              tokens_per_s=1.0, model_tflops_per_step=100.0)


def _row(label, kind, step_s, pipelined, peak, **kw):
  return dict(COMMON, label=label, kind=kind, step_s=step_s, step_s_pipelined=pipelined,
              samples_per_s=32 / step_s, achieved_tflops=100.0 / step_s, peak_tflops=peak, **kw)


def test_train_table_gives_synced_and_pipelined_mfu_and_ratios():
  rows = [_row("jax_a", "jax", 0.4, 0.32, 800.0),
          _row("torch_b", "torch", 0.5, 0.4, 780.0),
          # the same work lowered otherwise: still compared
          dict(_row("jax_rolled", "jax", 0.5, 0.45, 790.0),
               overrides=COMMON["overrides"] + ["--config.model.scan_unroll=false"]),
          # a different shape: no ratio against it
          dict(_row("torch_c", "torch", 0.25, 0.25, 790.0), overrides=["--config.model.llm.depth=4"])]
  out = run.train_table(rows).splitlines()
  jax_line = next(l for l in out if l.startswith("jax_a"))
  # MFU against the call's best matmul rate (800): 100 / 0.4 / 800 = 31.25%, pipelined 39.06%
  assert "31.2" in jax_line.split() and "39.1" in jax_line.split()
  assert "400.0" in jax_line.split() and "320.0" in jax_line.split()  # step ms, pipe ms
  assert "ours/ref jax_a: 1.25x torch_b" in out
  assert "ours/ref jax_a, pipelined: 1.25x torch_b" in out
  assert "ours/ref jax_rolled: 1.00x torch_b" in out
  assert not any("torch_c" in l for l in out if l.startswith("ours/ref"))


def test_train_table_without_pipelined_reference_prints_only_the_synced_ratio():
  ref = _row("torch_b", "torch", 0.5, None, 780.0)
  out = run.train_table([_row("jax_a", "jax", 0.4, 0.3, 800.0), ref]).splitlines()
  assert "ours/ref jax_a: 1.25x torch_b" in out
  assert not any("pipelined:" in l for l in out)
  assert any(l.startswith("torch_b") and " - " in l for l in out)  # no pipe ms, no pMFU
