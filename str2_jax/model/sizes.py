"""Named model sizes: the paper's backbones, the four configs the original was timed at on this
machine class (for bench/train_bench.py), and a ladder of small sizes for CPU scaling sweeps.

Paper (Table I), all with 8 kv heads, 8 experts, top-2, a 12-layer ViT whose width is half of d and
whose MLP is 768 wide at every size (the original's `vit_intermediate_size`): MoE-100m d 320 /
16 layers / hidden 1280 / 16 heads; MoE-800m 512 / 32 / 2048 / 32; MoE-1b 1024 / 16 / 4096 / 16.
Every size has output heads of hidden width 4 d (the original's `n_inner`, ModelConfig.head_mlp).
The ladder keeps a ViT MLP of 4 x its ViT width.
"""

from __future__ import annotations

import dataclasses

from str2_jax.model.str2 import ModelConfig


def _size(d, layers, heads, kv, mlp, vit_depth, **kw) -> ModelConfig:
    return ModelConfig(
        d_model=d,
        layers=layers,
        heads=heads,
        kv_heads=kv,
        mlp=mlp,
        vit_width=d // 2,
        vit_depth=vit_depth,
        vit_heads=heads,
        **kw,
    )


SIZES: dict[str, ModelConfig] = {
    # the paper's backbones
    "moe-100m": _size(320, 16, 16, 8, 1280, 12, vit_mlp=768),
    "moe-800m": _size(512, 32, 32, 8, 2048, 12, vit_mlp=768),
    "moe-1b": _size(1024, 16, 16, 8, 4096, 12, vit_mlp=768),
    # the original's PyTorch timings on a 2-core CPU (ViT MLP 4 x width, ViT heads = backbone heads)
    "torch-ref-d64": _size(64, 2, 4, 2, 256, 2),
    "torch-ref-d128": _size(128, 4, 8, 4, 512, 4),
    "torch-ref-d256": _size(256, 8, 8, 8, 1024, 6),
    "torch-ref-100m": dataclasses.replace(_size(320, 16, 16, 8, 1280, 12), vit_width=160),
    # CPU sweep ladder: 0.2M to 22M parameters in total (0.06M to 21M non-embedding); ladder-00
    # and ladder-01 (17k and 37k non-embedding at 32 px patches) start the cpu_scaling sweep's
    # 2 decades near 25k
    "ladder-00": _size(16, 1, 2, 1, 32, 1),
    "ladder-01": _size(24, 1, 2, 1, 48, 1),
    "ladder-0": _size(32, 1, 2, 1, 64, 1),
    "ladder-1": _size(48, 2, 4, 2, 128, 1),
    "ladder-2": _size(64, 2, 4, 2, 256, 2),
    "ladder-3": _size(96, 3, 4, 2, 384, 2),
    "ladder-4": _size(128, 4, 8, 4, 512, 3),
    "ladder-5": _size(160, 4, 8, 4, 640, 3),
    "ladder-6": _size(192, 6, 8, 4, 768, 4),
}


def get(name: str, **overrides) -> ModelConfig:
    """A named size, with field overrides (e.g. sequence="cpks")."""
    if name not in SIZES:
        import difflib

        close = difflib.get_close_matches(name, SIZES, n=1)
        raise KeyError(
            f"unknown model size {name!r}"
            + (f"; did you mean {close[0]!r}?" if close else f"; known: {sorted(SIZES)}")
        )
    return dataclasses.replace(SIZES[name], **overrides)
