#!/usr/bin/env bash
# Multi-host Cloud TPU training on GKE as a JobSet (one pod per TPU VM host).
# jax.distributed.initialize() auto-detects the TPU slice from the environment GKE sets
# (TPU_WORKER_HOSTNAMES, TPU_WORKER_ID), so the command is the same on every host.
#
#   IMAGE=us-docker.pkg.dev/PROJ/damvla:latest WORKDIR=/mnt/shared/runs/bridge \
#     launch/gke_tpu.sh bridge [--config.k=v ...]            # prints + applies the manifest
#   DRY_RUN=1 launch/gke_tpu.sh bridge                       # only prints it
#
# Defaults: a v5e 4x4 slice (16 chips = 4 hosts x 4 chips). WORKDIR must be a POSIX path on
# storage every host mounts (Filestore/NFS volume added to the pod spec): train.py writes
# metrics.jsonl and config.json with plain file I/O, so gs:// URLs are not supported yet.
# Needs the JobSet controller installed in the cluster.
set -euo pipefail
CONFIG=${1:?usage: launch/gke_tpu.sh CONFIG [--config.k=v ...]}; shift
IMAGE=${IMAGE:?set IMAGE to a container with damvla_jax and jax[tpu] installed}
WORKDIR=${WORKDIR:?set WORKDIR (a shared mount, e.g. /mnt/shared/runs/NAME)}
NAME=${NAME:-damvla-$(echo "$CONFIG" | tr '_.' '--')}
ACCEL=${ACCEL:-tpu-v5-lite-podslice}
TOPOLOGY=${TOPOLOGY:-4x4}
HOSTS=${HOSTS:-4}
CHIPS_PER_HOST=${CHIPS_PER_HOST:-4}
EXTRA=""
for a in "$@"; do EXTRA+=", \"$a\""; done
manifest=$(cat <<YAML
apiVersion: jobset.x-k8s.io/v1alpha2
kind: JobSet
metadata:
  name: ${NAME}
  annotations:
    alpha.jobset.sigs.k8s.io/exclusive-topology: cloud.google.com/gke-nodepool
spec:
  failurePolicy:
    maxRestarts: 3          # a restart re-runs the command: it resumes from the last checkpoint
  replicatedJobs:
  - name: workers
    replicas: 1
    template:
      spec:
        parallelism: ${HOSTS}
        completions: ${HOSTS}
        backoffLimit: 0
        template:
          spec:
            restartPolicy: Never
            nodeSelector:
              cloud.google.com/gke-tpu-accelerator: ${ACCEL}
              cloud.google.com/gke-tpu-topology: ${TOPOLOGY}
            containers:
            - name: train
              image: ${IMAGE}
              command: ["python", "-m", "damvla_jax.train", "--config=${CONFIG}", "--workdir=${WORKDIR}"${EXTRA}]
              resources:
                limits:
                  google.com/tpu: ${CHIPS_PER_HOST}
YAML
)
echo "$manifest"
if [[ -z ${DRY_RUN:-} ]]; then
  echo "$manifest" | kubectl apply -f -
fi
