#!/usr/bin/env bash
# N processes x D CPU devices on this machine, talking through jax.distributed (gloo).
# Exercises the multi-host code path (per-process data share, global batch assembly,
# multi-process orbax saves) without a cluster.
#
#   launch/local_multiprocess.sh NUM_PROCESSES DEVICES_PER_PROCESS --config=debug --workdir=DIR [--config.k=v ...]
#
# Process 0 logs to the terminal; process i>0 to DIR/process_<i>.log. Exits non-zero if any
# process fails. PORT (default: a free one) picks the coordinator port; PYTHON the interpreter.
set -euo pipefail
if [[ $# -lt 3 ]]; then
  sed -n '2,10p' "$0"; exit 2
fi
NPROC=$1; NDEV=$2; shift 2
PYTHON=${PYTHON:-python}
PORT=${PORT:-$("$PYTHON" -c 'import socket; s=socket.socket(); s.bind(("localhost",0)); print(s.getsockname()[1])')}
WORKDIR=""
for a in "$@"; do [[ $a == --workdir=* ]] && WORKDIR=${a#--workdir=}; done
[[ -n $WORKDIR ]] || { echo "local_multiprocess.sh: --workdir=DIR is required" >&2; exit 2; }
mkdir -p "$WORKDIR"
export JAX_PLATFORMS=cpu
export XLA_FLAGS="--xla_force_host_platform_device_count=$NDEV --xla_cpu_enable_concurrency_optimized_scheduler=false ${XLA_FLAGS_EXTRA:-}"
pids=()
for ((i = NPROC - 1; i >= 0; i--)); do
  args=("$@" --coordinator="localhost:$PORT" --num-processes="$NPROC" --process-id="$i")
  if [[ $i -eq 0 ]]; then
    "$PYTHON" -m damvla_jax.train "${args[@]}" &
  else
    "$PYTHON" -m damvla_jax.train "${args[@]}" > "$WORKDIR/process_$i.log" 2>&1 &
  fi
  pids+=($!)
done
status=0
for pid in "${pids[@]}"; do wait "$pid" || status=$?; done
if [[ $status -ne 0 ]]; then
  echo "local_multiprocess.sh: a process failed (exit $status); see $WORKDIR/process_*.log" >&2
fi
exit $status
