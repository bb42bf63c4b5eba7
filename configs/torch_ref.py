"""The four sizes the original PyTorch code was timed at on a 2-core CPU (float32, CKS; bench/
train_bench.py compares against those rates): torch-ref-d64 (batch 8), torch-ref-d128 (8),
torch-ref-d256 (8), torch-ref-100m (2).

    python -m str2_jax.train --config configs/torch_ref.py:torch-ref-d128 --workdir runs/d128
"""

from str2_jax.config import base

BATCH = {"torch-ref-d64": 8, "torch-ref-d128": 8, "torch-ref-d256": 8, "torch-ref-100m": 2}


def get_config(size: str = "torch-ref-d64"):
    c = base(size)
    c.batch_size = BATCH[size]
    c.steps = 1000
    return c
