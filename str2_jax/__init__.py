"""str2_jax: StateTransformer-2 motion planning in JAX/Flax."""

__version__ = "0.1.0"
