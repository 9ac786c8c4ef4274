"""Compile for an NVIDIA GPU on a machine without one (deviceless AOT), and read what XLA built.

XLA's GPU compiler runs on a CPU-only host when it is handed a target description (the
card's SM count, memory, bandwidth, compute capability, cuDNN and CUDA versions) instead of a
device: `jax.experimental.topologies.get_topology_desc(platform="cuda", target_config=...)`
gives devices that `jax.jit(...).lower(...)` accepts, and `.compile()` then produces the GPU
executable's optimized HLO and memory_analysis(). Nothing runs; no timing comes out of this.
What it does tell, before a device call:
- whether a variant fits the card (memory_analysis is the GPU compiler's own buffer plan);
- what the program launches per call: kernels by kind (GEMMs, cuDNN attention, Triton
  fusions, loop and reduction fusions, copies), loops with their trip counts, conditionals;
- bytes moved by copies and dynamic-update-slices.
Autotuning needs a device, so GEMM and fusion choices are XLA's untuned defaults: kernel
counts and memory can differ slightly from a compile on the card.

Needs the CUDA plugin (`pip install -e '.[gpu-aot]'`: jax-cuda12-plugin with its CUDA wheels,
for ptxas, nvJitLink and cuDNN's version) and JAX_PLATFORMS=cpu before JAX starts, so the
plugin registers without opening a CUDA device: `setup_env()` does that.

  python benchmarks/train_throughput.py --config=bridge --config.model.llm.depth=8 \\
      --batch 32 --gpu-target=h100 [--hlo-out step.hlo.txt]
"""

from __future__ import annotations

import os
import re
from collections import Counter

TARGETS_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "gpu_targets")


def available_targets() -> list[str]:
  return sorted(f[:-len(".txtpb")] for f in os.listdir(TARGETS_DIR) if f.endswith(".txtpb"))


def setup_env() -> None:
  """Call before `import jax`: keep JAX on the CPU client (no CUDA device is opened)."""
  os.environ["JAX_PLATFORMS"] = "cpu"


def target_config(name: str) -> str:
  path = os.path.join(TARGETS_DIR, f"{name}.txtpb")
  if not os.path.exists(path):
    raise SystemExit(f"--gpu-target={name!r}: no {path}; available: {', '.join(available_targets())}")
  with open(path) as f:
    return f.read()


def device_memory_bytes(name: str) -> int:
  m = re.search(r"device_memory_size:\s*(\d+)", target_config(name))
  return int(m.group(1)) if m else 0


def devices(name: str, n: int = 1):
  """`n` devices of the GPU target `name` (benchmarks/gpu_targets/NAME.txtpb), for a mesh."""
  import jax
  from jax.experimental import topologies
  try:
    topo = topologies.get_topology_desc(platform="cuda", target_config=target_config(name),
                                        topology=f"1x1x{n}")
  except NotImplementedError as e:
    raise SystemExit(
        f"--gpu-target={name}: JAX has no CUDA plugin here ({e}); install it with "
        "pip install -e '.[gpu-aot]' (jax-cuda12-plugin of the installed jax's version)") from None
  if jax.default_backend() != "cpu":
    raise SystemExit("--gpu-target: run with JAX_PLATFORMS=cpu (gpu_aot.setup_env())")
  return list(topo.devices)[:n]


# ----------------------------------------------------------------------------------------
# Reading the optimized HLO: what runs per call.
# ----------------------------------------------------------------------------------------
_COMP_RE = re.compile(r"^(ENTRY )?%?([\w.\-]+) \(.*\) -> .* \{$")
_INSTR_RE = re.compile(r"^\s*(ROOT )?%?([\w.\-]+) = (.+?) ([\w\-]+)\((.*)$")
_SHAPE_RE = re.compile(r"\b(pred|s4|s8|s16|s32|s64|u4|u8|u16|u32|u64|f8e4m3fn|f8e5m2|bf16|f16|f32|f64)\[([\d,]*)\]")
_BYTES = {"pred": 1, "s4": 0.5, "s8": 1, "s16": 2, "s32": 4, "s64": 8, "u4": 0.5, "u8": 1,
          "u16": 2, "u32": 4, "u64": 8, "f8e4m3fn": 1, "f8e5m2": 1, "bf16": 2, "f16": 2, "f32": 4,
          "f64": 8}
