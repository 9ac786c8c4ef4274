"""The TFRecord file format, without TensorFlow: one frame per record,

  uint64 length (little endian) | uint32 masked_crc32c(length) | data | uint32 masked_crc32c(data)

with `masked_crc32c(x) = ((crc >> 15) | (crc << 17)) + 0xa282ead8 (mod 2**32)`. The writer
(rlds_writer) frames records with `tfrecord_frame`; the reader (rlds.TFRecordSource) checks
each frame's checksums with `masked_crc32c`.
"""

from __future__ import annotations

import os
import struct
from typing import Iterable

import google_crc32c

_CRC_MASK_DELTA = 0xA282EAD8


def masked_crc32c(data: bytes) -> int:
  """The TFRecord checksum: crc32c rotated right by 15 bits plus a constant, mod 2**32."""
  crc = google_crc32c.value(bytes(data))
  return (((crc >> 15) | (crc << 17)) + _CRC_MASK_DELTA) & 0xFFFFFFFF


def tfrecord_frame(record: bytes) -> bytes:
  """One TFRecord frame: length, masked crc of the length, data, masked crc of the data."""
  header = struct.pack("<Q", len(record))
  return b"".join((header, struct.pack("<I", masked_crc32c(header)), record,
                   struct.pack("<I", masked_crc32c(record))))


def write_tfrecord_file(path: str | os.PathLike, records: Iterable[bytes]) -> int:
  """Writes `records` to a TFRecord file (no compression). Returns the number of bytes."""
  n = 0
  with open(path, "wb") as f:
    for rec in records:
      frame = tfrecord_frame(rec)
      f.write(frame)
      n += len(frame)
  return n
