#!/usr/bin/env bash
# The balance measurement: ladder-2 CKS, 2000 steps, the original's coefficient 0.001 against 0.01.
cd "$(dirname "$0")/.."
run() {  # core coef
  XLA_FLAGS="--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1" taskset -c "$1" \
  .venv/bin/python -m str2_jax.train --config configs/ladder.py:ladder-2 --workdir "runs/ladder2_bal$2" \
    --config.steps=2000 --config.optimizer.lr=1e-3 --config.optimizer.warmup_steps=100 \
    --config.data.synthetic_scenarios=1000 --config.eval.every=500 --config.eval.batches=32 \
    --config.checkpoint.every=250 --config.model.balance_coef="$2" --config.log.progress=false \
    > "runs/ladder2_bal$2.log" 2>&1
}
run 0 0.001 &
run 1 0.01 &
wait
