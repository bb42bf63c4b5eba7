"""Reference implementations of the model's fast paths, kept to test them and to time them
against: they compute the same as the library functions, the slow and obvious way.

- `generate_uncached`: `str2.generate` without a KV cache, re-running the whole prefix for every
  decision, as the original does (6-7 full passes).
- `dispatch_masks`: the capacity dispatch as GShard's one-hot masks (O(T^2 d) einsums), which
  `moe.capacity_experts` computes with indices.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from str2_jax.model import moe, str2


def generate_uncached(
    config: str2.ModelConfig, params: dict, batch: dict, *, proposals: jax.Array | None = None
) -> dict[str, jax.Array]:
    """The reference for `generate`: the same decisions, each made by re-running the whole prefix
    without a cache (what the original does: 6-7 full passes)."""
    B = batch["ego_past"].shape[0]
    choice = None
    if config.sequence == "cpks":
        # the candidates' hidden state does not depend on anything fed after it (causality)
        out = str2.apply(
            config,
            params,
            batch,
            proposals=proposals,
            key_points=jnp.zeros((B, 5, 2)),
            proposal_choice=jnp.zeros(B, jnp.int32),
        )
        choice = jnp.argmax(out["proposal_logits"], axis=-1)
    points = jnp.zeros((B, len(str2.KEY_POINT_STEPS), 2))
    for i in range(len(str2.KEY_POINT_STEPS)):
        out = str2.apply(
            config, params, batch, proposals=proposals, key_points=points, proposal_choice=choice
        )
        points = points.at[:, i].set(out["key_points"][:, i])
    return str2.apply(
        config, params, batch, proposals=proposals, key_points=points, proposal_choice=choice
    )


def dispatch_masks(
    experts: jax.Array, weights: jax.Array, capacity: int, num_experts: int
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """One sample's dispatch as dense masks (the GShard formulation; `capacity_experts` computes
    the same with indices): dispatch [T, E, C] (0/1), combine [T, E, C] (routing weights), kept [T, k]."""
    position, kept = moe.slots_of(experts, capacity, num_experts)
    onehot = jax.nn.one_hot(experts, num_experts, dtype=jnp.float32)  # [T, k, E]
    slot = jax.nn.one_hot(jnp.where(kept, position, capacity), capacity, dtype=jnp.float32)
    dispatch = jnp.einsum("tke,tkc->tec", onehot, slot)
    combine = jnp.einsum("tke,tkc,tk->tec", onehot, slot, weights)
    return dispatch, combine, kept
