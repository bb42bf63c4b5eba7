#!/usr/bin/env bash
# Baseline closed-loop scores (NR-CLS and R-CLS) of this repository's planners, on the synthetic
# validation split and on the real fixtures. Not comparable with nuPlan's Val14 (other scenarios,
# other maps, and the deviations the README lists). Resumable: a finished report is kept.
#   bash results/closed_loop/run.sh
# R-CLS: on the first 4 synthetic validation scenarios (the baselines' first runs), on the real
# fixtures, and on the whole synthetic validation split (last, the costliest).
set -euo pipefail
cd "$(dirname "$0")/../.."
PY=.venv/bin/python
OUT=results/closed_loop
W2=cache/synthetic-w2-n200-s0
ensure_cache() {  # builds a cache the first time a report needs it
  [ -f "$1/manifest.json" ] && return 0
  case $1 in
    cache/synthetic-n200-s0 | $W2)  # 200 scenarios, seed 0, in today's world version (2): the
      # world-1 rows' cache cannot be rebuilt, their reports are kept
      $PY -m str2_jax.data.cache --source synthetic --num-scenarios 200 --seed 0 --output "$1" --no-progress ;;
    cache/av2-fixtures)
      rm -rf /tmp/av2-fixtures && mkdir -p /tmp/av2-fixtures
      cp -r tests/fixtures/real/argoverse2/forecasting/* tests/fixtures/real/argoverse2/sensor/* /tmp/av2-fixtures/
      $PY -m str2_jax.data.cache --source av2 --input /tmp/av2-fixtures --output "$1" --no-progress ;;
    cache/nuscenes-fixtures)
      $PY -m str2_jax.data.cache --source scenarionet \
        --input tests/fixtures/real/nuscenes-mini-scenarionet --output "$1" --no-progress ;;
  esac
}
run() {  # name cache split agents planner [args]
  local name=$1 cache=$2 split=$3 agents=$4 planner=$5; shift 5
  local out=$OUT/$name-$agents-$planner.json
  [ -f "$out" ] && return 0
  ensure_cache "$cache"
  $PY -m str2_jax.simulate --cache "$cache" --split "$split" --agents "$agents" --planner "$planner" \
    --batch 8 --out "$out" "$@" | tee "$OUT/$name-$agents-$planner.txt"
}
run nuscenes cache/nuscenes-fixtures all log_replay pdm_closed
run av2 cache/av2-fixtures all log_replay pdm_closed
run nuscenes cache/nuscenes-fixtures all log_replay constant_velocity --no-baselines
run av2 cache/av2-fixtures all log_replay constant_velocity --no-baselines
run synthetic cache/synthetic-n200-s0 val log_replay pdm_closed
run synthetic cache/synthetic-n200-s0 val log_replay constant_velocity --no-baselines
# STR2 in closed loop (issue 15): the retrained ladder-2 CKS model with its 21 candidates (str2) and
# alone (str2_raw)
MODEL=(--config configs/ladder.py:ladder-2 --checkpoint results/ladder2_cks)
run synthetic cache/synthetic-n200-s0 val log_replay str2_raw --no-baselines "${MODEL[@]}"
run av2 cache/av2-fixtures all log_replay str2_raw --no-baselines "${MODEL[@]}"
run nuscenes cache/nuscenes-fixtures all log_replay str2_raw --no-baselines "${MODEL[@]}"
run av2 cache/av2-fixtures all log_replay str2 --no-baselines "${MODEL[@]}"
run nuscenes cache/nuscenes-fixtures all log_replay str2 --no-baselines "${MODEL[@]}"
run synthetic cache/synthetic-n200-s0 val log_replay str2 --no-baselines "${MODEL[@]}"
# World version 2 of the synthetic world (the kinematics fix; README "The synthetic world"): the
# rows above are on a version 1 cache. NR on its validation split, and log replay on all 200
run synthw2all $W2 all log_replay log_replay --no-baselines
run synthw2 $W2 val log_replay constant_velocity --no-baselines
run synthw2 $W2 val log_replay pdm_closed
run synthw2 $W2 val log_replay str2 --no-baselines "${MODEL[@]}"
run synthw2 $W2 val log_replay str2_raw --no-baselines "${MODEL[@]}"
# R-CLS with nuPlan's IDM agents as ported in sim/agents.py (lazy route growth, footprint gaps, stop
# lines): the world-2 validation split and the real fixtures; the baselines first, STR2 last
run synthw2 $W2 val idm pdm_closed
run av2 cache/av2-fixtures all idm pdm_closed
run nuscenes cache/nuscenes-fixtures all idm pdm_closed
run synthw2 $W2 val idm constant_velocity --no-baselines
run av2 cache/av2-fixtures all idm constant_velocity --no-baselines
run nuscenes cache/nuscenes-fixtures all idm constant_velocity --no-baselines
run av2 cache/av2-fixtures all idm str2 --no-baselines "${MODEL[@]}"
run nuscenes cache/nuscenes-fixtures all idm str2 --no-baselines "${MODEL[@]}"
run synthw2 $W2 val idm str2 --no-baselines "${MODEL[@]}"
run av2 cache/av2-fixtures all idm str2_raw --no-baselines "${MODEL[@]}"
run nuscenes cache/nuscenes-fixtures all idm str2_raw --no-baselines "${MODEL[@]}"
run synthw2 $W2 val idm str2_raw --no-baselines "${MODEL[@]}"
# The `idm` planner along nuPlan's breadth-first path (IDM_VERSION 2, `sim/idm_route.py`; it followed
# the route's lanes before): its own reports, in place of the older baselines
run synthw2 $W2 val log_replay idm --no-baselines
run av2 cache/av2-fixtures all log_replay idm --no-baselines
run nuscenes cache/nuscenes-fixtures all log_replay idm --no-baselines
run synthw2 $W2 val idm idm --no-baselines
run av2 cache/av2-fixtures all idm idm --no-baselines
run nuscenes cache/nuscenes-fixtures all idm idm --no-baselines
