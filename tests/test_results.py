"""The committed results checkpoint through the reported path (`evaluate.Evaluator`, which runs
`generate`): a window's prediction does not depend on the windows that share its batch."""

import json
from pathlib import Path

import jax
import numpy as np
import pytest

from str2_jax import checkpoint, parallel
from str2_jax import config as cfg
from str2_jax.data import pipeline
from str2_jax.evaluate import Evaluator
from str2_jax.model import str2

RESULT = Path(__file__).resolve().parents[1] / "results" / "ladder2_cks"


@pytest.fixture(scope="module")
def committed(tmp_path_factory):
    saved = json.loads((RESULT / "config.json").read_text())
    model = str2.ModelConfig(**saved["model"])
    mesh = parallel.make_mesh(parallel.MeshConfig(), jax.devices()[:1])
    mngr = checkpoint.manager(RESULT / "checkpoints", read_only=True)
    params, _ = checkpoint.restore_params(
        mngr, mngr.latest_step(), str2.abstract_params(model, mesh)
    )
    c = cfg.base(saved["model_name"])
    c.data.cache_dir = str(tmp_path_factory.mktemp("data") / "synthetic")
    c.data.synthetic_scenarios = 24
    cfg.ensure_data(c)
    return model, mesh, params, c


def run(committed, batch_size: int, windows: int = 24) -> dict:
    model, mesh, params, c = committed
    ev = Evaluator(model, mesh, parallel.batch_sharding(mesh), batch_size)
    it = iter(pipeline.make_dataset(cfg.pipeline_config(c, "all", batch_size)))
    return ev(params, it, max_batches=windows // batch_size)


def test_committed_ladder2_is_the_same_at_batch_1_and_8(committed):
    alone, together = run(committed, 1), run(committed, 8)
    assert alone["model"]["samples"] == together["model"]["samples"] == 24
    for key in ("ade_1s", "ade_8s", "fde_8s", "ahe_8s", "miss_rate", "ols"):
        assert alone["model"][key] == pytest.approx(together["model"][key], abs=1e-3), key
    per = alone["model"]["ols_per_scenario"]
    for sid, score in together["model"]["ols_per_scenario"].items():
        assert per[sid] == pytest.approx(score, abs=1e-3), sid
    assert alone["generate_moe_strategy"] == "dropless"
    assert np.isfinite(alone["model"]["ade_8s"])
