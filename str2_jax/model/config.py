"""The one model config every model module reads (grug style: no per-module copies, no renames).

Sequence constants of the original STR2 (its paper and code): the 5 key points at future steps 79, 39, 19, 9, 4
(8, 4, 2, 1, 0.5 s, generated in this order), 80 future states at 10 Hz, 7 ego-state features.
"""

from __future__ import annotations

import dataclasses

from str2_jax.data import raster

KEY_POINT_STEPS = (79, 39, 19, 9, 4)
FUTURE = 80
EGO_FEATURES = 7
MOE_STRATEGIES = ("dropless", "blocked", "ragged", "dense", "capacity")
ATTENTION_IMPLS = (None, "xla", "cudnn", "cpu_fused")  # "xla" = None, jax's name for it


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    # backbone (Mixtral-style decoder)
    d_model: int = 64
    layers: int = 2
    heads: int = 4
    kv_heads: int = 2
    rope_theta: float = 10_000.0
    # None: XLA's attention (jax.nn.dot_product_attention's choice); "cudnn": its GPU flash kernel
    # (backbone); "cpu_fused": the fused XLA:CPU kernel of cpu_attention.py (backbone and ViT)
    attention_impl: str | None = None
    attention_block: int | None = 128  # query rows per block of causal attention (None: dense)
    # mixture of experts (moe.py)
    mlp: int = 256  # expert hidden width
    experts: int = 8
    top_k: int = 2
    moe_strategy: str = "dropless"  # one of MOE_STRATEGIES (moe.py)
    capacity_factor: float = 1.25  # moe_strategy="capacity" only (per sample)
    moe_block: int = 128  # rows per block of the `blocked` dropless dispatch
    balance_coef: float = 0.001  # HF Mixtral's router_aux_loss_coef, as the original
    balance_bias_rate: float = 0.0  # > 0: DeepSeek-V3 auxiliary-loss-free balancing (moe.py)
    z_coef: float = 0.0
    # ViT (vit.py)
    vit_width: int = 32
    vit_depth: int = 2
    vit_heads: int = 4
    vit_mlp: int | None = None  # default 4 x vit_width; the original's vit_intermediate_size is 768
    image: int = 224
    patch: int = 16
    frames: int = raster.FRAMES
    # sequence and heads (str2.py)
    sequence: str = "cks"  # cks | cpks
    proposals: int = 512
    proposal_mask_m: float = 30.0  # proposals farther than this (ADE, m) get no target mass
    head_mlp: int | None = None  # hidden width of the output heads; default 4 x d_model (n_inner)
    dtype: str = "float32"  # compute dtype; parameters stay f32
    scan_layers: bool = False  # the blocks as one lax.scan each, their parameters stacked [L, ...]
    remat: str = "none"  # recompute block activations in the backward pass: none | dots | full
    position_scale_m: float = 10.0  # metre quantities enter divided by this and leave multiplied

    def __post_init__(self):
        if self.sequence not in ("cks", "cpks"):
            raise ValueError(f"sequence must be 'cks' or 'cpks', not {self.sequence!r}")
        if self.d_model % self.heads or self.heads % self.kv_heads:
            raise ValueError(
                f"d_model {self.d_model}, heads {self.heads}, kv_heads {self.kv_heads}: "
                "heads must divide d_model and kv_heads divide heads"
            )
        if self.image % self.patch or self.vit_width % self.vit_heads:
            raise ValueError("the patch size must divide the image, and vit_heads the ViT width")
        if self.attention_impl not in ATTENTION_IMPLS:
            raise ValueError(
                f"attention_impl must be one of {ATTENTION_IMPLS}, not {self.attention_impl!r}"
            )
        if self.remat not in ("none", "dots", "full"):
            raise ValueError(f"remat must be 'none', 'dots' or 'full', not {self.remat!r}")
        if self.moe_strategy not in MOE_STRATEGIES:
            raise ValueError(
                f"unknown MoE strategy {self.moe_strategy!r}: one of {', '.join(MOE_STRATEGIES)}"
            )

    @property
    def head_dim(self) -> int:
        return self.d_model // self.heads

    @property
    def vit_mlp_width(self) -> int:
        return self.vit_mlp or 4 * self.vit_width

    @property
    def vit_channels(self) -> int:
        return raster.FRAME_CHANNELS

    @property
    def patches(self) -> int:
        """Patch tokens per canvas image (196 for 224 px images and 16 px patches)."""
        return (self.image // self.patch) ** 2

    @property
    def head_width(self) -> int:
        return self.head_mlp or 4 * self.d_model

    @property
    def context_len(self) -> int:
        return self.frames * (self.patches + 1)

    @property
    def key_point_start(self) -> int:
        return self.context_len + (self.proposals + FUTURE if self.sequence == "cpks" else 0)

    @property
    def state_start(self) -> int:
        return self.key_point_start + len(KEY_POINT_STEPS)

    @property
    def seq_len(self) -> int:
        return self.state_start + FUTURE

    # where the heads read the hidden states
    @property
    def proposal_readout(self) -> int:
        """The last candidate-proposal token (CPKS): the proposal head reads it."""
        return self.context_len + self.proposals - 1

    @property
    def key_point_readouts(self) -> slice:
        """Key point i is read one position before its own token (autoregressive)."""
        return slice(self.key_point_start - 1, self.state_start - 1)

    @property
    def state_positions(self) -> slice:
        """The 80 state tokens: the trajectory head reads all of them."""
        return slice(self.state_start, self.seq_len)
