"""Expert parallelism for the MoE layer with `jax.shard_map`: the same function as `moe.apply`,
for every strategy, with the experts [E, ...] split over `expert_axis` (E / n_ep per device) and
the samples [B, ...] split over `token_axes` (the batch axes, which include `expert_axis`).

Dropless strategies (`dropless`, `blocked`, `ragged`, `dense`) use a ring over the expert axis
(grug's layout): per device,

    route its own tokens (f32)  ->  all_gather tokens, expert ids and weights over `expert_axis`
    ->  run this device's E / n_ep experts on the assignments that chose them (the strategy's
    local dispatch; others' ids are skipped)  ->  psum_scatter the partial outputs over
    `expert_axis`: each device gets the sum over all experts for its own tokens.

  Collectives per layer and direction, with n_ep devices on the expert axis, N_l tokens per device:
  the all_gather brings in (n_ep - 1) N_l d values, the psum_scatter reduces as many. An all_to_all
  dispatch would move (n_ep - 1) / n_ep N_l k d each way, n_ep / k times less, but needs either a
  fixed capacity (drops) or `ragged_all_to_all`, which XLA:CPU lacks. Under static shapes, the
  local `blocked` dispatch must size its blocks for the worst case (every gathered token choosing
  this device's experts): n_ep N_l min(k, E / n_ep) rows, so on CPU each device computes up to
  n_ep min(k, E / n_ep) / k times its share. `ragged_dot` on GPU / TPU computes the actual groups.

`capacity` (opt-in) keeps the all_to_all at a fixed capacity: each device scatters its samples'
tokens into per-sample [E, C, d] slots (C from the sample length, so exactly `moe.apply`'s drops),
the all_to_all sends each expert device its experts' slots ((n_ep - 1) / n_ep of B_l E C d values
out and as many in), the local experts run, and the reverse all_to_all brings the results back.

Routing sums (counts, probabilities, z, tokens, drops) are `psum`-ed over the token axes inside the
map, so the pooled losses equal the single-device ones.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from jax.sharding import PartitionSpec as P

from str2_jax.model import moe
from str2_jax.model.config import ModelConfig


def apply(
    params: dict[str, jax.Array],
    x: jax.Array,
    config: ModelConfig,
    *,
    token_axes: tuple[str, ...] = ("data", "fsdp", "expert"),
    expert_axis: str = "expert",
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """x [B, T, d] (samples split over `token_axes`) -> (y [B, T, d], routing sums as moe.apply),
    over the ambient mesh (`jax.set_mesh`)."""
    mesh = jax.sharding.get_abstract_mesh()
    if mesh.empty:
        raise ValueError("expert parallelism needs a mesh: call it under jax.set_mesh(mesh)")
    n_ep = mesh.shape[expert_axis]
    E, k = config.experts, config.top_k
    if E % n_ep:
        raise ValueError(
            f"{E} experts do not split over the {n_ep} devices of mesh axis {expert_axis!r}"
        )
    shards = math.prod(mesh.shape[a] for a in token_axes)
    if x.shape[0] % shards:
        raise ValueError(
            f"a batch of {x.shape[0]} samples does not split into {shards} shards over {token_axes}"
        )
    E_local = E // n_ep
    dtype = jnp.dtype(config.dtype)
    strategy = moe.resolve(config.moe_strategy)

    def ring(x_local, experts, weights, w):
        """Dropless: [B_l T, d] local tokens -> [B_l T, d], through all_gather / psum_scatter."""
        N_l = x_local.shape[0]
        gather = lambda a: jax.lax.all_gather(a, expert_axis, tiled=True)  # noqa: E731
        xs, es, ws = gather(x_local), gather(experts), gather(weights)  # [n_ep N_l, ...]
        first = jax.lax.axis_index(expert_axis) * E_local
        mine = jnp.where((es >= first) & (es < first + E_local), es - first, -1)
        if strategy == "dense":
            y = moe.dense_experts(xs, w, mine, ws)
        elif strategy == "ragged":
            y = moe.ragged_experts(xs, w, mine, ws)
        else:
            rows = n_ep * N_l * min(k, E_local)
            y = moe.blocked_experts(xs, w, mine, ws, rows=rows, block=config.moe_block)
        return jax.lax.psum_scatter(y, expert_axis, scatter_dimension=0, tiled=True)

    def all_to_all(x_local, experts, weights, w, B_l, T):
        """Capacity: per-sample slots, all_to_all there and back. -> ([B_l T, d], kept [B_l T, k])."""
        d = x_local.shape[-1]
        C = moe.capacity_of(T, config)
        # [B_l, E, C, d]
        buffers, flat, kept = jax.vmap(lambda xs, es: moe.scatter_to_slots(xs, es, C, E))(
            x_local.reshape(B_l, T, d), experts.reshape(B_l, T, k)
        )
        send = buffers.transpose(1, 0, 2, 3).reshape(n_ep, E_local, B_l * C, d)
        recv = jax.lax.all_to_all(send, expert_axis, split_axis=0, concat_axis=0, tiled=True)
        h = recv.transpose(1, 0, 2, 3).reshape(E_local, n_ep * B_l * C, d)
        out = jax.vmap(moe.swiglu)(h, w["w_gate"], w["w_up"], w["w_down"])
        back = out.reshape(E_local, n_ep, B_l * C, d).transpose(1, 0, 2, 3)
        mine = jax.lax.all_to_all(back, expert_axis, split_axis=0, concat_axis=0, tiled=True)
        mine = mine.reshape(E, B_l, C, d).transpose(1, 0, 2, 3)  # [B_l, E, C, d]
        gate = (weights.reshape(B_l, T, k) * kept).astype(dtype)
        y = jax.vmap(moe.gather_from_slots)(mine, flat, gate)
        return y.reshape(B_l * T, d), kept.reshape(B_l * T, k)

    def body(router, bias, w_gate, w_up, w_down, x_local):
        B_l, T, d = x_local.shape
        flat = x_local.reshape(B_l * T, d)
        logits = flat.astype(jnp.float32) @ router  # [B_l T, E]
        experts, weights = moe.route(logits, k, bias)
        w = {"w_gate": w_gate.astype(dtype), "w_up": w_up.astype(dtype)}
        w["w_down"] = w_down.astype(dtype)
        kept = None
        if strategy == "capacity":
            y, kept = all_to_all(flat.astype(dtype), experts, weights, w, B_l, T)
        else:
            y = ring(flat.astype(dtype), experts, weights, w)
        stats = moe.psum_stats(moe.routing_stats(logits, experts, kept), token_axes)
        return y.reshape(B_l, T, d).astype(x_local.dtype), stats

    stats_spec = {k: P() for k in ("counts", "prob_sum", "z_sum", "tokens", "dropped")}
    mapped = jax.shard_map(
        body,
        in_specs=(P(), P(), P(expert_axis), P(expert_axis), P(expert_axis), P(token_axes)),
        out_specs=(P(token_axes), stats_spec),
    )
    bias = params.get("router_bias")
    return mapped(params["router"], bias, params["w_gate"], params["w_up"], params["w_down"], x)
