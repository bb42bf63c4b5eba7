"""The fused CPU attention (`attention_impl="cpu_fused"`) against XLA's: values and gradients of the
kernel alone, then of the whole model, training and KV-cached generation; its build errors."""

import dataclasses
import os
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import assert_trees_close

from str2_jax.model import cpu_attention, str2

TINY = str2.ModelConfig(image=32, proposals=16)
COMPILER = next(
    (c for c in (os.environ.get("CXX"), "g++", "c++", "clang++") if c and shutil.which(c)), None
)
# a machine without a C++ compiler cannot build the kernel: its error is tested at the end
needs_compiler = pytest.mark.skipif(COMPILER is None, reason="no C++ compiler to build cpu_fused")


def qkv(B, T, H, KH, D, seed=0):
    rng = np.random.default_rng(seed)
    q = jnp.asarray(rng.normal(size=(B, T, H, D)), jnp.float32)
    k, v = (jnp.asarray(rng.normal(size=(B, T, KH, D)) * 1.5, jnp.float32) for _ in range(2))
    return q, k, v


@needs_compiler
@pytest.mark.parametrize(
    "B, T, H, KH, D, causal",
    [
        (2, 37, 4, 2, 16, True),  # grouped heads, T not a multiple of the kernel's 8-row block
        (1, 5, 2, 1, 32, True),  # fewer rows than one block
        (3, 50, 4, 4, 8, False),  # the ViT's full attention
        (2, 130, 2, 2, 20, True),  # several blocks, a head dim no vector width divides
    ],
)
def test_kernel_equals_dot_product_attention(B, T, H, KH, D, causal):
    """Forward values and the gradients of q, k and v (grouped heads summed into their kv head)."""
    q, k, v = qkv(B, T, H, KH, D)
    w = jax.random.normal(jax.random.key(1), (B, T, H, D))
    ref = lambda q, k, v: jax.nn.dot_product_attention(q, k, v, is_causal=causal)  # noqa: E731
    fused = lambda q, k, v: cpu_attention.attention(q, k, v, causal=causal)  # noqa: E731
    np.testing.assert_allclose(jax.jit(fused)(q, k, v), ref(q, k, v), rtol=1e-5, atol=2e-6)

    def grads(f):
        return jax.jit(jax.grad(lambda *a: jnp.sum(f(*a) * w), argnums=(0, 1, 2)))(q, k, v)

    assert_trees_close(grads(fused), grads(ref), rtol=1e-5)


@needs_compiler
def test_kernel_under_vmap_and_in_bfloat16():
    """vmap runs the call per element; bf16 inputs are computed in f32 and returned as bf16."""
    q, k, v = qkv(2, 24, 2, 2, 8, seed=3)
    stacked = [jnp.stack([x, x[::-1]]) for x in (q, k, v)]
    out = jax.vmap(lambda q, k, v: cpu_attention.attention(q, k, v, causal=True))(*stacked)
    ref = jax.vmap(lambda q, k, v: jax.nn.dot_product_attention(q, k, v, is_causal=True))(*stacked)
    np.testing.assert_allclose(out, ref, rtol=1e-5, atol=2e-6)
    low = cpu_attention.attention(*(x.astype(jnp.bfloat16) for x in (q, k, v)), causal=True)
    assert low.dtype == jnp.bfloat16
    np.testing.assert_allclose(low.astype(jnp.float32), ref[0], atol=0.05)


@needs_compiler
def test_model_trains_and_generates_as_with_xla_attention():
    """The whole model, backbone and ViT on the kernel: the loss, every gradient and the
    KV-cached generation (whose cached steps stay on XLA) agree with the default attention."""
    config = dataclasses.replace(TINY, layers=3, vit_depth=2)
    fused = dataclasses.replace(config, attention_impl="cpu_fused")
    params = str2.init(config, jax.random.key(5))
    batch = str2.example_batch(config, 2, 3)

    def value_and_grad(c):
        return jax.jit(jax.value_and_grad(lambda p: str2.loss(c, p, batch)[0]))(params)

    (l0, g0), (l1, g1) = value_and_grad(config), value_and_grad(fused)
    np.testing.assert_allclose(l1, l0, rtol=1e-5)
    assert_trees_close(g1, g0, rtol=1e-4)
    generate = jax.jit(str2.generate, static_argnums=0)
    a, b = generate(config, params, batch), generate(fused, params, batch)
    np.testing.assert_allclose(b["trajectory"], a["trajectory"], rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(b["key_points"], a["key_points"], rtol=1e-4, atol=1e-4)


def test_bad_shapes_and_settings_are_named():
    q, k, v = qkv(1, 6, 3, 2, 8)
    with pytest.raises(ValueError, match="H a multiple of KH"):
        cpu_attention.attention(q, k, v, causal=True)
    q, k, v = qkv(1, 6, 2, 2, 8)
    with pytest.raises(ValueError, match="causal needs as many keys"):
        cpu_attention.attention(q, k[:, :4], v[:, :4], causal=True)
    with pytest.raises(ValueError, match="attention_impl must be one of"):
        str2.ModelConfig(attention_impl="flash")


def test_a_failed_build_names_the_compiler_and_keeps_no_library(tmp_path, monkeypatch):
    """A compiler that fails (here `false`) gives a CpuAttentionError with its command, and no
    half-written library is left for a later load."""
    monkeypatch.setenv("STR2_JAX_CACHE", str(tmp_path))
    monkeypatch.setenv("CXX", "false")
    with pytest.raises(cpu_attention.CpuAttentionError, match=r"building cpu_attention.cc failed"):
        cpu_attention.build()
    assert not list((tmp_path / "ffi").iterdir())


def test_an_unwritable_cache_is_named(tmp_path, monkeypatch):
    blocked = tmp_path / "file"
    blocked.write_text("")  # a file where the cache folder would go
    monkeypatch.setenv("STR2_JAX_CACHE", str(blocked))
    with pytest.raises(cpu_attention.CpuAttentionError, match=r"STR2_JAX_CACHE to a writable"):
        cpu_attention.build()
