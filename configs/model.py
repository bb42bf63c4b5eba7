"""Model sizes as a big_vision-style config: `get_config("moe-800m")` -> ml_collections.ConfigDict.

The named sizes live in str2_jax/model/sizes.py: the paper's moe-100m / moe-800m / moe-1b, the
torch-ref-* sizes the original code was timed at, and the CPU ladder ladder-0 ... ladder-6. The
training configs (configs/tiny.py, ladder.py, paper.py, torch_ref.py) build on these.
"""

import dataclasses

import ml_collections

from str2_jax.model import sizes


def get_config(arg: str = "ladder-2") -> ml_collections.ConfigDict:
    """`arg`: a size name, optionally with the sequence, e.g. "moe-100m" or "moe-100m,cpks"."""
    name, _, sequence = arg.partition(",")
    config = sizes.get(name, **({"sequence": sequence} if sequence else {}))
    return ml_collections.ConfigDict(dataclasses.asdict(config))
