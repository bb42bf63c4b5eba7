"""Small pure-function layers shared by the ViT, the backbone and the heads.

Every parameter is made by `param`, with its logical axis names beside it (MaxText's boxed leaf:
flax's `LogicallyPartitioned`), so the axes are declared once, where the parameter is made: the
`init_*` functions return boxed trees, `unbox` turns them into the plain dicts of f32 arrays the
model computes with, and `axes_of` reads the names back (parallel.py maps them to mesh axes).
Compute happens in the dtype of the input; normalisation statistics and softmax in f32.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable

import jax
import jax.numpy as jnp
from flax.core import meta
from flax.linen import LogicallyPartitioned

_normal = jax.nn.initializers.variance_scaling(1.0, "fan_in", "truncated_normal")


def param(
    rng: jax.Array | None, shape: tuple[int, ...], init: Callable, axes: tuple[str, ...]
) -> LogicallyPartitioned:
    """An f32 parameter `init(rng, shape, float32)` with its logical axes, one name per dimension."""
    if len(axes) != len(shape):
        raise ValueError(f"a parameter of shape {shape} needs {len(shape)} axis names, got {axes}")
    return LogicallyPartitioned(init(rng, shape, jnp.float32), names=tuple(axes))


def zeros(rng, shape, dtype):
    del rng
    return jnp.zeros(shape, dtype)


def ones(rng, shape, dtype):
    del rng
    return jnp.ones(shape, dtype)


def normal(std: float) -> Callable:
    return lambda rng, shape, dtype: std * jax.random.normal(rng, shape, dtype)


def unbox(tree):
    """A boxed parameter tree -> the same tree of plain arrays."""
    return meta.unbox(tree)


def axes_of(tree) -> dict:
    """A boxed tree (of arrays or ShapeDtypeStructs) -> the same structure of axis-name tuples."""
    return jax.tree.map(lambda p: p.names, tree, is_leaf=lambda x: isinstance(x, meta.Partitioned))


def init_dense(
    rng: jax.Array, d_in: int, d_out: int, axes: tuple[str, str], bias: bool = True
) -> dict[str, LogicallyPartitioned]:
    """kernel [d_in, d_out] (fan-in scaled truncated normal) and bias [d_out] (zeros)."""
    p = {"kernel": param(rng, (d_in, d_out), _normal, axes)}
    if bias:
        p["bias"] = param(None, (d_out,), zeros, axes[1:])
    return p


def dense(p: dict[str, jax.Array], x: jax.Array) -> jax.Array:
    """x [..., d_in] -> [..., d_out] in x's dtype."""
    y = x @ p["kernel"].astype(x.dtype)
    return y + p["bias"].astype(x.dtype) if "bias" in p else y


def init_norm(d: int, axis: str, bias: bool) -> dict[str, LogicallyPartitioned]:
    """RMSNorm (scale) or LayerNorm (scale, bias) parameters [d]."""
    p = {"scale": param(None, (d,), ones, (axis,))}
    if bias:
        p["bias"] = param(None, (d,), zeros, (axis,))
    return p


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
    """The original's residual MLP (`DecoderResCat`): Linear -> LayerNorm -> ReLU, concat the
    input, Linear."""
    k1, k2 = jax.random.split(rng)
    return {
        "hidden": init_dense(k1, d_in, d_hidden, ("embed", "mlp")),
        "norm": init_norm(d_hidden, "mlp", bias=True),
        "out": init_dense(k2, d_hidden + d_in, d_out, ("mlp", "out")),
    }


def head(p: dict, x: jax.Array) -> jax.Array:
    h = jax.nn.relu(layer_norm(p["norm"], dense(p["hidden"], x)))
    return dense(p["out"], jnp.concatenate([h, x], axis=-1))


REMAT_POLICIES = ("none", "dots", "full")


