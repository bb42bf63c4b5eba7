"""Faults injected at seeded points lose nothing (bench/fault_bench.py runs many more):
damaged inputs end in a Scenario or an error naming the file, a training killed at random
moments (during asynchronous checkpoint writes among them) resumes to the same checkpoint, bit
for bit, and a killed cache build resumes to the same bytes."""

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent / "helpers"))

import faults
import fuzz

from str2_jax import config as cfg


@pytest.fixture(scope="module")
def cache(tmp_path_factory) -> str:
    c = cfg.base()
    c.data.cache_dir = str(tmp_path_factory.mktemp("data") / "synthetic")
    c.data.synthetic_scenarios = 24
    return cfg.ensure_data(c)


def test_fuzzed_inputs_end_in_a_scenario_or_a_named_error(tmp_path):
    counts, rows = fuzz.run(seed=0, per_target=8, workdir=tmp_path)
    bad = [r for r in rows if r[2] not in ("valid", "error")]
    assert not bad, bad
    assert sum(counts.values()) == 40
    errors = {target for (target, outcome) in counts if outcome == "error"}
    assert len(errors) >= 4  # the damage was real for (nearly) every kind of file


def test_a_training_killed_at_random_moments_resumes_to_the_same_checkpoint(cache, tmp_path):
    # after start-up and compilation (~5-15 s here), steps and async saves every 2 steps follow
    delays = np.random.default_rng(7).uniform(6.0, 16.0, 2).round(2).tolist()
    assert faults.train_kills(cache, tmp_path, delays, steps=12) == []


def test_a_killed_cache_build_resumes_to_the_same_bytes(tmp_path):
    assert faults.cache_kills(tmp_path, [2.5], scenarios=150) == []
