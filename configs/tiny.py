"""The README's first run: a ~0.2M-parameter STR2-CKS on 200 synthetic scenarios, a few minutes on
a 2-core CPU. The loss (m²) falls from ~1300 to ~80; the run checkpoints, logs and evaluates.

    python -m str2_jax.train --config configs/tiny.py --workdir runs/tiny
"""

from str2_jax.config import base


def get_config():
    c = base("ladder-0")
    c.steps = 150
    c.batch_size = 8
    c.optimizer.lr = 2e-3  # tiny models and short runs want a larger step than the original's 5e-5
    c.optimizer.warmup_steps = 10
    c.checkpoint.every = 50
    c.log.every = 5
    c.eval.batches = 4
    return c
