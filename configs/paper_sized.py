"""Any paper-sized backbone with the original's recipe, by name: the train config of
configs/sweeps/paper_like.py (`--config configs/paper_sized.py:moe-800m`)."""

from str2_jax.config import paper


def get_config(size: str = "moe-100m"):
    return paper(size, "cks")
