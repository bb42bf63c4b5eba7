"""The sweep launcher: a 2-point micro sweep, killed after its first point and rerun, skips the
finished point and completes the other; the results lines carry the documented fields."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from str2_jax import config as cfg

sys.path.insert(0, str(Path(__file__).parent / "helpers"))
import faults

ROOT = Path(__file__).resolve().parents[1]


def test_micro_sweep_resumes(tmp_path):
    c = cfg.base()
    c.data.cache_dir = str(tmp_path / "cache")
    c.data.synthetic_scenarios = 24
    cfg.ensure_data(c)
    sweep_file = tmp_path / "sweep.py"
    sweep_file.write_text(
        faults.sweep_config(
            tmp_path / "sw", c.data.cache_dir, min_steps=2, max_steps=3, eval_points=1
        )
    )
    env = faults.env(1)
    cmd = [sys.executable, "-m", "str2_jax.scaling.sweep", "--config", str(sweep_file)]
    printed = subprocess.run(
        [*cmd, "--backend", "print"], capture_output=True, text=True, env=env, cwd=ROOT, timeout=120
    )
    assert printed.returncode == 0, printed.stderr
    lines = printed.stdout.strip().splitlines()
    assert len(lines) == 2 and "--config.data.train_windows=16" in lines[0]

    results = tmp_path / "sw" / "results.jsonl"
    proc = subprocess.Popen(
        cmd,
        env=env,
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        start_new_session=True,
    )
    t = time.time()
    while not (results.exists() and results.read_text().strip()):
        assert proc.poll() is None, proc.communicate()
        assert time.time() - t < 300
        time.sleep(0.2)
    os.killpg(proc.pid, signal.SIGKILL)  # the sweep and its running point
    proc.wait()
    first = json.loads(results.read_text().splitlines()[0])
    assert first["run_id"] == "ladder-0_d16_s0" and first["status"] == "ok"
    for k in (
        "n_params_total",
        "n_params_active",
        "n_params_nonembed",
        "d_samples",
        "d_tokens",
        "compute_flops",
        "steps",
        "seed",
        "val_loss",
        "val_ade",
        "val_fde",
        "status",
        "config",
    ):
        assert k in first, k
    assert first["d_samples"] == 16 and first["config"]["data"]["train_windows"] == 16
    stamp = (tmp_path / "sw" / "runs" / "ladder-0_d16_s0" / "metrics.jsonl").stat().st_mtime

    again = subprocess.run(cmd, env=env, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0, again.stderr
    assert "skip ladder-0_d16_s0: finished" in again.stderr
    rows = [json.loads(x) for x in results.read_text().splitlines()]
    assert [r["run_id"] for r in rows] == ["ladder-0_d16_s0", "ladder-0_d24_s0"]
    assert all(r["status"] == "ok" for r in rows)
    assert (tmp_path / "sw" / "runs" / "ladder-0_d16_s0" / "metrics.jsonl").stat().st_mtime == stamp

    slurm = subprocess.run(
        [*cmd, "--backend", "slurm"], capture_output=True, text=True, env=env, cwd=ROOT, timeout=120
    )
    assert slurm.returncode == 0 and "nothing pending" in slurm.stdout, slurm.stderr
    pending = subprocess.run(
        [*cmd, "--backend", "slurm", "--retry_failed", "--config.data_sizes=(16, 24, 32)"],
        capture_output=True,
        text=True,
        env=env,
        cwd=ROOT,
        timeout=120,
    )
    assert pending.returncode == 0, pending.stderr
    script = (tmp_path / "sw" / "sweep.sbatch").read_text()
    assert "#SBATCH --array=0-0" in script and "ladder-0_d32_s0" in script and "--only" in script


def test_a_sweep_of_a_capacity_moe_is_refused():
    import pytest

    from str2_jax.scaling import sweep

    c = sweep.base()
    c.train_config = str(ROOT / "configs" / "ladder.py")
    sweep.check_dropless(c)  # the ladder is dropless
    c.overrides.model__moe_strategy = "capacity"
    with pytest.raises(SystemExit, match=r"ladder-0: model\.moe_strategy='capacity' drops tokens"):
        sweep.check_dropless(c)


def test_a_sample_budget_and_wsd_set_every_points_steps_and_schedule():
    from str2_jax.scaling import sweep

    c = sweep.base()
    c.sizes, c.data_sizes, c.batch_size = ("ladder-0",), (100, 1000, 100_000), 8
    c.budget_samples, c.schedule = 40_000, "wsd"
    pts = sweep.points(c)
    assert {p.steps for p in pts} == {5000}  # 40k samples / 8, whatever D
    cmd = sweep.train_command(c, pts[0])
    assert "--config.optimizer.schedule=wsd" in cmd and "--config.optimizer.restart_period=0" in cmd
    assert "--config.optimizer.warmup_steps=250" in cmd  # 5 % of 5000
    c.warmup_cap = 100
    assert "--config.optimizer.warmup_steps=100" in sweep.train_command(c, pts[0])  # capped
    c.budget_samples, c.schedule = 0, ""  # the epochs rule and the train config's schedule
    pts = sweep.points(c)
    assert [p.steps for p in pts] == [100, 500, 2000]
    assert not any("optimizer.schedule" in a for a in sweep.train_command(c, pts[0]))
