"""The CPU ladder (str2_jax/model/sizes.py: ladder-0 ... ladder-6, 0.2M to 22M parameters), CKS, on
synthetic data: the models of the CPU scaling sweep (configs/sweeps/cpu_small.py).

    python -m str2_jax.train --config configs/ladder.py:ladder-3 --workdir runs/ladder-3
"""

from str2_jax.config import base


def get_config(size: str = "ladder-2"):
    c = base(size)
    c.steps = 2000
    c.batch_size = 8
    c.optimizer.lr = 1e-3
    c.optimizer.warmup_steps = 50
    c.data.synthetic_scenarios = 1000
    c.checkpoint.every = 250
    c.log.every = 20
    c.eval.every = 500
    c.eval.batches = 16
    return c
