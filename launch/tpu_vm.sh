#!/usr/bin/env bash
# Cloud TPU VM (a pod slice): the same command on every worker; JAX detects the TPU pod by itself.
#   TPU_NAME=my-v5e-32 ZONE=us-west4-a launch/tpu_vm.sh
# Set STR2_COMMAND to change what runs; the repository must be at ~/str2_jax on every worker
# (e.g. `gcloud compute tpus tpu-vm scp --recurse . $TPU_NAME:~/str2_jax --worker=all --zone $ZONE`).
set -euo pipefail
: "${TPU_NAME:?set TPU_NAME}" "${ZONE:?set ZONE}"
: "${STR2_COMMAND:=python -m str2_jax.train --config configs/paper.py:moe-800m --workdir gs://YOUR_BUCKET/runs/str2}"
gcloud compute tpus tpu-vm ssh "$TPU_NAME" --zone "$ZONE" --worker=all \
  --command "cd ~/str2_jax && pip install -q -e . && $STR2_COMMAND"
