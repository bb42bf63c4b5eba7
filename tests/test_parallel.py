"""The mesh, the logical-axis rules, and sharded == unsharded on 8 fake CPU devices (GSPMD)."""

import functools

import jax
import numpy as np
import pytest
from conftest import assert_trees_close

from str2_jax import parallel
from str2_jax.model import layers, str2

TINY = str2.ModelConfig(image=32, capacity_factor=8.0, vit_width=32, vit_heads=4)


def test_impossible_meshes_are_named():
    with pytest.raises(ValueError, match="mesh data=2 x expert=4 needs 8 devices, found 4"):
        parallel.make_mesh(parallel.MeshConfig(data=2, expert=4), jax.devices()[:4])
    with pytest.raises(ValueError, match="cannot be filled: 8 devices are not a multiple of 3"):
        parallel.make_mesh(parallel.MeshConfig(expert=3))
    mesh = parallel.make_mesh(parallel.MeshConfig(fsdp=2, expert=4))
    assert dict(mesh.shape) == {"data": 1, "fsdp": 2, "expert": 4, "tensor": 1}


def test_unknown_logical_axis_is_named():
    mesh = parallel.make_mesh()
    with pytest.raises(KeyError, match="no sharding rule for logical axis 'stages'"):
        parallel.spec_for(("stages", "embed"), (2, 8), mesh)


