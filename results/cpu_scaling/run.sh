#!/usr/bin/env bash
# The CPU scaling sweep of issue 14, end to end; resumable (finished points, the cache and the
# rule are kept), so rerun it after a kill or to extend a sweep.
#   bash results/cpu_scaling/run.sh
set -euo pipefail
cd "$(dirname "$0")/../.."
PY=.venv/bin/python
OUT=results/cpu_scaling
[ -f cache/synthetic-n3000-v04/manifest.json ] || $PY -m str2_jax.data.cache --source synthetic \
  --num-scenarios 3000 --seed 0 --val-fraction 0.04 --output cache/synthetic-n3000-v04 --no-progress
# 1. the lr calibration (3 lrs x 2 widths) and its rule ln lr* = a + b ln d_model
$PY -m str2_jax.scaling.sweep --config configs/sweeps/cpu_scaling_lr.py
cp sweeps/cpu_scaling_lr/results.jsonl $OUT/lr_calibration.jsonl
$PY -m str2_jax.scaling.lr_rule --results $OUT/lr_calibration.jsonl --out $OUT/lr_rule.json
# 2. L(N) on fresh data with cooldown branches, L(D) on nested scenario subsets (its two smallest at
# twice the budget, its smallest with ladder-2), then the bridge (the three smallest sizes on the full input)
for law in L_N L_D L_D_long L_D_larger bridge; do
  case $law in
    L_N) dir=sweeps/cpu_scaling_n ;;
    L_D) dir=sweeps/cpu_scaling_d_annealed ;;
    L_D_long) dir=sweeps/cpu_scaling_d_long ;;  # the two smallest subsets at twice the budget
    L_D_larger) dir=sweeps/cpu_scaling_d_larger ;;  # the smallest subset with ladder-2
    *) dir=sweeps/cpu_scaling_bridge ;;
  esac
  # a fresh checkout has no sweep folder: seed it with the committed lines, so that the finished
  # points are skipped (the unfinished ones start over: their checkpoints are not committed)
  if [ ! -f $dir/results.jsonl ] && [ -f $OUT/results_$law.jsonl ]; then
    mkdir -p $dir && cp $OUT/results_$law.jsonl $dir/results.jsonl
  fi
  $PY -m str2_jax.scaling.sweep --config configs/sweeps/cpu_scaling.py:$law || true
  [ -f $dir/results.jsonl ] && cp $dir/results.jsonl $OUT/results_$law.jsonl
done
# 3. the fits (only the points whose convergence flags pass). Every L(N) point trains the same
# samples, so these runs make no IsoFLOP profile (configs/sweeps/gpu15.py's do)
if [ -f $OUT/results_L_N.jsonl ]; then
  $PY -m str2_jax.scaling.fit --results $OUT/results_L_N.jsonl --law L_N --out $OUT/fit_L_N.json \
    --plot $OUT/fit_L_N.png --quiet || true
fi
if [ -f $OUT/results_bridge.jsonl ]; then  # the full input's L(N) over the bridge sizes
  $PY -m str2_jax.scaling.fit --results $OUT/results_bridge.jsonl --law L_N --out $OUT/fit_bridge.json \
    --holdout-largest 0 --quiet || true
fi
if [ -f $OUT/results_L_D.jsonl ]; then
  $PY -m str2_jax.scaling.fit --results $OUT/results_L_D.jsonl --law L_D --out $OUT/fit_L_D.json \
    --plot $OUT/fit_L_D.png --quiet || true
fi
