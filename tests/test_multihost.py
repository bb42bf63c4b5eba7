"""Real processes on localhost: 2 processes x 4 CPU devices train like 1 process x 8 devices."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from str2_jax import parallel

SCRIPT = Path(__file__).parent / "helpers" / "multihost_train.py"


def test_two_processes_train_like_one(tmp_path):
    """3 AdamW steps of an expert-parallel model on a (data=2, expert=4) mesh, as 2 processes x 4
    devices started by launch/local.sh (with the STR2_* variables parallel.initialize reads) and as
    1 process x 8 devices: the parameters agree within f32 tolerance (not bit for bit: gloo's
    cross-process sums add in another order). Adam normalises each element's update, so a
    rounding difference in a near-zero gradient can move that element by a fraction of the lr
    (1e-3 a step): the absolute tolerance is 5 % of one step (one element of 131k in the MoE's
    w_gate once moved 2e-5); a wrong sum moves many elements by whole steps."""
    ref = tmp_path / "ref.npz"
    subprocess.run(
        [sys.executable, str(SCRIPT), "--devices", "8", "--out", str(ref)],
        check=True,
        timeout=300,
        capture_output=True,
    )
    launcher = Path(__file__).parents[1] / "launch" / "local.sh"
    out = tmp_path / "mp.npz"
    env = {**os.environ, "STR2_LOG_DIR": str(tmp_path)}
    r = subprocess.run(
        ["bash", str(launcher), "2", sys.executable, str(SCRIPT), "--devices", "4", "--out", str(out)],
        env=env, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    logs = [(tmp_path / f"process-{i}.log").read_text() for i in range(2)]
    assert r.returncode == 0, "\n".join(logs)[-3000:]
    assert "process 0/2" in logs[0] and "process 1/2" in logs[1]
    a, b = np.load(ref), np.load(out)
    assert a.files == b.files and len(a.files) > 50
    for k in a.files:
        np.testing.assert_allclose(b[k], a[k], rtol=1e-4, atol=5e-5, err_msg=k)


def test_missing_coordinator_is_named(monkeypatch):
    monkeypatch.delenv("STR2_COORDINATOR", raising=False)
    with pytest.raises(ValueError, match="needs coordinator"):
        parallel.initialize(num_processes=2, process_id=0)


def test_single_process_needs_no_initialization(monkeypatch):
    for var in ("STR2_COORDINATOR", "STR2_NUM_PROCESSES", "STR2_PROCESS_ID", "SLURM_NTASKS"):
        monkeypatch.delenv(var, raising=False)
    assert parallel.initialize() == (0, 1)
