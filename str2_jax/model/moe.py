"""Mixtral-style Mixture-of-Experts feed-forward layer, as pure functions.

Routing, capacity and dispatch are kept apart (MaxText style):
- `route`: router logits (f32) -> top-k experts per token, softmax over the chosen k, and the
  auxiliary terms: Switch-style load balancing E * sum_e f_e P_e (f_e: share of the token-expert
  assignments that go to e, P_e: mean router probability of e; 1.0 for uniform routing), the router
  z-loss mean(logsumexp(logits)^2), and per-expert assignment counts.
- three dispatch strategies with one meaning, chosen by `MoEConfig.strategy`:
  `dense` runs every expert on every token and weights the outputs (the numerical reference);
  `capacity` dispatches into a static [E, C, d] buffer, C = ceil(capacity_factor * T * k / E), dropping
  assignments past an expert's capacity. Slots go in token order (all of token 0's choices, then
  token 1's, ...), not GShard's "every top-1 before any top-2": in a causal decoder a token's slot,
  and whether it is dropped, must never depend on later tokens;
  `ragged` sorts the assignments by expert and uses `jax.lax.ragged_dot` (dropless; for GPU/TPU,
  slow on XLA:CPU).
Experts are SwiGLU: (silu(x Wg) * (x Wu)) Wd. Shapes: T tokens, d = embed, h = mlp, E = experts.
Parameters are a plain dict; `logical_axes` names their axes for the sharding rules.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp


@dataclasses.dataclass(frozen=True)
class MoEConfig:
    embed: int
    mlp: int
    experts: int = 8
    top_k: int = 2
    strategy: str = "capacity"  # dense | capacity | ragged
    capacity_factor: float = 1.25
    groups: int = (
        1  # capacity: tokens split into this many contiguous groups, C per expert per group
    )
    dtype: str = "float32"  # compute dtype of the experts; routing is always f32


def init(config: MoEConfig, rng: jax.Array) -> dict[str, jax.Array]:
    """Parameters (f32): router [d, E], w_gate / w_up [E, d, h], w_down [E, h, d]."""
    d, h, E = config.embed, config.mlp, config.experts
    k_r, k_g, k_u, k_d = jax.random.split(rng, 4)
    normal = jax.nn.initializers.variance_scaling(
        1.0, "fan_in", "truncated_normal", in_axis=-2, out_axis=-1
    )
    return {
        "router": normal(k_r, (d, E), jnp.float32),
        "w_gate": normal(k_g, (E, d, h), jnp.float32),
        "w_up": normal(k_u, (E, d, h), jnp.float32),
        "w_down": normal(k_d, (E, h, d), jnp.float32),
    }


def logical_axes(config: MoEConfig) -> dict[str, tuple[str, ...]]:
    return {
        "router": ("embed", "expert"),
        "w_gate": ("expert", "embed", "mlp"),
        "w_up": ("expert", "embed", "mlp"),
        "w_down": ("expert", "mlp", "embed"),
    }


@dataclasses.dataclass(frozen=True)
class Routing:
    experts: jax.Array  # [T, k] int32
    weights: jax.Array  # [T, k] f32, sum to 1 per token
    balance_loss: jax.Array  # [] f32
    z_loss: jax.Array  # [] f32
    counts: jax.Array  # [E] f32, assignments per expert


def route_logits(logits: jax.Array, top_k: int) -> Routing:
    """Routing from router logits [T, E] (f32)."""
    logits = logits.astype(jnp.float32)
    T, E = logits.shape
    top_logits, experts = jax.lax.top_k(logits, top_k)  # [T, k]
    weights = jax.nn.softmax(top_logits, axis=-1)
    probs = jax.nn.softmax(logits, axis=-1)  # [T, E]
    assign = jax.nn.one_hot(experts, E, dtype=jnp.float32).sum(axis=1)  # [T, E]
    counts = assign.sum(axis=0)
    f = counts / (T * top_k)
    p = probs.mean(axis=0)
    balance = E * jnp.sum(f * p)
    z = jnp.mean(jax.nn.logsumexp(logits, axis=-1) ** 2)
    return Routing(experts.astype(jnp.int32), weights, balance, z, counts)


def _swiglu(x, w_gate, w_up, w_down):
    """x [..., d] with one expert's weights -> [..., d]."""
    return (jax.nn.silu(x @ w_gate) * (x @ w_up)) @ w_down


