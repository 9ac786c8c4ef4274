"""Test setup: 8 fake CPU devices, and the XLA-on-CPU fixes from ENV-NOTES.

Must run before JAX initialises its backend.
"""

import os
import pathlib

_flags = os.environ.get("XLA_FLAGS", "")
if "xla_force_host_platform_device_count" not in _flags:
  _flags += " --xla_force_host_platform_device_count=8"
if "xla_cpu_enable_concurrency_optimized_scheduler" not in _flags:
  _flags += " --xla_cpu_enable_concurrency_optimized_scheduler=false"
os.environ["XLA_FLAGS"] = _flags.strip()
os.environ.setdefault("JAX_PLATFORMS", "cpu")

import pytest  # noqa: E402

REPO = pathlib.Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
OXE_DEBUG = SHARED / "data" / "oxe_debug"


@pytest.fixture(scope="session")
def oxe_debug_dir():
  """The real 25-episode BridgeData V2 shard, read in place from ../shared."""
  if not (OXE_DEBUG / "bridge_dataset" / "1.0.0" / "features.json").exists():
    pytest.skip(f"real Bridge shard not found at {OXE_DEBUG} (it lives in ../shared beside the repo)")
  return OXE_DEBUG
