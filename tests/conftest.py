"""Every test sees 8 fake CPU devices; XLA_FLAGS must be set before jax is first imported."""

import os
import tempfile

# The suite is dominated by compiling small programs; every comparison is made within one setting.
# XLA's LLVM optimisation off makes them compile about 1.6x faster (the runs are short); XLA:CPU's
# classic fusion emitters instead of its newer MLIR ones compile a model's gradient in 2.0 s
# instead of 4.0 s and a reactive rollout in 8.6 s instead of 12.1 s, and run it in 3.6 s instead
# of 6.8 s (measured on this 2-core machine, jaxlib 0.10.2)
os.environ["XLA_FLAGS"] = (
    os.environ.get("XLA_FLAGS", "")
    + " --xla_backend_optimization_level=0 --xla_cpu_use_fusion_emitters=false"
    + " --xla_force_host_platform_device_count=8"
).strip()
os.environ.setdefault("JAX_PLATFORMS", "cpu")
# `-n 2` runs two workers on two cores: one BLAS thread each, not two that fight over them
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
# The suite compiles the same tiny model in many processes (train, sweep and README runs): XLA's
# persistent cache, inherited by every subprocess, compiles each program once per machine.
os.environ.setdefault(
    "JAX_COMPILATION_CACHE_DIR",
    os.path.join(tempfile.gettempdir(), f"str2_jax-tests-xla-cache-{os.getuid()}"),
)

from pathlib import Path

import pytest

FIXTURES = Path(__file__).parent / "fixtures"
REAL = FIXTURES / "real"
AV2_FORECASTING = REAL / "argoverse2/forecasting/0a1e6f0a-1817-4a98-b02e-db8c9327d151"
AV2_SENSOR = REAL / "argoverse2/sensor/adcf7d18-0510-35b0-a2fa-b4cea13a6d76"
NUSCENES = REAL / "nuscenes-mini-scenarionet"
SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


@pytest.fixture(scope="session")
def real_fixtures() -> Path:
    return REAL


def assert_trees_close(got, want, rtol: float = 2e-4, scale_atol: float = 2e-6) -> None:
    """Leaf by leaf allclose, with an absolute tolerance of `scale_atol` x the leaf's largest |value|:
    gradients summed over thousands of patches in another order differ by float32 rounding relative
    to the leaf's scale, and near-zero elements must not fail on that."""
    import jax
    import numpy as np

    for (path, a), b in zip(
        jax.tree_util.tree_leaves_with_path(got), jax.tree.leaves(want), strict=True
    ):
        b = np.asarray(b)
        atol = scale_atol * max(float(np.abs(b).max()) if b.size else 0.0, 1.0)
        np.testing.assert_allclose(a, b, rtol=rtol, atol=atol, err_msg=jax.tree_util.keystr(path))
