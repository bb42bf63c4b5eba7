#!/usr/bin/env bash
# Baseline closed-loop scores (NR-CLS and R-CLS) of this repository's planners, on the synthetic
# validation split and on the real fixtures. Not comparable with nuPlan's Val14 (other scenarios,
# other maps, and the deviations the README lists). Resumable: a finished report is kept.
#   bash results/closed_loop/run.sh
set -euo pipefail
cd "$(dirname "$0")/../.."
PY=.venv/bin/python
OUT=results/closed_loop
[ -f cache/synthetic-n200-s0/manifest.json ] || $PY -m str2_jax.data.cache --source synthetic \
  --num-scenarios 200 --seed 0 --output cache/synthetic-n200-s0 --no-progress
if [ ! -f cache/av2-fixtures/manifest.json ]; then
  rm -rf /tmp/av2-fixtures && mkdir -p /tmp/av2-fixtures
  cp -r tests/fixtures/real/argoverse2/forecasting/* tests/fixtures/real/argoverse2/sensor/* /tmp/av2-fixtures/
  $PY -m str2_jax.data.cache --source av2 --input /tmp/av2-fixtures --output cache/av2-fixtures --no-progress
fi
[ -f cache/nuscenes-fixtures/manifest.json ] || $PY -m str2_jax.data.cache --source scenarionet \
  --input tests/fixtures/real/nuscenes-mini-scenarionet --output cache/nuscenes-fixtures --no-progress
run() {  # name cache split agents planner [args]
  local name=$1 cache=$2 split=$3 agents=$4 planner=$5; shift 5
  local out=$OUT/$name-$agents-$planner.json
  [ -f "$out" ] && return 0
  $PY -m str2_jax.simulate --cache "$cache" --split "$split" --agents "$agents" --planner "$planner" \
    --batch 8 --out "$out" "$@" | tee "$OUT/$name-$agents-$planner.txt"
}
for agents in log_replay idm; do
  run nuscenes cache/nuscenes-fixtures all $agents pdm_closed
  run av2 cache/av2-fixtures all $agents pdm_closed
  run nuscenes cache/nuscenes-fixtures all $agents constant_velocity --no-baselines
  run av2 cache/av2-fixtures all $agents constant_velocity --no-baselines
  run synthetic cache/synthetic-n200-s0 val $agents pdm_closed
  run synthetic cache/synthetic-n200-s0 val $agents constant_velocity --no-baselines
done