# Instructions that launch nothing (aliasing, tuples, metadata) or are walked into instead.
_FREE = {"parameter", "constant", "get-tuple-element", "tuple", "bitcast", "opt-barrier",
         "after-all", "partition-id", "replica-id", "add-dependency", "domain"}


def shape_bytes(shape: str) -> int:
  total = 0.0
  for dtype, dims in _SHAPE_RE.findall(shape):
    n = 1
    for d in filter(None, dims.split(",")):
      n *= int(d)
    total += n * _BYTES[dtype]
  return int(total)


def parse_hlo(text: str) -> tuple[str, dict[str, list[dict]]]:
  """(entry name, {computation: [instruction dicts]}) from an HloModule's text."""
  comps, entry, cur = {}, None, None
  for line in text.splitlines():
    m = _COMP_RE.match(line)
    if m:
      cur = m.group(2)
      comps[cur] = []
      if m.group(1):
        entry = cur
      continue
    if cur is None:
      continue
    if line.startswith("}"):
      cur = None
      continue
    m = _INSTR_RE.match(line)
    if m:
      comps[cur].append(dict(name=m.group(2), shape=m.group(3), op=m.group(4), rest=m.group(5),
                             root=bool(m.group(1))))
  if entry is None:
    raise ValueError("no ENTRY computation in the HLO text")
  return entry, comps


def _called(rest: str, key: str) -> list[str]:
  m = re.search(key + r"=\{([^}]*)\}", rest)
  if m:
    return [c.strip().lstrip("%") for c in m.group(1).split(",") if c.strip()]
  m = re.search(key + r"=%?([\w.\-]+)", rest)
  return [m.group(1)] if m else []


def _fused_root(ins: dict, comps: dict) -> str:
  """The op a fusion computes, looking through a copy or bitcast at its root."""
  called = _called(ins["rest"], "calls")
  body = comps.get(called[0], []) if called else []
  by_name = {i["name"]: i for i in body}
  node = next((i for i in body if i["root"]), None)
  while node is not None and node["op"] in ("copy", "bitcast"):
    ops = _operands(node["rest"])
    node = by_name.get(ops[0]) if ops else None
  return node["op"] if node else ""


def kernel_kind(ins: dict, comps: dict | None = None) -> str:
  op, rest = ins["op"], ins["rest"]
  if op == "custom-call":
    target = re.search(r'custom_call_target="([^"]+)"', rest)
    t = target.group(1) if target else "?"
    if "cudnn$fmha" in t:
      return "attention (cuDNN)"
    if "cublas" in t:
      return "gemm (cuBLAS)"
    return f"custom-call {t}"
  if op == "fusion":
    backend = re.search(r'"kind":"(\w+)"', rest)
    b = backend.group(1) if backend else ""
    if b in ("__triton_gemm", "__triton_nested_gemm_fusion"):
      return "gemm (Triton)"
    if b.startswith("__cublas") or b.startswith("__cudnn"):
      return "gemm (cuBLAS / cuDNN fusion)"
    if b == "__triton":
      return "fusion (Triton)"
    root = _fused_root(ins, comps or {})
    if root == "dynamic-update-slice" or (not root and "dynamic_update_slice" in ins["name"]):
      return "dynamic-update-slice fusion"
    if root == "dynamic-slice":
      return "dynamic-slice fusion"
    if b == "__custom_fusion":
      name = re.search(r'"name":"(\w+)"', rest)
      return f"custom fusion ({name.group(1) if name else '?'})"
    m = re.search(r"kind=(k\w+)", rest)
    return {"kLoop": "loop fusion", "kInput": "reduction fusion", "kCustom": "fusion (custom)",
            "kOutput": "output fusion"}.get(m.group(1) if m else "", "fusion (other)")
  return op


