"""Expert parallelism for the MoE layer: `jax.shard_map` with `all_to_all` dispatch at a fixed capacity.

Tokens [N, d] are split into contiguous shards over `token_axes` (each device holds one group of
N / n tokens); experts [E, ...] are split over `expert_axis` (each device holds E / n_ep of them).
Per device:

    route its tokens (f32)  ->  scatter into a static buffer [E, C, d] (C = capacity per expert for
    this group)  ->  all_to_all over `expert_axis`: chunk j of the E axis goes to expert device j
    ->  run the local experts on [E / n_ep, n_ep C, d]  ->  reverse all_to_all  ->  gather back
    into its tokens.

This computes exactly `moe.apply` with `strategy="capacity"` and `groups` = the number of token
shards, drops included (tested), so the dropped fraction is the unsharded one. The balancing loss,
z-loss, expert counts and dropped fraction use global statistics: `psum` over the token axes.
Static shapes throughout, so it runs on every backend.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
from jax.sharding import Mesh
from jax.sharding import PartitionSpec as P

from str2_jax.model import moe


def apply(
    params: dict[str, jax.Array],
    x: jax.Array,
    config: moe.MoEConfig,
    mesh: Mesh,
    *,
    token_axes: tuple[str, ...] = ("data", "fsdp", "expert"),
    expert_axis: str = "expert",
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """x [N, d] (N split over `token_axes`) -> (y [N, d], metrics as moe.apply)."""
    n_ep = mesh.shape[expert_axis]
    E, k, d = config.experts, config.top_k, x.shape[1]
    if E % n_ep:
        raise ValueError(
            f"{E} experts do not split over the {n_ep} devices of mesh axis {expert_axis!r}"
        )
    shards = math.prod(mesh.shape[a] for a in token_axes)
    if x.shape[0] % shards:
        raise ValueError(f"{x.shape[0]} tokens do not split into {shards} shards over {token_axes}")
    Tg = x.shape[0] // shards
    C = moe.capacity_of(Tg, config)
    E_local = E // n_ep
    dtype = jnp.dtype(config.dtype)

    def body(router, w_gate, w_up, w_down, x_local):
        logits = x_local.astype(jnp.float32) @ router  # [Tg, E]
        r = moe.route_logits(logits, k)
        buffer, flat, kept = moe.scatter_to_slots(
            x_local.astype(dtype), r.experts, C, E
        )  # [E, C, d]
        # all_to_all over the expert axis: this device keeps 1/n_ep of its buffer and sends each other
        # expert device the E/n_ep x C x d slots for that device's experts: (n_ep - 1)/n_ep of E C d values
        # out and as many in, the minimum for dispatching C slots per expert.
        send = buffer.reshape(n_ep, E_local, C, d)
        recv = jax.lax.all_to_all(
            send, expert_axis, split_axis=0, concat_axis=0, tiled=True
        )  # [n_ep src, E_local, C, d]
        h = recv.transpose(1, 0, 2, 3).reshape(E_local, n_ep * C, d)
        out = jax.vmap(moe._swiglu)(
            h, w_gate.astype(dtype), w_up.astype(dtype), w_down.astype(dtype)
        )
        back = out.reshape(E_local, n_ep, C, d).transpose(1, 0, 2, 3)  # [n_ep dest, E_local, C, d]
        # the reverse all_to_all: the same volume, each expert's results back to the devices whose tokens they are
        mine = jax.lax.all_to_all(
            back, expert_axis, split_axis=0, concat_axis=0, tiled=True
        ).reshape(E, C, d)
        y = moe.gather_from_slots(mine, flat, (r.weights * kept).astype(dtype))
        # global routing statistics: psum over the token axes moves E + 3 floats per device
        n_tokens = Tg * shards
        counts = jax.lax.psum(r.counts, token_axes)
        prob_mean = jax.lax.psum(jax.nn.softmax(logits, axis=-1).sum(0), token_axes) / n_tokens
        balance = E * jnp.sum(counts / (n_tokens * k) * prob_mean)
        z = jax.lax.psum(jnp.sum(jax.nn.logsumexp(logits, axis=-1) ** 2), token_axes) / n_tokens
        dropped = 1.0 - jax.lax.psum(kept.sum(), token_axes) / (n_tokens * k)
        return y.astype(x_local.dtype), balance, z, counts, dropped.astype(jnp.float32)

    mapped = jax.shard_map(
        body,
        mesh=mesh,
        in_specs=(P(), P(expert_axis), P(expert_axis), P(expert_axis), P(token_axes)),
        out_specs=(P(token_axes), P(), P(), P(), P()),
    )
    y, balance, z, counts, dropped = mapped(
        params["router"], params["w_gate"], params["w_up"], params["w_down"], x
    )
    return y, {
        "balance_loss": balance,
        "z_loss": z,
        "expert_counts": counts,
        "dropped_fraction": dropped,
    }


def grouped_reference(config: moe.MoEConfig, groups: int) -> moe.MoEConfig:
    """The unsharded config `apply` equals: capacity dispatch with one group per token shard."""
    return dataclasses.replace(config, strategy="capacity", groups=groups)
