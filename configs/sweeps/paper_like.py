"""The paper's scaling study for a cluster: CKS MoE-100m, MoE-800m and MoE-1b (str2_jax/model/
sizes.py) x D from 1% to 100% of a real cache, one seed, bf16, the original's recipe
(str2_jax.config.paper), one Slurm array task per point.

    python -m str2_jax.scaling.sweep --config configs/sweeps/paper_like.py --backend slurm --submit \\
        --config.overrides.data__cache_dir=/data/cache/nuplan

Set `data_sizes` to your cache's training windows (the defaults assume ~1M, as nuPlan's 0.7M+).
"""

from str2_jax.scaling.sweep import base


def get_config():
    c = base()
    c.directory = "sweeps/paper_like"
    c.train_config = "configs/paper.py"
    c.sizes = ("moe-100m", "moe-800m", "moe-1b")
    c.data_sizes = (10_000, 30_000, 100_000, 300_000, 1_000_000)
    c.batch_size = 128
    c.epochs = 20.0  # the original's 20 epochs ...
    c.min_steps = 2000
    c.max_steps = 200_000  # ... capped for the smallest D
    c.eval_points = 10
    c.overrides.data__source = "cache"
    c.overrides.data__cache_dir = "/data/cache/nuplan"
    c.overrides.data__workers = 8
    c.backend = "slurm"
    c.slurm_cpus = 16
    c.slurm_time = "48:00:00"
    return c
