"""The Mixtral-style decoder backbone: `layers` x [RMSNorm -> causal GQA attention with RoPE ->
residual -> RMSNorm -> MoE SwiGLU FFN -> residual], then a final RMSNorm.

x [B, T, d] -> hidden [B, T, d]. With a KV cache (one (k, v) pair of [B, S, kv_heads, head_dim]
per layer; stacked [L, B, S, ...] with `scan_layers`), a chunk of T tokens at positions index ... index + T - 1 is appended and attends to the
whole cached prefix: prefill and step-by-step decoding are the same call.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.sharding import PartitionSpec as P

from str2_jax.model import attention, layers, moe, moe_ep
from str2_jax.model.config import ModelConfig
from str2_jax.parallel import BATCH_AXES


def init(config: ModelConfig, rng: jax.Array) -> dict:
    """Boxed parameters: `layers` blocks of (attn_norm, attn, ffn_norm, moe), then final_norm.
    With `scan_layers` the blocks are one tree stacked over a leading "layers" axis [L, ...]."""
    d = config.d_model
    blocks = []
    for k in jax.random.split(rng, config.layers):
        ka, km = jax.random.split(k)
        blocks.append(
            {
                "attn_norm": layers.init_norm(d, "embed", bias=False),
                "attn": attention.init(ka, d, config.heads, config.kv_heads, config.head_dim),
                "ffn_norm": layers.init_norm(d, "embed", bias=False),
                "moe": moe.init(config, km),
            }
        )
    return {
        "blocks": layers.stack_boxed(blocks) if config.scan_layers else blocks,
        "final_norm": layers.init_norm(d, "embed", bias=False),
    }


def init_cache(config: ModelConfig, batch: int, length: int, dtype=jnp.float32):
    """Zeros for the KV cache of `length` positions: one (k, v) pair of [B, S, kv_heads,
    head_dim] per layer, or with `scan_layers` one pair stacked over the layers [L, B, S, ...]."""
    shape = (batch, length, config.kv_heads, config.head_dim)
    if config.scan_layers:
        stacked = (config.layers, *shape)
        return (jnp.zeros(stacked, dtype), jnp.zeros(stacked, dtype))
    return [(jnp.zeros(shape, dtype), jnp.zeros(shape, dtype)) for _ in range(config.layers)]


def apply(
    params: dict,
    x: jax.Array,
    config: ModelConfig,
    *,
    cache: list | tuple | None = None,
    index: jax.Array | int = 0,
) -> tuple[jax.Array, dict[str, jax.Array], list | tuple | None]:
    """x [B, T, d] -> (hidden [B, T, d], MoE metrics pooled over layers (`moe.summarize`),
    updated cache). Under a mesh (`jax.set_mesh`) activations stay batch-sharded between blocks
    and, when its `expert` axis has more than one device, the experts run expert-parallel.

    With `config.scan_layers` the blocks run as one `lax.scan` over their parameters, stored
    stacked [L, ...] (`init`): XLA compiles one block instead of `layers`, and the optimizer
    updates one array per kind of parameter instead of L (`layers.blocks_layout` converts).
    `config.remat` recomputes each block's activations in the backward pass: "dots" keeps the
    matmul outputs, "full" none."""
    positions = jnp.arange(x.shape[1]) + index
    mesh = jax.sharding.get_abstract_mesh()
    # keep activations batch-sharded between blocks (FSDP shards the weights, not them)
    sharded = not mesh.empty
    if sharded:
        x = jax.lax.with_sharding_constraint(x, P(BATCH_AXES))

    def block(x, blk, c):
        h, c = attention.apply(
            blk["attn"],
            layers.rms_norm(blk["attn_norm"], x),
            positions,
            cache=c,
            index=index,
            implementation=config.attention_impl,
            rope_theta=config.rope_theta,
            block=config.attention_block,
        )
        x = x + h
        y, s = _moe(blk["moe"], layers.rms_norm(blk["ffn_norm"], x), config, mesh)
        x = x + y
        if sharded:
            x = jax.lax.with_sharding_constraint(x, P(BATCH_AXES))
        return x, c, s

    block = layers.remat(block, config.remat, scanned=config.scan_layers)
    if config.scan_layers:
        layers.check_stacked(params["blocks"])

        def body(x, layer):
            x, c, s = block(x, *layer)
            return x, (c, s)

        x, (new_cache, stats) = jax.lax.scan(body, x, (params["blocks"], cache))
    else:
        new_cache, per_layer = [], []
        for i, blk in enumerate(params["blocks"]):
            x, c, s = block(x, blk, None if cache is None else cache[i])
            new_cache.append(c)
            per_layer.append(s)
        stats = jax.tree.map(lambda *s: jnp.stack(s), *per_layer)
    merged = moe.summarize(stats, config.top_k)
    return (
        layers.rms_norm(params["final_norm"], x),
        merged,
        (new_cache if cache is not None else None),
    )


def _moe(params: dict, h: jax.Array, config: ModelConfig, mesh) -> tuple[jax.Array, dict]:
    """The MoE FFN over h [B, T, d] -> (y [B, T, d], routing sums). With a mesh whose expert axis
    has more than one device, the experts run expert-parallel with the same strategy."""
    if not mesh.empty and mesh.shape.get("expert", 1) > 1:
        return moe_ep.apply(params, h, config)
    return moe.apply(params, h, config)