def _dims(shape: str) -> list[int]:
  m = _SHAPE_RE.search(shape)
  return [int(d) for d in m.group(2).split(",") if d] if m else []


def _operands(rest: str) -> list[str]:
  """Operand names of an instruction (the text before its operand list's closing paren)."""
  depth, end = 0, len(rest)
  for i, ch in enumerate(rest):
    if ch == "(":
      depth += 1
    elif ch == ")":
      if depth == 0:
        end = i
        break
      depth -= 1
  return re.findall(r"%([\w.\-]+)", rest[:end])


def _data_bytes(shape: str) -> int:
  """Bytes of a shape's arrays, leaving out s8/u8 scratch (cuBLAS / cuDNN workspaces)."""
  return shape_bytes(re.sub(r"\b[su]8\[[\d,]*\]", "", shape))


def _fused_dot_flops(ins: dict, comps: dict) -> float:
  """FLOPs of the dots inside a GEMM fusion (Triton's; nested fusions included)."""
  total = 0.0
  for c in _called(ins["rest"], "calls"):
    body = comps.get(c, [])
    sh = {i["name"]: i["shape"] for i in body}
    for i in body:
      if i["op"] == "dot":
        total += _gemm_flops(i, sh)
      elif i["op"] == "fusion":
        total += _fused_dot_flops(i, comps)
  return total


def _gemm_flops(ins: dict, shapes: dict) -> float:
  """2 x output elements x contracted size, for a cuBLAS custom call or an HLO dot."""
  out = _dims(ins["shape"])
  ops = _operands(ins["rest"])
  m = (re.search(r'"lhs_contracting_dimensions":\[([^\]]*)\]', ins["rest"])
       or re.search(r"lhs_contracting_dims=\{([^}]*)\}", ins["rest"]))
  if not out or not ops or not m or ops[0] not in shapes:
    return 0.0
  lhs = _dims(shapes[ops[0]])
  k = 1
  for d in re.findall(r"\d+", m.group(1)):
    k *= lhs[int(d)] if int(d) < len(lhs) else 1
  n = 1
  for d in out:
    n *= d
  return 2.0 * n * k


def _attention_flops(ins: dict) -> float:
  """cuDNN flash attention: 4 B N T S H (two products) forward, 2.5x that backward; half of it
  under a causal mask."""
  m = re.search(r'"intermediate_tensor_shape": ?\{"element_type": ?"\w+", ?"dimensions": ?'
                r'\["(\d+)", ?"(\d+)", ?"(\d+)", ?"(\d+)"\]', ins["rest"])
  q = _dims(ins["shape"])
  if not m or not q:
    return 0.0
  b, n, t, s_ = (int(x) for x in m.groups())
  f = 4.0 * b * n * t * s_ * q[-1]
  if "Backward" in ins["rest"].split("custom_call_target=")[1][:60]:
    f *= 2.5
  if '"mask_type":"CAUSAL"' in ins["rest"]:
    f *= 0.5
  return f


def _fusion_reads(ins: dict, comps: dict, sh: dict) -> float:
  """Bytes a fusion reads: each operand whole, except one the fused computation only slices
  (a layer's slice of a stacked buffer, say), which counts as its slices, and the
  buffer a root dynamic-update-slice updates in place, which counts as nothing."""
  ops = _operands(ins["rest"])
  called = _called(ins["rest"], "calls")
  body = comps.get(called[0], []) if called else []
  params = {}
  for i in body:
    if i["op"] == "parameter":
      m = re.match(r"(\d+)\)", i["rest"])
      if m:
        params[i["name"]] = int(m.group(1))
  uses: dict = {}
  for i in body:
    for pos, o in enumerate(_operands(i["rest"])):
      if o in params:
        uses.setdefault(o, []).append((i, pos))
  total = 0.0
  for name, k in params.items():
    if k >= len(ops) or ops[k] not in sh:
      continue
    us = uses.get(name, [])
    if us and all(u["op"] in ("dynamic-slice", "slice") and pos == 0 for u, pos in us):
      total += sum(_data_bytes(u["shape"]) for u, _ in us)
    elif us and all(u["op"] == "dynamic-update-slice" and pos == 0 for u, pos in us):
      continue
    else:
      total += _data_bytes(sh[ops[k]])
  return total


