"""A bounded least-recently-used map, safe to share between threads (no dependencies).

The policy memoises tokenised prompts in one: a server fed distinct instructions keeps at
most `maxsize` of them instead of every string it was ever sent.
"""

from __future__ import annotations

import collections
import threading
from typing import Any, Hashable


class LRUCache:
  """`get(key)` (None when absent) and `cache[key] = value`; past `maxsize` entries the one
  used least recently goes. `maxsize` may be lowered at any time (the excess goes at the next
  insertion)."""

  def __init__(self, maxsize: int):
    if int(maxsize) < 1:
      raise ValueError(f"LRUCache: maxsize must be >= 1, got {maxsize}")
    self.maxsize = int(maxsize)
    self._data: collections.OrderedDict[Hashable, Any] = collections.OrderedDict()
    self._lock = threading.Lock()

  def get(self, key: Hashable, default: Any = None) -> Any:
    with self._lock:
      if key not in self._data:
        return default
      self._data.move_to_end(key)
      return self._data[key]

  def __setitem__(self, key: Hashable, value: Any) -> None:
    with self._lock:
      self._data[key] = value
      self._data.move_to_end(key)
      while len(self._data) > self.maxsize:
        self._data.popitem(last=False)

  def __contains__(self, key: Hashable) -> bool:
    with self._lock:
      return key in self._data

  def __len__(self) -> int:
    with self._lock:
      return len(self._data)

  def clear(self) -> None:
    with self._lock:
      self._data.clear()
