"""Faults injected at seeded points lose nothing (bench/fault_bench.py runs many more): damaged
inputs end in a Scenario or an error naming the file, and a killed cache build resumes to the same
bytes. A killed training resuming to the same checkpoint, bit for bit, is
tests/test_train.py::test_resume_after_sigkill_is_exact."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent / "helpers"))

import faults
import fuzz


def test_fuzzed_inputs_end_in_a_scenario_or_a_named_error(tmp_path):
    counts, rows = fuzz.run(seed=0, per_target=8, workdir=tmp_path)
    bad = [r for r in rows if r[2] not in ("valid", "error")]
    assert not bad, bad
    assert sum(counts.values()) == 56
    errors = {target for (target, outcome) in counts if outcome == "error"}
    assert len(errors) >= 6  # the damage was real for (nearly) every kind of file


def test_a_killed_cache_build_resumes_to_the_same_bytes(tmp_path):
    # two worker processes, the parent killed: its workers die with it, and the rerun keeps the
    # shards they finished; the result is the one-process build's bytes
    assert faults.cache_kills(tmp_path, [3.0], scenarios=150, workers=2) == []
