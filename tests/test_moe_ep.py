"""Expert parallelism (shard_map) equals the single-device MoE, strategy for strategy, on 8 fake
CPU devices: the dropless ring (all_gather + psum_scatter) and the capacity all_to_all."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from str2_jax import parallel
from str2_jax.model import layers, moe, moe_ep
from str2_jax.model.config import ModelConfig

TOKEN_AXES = ("data", "fsdp", "expert")
MESHES = [dict(data=2, expert=4), dict(data=1, expert=8), dict(fsdp=2, expert=4)]


def setup(mesh_shape, strategy="dropless", capacity_factor=1.25, samples=8, tokens=12):
    cfg = ModelConfig(
        d_model=16,
        mlp=32,
        experts=8,
        top_k=2,
        moe_strategy=strategy,
        capacity_factor=capacity_factor,
    )
    mesh = parallel.make_mesh(parallel.MeshConfig(**mesh_shape))
    params = layers.unbox(moe.init(cfg, jax.random.key(0)))
    params["router"] = params["router"] * 40  # skewed: a capacity would drop, groups are unequal
    x = jax.random.normal(jax.random.key(1), (samples, tokens, 16)) + 0.3
    specs = {
        "router": P(None, "expert"),
        "w_gate": P("expert"),
        "w_up": P("expert"),
        "w_down": P("expert"),
    }
    params_sh = {k: jax.device_put(v, NamedSharding(mesh, specs[k])) for k, v in params.items()}
    x_sh = jax.device_put(x, NamedSharding(mesh, P(TOKEN_AXES)))
    return cfg, mesh, params, x, params_sh, x_sh


def summary(stats):
    return moe.summarize(jax.tree.map(lambda s: s[None], stats), 2)


def loss_of(apply):
    def loss(p, x):
        y, stats = apply(p, x)
        return jnp.sum(y**2) + summary(stats)["balance_loss"]

    return loss


@pytest.mark.parametrize("strategy", ["dropless", "dense", "capacity"])
@pytest.mark.parametrize("mesh_shape", MESHES)
def test_expert_parallel_equals_one_device(mesh_shape, strategy):
    cfg, mesh, params, x, params_sh, x_sh = setup(mesh_shape, strategy, capacity_factor=0.75)
    ep = parallel.on_mesh(jax.jit(lambda p, x: moe_ep.apply(p, x, cfg)), mesh)
    y, stats = ep(params_sh, x_sh)
    y_ref, stats_ref = moe.apply(params, x, cfg)
    m, m_ref = summary(stats), summary(stats_ref)
    if strategy == "capacity":
        assert float(m_ref["dropped_fraction"]) > 0.05
    else:
        assert float(m["dropped_fraction"]) == 0.0
    assert float(m["dropped_fraction"]) == pytest.approx(float(m_ref["dropped_fraction"]), abs=1e-7)
    np.testing.assert_allclose(y, y_ref, rtol=1e-5, atol=1e-5)
    for k in ("balance_loss", "z_loss"):
        np.testing.assert_allclose(m[k], m_ref[k], rtol=1e-5, err_msg=k)
    np.testing.assert_array_equal(m["expert_counts"], m_ref["expert_counts"])
    grad_ep = jax.jit(jax.grad(loss_of(lambda p, x: moe_ep.apply(p, x, cfg)), argnums=(0, 1)))
    g = parallel.on_mesh(grad_ep, mesh)(params_sh, x_sh)
    g_ref = jax.grad(loss_of(lambda p, x: moe.apply(p, x, cfg)), argnums=(0, 1))(params, x)
    for a, b in zip(jax.tree.leaves(g), jax.tree.leaves(g_ref), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)


def collectives(hlo: str) -> dict[str, int]:
    return {
        op: hlo.count(f" {op}(") + hlo.count(f" {op}-start(")
        for op in ("all-gather", "reduce-scatter", "all-to-all", "all-reduce")
    }


def test_compiled_ring_has_all_gather_and_reduce_scatter_and_no_all_to_all():
    cfg, mesh, _, _, params_sh, x_sh = setup(dict(data=2, expert=4), "dropless")
    step = jax.jit(jax.grad(lambda p, x: jnp.sum(moe_ep.apply(p, x, cfg)[0] ** 2)))
    with jax.set_mesh(mesh):
        ops = collectives(step.lower(params_sh, x_sh).compile().as_text())
    # forward: gather of tokens / ids / weights, one reduce-scatter; backward: their transposes
    assert ops["all-gather"] >= 3 and ops["reduce-scatter"] >= 1 and ops["all-to-all"] == 0, ops
    w = params_sh["w_gate"]
    assert {s.data.shape[0] for s in w.addressable_shards} == {cfg.experts // 4}


def test_compiled_capacity_step_has_all_to_all():
    cfg, mesh, _, _, params_sh, x_sh = setup(dict(data=2, expert=4), "capacity")
    step = jax.jit(jax.grad(lambda p, x: jnp.sum(moe_ep.apply(p, x, cfg)[0] ** 2)))
    with jax.set_mesh(mesh):
        ops = collectives(step.lower(params_sh, x_sh).compile().as_text())
    # forward: dispatch and return; backward (to the parameters): the return's transpose
    assert ops["all-to-all"] >= 3 and ops["reduce-scatter"] == 0, ops


def test_bad_splits_are_named():
    cfg = ModelConfig(d_model=16, mlp=32, experts=6, top_k=2)
    mesh = parallel.make_mesh(parallel.MeshConfig(data=2, expert=4))
    params = layers.unbox(moe.init(cfg, jax.random.key(0)))
    cfg8 = dataclasses.replace(cfg, experts=8)
    params8 = layers.unbox(moe.init(cfg8, jax.random.key(0)))
    with pytest.raises(ValueError, match="expert parallelism needs a mesh"):
        moe_ep.apply(params8, jnp.zeros((8, 4, 16)), cfg8)
    with jax.set_mesh(mesh):
        with pytest.raises(ValueError, match="6 experts do not split over the 4 devices"):
            moe_ep.apply(params, jnp.zeros((8, 4, 16)), cfg)
        with pytest.raises(ValueError, match="a batch of 4 samples does not split into 8 shards"):
            moe_ep.apply(params8, jnp.zeros((4, 4, 16)), cfg8)
