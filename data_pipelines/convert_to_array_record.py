"""Convert a TFRecord RLDS dataset (as on the OXE bucket) to ArrayRecord for random access.

  python data_pipelines/convert_to_array_record.py \
      --src /data/oxe/bridge_dataset/1.0.0 --out /data/oxe_ar [--splits train,val]

Writes /data/oxe_ar/bridge_dataset/1.0.0/ with `.array_record-XXXXX-of-YYYYY` shards, the same
features.json and `"fileFormat": "array_record"`. No TensorFlow or Apache Beam needed (unlike
`tfds convert_format`); records are copied byte for byte. Local files only: copy from GCS first
(`gsutil -m cp -r gs://gresearch/robotics/bridge/0.1.0 ...`). Not required for training: the
pipeline reads TFRecord shards directly through an offset index; ArrayRecord is faster to open
(no index pass) and works with `tfds.data_source`.
"""

from __future__ import annotations

import argparse
import time

from damvla_jax.data.rlds_writer import convert_to_array_record


def main(argv=None) -> None:
  p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  p.add_argument("--src", required=True, help="<root>/<name>/<version> directory of TFRecord shards")
  p.add_argument("--out", required=True, help="output root; writes <out>/<name>/<version>")
  p.add_argument("--splits", default="", help="comma-separated splits (default: all)")
  a = p.parse_args(argv)
  t0 = time.time()
  splits = [s for s in a.splits.split(",") if s] or None
  out = convert_to_array_record(a.src, a.out, splits)
  print(f"wrote {out} in {time.time() - t0:.1f}s")


if __name__ == "__main__":
  main()