def remat(fn: Callable, policy: str, scanned: bool = False) -> Callable:
    """`fn` with its activations recomputed in the backward pass: "none" keeps them all, "dots"
    keeps the matmul outputs (`dots_saveable`) and recomputes the rest, "full" recomputes all."""
    if policy == "none":
        return fn
    policies = {"dots": jax.checkpoint_policies.dots_saveable, "full": None}
    if policy not in policies:
        raise ValueError(f"unknown remat policy {policy!r}: one of {', '.join(REMAT_POLICIES)}")
    # inside a scan, common-subexpression elimination cannot merge the recomputation away
    return jax.checkpoint(fn, policy=policies[policy], prevent_cse=not scanned)


# ---------------------------------------------------------------------- block layouts
def stack_boxed(blocks: list[dict]) -> dict:
    """Per-block boxed trees -> one boxed tree, each parameter stacked on a leading "layers" axis:
    the layout of `scan_layers` (one array per kind of parameter for the optimizer and XLA)."""
    return jax.tree.map(
        lambda *p: LogicallyPartitioned(
            jnp.stack([q.value for q in p]), names=("layers", *p[0].names)
        ),
        *blocks,
        is_leaf=lambda x: isinstance(x, meta.Partitioned),
    )


def blocks_layout(tree, stacked: bool):
    """`tree` with every `blocks` entry in one layout: stacked over a leading axis (`stacked`, the
    layout of `scan_layers`) or a list of per-block trees. `tree` is parameters or anything holding
    parameter-shaped trees (the optimizer state), of arrays or of ShapeDtypeStructs (their
    NamedShardings follow: the layers axis is never sharded). Converts a checkpoint between forms."""

    def convert(node):
        if not (isinstance(node, dict) and "blocks" in node):
            return node
        blocks = node["blocks"]
        if stacked and isinstance(blocks, list):
            blocks = jax.tree.map(lambda *x: _stack(x), *blocks)
        elif not stacked and not isinstance(blocks, list):
            n = jax.tree.leaves(blocks)[0].shape[0]
            blocks = [jax.tree.map(lambda x, i=i: _take(x, i), blocks) for i in range(n)]
        return {**node, "blocks": blocks}

    return jax.tree.map(convert, tree, is_leaf=lambda x: isinstance(x, dict) and "blocks" in x)


def check_stacked(blocks) -> None:
    """Raises ValueError for blocks given as a list where `scan_layers` takes them stacked."""
    if isinstance(blocks, list):
        raise ValueError(
            "scan_layers=True takes the blocks stacked over a leading axis, got a list of blocks: "
            "convert them with layers.blocks_layout(params, stacked=True)"
        )


def is_stacked(path) -> bool:
    """Whether the leaf at `path` (a key path) lies in stacked blocks, with a leading layers axis."""
    return any(
        getattr(k, "key", None) == "blocks" and isinstance(nxt, jax.tree_util.DictKey)
        for k, nxt in itertools.pairwise(path)
    )


def _respec(sharding, spec: tuple):
    if isinstance(sharding, jax.sharding.NamedSharding):
        return jax.sharding.NamedSharding(sharding.mesh, jax.sharding.PartitionSpec(*spec))
    return sharding


def _stack(xs: tuple):
    x = xs[0]
    if isinstance(x, jax.ShapeDtypeStruct):
        spec = tuple(getattr(x.sharding, "spec", ()))
        return jax.ShapeDtypeStruct(
            (len(xs), *x.shape), x.dtype, sharding=_respec(x.sharding, (None, *spec))
        )
    return jnp.stack(xs)


def _take(x, i: int):
    if isinstance(x, jax.ShapeDtypeStruct):
        spec = tuple(getattr(x.sharding, "spec", ()))
        return jax.ShapeDtypeStruct(x.shape[1:], x.dtype, sharding=_respec(x.sharding, spec[1:]))
    return x[i]


def count(tree) -> int:
    """Number of scalars in a pytree of arrays (or ShapeDtypeStructs)."""
    return int(sum(math.prod(x.shape) for x in jax.tree.leaves(tree)))
