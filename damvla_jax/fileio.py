"""Atomic file writes: a reader sees the old file or the whole new one, never a half.

The bytes go to a uniquely named hidden file next to the target (same filesystem, so the
rename is atomic), are flushed and fsynced, and then `os.replace` puts them in place. If
anything fails first (a value `json` cannot encode, a full disk, Ctrl-C), the temporary file
is removed and the target is left as it was. The file gets the usual permissions (umask), not
the 0600 of `tempfile.mkstemp`. Used for every small file we write: run configs, dataset
statistics, tokenizer models, benchmark and study results.
"""

from __future__ import annotations

import json
import os
import uuid
from pathlib import Path
from typing import Any


def atomic_write(path: str | os.PathLike, data: str | bytes) -> Path:
  """Writes `data` (text is UTF-8 encoded) to `path`, creating its folder. Returns the path."""
  path = Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  tmp = path.parent / f".{path.name}.{uuid.uuid4().hex[:8]}.tmp"
  try:
    with open(tmp, "xb") as f:
      f.write(data.encode() if isinstance(data, str) else data)
      f.flush()
      os.fsync(f.fileno())
    os.replace(tmp, path)
  except BaseException:
    tmp.unlink(missing_ok=True)
    raise
  return path


def atomic_write_json(path: str | os.PathLike, obj: Any, **dumps_kwargs) -> Path:
  """`json.dumps(obj, **dumps_kwargs)` written with `atomic_write`. The encoding happens
  before anything touches the disk, so a value that cannot be encoded leaves no trace."""
  return atomic_write(path, json.dumps(obj, **dumps_kwargs))


def atomic_write_npz(path: str | os.PathLike, arrays: dict) -> Path:
  """`numpy.savez` of `arrays` written with `atomic_write` (the name is kept as given)."""
  import io
  import numpy as np
  buf = io.BytesIO()
  np.savez(buf, **arrays)
  return atomic_write(path, buf.getvalue())
