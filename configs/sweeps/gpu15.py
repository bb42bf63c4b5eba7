"""The one-GPU scaling sweep (issue 14): L(N) for ladder-0 .. ladder-5 and 3-budget IsoFLOP
profiles in at most 8 minutes of one GPU, start-up included (str2_jax/scaling/gpu_sweep.py).

    python -m str2_jax.scaling.gpu_sweep --config configs/sweeps/gpu15.py --out $OUT
    python -m str2_jax.scaling.gpu_sweep --config configs/sweeps/gpu15.py --out /tmp/g --dry-run

The full input (16 px patches, 873 tokens), batch 64, WSD; ladder-0 .. ladder-2 train as one vmap
over 2 seeds x 3 lrs (0.5, 1, 2 x the rule's). The lr rule is the CPU calibration's
(results/cpu_scaling/lr_rule.json) when it exists, else 2e-3 at every width, and timing.json
says which.
"""

import json
import os
from pathlib import Path

import ml_collections

RULE = Path("results/cpu_scaling/lr_rule.json")


def get_config(arg: str = ""):
    c = ml_collections.ConfigDict()
    c.sizes = ("ladder-0", "ladder-1", "ladder-2", "ladder-3", "ladder-4", "ladder-5")
    c.vmap_sizes = ("ladder-0", "ladder-1", "ladder-2")
    c.seeds = (0, 1)
    c.lr_factors = (0.5, 1.0, 2.0)
    if RULE.exists():
        rule = json.loads(RULE.read_text())
        c.lr_rule, c.lr_rule_source = (rule["a"], rule["b"]), str(RULE)
    else:
        c.lr_rule, c.lr_rule_source = (
            (float(__import__("math").log(2e-3)), 0.0),
            "uncalibrated: 2e-3",
        )
    c.model_overrides = ml_collections.ConfigDict({"balance_bias_rate": 0.01})  # the ladder's
    c.patch = 16
    c.batch_size = 64
    c.eval_batch_size = 64
    c.scenarios = 4000  # generated on the host's cores
    c.data_workers = min(os.cpu_count() or 1, 16)  # cache-building processes (0: in the sweep's)
    c.val_fraction = 0.05
    c.workers = 8  # grain worker processes feeding the step
    c.budget_s = 480.0  # the whole run, start-up included
    c.eval_reserve_s = 60.0
    c.timing_steps = 3
    c.min_steps = 40
    c.max_steps = 1_000_000  # the time budget decides
    c.log_every = 10
    c.warmup_fraction, c.warmup_cap, c.cooldown_fraction = 0.05, 500, 0.2
    if arg == "dry-run":  # a CPU proof of the whole path
        c.sizes, c.vmap_sizes = ("ladder-00", "ladder-01"), ("ladder-00",)
        c.seeds, c.lr_factors = (0,), (1.0, 2.0)
        c.patch, c.batch_size, c.eval_batch_size = 32, 8, 16
        c.scenarios, c.val_fraction, c.workers, c.data_workers = 40, 0.2, 0, 0
        c.budget_s, c.eval_reserve_s = 60.0, 15.0
        # 8 steps whatever the machine's speed: the tests check the points
        c.timing_steps, c.min_steps, c.max_steps, c.log_every = 1, 8, 8, 2
    return c
