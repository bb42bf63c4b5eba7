"""bench/device_check.py, the prepared GPU check, in its --dry-run form on this CPU: every section
runs (or records why it cannot) and lands in the JSON that a GPU run would write."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_device_check_dry_run_writes_every_section(tmp_path):
    done = subprocess.run(
        [sys.executable, str(ROOT / "bench/device_check.py"), "--dry-run", "--out", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    report = json.loads((tmp_path / "device_check.json").read_text())
    assert report["dry_run"] and report["dtype"] == "bfloat16"
    step = report["train_step"]["ladder-2"]
    assert step["samples_per_s"] > 0 and step["step_s"] > 0 and step["mfu"] is None  # no peak: CPU
    # 4 frames x (4 patches + the ego) + 5 key points + 80 states = 105 tokens a sample
    assert step["tokens_per_s"] == pytest.approx(step["samples_per_s"] * 105, rel=1e-3)
    assert {"ragged", "capacity"} <= set(report["moe"])
    assert all(r["samples_per_s"] > 0 for r in report["moe"].values())
    assert report["attention"]["xla"] == step  # the same config: timed once, reported twice
    assert "unavailable" in report["attention"]["cudnn"]  # no cuDNN on a CPU: recorded, not raised
    assert report["pipeline"]["samples_per_s_by_workers"]["0"] > 0
    assert report["pipeline"]["fastest_step_consumes_samples_per_s"] == step["samples_per_s"]
    assert report["largest_batch"]["moe-100m"]["largest"] == 4  # the dry run's cap
