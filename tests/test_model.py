"""The STR2 model: shapes, gradients, strategies, causality, KV-cached generation, counts."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import assert_trees_close

from str2_jax.model import counting, layers, sizes, str2, transformer
from str2_jax.reference import model as ref_model

TINY = str2.ModelConfig(image=32, proposals=16)  # 4 patches per frame image; dropless MoE
B = 2


def make_batch(config, seed=0):
    return str2.example_batch(config, B, seed)


apply = jax.jit(str2.apply, static_argnums=0)
loss = jax.jit(str2.loss, static_argnums=0)
generate = jax.jit(str2.generate, static_argnums=0)

PROPOSALS = jnp.asarray(
    np.cumsum(np.random.default_rng(1).normal(size=(16, 80, 3)) * 0.3, axis=1), jnp.float32
)


@pytest.fixture(scope="module", params=["cks", "cpks"])
def model(request):
    config = dataclasses.replace(TINY, sequence=request.param)
    return config, str2.init(config, jax.random.key(0))


def test_sequence_lengths_of_the_paper():
    assert str2.ModelConfig(sequence="cks").seq_len == 873
    assert str2.ModelConfig(sequence="cpks").seq_len == 1465
    assert str2.ModelConfig().context_len == 788


def test_output_shapes(model):
    config, params = model
    out = apply(config, params, make_batch(config), proposals=PROPOSALS)
    assert out["trajectory"].shape == (B, 80, 3) and out["key_points"].shape == (B, 5, 2)
    if config.sequence == "cpks":
        assert out["proposal_logits"].shape == (B, 16) and out["proposal_choice"].shape == (B,)
    assert out["moe"]["expert_counts"].shape == (config.layers, config.experts)
    gen = generate(config, params, make_batch(config), proposals=PROPOSALS)
    assert gen["trajectory"].shape == (B, 80, 3)


def test_gradient_reaches_every_parameter(model):
    config, params = model
    batch = make_batch(config)
    grads = jax.jit(jax.grad(lambda p: str2.loss(config, p, batch, proposals=PROPOSALS)[0]))(params)
    flat = jax.tree_util.tree_leaves_with_path(grads)
    dead = [jax.tree_util.keystr(k) for k, g in flat if not float(jnp.abs(g).max()) > 0]
    assert not dead, dead
    _, metrics = loss(config, params, batch, proposals=PROPOSALS)
    parts = {"trajectory_xy", "trajectory_yaw", "key_points", "balance_loss", "z_loss"}
    assert parts <= metrics.keys() and ("proposal" in metrics) == (config.sequence == "cpks")


def test_every_parameter_is_made_with_axes_the_rules_know(model):
    from str2_jax import parallel

    config, params = model
    axes = str2.logical_axes(config)
    is_axes = lambda x: isinstance(x, tuple)  # noqa: E731
    assert jax.tree.structure(params) == jax.tree.structure(axes, is_leaf=is_axes)
    for p, a in zip(jax.tree.leaves(params), jax.tree.leaves(axes, is_leaf=is_axes), strict=True):
        assert len(a) == p.ndim and all(n in parallel.RULES for n in a), a
    assert axes["backbone"]["blocks"][0]["moe"]["w_gate"] == ("expert", "embed", "mlp")
    assert axes["vit"]["blocks"][0]["attn"]["q"] == ("vit_embed", "vit_heads", "vit_head_dim")
    with pytest.raises(ValueError, match="needs 2 axis names"):
        layers.param(jax.random.key(0), (3, 4), layers.zeros, ("embed",))


@pytest.mark.parametrize("strategy", ["blocked", "ragged", "capacity"])
def test_strategies_agree_on_the_whole_model(strategy):
    """Dropless strategies equal dense; so does capacity when its slots hold every token."""
    config = dataclasses.replace(TINY, moe_strategy="dense", capacity_factor=4.0)
    params = str2.init(config, jax.random.key(3))
    batch = make_batch(config, seed=4)

    def run(cfg):
        return jax.jit(jax.value_and_grad(lambda p: str2.loss(cfg, p, batch)[0]))(params)

    l_ref, g_ref = run(config)
    l, g = run(dataclasses.replace(config, moe_strategy=strategy))
    np.testing.assert_allclose(l, l_ref, rtol=1e-5)
    assert_trees_close(g, g_ref)


def test_backbone_is_causal():
    config = TINY
    params = layers.unbox(transformer.init(config, jax.random.key(5)))
    x = jax.random.normal(jax.random.key(6), (1, 40, config.d_model))
    h, _, _ = transformer.apply(params, x, config)
    for j in (0, 17, 39):
        x2 = x.at[:, j].add(3.0)
        h2, _, _ = transformer.apply(params, x2, config)
        np.testing.assert_array_equal(h2[:, :j], h[:, :j])
        assert not np.allclose(h2[:, j], h[:, j])


def test_teacher_forced_inputs_never_change_earlier_outputs():
    # a capacity that drops
    config = dataclasses.replace(
        TINY, sequence="cpks", moe_strategy="capacity", capacity_factor=0.5
    )
    params = str2.init(config, jax.random.key(0))
    batch = make_batch(config)
    a = apply(config, params, batch, proposals=PROPOSALS)
    kp = batch["target"][:, jnp.array(str2.KEY_POINT_STEPS), :2]
    b = apply(
        config,
        params,
        batch,
        proposals=PROPOSALS,
        key_points=kp.at[:, 2].add(5.0),
        proposal_choice=(a["proposal_choice"] + 3) % 16,
    )
    # the proposal logits are read before the chosen proposal and the key points are fed
    np.testing.assert_array_equal(a["proposal_logits"], b["proposal_logits"])
    # with the same proposal, changing key point 2's input leaves key points 0-2 (read at or
    # before the position preceding its token) unchanged, and changes 3 and 4
    c = apply(config, params, batch, proposals=PROPOSALS, key_points=kp.at[:, 2].add(5.0))
    np.testing.assert_array_equal(a["key_points"][:, :3], c["key_points"][:, :3])
    assert not np.allclose(a["key_points"][:, 3:], c["key_points"][:, 3:])


def test_kv_cached_generate_equals_the_uncached_reference(model):
    config, params = model
    batch = make_batch(config, seed=7)
    cached = generate(config, params, batch, proposals=PROPOSALS)
    reference = jax.jit(ref_model.generate_uncached, static_argnums=0)(
        config, params, batch, proposals=PROPOSALS
    )
    np.testing.assert_allclose(cached["key_points"], reference["key_points"], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(cached["trajectory"], reference["trajectory"], rtol=1e-5, atol=1e-5)
    if config.sequence == "cpks":
        np.testing.assert_array_equal(cached["proposal_choice"], reference["proposal_choice"])


def skewed(params: dict, config) -> dict:
    """The same weights with every router scaled and tilted towards experts 0 and 1, so routing
    is sharp and unequal: a capacity dispatch at factor 1.25 drops a share of the assignments."""
    blocks = []
    for blk in params["backbone"]["blocks"]:
        r = blk["moe"]["router"] * 60.0
        r = r.at[:, :2].add(0.3)
        blocks.append({**blk, "moe": {**blk["moe"], "router": r}})
    return {**params, "backbone": {**params["backbone"], "blocks": blocks}}


@pytest.fixture(scope="module")
def skewed_model():
    config = TINY
    params = skewed(str2.init(config, jax.random.key(11)), config)
    batch = str2.example_batch(config, 8, seed=12)
    capacity = dataclasses.replace(config, moe_strategy="capacity", capacity_factor=1.25)
    dropped = float(loss(capacity, params, batch)[1]["dropped_fraction"])
    assert dropped > 0.05, dropped  # the skew is strong enough to make a capacity path drop
    return config, params, batch


def test_generate_is_the_same_alone_and_in_a_batch_of_8(skewed_model):
    config, params, batch = skewed_model
    together = generate(config, params, batch)
    _, metrics = loss(config, params, batch)
    assert float(metrics["dropped_fraction"]) == 0.0
    assert float(metrics["load_max_over_uniform"].max()) > 1.5
    for i in (0, 5):
        alone = generate(config, params, {k: v[i : i + 1] for k, v in batch.items()})
        np.testing.assert_allclose(
            alone["trajectory"][0], together["trajectory"][i], rtol=1e-5, atol=1e-4
        )
        np.testing.assert_allclose(
            alone["key_points"][0], together["key_points"][i], rtol=1e-5, atol=1e-4
        )


def test_generate_equals_uncached_under_a_skewed_router(skewed_model):
    config, params, batch = skewed_model
    cached = generate(config, params, batch)
    reference = jax.jit(ref_model.generate_uncached, static_argnums=0)(config, params, batch)
    np.testing.assert_allclose(cached["key_points"], reference["key_points"], rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(cached["trajectory"], reference["trajectory"], rtol=1e-5, atol=1e-4)


def test_generate_refuses_a_capacity_moe():
    config = dataclasses.replace(TINY, moe_strategy="capacity")
    params = str2.init(config, jax.random.key(0))
    with pytest.raises(ValueError, match="generate needs a dropless MoE"):
        str2.generate(config, params, make_batch(config))
    assert str2.dropless_for_inference(config).moe_strategy == "dropless"


@pytest.mark.parametrize("strategy", ["dropless", "blocked", "ragged", "dense"])
def test_dropless_strategies_report_no_drops(skewed_model, strategy):
    config, params, batch = skewed_model
    _, metrics = loss(dataclasses.replace(config, moe_strategy=strategy), params, batch)
    assert float(metrics["dropped_fraction"]) == 0.0


def test_masked_target_steps_never_reach_the_loss():
    """NaN at masked steps (a key point's among them) changes no loss term and no gradient."""
    config = TINY
    params = str2.init(config, jax.random.key(0))
    batch = make_batch(config)
    valid = batch["target_valid"].at[0, 60:].set(False).at[1, 4].set(False)
    clean = {**batch, "target_valid": valid}
    poisoned = {**clean, "target": jnp.where(valid[..., None], batch["target"], jnp.nan)}
    zeroed = {**clean, "target": jnp.where(valid[..., None], batch["target"], 0.0)}

    def run(b):
        return jax.jit(jax.value_and_grad(lambda p: str2.loss(config, p, b), has_aux=True))(params)

    (l_p, m_p), g_p = run(poisoned)
    (_, m_z), g_z = run(zeroed)
    assert np.isfinite(float(l_p))
    for k in ("trajectory_xy", "trajectory_yaw", "key_points", "ade8"):
        assert float(m_p[k]) == pytest.approx(float(m_z[k]), rel=1e-6), k
    assert_trees_close(g_p, g_z)
    # the key-point term skips sample 1's masked key point (step 4): moving it changes nothing
    moved = {**zeroed, "target": zeroed["target"].at[1, 4].set(50.0)}
    (_, m_moved), _ = run(moved)
    assert float(m_moved["key_points"]) == pytest.approx(float(m_z["key_points"]), rel=1e-6)


def test_bfloat16_compute_keeps_f32_parameters():
    config = dataclasses.replace(TINY, dtype="bfloat16")
    params = str2.init(config, jax.random.key(0))
    assert {p.dtype for p in jax.tree.leaves(params)} == {jnp.dtype("float32")}
    total, metrics = loss(config, params, make_batch(config))
    assert np.isfinite(float(total)) and metrics["trajectory_xy"].dtype == jnp.float32


@pytest.mark.parametrize(
    "name", ["moe-100m", "moe-800m", "moe-1b", "torch-ref-100m", "ladder-0", "ladder-6"]
)
@pytest.mark.parametrize("sequence", ["cks", "cpks"])
def test_parameter_counts_match_the_formula(name, sequence):
    config = sizes.get(name, sequence=sequence)
    counted, closed = counting.counts(config), counting.formula(config)
    for key in ("total", "active", "nonembed"):
        assert counted[key] == closed[key], key
    assert counted["total"] == counted["vit"] + counted["backbone"] + counted["heads"]
    assert counted["active"] < counted["total"] and counted["nonembed"] < counted["total"]


def test_paper_sizes_and_flops():
    c = counting.counts(sizes.get("moe-800m"))
    # 8 experts, top-2: the experts hold most parameters, a quarter of them active per token
    assert 0.8e9 < c["total"] < 0.9e9 and 0.2e9 < c["active"] < 0.25e9
    f = counting.flops_per_sample(sizes.get("moe-800m"))
    # about 6 x active backbone parameters x tokens, plus attention and the ViT
    approx = 6 * counting.counts(sizes.get("moe-800m"))["active_backbone"] * 873
    assert approx < f["forward_backward"] < 2 * approx
    with pytest.raises(KeyError, match="did you mean 'moe-800m'"):
        sizes.get("moe-800")


def test_bad_configs_are_named():
    with pytest.raises(ValueError, match="sequence must be"):
        str2.ModelConfig(sequence="ks")
    with pytest.raises(ValueError, match="kv_heads"):
        str2.ModelConfig(heads=4, kv_heads=3)
    with pytest.raises(ValueError, match="needs `proposals`"):
        config = dataclasses.replace(TINY, sequence="cpks")
        str2.apply(config, str2.init(config, jax.random.key(0)), make_batch(config))


def test_shared_channel_patch_embedding_equals_full_frame_images():
    """The context embeds the 26 shared map channels once per canvas; the result must equal
    running the ViT on the 4 full 34-channel frame images."""
    from str2_jax.data import raster
    from str2_jax.model import vit

    config = TINY
    params = str2.init(config, jax.random.key(0))
    batch = make_batch(config)
    frames = raster.frame_images(batch["raster_high"])  # [B, F, H, W, 34]
    full = vit.apply(params["vit"], frames.reshape(-1, *frames.shape[2:]), config)
    planes = raster.unpack(batch["raster_high"], config.image)
    shared = planes[:, : raster.MAP_CHANNELS]
    per_frame = planes[:, raster.MAP_CHANNELS :].reshape(
        B, config.frames, raster.AGENT_CHANNELS, config.image, config.image
    )
    tokens = vit.embed_shared(params["vit"], shared, per_frame, config)
    factored = vit.encode(params["vit"], tokens.reshape(-1, *tokens.shape[2:]), config)
    np.testing.assert_allclose(factored, full, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("T", [100, 300])
def test_blockwise_causal_attention_equals_dense(T):
    from str2_jax.model import attention

    p = layers.unbox(attention.init(jax.random.key(0), 32, 4, 2, 8))
    x = jax.random.normal(jax.random.key(1), (2, T, 32))

    def run(block):
        return jax.value_and_grad(
            lambda p, x: jnp.sum(attention.apply(p, x, block=block)[0] ** 2), argnums=(0, 1)
        )(p, x)

    (v_ref, g_ref), (v, g) = run(None), run(64)
    np.testing.assert_allclose(v, v_ref, rtol=1e-5)
    assert_trees_close(g, g_ref, rtol=1e-4)  # blocks sum the softmax in another order
    y_ref, _ = attention.apply(p, x, block=None)
    y, _ = attention.apply(p, x, block=64)
    np.testing.assert_allclose(y, y_ref, rtol=1e-5, atol=1e-6)


def test_model_config_file_round_trips():
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location(
        "model_config", Path(__file__).parents[1] / "configs/model.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    cfg = module.get_config("moe-800m,cpks")
    model = str2.ModelConfig(**cfg.to_dict())
    assert model == sizes.get("moe-800m", sequence="cpks") and model.seq_len == 1465


def test_the_model_object_binds_the_pure_functions():
    model = str2.STR2(TINY)
    params = model.init(jax.random.key(0))
    batch = make_batch(TINY)
    taught = jax.jit(lambda p, b: model.apply(p, b, train=True, rng=jax.random.key(1)))(
        params, batch
    )
    np.testing.assert_allclose(
        taught["trajectory"], apply(TINY, params, batch)["trajectory"], rtol=1e-5, atol=1e-5
    )
    total, metrics = jax.jit(lambda p, b: model.loss(p, b, jax.random.key(2)))(params, batch)
    assert "trajectory_xy" in metrics
    assert float(total) == pytest.approx(float(loss(TINY, params, batch)[0]), rel=1e-6)
    generated = jax.jit(lambda p, b: model.apply(p, b, train=False))(params, batch)
    np.testing.assert_allclose(
        generated["trajectory"], generate(TINY, params, batch)["trajectory"], rtol=1e-5, atol=1e-5
    )


def test_scanned_layers_equal_the_unrolled_loops():
    """The same parameters, stored stacked, through `lax.scan` (backbone and ViT): the loss, every
    gradient and the KV-cached generation of the unrolled form; `init` stacks the same values."""
    config = dataclasses.replace(TINY, layers=3, vit_depth=2)
    scanned = dataclasses.replace(config, scan_layers=True)
    params = str2.init(config, jax.random.key(5))
    stacked = layers.blocks_layout(params, stacked=True)
    assert stacked["backbone"]["blocks"]["moe"]["w_gate"].shape[0] == 3
    assert stacked["vit"]["blocks"]["mlp_in"]["kernel"].shape[0] == 2
    assert_trees_close(str2.init(scanned, jax.random.key(5)), stacked, rtol=0)
    assert_trees_close(layers.blocks_layout(stacked, stacked=False), params, rtol=0)
    batch = make_batch(config, seed=3)

    def value_and_grad(c, p):
        return jax.jit(jax.value_and_grad(lambda p: str2.loss(c, p, batch)[0]))(p)

    (l0, g0), (l1, g1) = value_and_grad(config, params), value_and_grad(scanned, stacked)
    np.testing.assert_allclose(l1, l0, rtol=1e-6)
    assert_trees_close(layers.blocks_layout(g1, stacked=False), g0, rtol=1e-5)
    cache = transformer.init_cache(scanned, B, 8)
    assert cache[0].shape == (3, B, 8, config.kv_heads, config.head_dim)  # stacked [L, ...]
    a, b = generate(config, params, batch), generate(scanned, stacked, batch)
    np.testing.assert_allclose(b["trajectory"], a["trajectory"], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(b["key_points"], a["key_points"], rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("scan", [False, True])
@pytest.mark.parametrize("remat", ["dots", "full"])
def test_remat_recomputes_the_same_gradients(remat, scan):
    """Each remat policy, unrolled and scanned: the backbone's value and gradients unchanged."""
    config = dataclasses.replace(TINY, layers=3)
    params = layers.unbox(transformer.init(config, jax.random.key(2)))
    x, w = jax.random.normal(jax.random.key(3), (2, B, 40, config.d_model))

    def value_and_grad(c):
        # a random projection: the final RMSNorm makes sum(h ** 2) a constant with ~0 gradients
        f = lambda p: jnp.sum(transformer.apply(p, x, c)[0] * w)  # noqa: E731
        return jax.jit(jax.value_and_grad(f))(params)

    (l0, g0) = value_and_grad(config)
    if scan:
        params = layers.blocks_layout(params, stacked=True)
    (l1, g1) = value_and_grad(dataclasses.replace(config, scan_layers=scan, remat=remat))
    np.testing.assert_allclose(l1, l0, rtol=1e-6)
    assert_trees_close(layers.blocks_layout(g1, stacked=False), g0, rtol=1e-5)


def test_evaluation_shares_one_context_pass():
    """The evaluator's batch (one ViT pass for generate and the teacher-forced loss) equals the two
    run on their own, for a capacity-trained model generated dropless (the configs differ)."""
    from str2_jax.evaluate import evaluate_batch

    model = dataclasses.replace(TINY, moe_strategy="capacity", capacity_factor=1.0)
    inference = str2.dropless_for_inference(model)
    params = str2.init(model, jax.random.key(8))
    batch = make_batch(model, seed=9)

    def both(p, b):
        shared = evaluate_batch(model, inference, p, b, None)
        alone = (str2.generate(inference, p, b), str2.loss(model, p, b, per_sample=True)[1])
        return shared, alone

    shared, alone = jax.jit(both)(params, batch)
    assert_trees_close(shared, alone, rtol=1e-6)
