"""The Mixtral-style decoder backbone: `layers` x [RMSNorm -> causal GQA attention with RoPE ->
residual -> RMSNorm -> MoE SwiGLU FFN -> residual], then a final RMSNorm.

x [B, T, d] -> hidden [B, T, d]. With a KV cache (one (k, v) pair of [B, S, kv_heads, head_dim]
per layer), a chunk of T tokens at positions index ... index + T - 1 is appended and attends to the
whole cached prefix: prefill and step-by-step decoding are the same call.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from str2_jax.model import attention, layers, moe, moe_ep
from str2_jax.parallel import BATCH_AXES


@dataclasses.dataclass(frozen=True)
class BackboneConfig:
    d: int
    layers: int
    heads: int
    kv_heads: int
    moe: moe.MoEConfig
    rope_theta: float = 10_000.0
    attention_impl: str | None = None  # jax.nn.dot_product_attention implementation
    attention_block: int | None = 128  # query block of the blockwise causal path (None: dense)

    @property
    def head_dim(self) -> int:
        return self.d // self.heads


def init(config: BackboneConfig, rng: jax.Array) -> dict:
    blocks = []
    for k in jax.random.split(rng, config.layers):
        ka, km = jax.random.split(k)
        blocks.append(
            {
                "attn_norm": layers.init_norm(config.d, bias=False),
                "attn": attention.init(
                    ka, config.d, config.heads, config.kv_heads, config.head_dim
                ),
                "ffn_norm": layers.init_norm(config.d, bias=False),
                "moe": moe.init(config.moe, km),
            }
        )
    return {"blocks": blocks, "final_norm": layers.init_norm(config.d, bias=False)}


def axes(config: BackboneConfig) -> dict:
    block = {
        "attn_norm": layers.norm_axes("embed", False),
        "attn": attention.axes(),
        "ffn_norm": layers.norm_axes("embed", False),
        "moe": moe.logical_axes(config.moe),
    }
    return {"blocks": [block] * config.layers, "final_norm": layers.norm_axes("embed", False)}


def init_cache(config: BackboneConfig, batch: int, length: int, dtype=jnp.float32) -> list:
    shape = (batch, length, config.kv_heads, config.head_dim)
    return [(jnp.zeros(shape, dtype), jnp.zeros(shape, dtype)) for _ in range(config.layers)]


def apply(
    params: dict,
    x: jax.Array,
    config: BackboneConfig,
    *,
    cache: list | None = None,
    index: jax.Array | int = 0,
    mesh=None,
) -> tuple[jax.Array, dict[str, jax.Array], list | None]:
    """x [B, T, d] -> (hidden [B, T, d], MoE metrics pooled over layers (`moe.summarize`),
    updated cache).
    `mesh`: run the experts expert-parallel over its `expert` axis (see `_moe`)."""
    positions = jnp.arange(x.shape[1]) + index
    # keep activations batch-sharded between blocks (FSDP shards the weights, not them)
    if mesh is not None:
        batch_spec = NamedSharding(mesh, P(BATCH_AXES))
        x = jax.lax.with_sharding_constraint(x, batch_spec)
    new_cache, stats = [], []
    for i, blk in enumerate(params["blocks"]):
        h, c = attention.apply(
            blk["attn"],
            layers.rms_norm(blk["attn_norm"], x),
            positions,
            cache=None if cache is None else cache[i],
            index=index,
            implementation=config.attention_impl,
            rope_theta=config.rope_theta,
            block=config.attention_block,
        )
        new_cache.append(c)
        x = x + h
        y, s = _moe(blk["moe"], layers.rms_norm(blk["ffn_norm"], x), config, mesh)
        x = x + y
        if mesh is not None:
            x = jax.lax.with_sharding_constraint(x, batch_spec)
        stats.append(s)
    merged = moe.summarize(jax.tree.map(lambda *s: jnp.stack(s), *stats), config.moe.top_k)
    return (
        layers.rms_norm(params["final_norm"], x),
        merged,
        (new_cache if cache is not None else None),
    )


def _moe(params: dict, h: jax.Array, config: BackboneConfig, mesh) -> tuple[jax.Array, dict]:
    """The MoE FFN over h [B, T, d] -> (y [B, T, d], routing sums). With a mesh whose expert axis
    has more than one device, the experts run expert-parallel with the same strategy."""
    if mesh is not None and mesh.shape.get("expert", 1) > 1:
        return moe_ep.apply(params, h, config.moe, mesh)
    return moe.apply(params, h, config.moe)
