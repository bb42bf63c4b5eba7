"""A scaling sweep for one 2-core CPU in about an hour: 5 CKS ladder sizes (ladder-0 ... ladder-4:
0.058M to 6.7M non-embedding parameters, 2.1 decades) x 4 data sizes (100 ... 3200 training windows,
1.5 decades) on 1000 synthetic scenarios (9.7k training windows; each D is a fixed subset of the next),
one seed, two points at a time on one core each.

    python -m str2_jax.scaling.sweep --config configs/sweeps/cpu_small.py
    python -m str2_jax.scaling.fit --results sweeps/cpu_small/results.jsonl --law L_N --out fit_N.json

The compute is what one CPU-hour allows, not what convergence needs: each run trains
clip(2 epochs of D, 60, 120) steps of batch 8 (so the large-D points see under one epoch) and
evaluates twice on 64 validation windows; the reported loss is the lower of the two.
"""

from str2_jax.scaling.sweep import base


def get_config():
    c = base()
    c.directory = "sweeps/cpu_small"
    c.train_config = "configs/ladder.py"
    c.sizes = ("ladder-0", "ladder-1", "ladder-2", "ladder-3", "ladder-4")
    c.data_sizes = (100, 300, 1000, 3200)
    c.epochs = 2.0
    c.min_steps = 60
    c.max_steps = 120
    c.eval_points = 2
    c.overrides.data__synthetic_scenarios = 1000
    c.overrides.data__cache_dir = ""  # "": cache/synthetic-n1000-s0
    c.overrides.eval__batches = 4
    c.overrides.eval__batch_size = 16
    c.overrides.optimizer__lr = 1e-3
    c.overrides.optimizer__warmup_steps = 20
    c.parallel = 2
    return c
