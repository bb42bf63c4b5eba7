"""The CPU ladder (str2_jax/model/sizes.py: ladder-0 ... ladder-6, 0.2M to 22M parameters), CKS, on
synthetic data: the models of the CPU scaling sweeps (configs/sweeps/).

    python -m str2_jax.train --config configs/ladder.py:ladder-3 --workdir runs/ladder-3

Load balancing: DeepSeek-V3's auxiliary-loss-free bias (rate 0.01) on top of the original's 0.001
balance loss. Measured on ladder-2 over 2000 steps (results/ladder2_cks/README.md): with the
original's recipe alone the router sends every token to the same expert (max load / uniform 4.0 in
both layers, the most top-2 allows); with the bias the load stays within 1.3x of uniform and the
validation loss (teacher-forced trajectory L2) is 2.6x lower. The paper configs keep the
original's recipe.
"""

from str2_jax.config import base


def get_config(size: str = "ladder-2"):
    c = base(size)
    c.steps = 2000
    c.batch_size = 8
    c.optimizer.lr = 1e-3
    c.optimizer.warmup_steps = 50
    c.model.balance_bias_rate = 0.01
    c.data.synthetic_scenarios = 1000
    c.checkpoint.every = 250
    c.log.every = 20
    c.eval.every = 500
    c.eval.batches = 16
    return c
