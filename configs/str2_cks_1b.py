"""STR2-CKS with the paper's MoE-1b backbone (paper Table I) and the original's training settings
(str2_jax.config.paper)."""

from str2_jax.config import paper


def get_config():
    return paper("moe-1b", "cks")
