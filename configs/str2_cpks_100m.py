"""STR2-CPKS with the paper's MoE-100m backbone (paper Table I) and the original's training settings
(str2_jax.config.paper)."""

from str2_jax.config import paper


def get_config():
    return paper("moe-100m", "cpks")
