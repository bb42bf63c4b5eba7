#!/usr/bin/env bash
# A scenario cache built by a Slurm array: task i builds its contiguous range of shards into the
# build's partial folder (on a filesystem every node sees), then one job that waits for all of
# them merges the index and the manifest and moves the cache into place. A failed or killed task
# is rerun with the same command: its finished shards are kept.
#   TASKS=32 CPUS=16 CACHE_ARGS="--source nuplan --input $NUPLAN_DATA_ROOT/nuplan-v1.1/splits/trainval \
#     --maps $NUPLAN_MAPS_ROOT --output /shared/caches/nuplan-trainval --shards 512" bash launch/slurm_cache.sh
set -euo pipefail
: "${TASKS:?set TASKS, the number of array tasks}" "${CACHE_ARGS:?set CACHE_ARGS, the cache build arguments}"
CPUS=${CPUS:-8}
PYTHON=${PYTHON:-python}
SBATCH_ARGS=${SBATCH_ARGS:-}
build="$PYTHON -m str2_jax.data.cache $CACHE_ARGS --workers $CPUS --no-progress"
# shellcheck disable=SC2086
array=$(sbatch --parsable $SBATCH_ARGS --job-name=str2-cache --cpus-per-task="$CPUS" \
  --array="0-$((TASKS - 1))" --output=str2-cache-%A-%a.log \
  --wrap "$build --task \$SLURM_ARRAY_TASK_ID --num-tasks $TASKS")
# shellcheck disable=SC2086
merge=$(sbatch --parsable $SBATCH_ARGS --job-name=str2-cache-merge --dependency="afterok:$array" \
  --output=str2-cache-%j-merge.log --wrap "$build --merge")
echo "cache build: array job $array ($TASKS tasks), merge job $merge"
