"""The paper's backbones (paper Table I: moe-100m, moe-800m, moe-1b) with the original's recipe
(str2_jax.config.paper: AdamW 5e-5, weight decay 0.01, 50 warm-up steps, cosine with hard
restarts, batch 128, bf16 compute), CKS or CPKS:

    python -m str2_jax.train --config configs/paper.py:size=moe-800m,sequence=cpks --workdir runs/cpks800m
    python -m str2_jax.train --config configs/paper.py:moe-100m --workdir runs/cks100m   # sequence=cks

A sweep passes the bare size (configs/sweeps/paper_like.py).
"""

from str2_jax.config import paper, parse_arg


def get_config(arg: str = "size=moe-100m,sequence=cks"):
    a = parse_arg(arg, size="moe-100m", sequence="cks")
    return paper(a.size, a.sequence)