def _traffic(ins: dict, kind: str, sh: dict, comps: dict) -> float:
  """Bytes a kernel moves: what it reads (`_fusion_reads` for a fusion, its operands
  otherwise) plus its results; a dynamic-update-slice writes only its update."""
  if ins["op"] == "copy" or kind == "dynamic-slice fusion":
    return 2.0 * _data_bytes(ins["shape"])
  if ins["op"] == "fusion":
    reads = _fusion_reads(ins, comps, sh)
    if kind == "dynamic-update-slice fusion":
      return 2.0 * reads
    return reads + _data_bytes(ins["shape"])
  return _data_bytes(ins["shape"]) + sum(_data_bytes(sh[o]) for o in _operands(ins["rest"]) if o in sh)


def _new_acc() -> dict:
  return dict(kernels=Counter(), gb=Counter(), tflop=Counter(), copies=Counter(), loops=[],
              conds=0.0)


def _cost(acc: dict) -> float:
  """A branch's weight for picking the heavy one: GB moved + TFLOP (any fixed mix ranks a
  full branch and a lighter special-case branch the same way)."""
  return sum(acc["gb"].values()) + sum(acc["tflop"].values()) + 1e-6 * sum(acc["kernels"].values())


def _merge(into: dict, acc: dict, w: float) -> None:
  for k in ("kernels", "gb", "tflop", "copies"):
    for key, v in acc[k].items():
      into[k][key] += w * v
  into["loops"] += [dict(l, times=l["times"] * w) for l in acc["loops"]]
  into["conds"] += w * acc["conds"]


def launch_stats(text: str) -> dict:
  """Per call of the program: kernels by kind with the bytes they move, the FLOPs of the GEMMs
  and attention, copies, loops and conditionals.

  A loop counts its body `known_trip_count` times. A conditional inside a loop of n trips is
  counted as a last-iteration special case (a loop whose last trip does less): its heavier
  branch n - 1 times and the lighter once. Outside a loop, the heavier branch (an upper
  bound: which branch runs is data)."""
  entry, comps = parse_hlo(text)
  shapes = {c: {i["name"]: i["shape"] for i in ins} for c, ins in comps.items()}

  def walk(comp: str, trips: int) -> dict:
    """Counts for one execution of `comp`; `trips`: the enclosing loop's trip count."""
    acc = _new_acc()
    sh = shapes.get(comp, {})
    for ins in comps.get(comp, []):
      op, rest = ins["op"], ins["rest"]
      if op in _FREE or op.endswith("-done") or op.endswith("-update"):
        continue
      if op == "while":
        m = re.search(r'"known_trip_count":\{"n":"(\d+)"', rest)
        n = int(m.group(1)) if m else 1
        acc["loops"].append(dict(name=ins["name"], trips=n, known=bool(m), times=1.0))
        for body in _called(rest, "body"):
          _merge(acc, walk(body, n), n)
        continue
      if op == "conditional":
        acc["conds"] += 1
        branches = _called(rest, "branch_computations") or (
            _called(rest, "true_computation") + _called(rest, "false_computation"))
        runs = sorted((walk(b, trips) for b in branches), key=_cost)
        if not runs:
          continue
        if trips > 1 and len(runs) == 2:
          _merge(acc, runs[1], (trips - 1) / trips)
          _merge(acc, runs[0], 1 / trips)
        else:
          _merge(acc, runs[-1], 1.0)
        continue
      if op in ("call", "async-start") or (op.endswith("-start") and "calls=" in rest):
        for c in _called(rest, "calls") or _called(rest, "to_apply"):
          _merge(acc, walk(c, trips), 1.0)
        continue
      kind = kernel_kind(ins, comps)
      acc["kernels"][kind] += 1
      acc["gb"][kind] += _traffic(ins, kind, sh, comps) / 1e9
      if kind.startswith("gemm"):
        f = _fused_dot_flops(ins, comps) if op == "fusion" else _gemm_flops(ins, sh)
        acc["tflop"][kind] += f / 1e12
      elif kind.startswith("attention"):
        acc["tflop"][kind] += _attention_flops(ins) / 1e12
      if op == "copy":
        where = re.search(r'op_name="([^"]*)"', rest)
        acc["copies"][(ins["shape"].split("{")[0], where.group(1) if where else "")] += (
            shape_bytes(ins["shape"]))
    return acc

  acc = walk(entry, 1)
  kinds = Counter({k: v for k, v in acc["kernels"].items() if v})
  return dict(kernels=int(round(sum(kinds.values()))), by_kind=dict(kinds.most_common()),
              gb_by_kind={k: acc["gb"][k] for k in kinds}, tflop_by_kind=dict(acc["tflop"]),
              gb_total=sum(acc["gb"].values()), copy_gb=sum(acc["copies"].values()) / 1e9,
              loops=acc["loops"], conditional_executions=int(round(acc["conds"])),
              top_copies=[dict(shape=k[0], op_name=k[1], gb_per_call=v / 1e9)
                          for k, v in acc["copies"].most_common(12) if v])


