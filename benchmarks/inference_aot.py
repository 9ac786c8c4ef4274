"""The policy's inference program (what Policy.act runs) compiled for a GPU on a machine
without one (benchmarks/gpu_aot.py): its memory, what it launches per call, the bytes
and FLOPs behind it and an estimate per kind of kernel. Nothing runs.

  python benchmarks/inference_aot.py --config=bridge --gpu-target=h100 [--batch 1] \\
      [--quantize=fp8] [--compiler-option NAME=VALUE] [--hlo-out f.hlo] [--json f]

The program is Policy's on an accelerator (inference.layout.ACCELERATED's layout) in one piece: unrolled
stacks and DDIM loop, the params cast to --param-dtype (heads and router kept in float32 as
Policy keeps them), q/k/v fused, fp8 layers quantized with --quantize, built from abstract
params (jax.eval_shape: no weights are made). The text field is the full data.max_text_len.
Needs the gpu-aot extra (see gpu_aot.py).
"""

from __future__ import annotations

import argparse
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import gpu_aot  # noqa: E402  (benchmarks/; imports no JAX)
from xla_options import compiler_options  # noqa: E402

gpu_aot.setup_env()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from damvla_jax import config as config_lib  # noqa: E402
from damvla_jax.inference import layout as layout_lib, program as program_lib  # noqa: E402
from damvla_jax.model import attention, params as params_lib  # noqa: E402

GIB = 1024 ** 3


def program_args(config, batch: int, param_dtype: str | None, device, quantize: str | None = None):
  """Abstract (params, images, tokens, token_mask, keys, q01, q99, identity) of Policy's
  unrolled program, on `device`."""
  fn = program_lib.inference_fn(config, layout_lib.inference_layout(config, layout_lib.ACCELERATED,
                                                                    quantize))
  prepare = lambda p: layout_lib.program_params(config, fn.layout, p, param_dtype)
  params = jax.eval_shape(prepare, params_lib.abstract_params(config))
  s = jax.sharding.SingleDeviceSharding(device)
  put = lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s)
  m, t = config.model, int(config.data.max_text_len)
  key_shape = tuple(jax.random.key_data(jax.random.key(0)).shape)
  args = (jax.tree.map(put, params),
          put(jax.ShapeDtypeStruct((batch, m.image_size, m.image_size, 3), jnp.uint8)),
          put(jax.ShapeDtypeStruct((batch, t), jnp.int32)),
          put(jax.ShapeDtypeStruct((batch, t), jnp.bool_)),
          put(jax.ShapeDtypeStruct((batch, *key_shape), jnp.uint32)),
          put(jax.ShapeDtypeStruct((m.action_dim,), jnp.float32)),
          put(jax.ShapeDtypeStruct((m.action_dim,), jnp.float32)),
          put(jax.ShapeDtypeStruct((), jnp.bool_)))
  return fn, args


def main(argv=None):
  name, overrides, rest = config_lib.split_argv(sys.argv[1:] if argv is None else argv)
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--gpu-target", default="h100", help="benchmarks/gpu_targets/NAME.txtpb")
  p.add_argument("--batch", type=int, default=1)
  p.add_argument("--param-dtype", default="bfloat16", help="bfloat16 | float32")
  p.add_argument("--compiler-option", action="append", default=[], metavar="NAME=VALUE")
  p.add_argument("--quantize", default=None, choices=("fp8",))
  p.add_argument("--hlo-out", default="")
  p.add_argument("--json", default="")
  a = p.parse_args(rest)
  if name is None:
    p.error(f"--config=NAME is required; available: {', '.join(config_lib.available_configs())}")
  config = config_lib.load_config(name, overrides)
  param_dtype = None if a.param_dtype in ("float32", "fp32", "none", "") else a.param_dtype
  dev = gpu_aot.devices(a.gpu_target)[0]
  fn, args = program_args(config, a.batch, param_dtype, dev, a.quantize)
  with attention.target_platform("gpu"):
    compiled = jax.jit(fn.__call__).lower(*args).compile(
        compiler_options=compiler_options(a.compiler_option) or None)
  ma = compiled.memory_analysis()
  text = compiled.as_text()
  if a.hlo_out:
    with open(a.hlo_out, "w") as f:
      f.write(text)
  stats = gpu_aot.launch_stats(text)
  est = gpu_aot.roofline_ms(stats, **gpu_aot.H100_RATES)
  print(f"== {name} {' '.join(overrides)} batch={a.batch} on gpu-aot:{a.gpu_target}")
  print(f"memory: arguments {ma.argument_size_in_bytes / GIB:.2f} GiB, temp {ma.temp_size_in_bytes / GIB:.2f} GiB")
  print(gpu_aot.format_stats(stats))
  print("estimate ms (H100 rates): " + ", ".join(f"{k} {v:.2f}" for k, v in est.items()))
  result = dict(config=name, overrides=overrides, batch=a.batch, target=a.gpu_target,
                compiler_options=compiler_options(a.compiler_option),
                memory=dict(argument=ma.argument_size_in_bytes, temp=ma.temp_size_in_bytes),
                launches={k: v for k, v in stats.items() if k != "loops"}, estimate_ms=est)
  if a.json:
    with open(a.json, "w") as f:
      json.dump(result, f, indent=1)
  print(f"RESULT {json.dumps(result)}")
  return result


if __name__ == "__main__":
  main()
