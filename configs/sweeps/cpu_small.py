"""A scaling sweep for one 2-core CPU: 5 CKS ladder sizes (ladder-0 ... ladder-4: 0.06M to 3.2M
non-embedding parameters, 1.7 decades) x 4 data sizes (250 ... 8000 windows, 1.5 decades) on 4000
synthetic scenarios (~39k training windows, so the largest D is a subset), one seed.

    python -m str2_jax.sweep --config configs/sweeps/cpu_small.py
    python -m str2_jax.scaling.fit --results sweeps/cpu_small/results.jsonl --law L_N --out fit_N.json

Each run trains 1.5 epochs over its D (60 to 1500 steps of batch 8) with 3 validation evaluations of
16 batches; the reported loss is the minimum of that curve. Not yet run to completion: the hour on
2 cores is an estimate that the ladder-3/4 points at D = 8000 will likely exceed.
"""

from str2_jax.sweep import base


def get_config():
    c = base()
    c.directory = "sweeps/cpu_small"
    c.train_config = "configs/ladder.py"
    c.sizes = ("ladder-0", "ladder-1", "ladder-2", "ladder-3", "ladder-4")
    c.data_sizes = (250, 1000, 3000, 8000)
    c.epochs = 1.5
    c.min_steps = 60
    c.max_steps = 1500
    c.eval_points = 3
    c.overrides.data__synthetic_scenarios = 4000
    c.overrides.eval__batches = 16
    c.overrides.optimizer__lr = 1e-3
    c.overrides.optimizer__warmup_steps = 30
    c.parallel = 2
    return c