def test_expert_weights_are_sharded_over_the_expert_axis():
    mesh = parallel.make_mesh(parallel.MeshConfig(data=2, expert=4))
    params = str2.init(TINY, jax.random.key(0))
    shardings = parallel.param_shardings(str2.logical_axes(TINY), params, mesh)
    placed = jax.device_put(params, shardings)
    w = placed["backbone"]["blocks"][0]["moe"]["w_gate"]  # [E, d, h]
    assert w.sharding.spec[0] == "expert"
    # 1/4 of the experts each
    assert {s.data.shape[0] for s in w.addressable_shards} == {TINY.experts // 4}
    router = placed["backbone"]["blocks"][0]["moe"]["router"]  # [d, E]
    assert router.sharding.spec == jax.sharding.PartitionSpec(None, "expert")


PROPOSALS = str2.example_batch(str2.ModelConfig(image=32), 16, seed=9)["target"]  # [16, 80, 3]


@pytest.mark.parametrize(
    "shape,sequence",
    [
        (dict(data=8), "cks"),
        (dict(data=2, expert=4), "cks"),
        (dict(data=1, expert=8), "cks"),
        (dict(fsdp=2, expert=4), "cks"),
        (dict(fsdp=2, expert=4), "cpks"),  # CPKS on the mesh with every kind of sharding
    ],
)
def test_sharded_model_equals_one_device(shape, sequence):
    """Outputs, loss, gradients and one AdamW step on the mesh (experts expert-parallel where the
    mesh has an expert axis) equal the single-device ones within f32 tolerance."""
    import dataclasses

    import optax

    config = dataclasses.replace(TINY, sequence=sequence, proposals=16)
    params = str2.init(config, jax.random.key(0))
    batch = str2.example_batch(config, 8, seed=1)
    # eps 1e-5, not 1e-8: AdamW's first step is ~ lr * g / (|g| + eps), so with a tiny eps a
    # gradient element within f32 rounding of 0 (near-uniform routing makes some) flips sign and
    # moves by 2 lr; with 1e-5 the step is still AdamW's and rounding moves it by < lr / 10
    tx = optax.adamw(1e-3, weight_decay=0.01, eps=1e-5)

    def step(p, b):
        (loss, _), grads = jax.value_and_grad(
            lambda p: str2.loss(config, p, b, proposals=PROPOSALS), has_aux=True
        )(p)
        updates, _ = tx.update(grads, tx.init(p), p)
        out = str2.apply(config, p, b, proposals=PROPOSALS)
        return loss, grads, optax.apply_updates(p, updates), out["trajectory"]

    ref = jax.jit(step)(params, batch)
    mesh = parallel.make_mesh(parallel.MeshConfig(**shape))
    p_sh = parallel.param_shardings(str2.logical_axes(config), params, mesh)
    b_sh = {k: parallel.batch_sharding(mesh) for k in batch}
    sharded = parallel.on_mesh(jax.jit(step, in_shardings=(p_sh, b_sh)), mesh)
    got = sharded(jax.device_put(params, p_sh), jax.device_put(batch, b_sh))
    np.testing.assert_allclose(got[0], ref[0], rtol=1e-5)
    np.testing.assert_allclose(got[3], ref[3], rtol=1e-4, atol=1e-5)
    # gradients within f32 tolerance; parameters after the step within a quarter of the learning rate
    assert_trees_close(got[1], ref[1], scale_atol=1e-5)
    for (path, a), b in zip(
        jax.tree_util.tree_leaves_with_path(got[2]), jax.tree.leaves(ref[2]), strict=True
    ):
        np.testing.assert_allclose(
            a, b, rtol=2e-4, atol=0.25e-3, err_msg=jax.tree_util.keystr(path)
        )
    if shape.get("expert", 1) > 1:
        assert got[1]["backbone"]["blocks"][0]["moe"]["w_up"].sharding.spec[0] == "expert"


def test_tiny_dimensions_stay_replicated():
    mesh = parallel.make_mesh(parallel.MeshConfig(fsdp=8))
    spec = parallel.spec_for(("embed", "mlp"), (12, 16), mesh)  # 12 is not divisible by 8
    assert spec == jax.sharding.PartitionSpec(None, None)
    assert parallel.spec_for(("embed", "mlp"), (16, 16), mesh) == jax.sharding.PartitionSpec(
        "fsdp", None
    )


@pytest.mark.parametrize(
    "mesh_shape,strategy,scan",
    [
        (dict(data=2, expert=4), "dropless", False),
        (dict(data=1, expert=8), "dropless", False),
        (dict(fsdp=2, expert=4), "dropless", True),
        (dict(data=2, expert=4), "capacity", False),
    ],
)
def test_expert_parallel_model_equals_one_device(mesh_shape, strategy, scan):
    """The whole model with its experts expert-parallel (the dropless ring, or the capacity
    all_to_all) equals the single-device model of the same strategy: loss, drops, gradients; with
    `scan`, the mesh runs the blocks as a lax.scan and the reference unrolled."""
    import dataclasses

    config = dataclasses.replace(TINY, moe_strategy=strategy, capacity_factor=0.75)
    params = str2.init(config, jax.random.key(0))
    batch = str2.example_batch(config, 8, seed=2)
    mesh = parallel.make_mesh(parallel.MeshConfig(**mesh_shape))

    def grad_fn(p, b, c=config):
        return jax.value_and_grad(lambda p: str2.loss(c, p, b), has_aux=True)(p)

    (loss_ref, m_ref), grads_ref = jax.jit(grad_fn)(params, batch)
    on_mesh = dataclasses.replace(config, scan_layers=scan)
    if scan:  # the same values, stored stacked over the layers
        params = layers.blocks_layout(params, stacked=True)
    p_sh = parallel.param_shardings(str2.logical_axes(on_mesh), params, mesh)
    b_sh = jax.tree.map(lambda _: parallel.batch_sharding(mesh), batch)
    ep = jax.jit(functools.partial(grad_fn, c=on_mesh), in_shardings=(p_sh, b_sh))
    with jax.set_mesh(mesh):
        (loss, m), grads = ep(jax.device_put(params, p_sh), jax.device_put(batch, b_sh))
    np.testing.assert_allclose(loss, loss_ref, rtol=1e-5)
    np.testing.assert_allclose(m["dropped_fraction"], m_ref["dropped_fraction"], atol=1e-7)
    np.testing.assert_allclose(m["balance_loss"], m_ref["balance_loss"], rtol=1e-5)
    if strategy == "capacity":
        assert float(m["dropped_fraction"]) > 0.01
    else:
        assert float(m["dropped_fraction"]) == 0.0
    assert_trees_close(layers.blocks_layout(grads, stacked=False), grads_ref)
    with jax.set_mesh(mesh):
        lowered = ep.lower(jax.device_put(params, p_sh), jax.device_put(batch, b_sh))
    hlo = lowered.compile().as_text()
    # the MoE's own collectives (GSPMD may add all-to-alls of its own to reshard FSDP weights)
    assert ("all-to-all" if strategy == "capacity" else "reduce-scatter") in hlo