# Rates that reproduce a measured H100 profile of the 7B-width train step (remat dots, scanned
# layers; docs/performance.md): GEMMs at the measured 8192^3 bf16 rate, cuDNN attention at the
# rate its measured 23.8 ms gives for its FLOPs at these short sequences, everything else at
# ~90% of HBM bandwidth.
H100_RATES = dict(bandwidth_tb_s=3.0, matmul_tflop_s=754.0, attention_tflop_s=160.0, launch_us=2.0)


def roofline_ms(s: dict, *, bandwidth_tb_s: float, matmul_tflop_s: float,
                attention_tflop_s: float, launch_us: float = 2.0) -> dict:
  """An estimate per kind of kernel: its bytes at `bandwidth_tb_s` or its FLOPs at the GEMM /
  attention rate, whichever takes longer, plus `launch_us` per kernel. Not a measurement: it
  ranks variants of one program before a device call (docs/performance.md compares it with a
  measured profile)."""
  out = {}
  for k, n in s["by_kind"].items():
    rate = attention_tflop_s if k.startswith("attention") else matmul_tflop_s
    t_mem = s["gb_by_kind"].get(k, 0.0) / bandwidth_tb_s  # GB / (TB/s) = ms
    t_flop = s["tflop_by_kind"].get(k, 0.0) / rate * 1e3
    out[k] = max(t_mem, t_flop) + n * launch_us / 1e3
  out["total"] = sum(out.values())
  return out


def format_stats(s: dict) -> str:
  lines = [f"kernels per call {s['kernels']:,}; conditionals executed {s['conditional_executions']}; "
           f"bytes moved {s['gb_total']:.1f} GB, of which copies {2 * s['copy_gb']:.2f} GB"]
  lines.append("  by kind (kernels, GB moved, TFLOP): " + ", ".join(
      f"{k} {int(v):,} / {s['gb_by_kind'].get(k, 0):.1f}"
      + (f" / {s['tflop_by_kind'][k]:.1f}" if k in s["tflop_by_kind"] else "")
      for k, v in s["by_kind"].items()))
  trips = Counter((l["trips"], l["known"]) for l in s["loops"])
  lines.append("  loops (trip count: how many): " + ", ".join(
      f"{n}{'' if known else '?'}: {c}" for (n, known), c in sorted(trips.items())))
  return "\n".join(lines)
