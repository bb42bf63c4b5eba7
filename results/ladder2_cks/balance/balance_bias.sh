#!/usr/bin/env bash
# The third arm of the balance measurement: DeepSeek-V3's auxiliary-loss-free bias (rate 0.01),
# with the original's aux coefficient 0.001 kept.
cd "$(dirname "$0")/.."
XLA_FLAGS="--xla_cpu_multi_thread_eigen=false" taskset -c 0,1 \
.venv/bin/python -m str2_jax.train --config configs/ladder.py:ladder-2 --workdir runs/ladder2_bias0.01 \
  --config.steps=2000 --config.optimizer.lr=1e-3 --config.optimizer.warmup_steps=100 \
  --config.data.synthetic_scenarios=1000 --config.eval.every=500 --config.eval.batches=32 \
  --config.checkpoint.every=250 --config.model.balance_bias_rate=0.01 --config.log.progress=false \
  > runs/ladder2_bias0.01.log 2>&1
