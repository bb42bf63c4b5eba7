"""The ViT encoder (big_vision style, pure functions): one frame image -> patch tokens.

[N, H, W, C] -> patches of `patch` px -> [N, P, patch * patch * C] -> Linear -> + learned position
table -> `depth` pre-LayerNorm blocks (full attention, GeLU MLP of `mlp` width, no dropout) ->
LayerNorm -> [N, P, width]. No CLS token: STR2 uses the patch tokens only.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from str2_jax.model import attention, layers
from str2_jax.model.config import ModelConfig


def init(config: ModelConfig, rng: jax.Array) -> dict:
    """Boxed parameters: patch_embed [p p C, w], pos_embed [P, w], `vit_depth` blocks (stacked
    [depth, ...] with `scan_layers`), norm."""
    w, m = config.vit_width, config.vit_mlp_width
    keys = jax.random.split(rng, 2 + config.vit_depth)
    blocks = []
    for k in keys[2:]:
        ka, k1, k2 = jax.random.split(k, 3)
        heads = config.vit_heads
        blocks.append(
            {
                "norm1": layers.init_norm(w, "vit_embed", bias=True),
                "attn": attention.init(ka, w, heads, heads, w // heads, prefix="vit_"),
                "norm2": layers.init_norm(w, "vit_embed", bias=True),
                "mlp_in": layers.init_dense(k1, w, m, ("vit_embed", "vit_mlp")),
                "mlp_out": layers.init_dense(k2, m, w, ("vit_mlp", "vit_embed")),
            }
        )
    patch_dim = config.patch * config.patch * config.vit_channels
    return {
        "patch_embed": layers.init_dense(keys[0], patch_dim, w, ("patch", "vit_embed")),
        "pos_embed": layers.param(
            keys[1], (config.patches, w), layers.normal(0.02), ("vit_patches", "vit_embed")
        ),
        "blocks": layers.stack_boxed(blocks) if config.scan_layers else blocks,
        "norm": layers.init_norm(w, "vit_embed", bias=True),
    }


def patchify(images: jax.Array, patch: int) -> jax.Array:
    """[N, H, W, C] -> [N, (H/p)(W/p), p p C], rows of patches first."""
    N, H, W, C = images.shape
    x = images.reshape(N, H // patch, patch, W // patch, patch, C).transpose(0, 1, 3, 2, 4, 5)
    return x.reshape(N, (H // patch) * (W // patch), patch * patch * C)


def apply(params: dict, images: jax.Array, config: ModelConfig, dtype=jnp.float32) -> jax.Array:
    """Frame images [N, H, W, C] (bool or float) -> patch features [N, P, width]."""
    return encode(
        params,
        layers.dense(params["patch_embed"], patchify(images.astype(dtype), config.patch)),
        config,
    )


def embed_shared(
    params: dict, shared: jax.Array, per_frame: jax.Array, config: ModelConfig, dtype=jnp.float32
) -> jax.Array:
    """Patch embeddings [N, F, P, width] of F frame images whose first Cs channels are the same in
    every frame: `shared` [N, Cs, H, W] and `per_frame` [N, F, Cf, H, W], Cs + Cf = C (channels first).

    The patch embedding is linear, so the shared channels are embedded once and added to each
    frame's own: identical to embedding the F full frame images (`apply`), with (Cs + F Cf) / (F C)
    of the work and without building the frame images.
    """
    N, F, Cf, H, W = per_frame.shape
    Cs, p = shared.shape[1], config.patch
    kernel = params["patch_embed"]["kernel"].reshape(p, p, Cs + Cf, -1).astype(dtype)
    k_shared = kernel[:, :, :Cs].reshape(p * p * Cs, -1)
    k_frame = kernel[:, :, Cs:].reshape(p * p * Cf, -1)
    shared_emb = _patchify_channels_first(shared.astype(dtype), p) @ k_shared  # [N, P, w]
    frame_emb = (
        _patchify_channels_first(per_frame.reshape(N * F, Cf, H, W).astype(dtype), p) @ k_frame
    )
    frame_emb = frame_emb.reshape(N, F, *frame_emb.shape[1:])
    return shared_emb[:, None] + frame_emb + params["patch_embed"]["bias"].astype(dtype)


def _patchify_channels_first(x: jax.Array, patch: int) -> jax.Array:
    """[N, C, H, W] -> [N, P, p p C] in `patchify`'s (row, col, channel) order."""
    N, C, H, W = x.shape
    x = x.reshape(N, C, H // patch, patch, W // patch, patch).transpose(0, 2, 4, 3, 5, 1)
    return x.reshape(N, (H // patch) * (W // patch), patch * patch * C)


def encode(params: dict, tokens: jax.Array, config: ModelConfig) -> jax.Array:
    """Patch embeddings [N, P, width] -> + position table -> blocks -> LayerNorm -> [N, P, width].
    With `config.scan_layers` the blocks run as one `lax.scan` (see transformer.apply)."""
    x = tokens + params["pos_embed"].astype(tokens.dtype)
    # the fused CPU kernel serves the ViT too; cuDNN's stays on the backbone (bf16, larger heads)
    impl = "cpu_fused" if config.attention_impl == "cpu_fused" else None

    def block(x, b):
        h, _ = attention.apply(
            b["attn"],
            layers.layer_norm(b["norm1"], x),
            causal=False,
            rope_theta=None,
            implementation=impl,
        )
        x = x + h
        h = layers.dense(
            b["mlp_out"], jax.nn.gelu(layers.dense(b["mlp_in"], layers.layer_norm(b["norm2"], x)))
        )
        return x + h

    block = layers.remat(block, config.remat, scanned=config.scan_layers)
    if config.scan_layers:
        layers.check_stacked(params["blocks"])
        x, _ = jax.lax.scan(lambda x, b: (block(x, b), None), x, params["blocks"])
    else:
        for b in params["blocks"]:
            x = block(x, b)
    return layers.layer_norm(params["norm"], x)
