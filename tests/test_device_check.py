"""bench/device_check.py, the prepared GPU check, stands ready: its dry run on this CPU runs every
section and writes the documented JSON (the figures themselves are a GPU's to give)."""

import json
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent / "helpers"))
import faults

ROOT = Path(__file__).resolve().parents[1]


def test_dry_run_writes_every_section(tmp_path):
    r = subprocess.run(
        [sys.executable, str(ROOT / "bench/device_check.py"), "--dry-run", "--out", str(tmp_path)],
        capture_output=True, text=True, timeout=900, env=faults.env(1), cwd=ROOT,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr[-3000:]
    report = json.loads((tmp_path / "device_check.json").read_text())
    assert report["dry_run"] and report["dtype"] == "bfloat16"
    step = report["train_step"]["ladder-2"]
    assert step["samples_per_s"] > 0 and step["first_call_s"] >= step["step_s"] > 0
    assert step["mfu"] is None  # no known peak for a CPU
    for strategy in ("ragged", "capacity"):
        assert report["moe"][strategy]["samples_per_s"] > 0
    assert report["attention"]["xla"]["samples_per_s"] > 0
    assert "cuDNN" in report["attention"]["cudnn"]["unavailable"]  # said, not raised
    pipe = report["pipeline"]
    assert pipe["samples_per_s_by_workers"]["0"] > 0
    assert pipe["fastest_step_consumes_samples_per_s"] == step["samples_per_s"]
    batch = report["largest_batch"]["moe-100m"]
    assert batch["largest"] == 4 and [t["batch"] for t in batch["tried"]] == [2, 4]
