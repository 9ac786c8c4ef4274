"""benchmarks/gpu_aot.py: reading a GPU-compiled program's optimized HLO (what it launches per
call, the bytes its kernels move, the FLOPs of its GEMMs) and the GPU targets.

The fixture is the real output of XLA's GPU compiler for an H100 target, compiled here on a
CPU-only machine with the gpu-aot extra (jax-cuda12-plugin 0.10.2), metadata stripped:

    devs = gpu_aot.devices("h100")            # after gpu_aot.setup_env(), before JAX starts
    x: bf16[64, 256], w: bf16[4, 256, 256], both on devs[0]
    def f(x, w):
      def body(h, inp):
        wi, i = inp
        h = lax.cond(i == 3, lambda h, wi: h * 2, lambda h, wi: jnp.tanh(h @ wi), h, wi)
        return h, h[:, :8]
      return lax.scan(body, x, (w, jnp.arange(4)))
    jax.jit(f).lower(x, w).compile().as_text()

so a 4-trip loop whose body is a conditional: the GEMM branch in three trips, the light one
in the last (a last-iteration special case inside a loop)."""

import importlib.util
import os
import sys

import pytest

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "benchmarks"))
import gpu_aot  # noqa: E402

FIXTURE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "data", "gpu_aot_scan_cond_h100.hlo.txt")


@pytest.fixture(scope="module")
def stats():
  with open(FIXTURE) as f:
    return gpu_aot.launch_stats(f.read())


def test_loops_and_a_conditional_inside_are_counted_per_trip(stats):
  assert [(l["trips"], l["known"], l["times"]) for l in stats["loops"]] == [(4, True, 1.0)]
  assert stats["conditional_executions"] == 4
  # The heavy branch (the GEMM) runs in 3 of the 4 trips: 3 GEMMs of 2 * 64 * 256 * 256 FLOPs.
  assert stats["by_kind"]["gemm (Triton)"] == pytest.approx(3.0)
  assert stats["tflop_by_kind"]["gemm (Triton)"] == pytest.approx(3 * 2 * 64 * 256 * 256 / 1e12)


def test_a_layer_slice_of_a_stack_counts_as_the_slice_not_the_stack(stats):
  # One dynamic-slice per trip takes the layer's w [256, 256] bf16 (128 KiB) out of the
  # [4, 256, 256] stack: read and written once each, not the 512 KiB stack.
  assert stats["by_kind"]["dynamic-slice fusion"] == 4
  assert stats["gb_by_kind"]["dynamic-slice fusion"] == pytest.approx(4 * 2 * 256 * 256 * 2 / 1e9)
  # Each trip writes h[:, :8] into the [4, 64, 8] ys stack in place: it reads and writes that
  # bf16 [64, 8] slice (and a 4-byte index), neither the stack nor all of h.
  assert stats["by_kind"]["dynamic-update-slice fusion"] == 4
  assert stats["gb_by_kind"]["dynamic-update-slice fusion"] == pytest.approx(4 * 2 * (64 * 8 * 2 + 4) / 1e9)


def test_roofline_takes_the_slower_of_bytes_and_flops_per_kind(stats):
  r = gpu_aot.roofline_ms(stats, bandwidth_tb_s=1.0, matmul_tflop_s=1e-3, attention_tflop_s=1.0,
                          launch_us=0.0)
  # At 1 GFLOP/s the GEMMs' 25.2 MFLOP take 25.2 ms, far more than their bytes at 1 TB/s.
  assert r["gemm (Triton)"] == pytest.approx(stats["tflop_by_kind"]["gemm (Triton)"] / 1e-3 * 1e3)
  assert r["copy"] == pytest.approx(stats["gb_by_kind"]["copy"] / 1.0)
  assert r["total"] == pytest.approx(sum(v for k, v in r.items() if k != "total"))
  launches = gpu_aot.roofline_ms(stats, bandwidth_tb_s=1e9, matmul_tflop_s=1e9, attention_tflop_s=1e9,
                                 launch_us=2.0)
  assert launches["total"] == pytest.approx(stats["kernels"] * 2e-3, rel=1e-6)


def test_targets_and_their_errors():
  assert set(gpu_aot.available_targets()) >= {"h100", "h200"}
  assert gpu_aot.device_memory_bytes("h100") == 81559 * 2 ** 20  # nvidia-smi's 81559 MiB
  assert gpu_aot.device_memory_bytes("h200") == 143771 * 2 ** 20
  with pytest.raises(SystemExit, match=r"--gpu-target='a100'.*available: h100, h200"):
    gpu_aot.target_config("a100")
  if importlib.util.find_spec("jax_cuda12_plugin") is None:  # the gpu-aot extra not installed
    with pytest.raises(SystemExit, match=r"no CUDA plugin here.*gpu-aot"):
      gpu_aot.devices("h100")