def apply(
    params: dict[str, jax.Array], x: jax.Array, config: MoEConfig
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """x [T, d] -> (y [T, d], metrics: balance_loss, z_loss, expert_counts [E], dropped_fraction)."""
    dtype = jnp.dtype(config.dtype)
    r = route_logits(x.astype(jnp.float32) @ params["router"], config.top_k)
    w = {k: params[k].astype(dtype) for k in ("w_gate", "w_up", "w_down")}
    xc = x.astype(dtype)
    if config.strategy == "dense":
        y, dropped = _dense(xc, w, r, config), jnp.float32(0.0)
    elif config.strategy == "capacity":
        y, dropped = _capacity(xc, w, r, config)
    elif config.strategy == "ragged":
        y, dropped = _ragged(xc, w, r, config), jnp.float32(0.0)
    else:
        raise ValueError(f"unknown MoE strategy {config.strategy!r}: dense, capacity or ragged")
    metrics = {
        "balance_loss": r.balance_loss,
        "z_loss": r.z_loss,
        "expert_counts": r.counts,
        "dropped_fraction": dropped,
    }
    return y.astype(x.dtype), metrics


def _dense(x, w, r: Routing, config: MoEConfig):
    out = jax.vmap(_swiglu, in_axes=(None, 0, 0, 0))(
        x, w["w_gate"], w["w_up"], w["w_down"]
    )  # [E, T, d]
    gate = (jax.nn.one_hot(r.experts, config.experts) * r.weights[..., None]).sum(1)  # [T, E]
    return jnp.einsum("te,etd->td", gate.astype(out.dtype), out)


def capacity_of(tokens: int, config: MoEConfig) -> int:
    return max(1, math.ceil(config.capacity_factor * tokens * config.top_k / config.experts))


def slots(r: Routing, tokens: int, config: MoEConfig) -> tuple[jax.Array, jax.Array]:
    """Each assignment's slot in its expert [T, k] and whether it fits the capacity [T, k].

    Slots go to assignments in token order (causal: see the module docstring)."""
    return slots_of(r.experts, capacity_of(tokens, config), config.experts)


def slots_of(experts: jax.Array, capacity: int, num_experts: int) -> tuple[jax.Array, jax.Array]:
    """`slots` for expert choices [T, k] and a capacity C."""
    onehot = jax.nn.one_hot(experts, num_experts, dtype=jnp.int32)  # [T, k, E], token-major
    position = jnp.cumsum(onehot.reshape(-1, num_experts), axis=0).reshape(onehot.shape) - 1
    position = (position * onehot).sum(-1)
    return position, position < capacity


def dispatch_masks(
    r: Routing, tokens: int, config: MoEConfig
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The dispatch as dense masks (the GShard formulation; `_capacity` computes the same with
    indices): dispatch [T, E, C] (0/1), combine [T, E, C] (routing weights), dropped fraction."""
    C = capacity_of(tokens, config)
    position, kept = slots(r, tokens, config)
    onehot = jax.nn.one_hot(r.experts, config.experts, dtype=jnp.float32)  # [T, k, E]
    slot = jax.nn.one_hot(
        jnp.where(kept, position, C), C, dtype=jnp.float32
    )  # [T, k, C]; dropped: 0
    dispatch = jnp.einsum("tke,tkc->tec", onehot, slot)
    combine = jnp.einsum("tke,tkc,tk->tec", onehot, slot, r.weights)
    return dispatch, combine, (1.0 - kept.sum() / kept.size).astype(jnp.float32)


def _capacity(x, w, r: Routing, config: MoEConfig):
    """Scatter the kept assignments into a static [E, C, d] buffer per group, run the experts on all
    groups' slots, gather back: O(T k d) data movement (the one-hot einsums of `dispatch_masks`
    would cost O(T^2 d)). Groups are what expert parallelism shards over (moe_ep.py)."""
    T, d = x.shape
    G = config.groups
    if T % G:
        raise ValueError(f"{T} tokens do not split into {G} MoE groups")
    Tg, E, k = T // G, config.experts, config.top_k
    C = capacity_of(Tg, config)
    experts, gates = r.experts.reshape(G, Tg, k), r.weights.reshape(G, Tg, k)
    buffers, flat, kept = jax.vmap(lambda xg, eg: scatter_to_slots(xg, eg, C, E))(
        x.reshape(G, Tg, d), experts
    )
    expert_in = buffers.transpose(1, 0, 2, 3).reshape(E, G * C, d)  # [E, G C, d]
    expert_out = jax.vmap(_swiglu)(expert_in, w["w_gate"], w["w_up"], w["w_down"])
    expert_out = expert_out.reshape(E, G, C, d).transpose(1, 0, 2, 3)  # [G, E, C, d]
    y = jax.vmap(gather_from_slots)(expert_out, flat, (gates * kept).astype(x.dtype))
    return y.reshape(T, d), (1.0 - kept.sum() / kept.size).astype(jnp.float32)


def scatter_to_slots(x: jax.Array, experts: jax.Array, capacity: int, num_experts: int):
    """One group's tokens x [T, d] with choices [T, k] -> (buffer [E, C, d], flat slot [T, k]
    (E C for dropped), kept [T, k])."""
    T, d = x.shape
    k = experts.shape[1]
    position, kept = slots_of(experts, capacity, num_experts)
    flat = jnp.where(
        kept, experts * capacity + position, num_experts * capacity
    )  # dropped -> spare row
    token = jnp.broadcast_to(jnp.arange(T)[:, None], (T, k))
    buffer = (
        jnp.zeros((num_experts * capacity + 1, d), x.dtype)
        .at[flat.reshape(-1)]
        .add(x[token.reshape(-1)])
    )
    return buffer[:-1].reshape(num_experts, capacity, d), flat, kept


def gather_from_slots(expert_out: jax.Array, flat: jax.Array, gate: jax.Array) -> jax.Array:
    """One group's expert outputs [E, C, d] back to its tokens: sum over k of gate [T, k] x slot."""
    d = expert_out.shape[-1]
    rows = jnp.concatenate([expert_out.reshape(-1, d), jnp.zeros((1, d), expert_out.dtype)])
    return (rows[flat] * gate[..., None]).sum(axis=1)


def _ragged(x, w, r: Routing, config: MoEConfig):
    T, k, E = x.shape[0], config.top_k, config.experts
    flat_expert = r.experts.reshape(-1)  # [T k]
    order = jnp.argsort(flat_expert, stable=True)
    token = order // k
    xs = x[token]  # [T k, d], grouped by expert
    sizes = jnp.bincount(flat_expert, length=E).astype(jnp.int32)
    h = jax.nn.silu(jax.lax.ragged_dot(xs, w["w_gate"], sizes)) * jax.lax.ragged_dot(
        xs, w["w_up"], sizes
    )
    out = jax.lax.ragged_dot(h, w["w_down"], sizes)  # [T k, d]
    weighted = out * r.weights.reshape(-1)[order][:, None].astype(out.dtype)
    return jax.ops.segment_sum(weighted, token, num_segments=T)
