"""The lr calibration of the cpu_scaling sweep (issue 14): 4 peak lrs x 2 widths (ladder-0, d 32,
and ladder-2, d 64) on WSD, fresh data, the cpu_scaling family (32 px patches: 285 tokens).

    python -m str2_jax.data.cache --source synthetic --num-scenarios 3000 --seed 0 \\
        --val-fraction 0.04 --output cache/synthetic-n3000-v04
    python -m str2_jax.scaling.sweep --config configs/sweeps/cpu_scaling_lr.py
    python -m str2_jax.scaling.lr_rule --results sweeps/cpu_scaling_lr/results.jsonl \\
        --out results/cpu_scaling/lr_rule.json

lr_rule.py fits ln lr* = a + b ln d_model through the two widths' optima; cpu_scaling.py takes
(a, b) as its `lr_rule`.
"""

from str2_jax.scaling.sweep import base

CACHE = "cache/synthetic-n3000-v04"  # 3000 scenarios: ~28k training windows, ~120 validation


def family(c):
    """The cpu_scaling family, shared by the calibration and the sweep: 32 px patches on the same
    224 px rasters (4 x (49 + 1) + 5 + 80 = 285 tokens instead of 873), WSD with a 5 % warm-up,
    the validation loss pooled over the whole validation split (loss on every window, generation
    on the first 4 batches for the ADE and OLS beside it)."""
    c.train_config = "configs/ladder.py"
    c.batch_size = 8
    c.schedule = "wsd"
    c.overrides.model__patch = 32
    c.overrides.data__source = "cache"  # the prebuilt cache above, as it is
    c.overrides.data__cache_dir = CACHE
    c.overrides.eval__batches = 0
    c.overrides.eval__batch_size = 16
    c.overrides.eval__generate_batches = 4
    c.overrides.log__every = 10
    c.checkpoint_every = 200  # a killed point resumes from at most 200 steps back
    c.parallel = 2
    return c


def get_config():
    c = family(base())
    c.directory = "sweeps/cpu_scaling_lr"
    c.sizes = ("ladder-0", "ladder-2")
    c.data_sizes = (0,)  # the whole training split: 6400 samples are under a quarter epoch
    c.budget_samples = 6400  # 800 steps
    c.eval_points = 1
    c.lrs = (7e-4, 2e-3, 6e-3, 1.8e-2)  # 1.8e-2 added: ladder-0 still improved at 6e-3
    return c
