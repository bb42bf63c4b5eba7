"""Parameter and FLOP counts of an STR2 config, for scaling plots and MFU.

`counts(config)` counts the real parameter shapes (`jax.eval_shape` of `init`, nothing allocated);
`formula(config)` computes the same totals from the dimensions alone, as an independent check:

    ViT (width w, depth Lv, MLP m, patch p, channels C, P patches):
        patch embedding p^2 C w + w;  position table P w;
        per block 4 w^2 (attention) + 2 w m + m + w (MLP) + 4 w (two LayerNorms);  final LayerNorm 2 w
    backbone (d, layers L, heads H, kv heads Kv, head dim hd = d / H, expert hidden h, E experts):
        per layer d (H + 2 Kv) hd + H hd d (attention) + d E (router) + 3 E d h (SwiGLU experts) + 2 d (RMSNorms)
        (+ E for the selection bias of auxiliary-loss-free balancing);
        final RMSNorm d
    input embeddings: ego state 8 d, key point 3 d, state query d, patch projection (2 w + 1) d when 2 w != d;
        CPKS: candidates 241 d, proposal points 4 d
    heads (residual MLP d -> n -> o, n = head_width = 4 d by default): d n + n + 2 n + (n + d) o + o,
        for the key points (o = 2), the trajectory (o = 3) and, CPKS, the proposals (o = K)

Active parameters per token count top_k of the E experts. Non-embedding parameters (Kaplan's N)
leave out the input embeddings and the position table: the patch embedding, the ViT position table,
the ego-state, key-point, state-query and proposal embeddings.
"""

from __future__ import annotations

import jax

from str2_jax.model import layers, str2
from str2_jax.model.str2 import FUTURE, KEY_POINT_STEPS, ModelConfig

_INPUT_EMBEDDINGS = (
    "ego_embed",
    "key_point_embed",
    "state_query",
    "candidate_embed",
    "proposal_point_embed",
)
_HEADS = ("key_point_head", "trajectory_head", "proposal_head")


def counts(config: ModelConfig) -> dict[str, int]:
    """total / active / nonembed parameters, each also split into vit / backbone / heads."""
    shapes = jax.eval_shape(lambda: str2.init(config, jax.random.key(0)))
    vit_all = layers.count(shapes["vit"])
    vit_embed = layers.count(shapes["vit"]["patch_embed"]) + layers.count(
        shapes["vit"]["pos_embed"]
    )
    embeds = sum(layers.count(shapes[k]) for k in _INPUT_EMBEDDINGS if k in shapes)
    backbone = (
        layers.count(shapes["backbone"]) + layers.count(shapes.get("patch_proj", {})) + embeds
    )
    heads = sum(layers.count(shapes[k]) for k in _HEADS if k in shapes)
    blocks = shapes["backbone"]["blocks"]  # a list, or one tree stacked over the layers
    experts = sum(
        layers.count({k: v for k, v in b["moe"].items() if k not in ("router", "router_bias")})
        for b in (blocks if isinstance(blocks, list) else [blocks])
    )
    inactive = experts - experts * config.top_k // config.experts
    out = {
        "total": vit_all + backbone + heads,
        "vit": vit_all,
        "backbone": backbone,
        "heads": heads,
    }
    out.update(active=out["total"] - inactive, active_backbone=backbone - inactive)
    out.update(
        nonembed=out["total"] - vit_embed - embeds,
        nonembed_vit=vit_all - vit_embed,
        nonembed_backbone=backbone - embeds,
        nonembed_heads=heads,
    )
    return out


def formula(config: ModelConfig) -> dict[str, int]:
    """total, active and nonembed from the closed forms in the module docstring."""
    c = config
    w, m = c.vit_width, c.vit_mlp_width
    vit_embed = c.patch**2 * c.vit_channels * w + w + c.patches * w
    vit_total = vit_embed + c.vit_depth * (4 * w * w + 2 * w * m + m + w + 4 * w) + 2 * w
    d, hd = c.d_model, c.head_dim
    per_layer_shared = (
        d * (c.heads + 2 * c.kv_heads) * hd + c.heads * hd * d + d * c.experts + 2 * d
    ) + (c.experts if c.balance_bias_rate > 0 else 0)  # the selection bias
    per_layer_experts = 3 * config.experts * d * config.mlp
    backbone_core = config.layers * (per_layer_shared + per_layer_experts) + d
    embeds = 8 * d + 3 * d + d + (241 * d + 4 * d if config.sequence == "cpks" else 0)
    proj = (2 * w + 1) * d if 2 * w != d else 0

    n = config.head_width

    def head(o: int) -> int:
        return d * n + n + 2 * n + (n + d) * o + o

    heads = head(2) + head(3) + (head(config.proposals) if config.sequence == "cpks" else 0)
    total = vit_total + backbone_core + proj + embeds + heads
    active = total - config.layers * 3 * (config.experts - config.top_k) * d * config.mlp
    return {"total": total, "active": active, "nonembed": total - vit_embed - embeds}


def flops_per_sample(config: ModelConfig) -> dict[str, float]:
    """Matmul FLOPs of one sample, forward and forward + backward (3x forward).

    forward = 2 x (parameters used per token x tokens) for every matmul, plus attention's two
    T x T products per layer (2 x 2 x T^2 x heads x head_dim, the full square: dense attention does
    the masked half too), for the ViT over F x 2 images of P patches and for the backbone over T tokens.
    """
    c = config
    P, w = c.patches, c.vit_width
    images = c.frames * 2
    vit_matmul = c.patch**2 * c.vit_channels * w + c.vit_depth * (
        4 * w * w + 2 * w * c.vit_mlp_width
    )
    vit_fwd = images * (2 * P * vit_matmul + c.vit_depth * 4 * P * P * w)
    T, d = c.seq_len, c.d_model
    attn = d * (c.heads + 2 * c.kv_heads) * c.head_dim + c.heads * c.head_dim * d
    token_matmul = c.layers * (attn + d * c.experts + 3 * c.top_k * d * c.mlp)
    backbone_fwd = 2 * T * token_matmul + c.layers * 4 * T * T * c.heads * c.head_dim
    head_positions = {2: len(KEY_POINT_STEPS), 3: FUTURE, config.proposals: 1}
    hw = config.head_width
    heads_fwd = sum(
        2 * n * (d * hw + (hw + d) * o)
        for o, n in head_positions.items()
        if o != config.proposals or config.sequence == "cpks"
    )
    fwd = vit_fwd + backbone_fwd + heads_fwd
    return {
        "forward": float(fwd),
        "forward_backward": float(3 * fwd),
        "vit_forward": float(vit_fwd),
        "backbone_forward": float(backbone_fwd),
    }


# dense bf16 matmul peak per chip, FLOP/s (vendor figures), by a substring of jax's device_kind
PEAK_FLOPS = {
    "H100": 989e12,
    "H200": 989e12,
    "B200": 2250e12,
    "A100": 312e12,
    "TPU v4": 275e12,
    "TPU v5 lite": 197e12,
    "TPU v5p": 459e12,
    "TPU v6 lite": 918e12,
}


def peak_flops(device: jax.Device) -> float | None:
    """The chip's dense bf16 peak in FLOP/s, or None for a kind not in PEAK_FLOPS (CPUs)."""
    kind = getattr(device, "device_kind", "")
    return next((v for k, v in PEAK_FLOPS.items() if k in kind), None)
