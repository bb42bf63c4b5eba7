"""Small pure-function layers shared by the ViT, the backbone and the heads.

Parameters are plain dicts of f32 arrays; every `init_*` has a matching `*_axes` giving the logical
axis names of each parameter. Compute happens in the dtype of the input; normalisation statistics
and softmax in f32.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

_normal = jax.nn.initializers.variance_scaling(1.0, "fan_in", "truncated_normal")


def init_dense(rng: jax.Array, d_in: int, d_out: int, bias: bool = True) -> dict[str, jax.Array]:
    p = {"kernel": _normal(rng, (d_in, d_out), jnp.float32)}
    if bias:
        p["bias"] = jnp.zeros((d_out,), jnp.float32)
    return p


def dense_axes(in_axis: str, out_axis: str, bias: bool = True) -> dict[str, tuple[str, ...]]:
    a = {"kernel": (in_axis, out_axis)}
    if bias:
        a["bias"] = (out_axis,)
    return a


def dense(p: dict[str, jax.Array], x: jax.Array) -> jax.Array:
    """x [..., d_in] -> [..., d_out] in x's dtype."""
    y = x @ p["kernel"].astype(x.dtype)
    return y + p["bias"].astype(x.dtype) if "bias" in p else y


def init_norm(d: int, bias: bool) -> dict[str, jax.Array]:
    p = {"scale": jnp.ones((d,), jnp.float32)}
    if bias:
        p["bias"] = jnp.zeros((d,), jnp.float32)
    return p


def norm_axes(axis: str, bias: bool) -> dict[str, tuple[str, ...]]:
    return {"scale": (axis,), **({"bias": (axis,)} if bias else {})}


def rms_norm(p: dict[str, jax.Array], x: jax.Array, eps: float = 1e-6) -> jax.Array:
    x32 = x.astype(jnp.float32)
    y = x32 * jax.lax.rsqrt(jnp.mean(x32 * x32, axis=-1, keepdims=True) + eps) * p["scale"]
    return y.astype(x.dtype)


def layer_norm(p: dict[str, jax.Array], x: jax.Array, eps: float = 1e-6) -> jax.Array:
    x32 = x.astype(jnp.float32)
    mean = x32.mean(-1, keepdims=True)
    var = ((x32 - mean) ** 2).mean(-1, keepdims=True)
    return ((x32 - mean) * jax.lax.rsqrt(var + eps) * p["scale"] + p["bias"]).astype(x.dtype)


def rope(x: jax.Array, positions: jax.Array, theta: float = 10_000.0) -> jax.Array:
    """Rotary position embedding of x [B, T, heads, head_dim] at integer positions [T]."""
    half = x.shape[-1] // 2
    freq = theta ** (-jnp.arange(half, dtype=jnp.float32) / half)
    angle = positions.astype(jnp.float32)[:, None] * freq[None]  # [T, half]
    cos, sin = jnp.cos(angle)[None, :, None], jnp.sin(angle)[None, :, None]
    x1, x2 = x[..., :half].astype(jnp.float32), x[..., half:].astype(jnp.float32)
    return jnp.concatenate([x1 * cos - x2 * sin, x1 * sin + x2 * cos], axis=-1).astype(x.dtype)


# ---------------------------------------------------------------------- residual MLP head
def init_head(rng: jax.Array, d_in: int, d_hidden: int, d_out: int) -> dict:
    """The original's residual MLP: Linear -> LayerNorm -> ReLU, concat the input, Linear."""
    k1, k2 = jax.random.split(rng)
    return {
        "hidden": init_dense(k1, d_in, d_hidden),
        "norm": init_norm(d_hidden, bias=True),
        "out": init_dense(k2, d_hidden + d_in, d_out),
    }


def head_axes() -> dict:
    return {
        "hidden": dense_axes("embed", "mlp"),
        "norm": norm_axes("mlp", True),
        "out": dense_axes("mlp", "out"),
    }


def head(p: dict, x: jax.Array) -> jax.Array:
    h = jax.nn.relu(layer_norm(p["norm"], dense(p["hidden"], x)))
    return dense(p["out"], jnp.concatenate([h, x], axis=-1))


def count(tree) -> int:
    """Number of scalars in a pytree of arrays (or ShapeDtypeStructs)."""
    return int(sum(math.prod(x.shape) for x in jax.tree.leaves(tree)))
