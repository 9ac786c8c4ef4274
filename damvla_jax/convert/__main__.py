"""`python -m damvla_jax.convert`: pretrained checkpoints -> a `--config.init_from` directory."""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from damvla_jax import cli
from damvla_jax.convert.readers import ConversionError
from damvla_jax.convert.store import read_info
from damvla_jax.convert.weights import convert_to_dir


USAGE = """python -m damvla_jax.convert --config=NAME [--config.key=value ...] --out=DIR SOURCES
  SOURCES (one or more): --dinov2=HF_DIR --siglip=HF_DIR --llama=HF_DIR --cogact=FILE.pt
  options: --dtype=source|float32|bfloat16|float16  --pos-resample=bicubic_aa|bicubic
           --eos-id=2  --overwrite"""


def main(argv: list[str] | None = None) -> int:
  from damvla_jax import config as config_lib
  argv = sys.argv[1:] if argv is None else argv
  name, overrides, rest = config_lib.split_argv(argv)
  ap = argparse.ArgumentParser(prog="python -m damvla_jax.convert", usage=USAGE)
  ap.add_argument("--out", required=True)
  ap.add_argument("--dinov2")
  ap.add_argument("--siglip")
  ap.add_argument("--llama")
  ap.add_argument("--cogact")
  ap.add_argument("--dtype", default="source", choices=["source", "float32", "bfloat16", "float16"])
  ap.add_argument("--pos-resample", default="bicubic_aa", choices=["bicubic_aa", "bicubic"])
  ap.add_argument("--eos-id", type=int, default=2)
  ap.add_argument("--overwrite", action="store_true")
  args = ap.parse_args(rest)
  if name is None:
    ap.error("--config=NAME is required (the model the weights are converted for)")
  config = config_lib.load_config_for_cli(ap.prog, name, overrides)
  t0 = time.time()
  with cli.one_line_errors(ap.prog, ConversionError, ValueError, KeyError, OSError):
    out = convert_to_dir(config, args.out, overwrite=args.overwrite, dinov2=args.dinov2,
                         siglip=args.siglip, llama=args.llama, cogact=args.cogact,
                         dtype=args.dtype, antialias=args.pos_resample == "bicubic_aa",
                         eos_id=args.eos_id)
  info = read_info(out)
  n = sum(int(np.prod(s)) for s, _ in info["leaves"].values())
  print(f"wrote {len(info['leaves'])} leaves ({n / 1e6:.1f}M values) to {out} in {time.time() - t0:.0f}s")
  print(f"not converted (keep the model's fresh init): {len(info['not_converted'])} leaves, e.g. "
        f"{info['not_converted'][:6]}")
  print(f"train from it with --config={name} --config.init_from={out}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
