"""Expert parallelism (shard_map + all_to_all) equals the unsharded MoE, on 8 fake CPU devices."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from str2_jax import parallel
from str2_jax.model import moe, moe_ep

TOKEN_AXES = ("data", "fsdp", "expert")


def setup(mesh_shape, capacity_factor, tokens=64):
    cfg = moe.MoEConfig(embed=16, mlp=32, experts=8, top_k=2, capacity_factor=capacity_factor)
    mesh = parallel.make_mesh(parallel.MeshConfig(**mesh_shape))
    params = moe.init(cfg, jax.random.key(0))
    x = jax.random.normal(jax.random.key(1), (tokens, 16))
    specs = {
        "router": P(None, "expert"),
        "w_gate": P("expert"),
        "w_up": P("expert"),
        "w_down": P("expert"),
    }
    params_sh = {k: jax.device_put(v, NamedSharding(mesh, specs[k])) for k, v in params.items()}
    x_sh = jax.device_put(x, NamedSharding(mesh, P(TOKEN_AXES)))
    return cfg, mesh, params, x, params_sh, x_sh


@pytest.mark.parametrize(
    "mesh_shape", [dict(data=2, expert=4), dict(data=1, expert=8), dict(fsdp=2, expert=4)]
)
def test_expert_parallel_equals_dense_when_nothing_drops(mesh_shape):
    cfg, mesh, params, x, params_sh, x_sh = setup(mesh_shape, capacity_factor=8.0)
    y, m = jax.jit(lambda p, x: moe_ep.apply(p, x, cfg, mesh))(params_sh, x_sh)
    y_ref, m_ref = moe.apply(params, x, moe.MoEConfig(**{**cfg.__dict__, "strategy": "dense"}))
    assert float(m["dropped_fraction"]) == 0.0
    np.testing.assert_allclose(y, y_ref, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(m["balance_loss"], m_ref["balance_loss"], rtol=1e-6)
    np.testing.assert_allclose(m["z_loss"], m_ref["z_loss"], rtol=1e-6)
    np.testing.assert_array_equal(m["expert_counts"], m_ref["expert_counts"])


@pytest.mark.parametrize("mesh_shape", [dict(data=2, expert=4), dict(data=1, expert=8)])
def test_expert_parallel_drops_exactly_like_grouped_capacity(mesh_shape):
    cfg, mesh, params, x, params_sh, x_sh = setup(mesh_shape, capacity_factor=0.75)
    y, m = jax.jit(lambda p, x: moe_ep.apply(p, x, cfg, mesh))(params_sh, x_sh)
    reference = moe_ep.grouped_reference(cfg, groups=8)
    y_ref, m_ref = moe.apply(params, x, reference)
    assert float(m_ref["dropped_fraction"]) > 0.05
    assert float(m["dropped_fraction"]) == pytest.approx(float(m_ref["dropped_fraction"]), abs=1e-7)
    np.testing.assert_allclose(y, y_ref, rtol=1e-5, atol=1e-6)


def test_expert_parallel_gradients_equal_unsharded():
    cfg, mesh, params, x, params_sh, x_sh = setup(dict(data=2, expert=4), capacity_factor=0.75)
    reference = moe_ep.grouped_reference(cfg, groups=8)

    def loss_ep(p, x):
        y, m = moe_ep.apply(p, x, cfg, mesh)
        return jnp.sum(y**2) + m["balance_loss"]

    def loss_ref(p, x):
        y, m = moe.apply(p, x, reference)
        return jnp.sum(y**2) + m["balance_loss"]

    g = jax.jit(jax.grad(loss_ep, argnums=(0, 1)))(params_sh, x_sh)
    g_ref = jax.grad(loss_ref, argnums=(0, 1))(params, x)
    for a, b in zip(jax.tree.leaves(g), jax.tree.leaves(g_ref), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)


def test_compiled_step_has_all_to_all_and_sharded_experts():
    cfg, mesh, _, _, params_sh, x_sh = setup(dict(data=2, expert=4), capacity_factor=1.25)
    step = jax.jit(jax.grad(lambda p, x: jnp.sum(moe_ep.apply(p, x, cfg, mesh)[0] ** 2)))
    hlo = step.lower(params_sh, x_sh).compile().as_text()
    assert hlo.count("all-to-all") >= 4  # dispatch and return, forward and backward
    w = params_sh["w_gate"]
    assert {s.data.shape[0] for s in w.addressable_shards} == {cfg.experts // 4}


def test_bad_expert_split_is_named():
    cfg = moe.MoEConfig(embed=16, mlp=32, experts=6, top_k=2)
    mesh = parallel.make_mesh(parallel.MeshConfig(data=2, expert=4))
    params = moe.init(cfg, jax.random.key(0))
    with pytest.raises(ValueError, match="6 experts do not split over the 4 devices"):
        moe_ep.apply(params, jnp.zeros((64, 16)), cfg, mesh)
