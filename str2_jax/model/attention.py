"""Multi-head attention with grouped-query heads, RoPE and an optional KV cache.

x [B, T, d] -> q [B, T, heads, head_dim], k / v [B, T, kv_heads, head_dim] -> jax.nn.dot_product_attention
(`implementation`: None lets XLA choose; "cudnn" on GPUs; "cpu_fused" the fused XLA:CPU kernel of
cpu_attention.py) -> [B, T, d]. With a cache (k, v of
[B, S, kv_heads, head_dim]), the chunk's keys and values are written at `index` and the chunk attends
to every cached position at or before its own (positions index ... index + T - 1).

Without a cache, causal attention runs blockwise (`block` query rows at a time, each attending only
to the keys up to its own end): the masked upper triangle is never computed, which halves the work
and the [B, heads, T, T] logits that XLA:CPU's dense attention materialises (2x faster forward +
backward at 873 tokens). It is exact: the skipped keys are the masked ones.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from str2_jax.model import cpu_attention, layers

_normal = jax.nn.initializers.variance_scaling(
    1.0, "fan_in", "truncated_normal", in_axis=0, out_axis=(1, 2)
)
_normal_out = jax.nn.initializers.variance_scaling(
    1.0, "fan_in", "truncated_normal", in_axis=(0, 1), out_axis=2
)


def init(
    rng: jax.Array, d: int, heads: int, kv_heads: int, head_dim: int, prefix: str = ""
) -> dict:
    """Boxed q [d, heads, hd], k / v [d, kv_heads, hd], o [heads, hd, d]; axis names get `prefix`
    ("vit_" in the ViT, whose widths shard by their own rules)."""
    kq, kk, kv, ko = jax.random.split(rng, 4)
    embed, h, kvh, hd = (prefix + n for n in ("embed", "heads", "kv_heads", "head_dim"))
    return {
        "q": layers.param(kq, (d, heads, head_dim), _normal, (embed, h, hd)),
        "k": layers.param(kk, (d, kv_heads, head_dim), _normal, (embed, kvh, hd)),
        "v": layers.param(kv, (d, kv_heads, head_dim), _normal, (embed, kvh, hd)),
        "o": layers.param(ko, (heads, head_dim, d), _normal_out, (h, hd, embed)),
    }


def apply(
    p: dict[str, jax.Array],
    x: jax.Array,
    positions: jax.Array | None = None,
    *,
    causal: bool = True,
    cache: tuple[jax.Array, jax.Array] | None = None,
    index: jax.Array | int = 0,
    implementation: str | None = None,
    rope_theta: float | None = 10_000.0,
    block: int | None = 128,
) -> tuple[jax.Array, tuple[jax.Array, jax.Array] | None]:
    """Attention of x [B, T, d] at `positions` [T]; returns (y [B, T, d], updated cache or None)."""
    dt = x.dtype
    q = jnp.einsum("btd,dnh->btnh", x, p["q"].astype(dt))
    k = jnp.einsum("btd,dnh->btnh", x, p["k"].astype(dt))
    v = jnp.einsum("btd,dnh->btnh", x, p["v"].astype(dt))
    T = x.shape[1]
    if positions is None:
        positions = jnp.arange(T) + index
    if rope_theta is not None:
        q, k = layers.rope(q, positions, rope_theta), layers.rope(k, positions, rope_theta)
    if implementation == "cpu_fused":
        if cache is None:
            out = cpu_attention.attention(q, k, v, causal=causal)
            return jnp.einsum("btnh,nhd->btd", out, p["o"].astype(dt)), None
        implementation = None  # a KV-cached step: XLA's attention over the cache
    if cache is None and causal and block and T > block and implementation != "cudnn":
        out = _blockwise_causal(q, k, v, block, implementation)
        return jnp.einsum("btnh,nhd->btd", out, p["o"].astype(dt)), None
    mask = None
    if cache is not None:
        k = jax.lax.dynamic_update_slice(cache[0], k.astype(cache[0].dtype), (0, index, 0, 0))
        v = jax.lax.dynamic_update_slice(cache[1], v.astype(cache[1].dtype), (0, index, 0, 0))
        cache = (k, v)
        key_pos = jnp.arange(k.shape[1])
        mask = (key_pos[None, :] <= positions[:, None])[None, None]  # [1, 1, T, S]
    elif causal:
        mask = (positions[None, :] <= positions[:, None])[None, None]
    out = jax.nn.dot_product_attention(
        q, k.astype(dt), v.astype(dt), mask=mask, implementation=implementation
    )
    return jnp.einsum("btnh,nhd->btd", out, p["o"].astype(dt)), cache


def _blockwise_causal(q, k, v, block: int, implementation: str | None) -> jax.Array:
    """Causal attention of contiguous positions, `block` queries at a time: [B, T, heads, head_dim]."""
    T = q.shape[1]
    outs = []
    for start in range(0, T, block):
        end = min(start + block, T)
        mask = (jnp.arange(end)[None, :] <= jnp.arange(start, end)[:, None])[None, None]
        outs.append(
            jax.nn.dot_product_attention(
                q[:, start:end], k[:, :end], v[:, :end], mask=mask, implementation=implementation
            )
        )
    return jnp.concatenate(outs, axis=1)
