"""K-means proposals: planted clusters are recovered, deterministic per seed; the CLI on a cache."""

import subprocess
import sys

import numpy as np
import pytest

from str2_jax import proposals
from str2_jax.data import cache
from str2_jax.data.cache_source import WindowSource
from str2_jax.data.sample import make_sample

T = np.arange(1, 81) * 0.1


def prototypes() -> np.ndarray:
    """6 distinct 8 s futures: three speeds straight, a left and a right curve, a stop."""
    out = []
    for v, curv in ((5, 0), (10, 0), (15, 0), (8, 0.05), (8, -0.05)):
        yaw = curv * v * T
        x = np.cumsum(v * np.cos(yaw) * 0.1)
        y = np.cumsum(v * np.sin(yaw) * 0.1)
        out.append(np.stack([x, y, yaw], -1))
    stop = np.minimum(6 * T - 0.5 * 1.5 * T**2, 12.0)
    out.append(np.stack([stop, 0 * T, 0 * T], -1))
    return np.stack(out)


def test_planted_clusters_are_recovered():
    protos = prototypes()
    rng = np.random.default_rng(0)
    labels = rng.integers(0, len(protos), 3000)
    data = protos[labels] + rng.normal(0, 0.05, (3000, 80, 3))
    centres = proposals.kmeans(data, 6, batch=1000, epochs=5, seed=1, progress=False)
    assert centres.shape == (6, 80, 3) and centres.dtype == np.float32
    ade = np.linalg.norm(centres[:, None, :, :2] - protos[None, :, :, :2], axis=-1).mean(-1)
    assert sorted(ade.argmin(1)) == list(range(6))  # one centre per prototype
    assert ade.min(1).max() < 0.1  # every centre within 10 cm (ADE) of a planted prototype
    again = proposals.kmeans(data, 6, batch=1000, epochs=5, seed=1, progress=False)
    np.testing.assert_array_equal(centres, again)
    with pytest.raises(ValueError, match="cannot make 512 clusters"):
        proposals.kmeans(data[:100], 512, progress=False)


def test_cli_on_a_cache(tmp_path):
    settings = cache.Settings("synthetic", None, 6, 3, 1, 0.1, "raise")
    cache.build(settings, tmp_path / "c", progress=False)
    src = WindowSource(tmp_path / "c", "train")
    # the futures are the unaugmented samples' targets
    item = src[0]
    futs = proposals.futures(tmp_path / "c", progress=False)
    np.testing.assert_allclose(
        futs[0], make_sample(item["scenario"], item["t0"])["target"], atol=1e-5
    )
    out = tmp_path / "p.npy"
    cache_dir = str(tmp_path / "c")
    r = proposals_cli(
        "--cache",
        cache_dir,
        "--k",
        "8",
        "--out",
        str(out),
        "--plot",
        str(tmp_path / "p.png"),
        "--epochs",
        "2",
    )
    assert r.returncode == 0, r.stderr
    assert np.load(out).shape == (8, 80, 3) and (tmp_path / "p.png").stat().st_size > 0
    bad = proposals_cli("--cache", cache_dir, "--k", "100000", "--out", str(out))
    assert bad.returncode == 2 and "cannot make 100000 clusters" in bad.stderr


def proposals_cli(*args) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "str2_jax.proposals", "--no-progress", *args],
        capture_output=True,
        text=True,
        timeout=300,
    )
