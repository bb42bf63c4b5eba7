"""The MoE feed-forward layer: the three dispatch strategies agree; routing losses by hand."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from str2_jax.model import moe

CFG = moe.MoEConfig(embed=16, mlp=32, experts=8, top_k=2, capacity_factor=8.0)


@pytest.fixture(scope="module")
def setup():
    params = moe.init(CFG, jax.random.key(0))
    x = jax.random.normal(jax.random.key(1), (24, CFG.embed))
    return params, x


@pytest.mark.parametrize("strategy", ["capacity", "ragged"])
def test_strategies_match_dense_outputs_and_gradients(setup, strategy):
    params, x = setup

    def loss(p, x, strategy):
        y, m = moe.apply(p, x, dataclasses.replace(CFG, strategy=strategy))
        return jnp.sum(y**2) + m["balance_loss"], (y, m)

    (l_ref, (y_ref, m_ref)), g_ref = jax.value_and_grad(loss, has_aux=True)(params, x, "dense")
    (l, (y, m)), g = jax.value_and_grad(loss, has_aux=True)(params, x, strategy)
    assert float(m["dropped_fraction"]) == 0.0  # capacity factor 8: nothing dropped
    np.testing.assert_array_equal(m["expert_counts"], m_ref["expert_counts"])  # same routing
    np.testing.assert_allclose(y, y_ref, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(l, l_ref, rtol=1e-5)
    for k in params:
        np.testing.assert_allclose(g[k], g_ref[k], rtol=1e-4, atol=1e-5, err_msg=k)
        assert float(jnp.abs(g[k]).max()) > 0, k


def test_dropped_fraction_matches_a_hand_count():
    """8 tokens, 4 experts, top-1, capacity factor 1 -> C = 2 slots per expert. Tokens 0-4 pick
    expert 0, 5-6 expert 1, 7 expert 2: expert 0 keeps tokens 0, 1 and drops 2, 3, 4 (3 of 8)."""
    cfg = moe.MoEConfig(embed=4, mlp=8, experts=4, top_k=1, capacity_factor=1.0)
    choice = jnp.array([0, 0, 0, 0, 0, 1, 1, 2])
    logits = jax.nn.one_hot(choice, 4) * 10.0
    r = moe.route_logits(logits, 1)
    dispatch, combine, dropped = moe.dispatch_masks(r, 8, cfg)
    assert moe.capacity_of(8, cfg) == 2
    assert float(dropped) == pytest.approx(3 / 8)
    kept = np.asarray(dispatch.sum(axis=(1, 2)))
    assert kept.tolist() == [1, 1, 0, 0, 0, 1, 1, 1]
    assert np.allclose(np.asarray(combine.sum(axis=(1, 2))), kept)  # top-1: weight 1 where kept


def test_earlier_tokens_take_slots_first():
    """2 tokens, 2 experts, top-2, C = 1: token 0 fills both experts' only slot, token 1 is dropped
    from both, whatever its preferences: a later token never displaces an earlier one."""
    cfg = moe.MoEConfig(embed=4, mlp=8, experts=2, top_k=2, capacity_factor=0.5)
    logits = jnp.array([[2.0, 1.0], [1.0, 2.0]])
    r = moe.route_logits(logits, 2)
    dispatch, _, dropped = moe.dispatch_masks(r, 2, cfg)
    assert moe.capacity_of(2, cfg) == 1
    assert np.asarray(dispatch[:, :, 0]).tolist() == [[1, 1], [0, 0]]
    assert float(dropped) == pytest.approx(0.5)


def test_capacity_routing_is_causal():
    """With a capacity that drops, changing later tokens changes nothing for earlier ones."""
    cfg = moe.MoEConfig(embed=16, mlp=32, experts=4, top_k=2, capacity_factor=0.5)
    params = moe.init(cfg, jax.random.key(0))
    x = jax.random.normal(jax.random.key(1), (32, 16))
    y, m = moe.apply(params, x, cfg)
    assert float(m["dropped_fraction"]) > 0.2
    y2, _ = moe.apply(params, x.at[20:].set(jax.random.normal(jax.random.key(2), (12, 16))), cfg)
    np.testing.assert_array_equal(y2[:20], y[:20])


def test_balance_loss_by_hand_and_its_uniform_minimum():
    E = 4
    # 4 tokens, top-1; logits chosen so the softmax rows are known exactly
    logits = jnp.log(
        jnp.array(
            [[0.7, 0.1, 0.1, 0.1], [0.7, 0.1, 0.1, 0.1], [0.1, 0.7, 0.1, 0.1], [0.1, 0.1, 0.7, 0.1]]
        )
    )
    r = moe.route_logits(logits, 1)
    f = np.array([2, 1, 1, 0]) / 4  # assignments per expert / (T k)
    p = np.array([1.6, 1.0, 1.0, 0.4]) / 4  # mean router probability
    assert float(r.balance_loss) == pytest.approx(E * np.sum(f * p), rel=1e-6)
    assert np.asarray(r.counts).tolist() == [2, 1, 1, 0]
    z = np.mean(np.log(np.exp(np.asarray(logits)).sum(-1)) ** 2)
    assert float(r.z_loss) == pytest.approx(z, abs=1e-6)
    # uniform routing (every expert equally likely and equally used) gives exactly 1
    uniform = moe.route_logits(jnp.log(jnp.eye(E) * 0.4 + 0.15), 1)
    assert float(uniform.balance_loss) == pytest.approx(1.0, rel=1e-6)
    assert float(r.balance_loss) > float(uniform.balance_loss)


def test_unknown_strategy_is_named(setup):
    params, x = setup
    with pytest.raises(ValueError, match="unknown MoE strategy 'sparse'"):
        moe.apply(params, x, dataclasses.replace(CFG, strategy="sparse"))


def test_logical_axes_cover_every_parameter():
    params = moe.init(CFG, jax.random.key(0))
    axes = moe.logical_axes(CFG)
    assert axes.keys() == params.keys()
    for k, v in params.items():
        assert len(axes[k]) == v.ndim, k


def test_index_dispatch_equals_the_mask_formulation_when_dropping():
    """`capacity`'s scatter/gather path equals GShard's one-hot dispatch/combine einsums."""
    cfg = moe.MoEConfig(embed=16, mlp=32, experts=4, top_k=2, capacity_factor=0.6)
    params = moe.init(cfg, jax.random.key(4))
    x = jax.random.normal(jax.random.key(5), (40, 16))
    y, m = moe.apply(params, x, cfg)
    r = moe.route_logits(x @ params["router"], 2)
    dispatch, combine, dropped = moe.dispatch_masks(r, 40, cfg)
    expert_in = jnp.einsum("tec,td->ecd", dispatch, x)
    expert_out = jax.vmap(moe._swiglu)(
        expert_in, params["w_gate"], params["w_up"], params["w_down"]
    )
    np.testing.assert_allclose(
        y, jnp.einsum("tec,ecd->td", combine, expert_out), rtol=1e-5, atol=1e-6
    )
    assert float(m["dropped_fraction"]) == pytest.approx(float(dropped)) and float(dropped) > 0.1
