#!/usr/bin/env bash
# Slurm: one task per host, all the host's accelerators per task.
#   sbatch --nodes=4 launch/slurm.sbatch
# JAX detects Slurm by itself (SLURM_NTASKS > 1): str2_jax.parallel.initialize() joins the job.
#SBATCH --job-name=str2
#SBATCH --ntasks-per-node=1
#SBATCH --gpus-per-node=8
#SBATCH --cpus-per-task=32
#SBATCH --time=24:00:00
#SBATCH --output=str2-%j-%t.log
set -euo pipefail
: "${STR2_COMMAND:=python -m str2_jax.train --config configs/str2_cks_100m.py --workdir runs/$SLURM_JOB_ID}"
srun --kill-on-bad-exit=1 bash -c "$STR2_COMMAND"
