"""The sweep launcher: a 2-point micro sweep, killed after its first point and rerun, skips the
finished point and completes the other; the results lines carry the documented fields."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from str2_jax import config as cfg

sys.path.insert(0, str(Path(__file__).parent / "helpers"))
import faults
from test_train import final_params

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

    def sweep_cli(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run(
            [*cmd, *args], capture_output=True, text=True, env=env, cwd=ROOT, timeout=120
        )

    slurm = sweep_cli("--backend", "slurm")
    assert slurm.returncode == 0 and "nothing pending" in slurm.stdout, slurm.stderr
    pending = sweep_cli("--backend", "slurm", "--retry_failed", "--config.data_sizes=(16, 24, 32)")
    assert pending.returncode == 0, pending.stderr
    script = (tmp_path / "sw" / "sweep.sbatch").read_text()
    assert "#SBATCH --array=0-0" in script and "ladder-0_d32_s0" in script and "--only" in script
    # a raised budget neither skips the finished points as done nor resumes their folders
    raised = sweep_cli("--backend", "print", "--config.min_steps=5", "--config.max_steps=6")
    assert raised.returncode != 0 and not raised.stdout
    assert "runs/ladder-0_d16_s0: steps was 2, the sweep now asks 5" in raised.stderr
    assert "2 point(s) differ" in raised.stderr and "new `directory`" in raised.stderr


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


def test_a_cooldown_branch_equals_a_run_of_its_length(tmp_path):
    """A sweep point's cooldown branch, started from its parent's kept stable-phase checkpoint,
    ends bit for bit where an uninterrupted run of the branch's length ends (WSD: until its
    cooldown the lr does not depend on the run's length); its results line joins the parent's
    training curve and carries D in windows and scenarios, and the flags."""
    from str2_jax import train
    from str2_jax.cli import run_config
    from str2_jax.scaling import results, sweep

    cache = tmp_path / "cache"
    s = sweep.base()
    s.directory = str(tmp_path / "sw")
    s.train_config = str(ROOT / "configs" / "ladder.py")
    s.sizes, s.data_sizes, s.batch_size = ("ladder-0",), (6,), 8  # 8: the suite's 8 devices
    s.budget_samples, s.schedule, s.branches = 80, "wsd", (0.5,)  # 10 steps; a 5-step branch
    s.warmup_fraction, s.d_unit, s.eval_points = 0.2, "scenarios", 1
    s.overrides.model__patch = 32  # the cpu_scaling family's 285 tokens: a quicker compile
    parent, child = sweep.points(s)
    assert (parent.steps, parent.branch_steps) == (10, (4,))  # 5 - round(0.2 x 5) = 4
    assert (child.run_id, child.steps, child.branch_step, child.warmup) == (
        "ladder-0_d6_s0_b5",
        5,
        4,
        2,
    )
    cmd = sweep.train_command(s, child)
    assert "--config.eval.every=0" in cmd and "--config.data.train_scenarios=6" in cmd
    assert "--config.checkpoint.branch_steps=(4, )" in sweep.train_command(s, parent)

    def config(p: "sweep.Point", evaluate: bool = True):
        """The train command's config, with this test's cache and quick evaluation (or none)."""
        args = sweep.train_command(s, p) + ([] if evaluate else ["--config.eval.every=-1"])
        return run_config(
            args[args.index("--config") + 1],
            [
                *args[args.index("--workdir") + 2 :],
                f"--config.data.cache_dir={cache}",
                "--config.data.synthetic_scenarios=64",  # several validation scenarios
                "--config.checkpoint.async_save=False",
                "--config.eval.batches=0",  # the whole split: several scenarios
                "--config.eval.generate_batches=1",
                "--config.eval.batch_size=8",
                "--config.log.every=1",
            ],
        )

    runs = Path(s.directory) / "runs"
    assert not sweep.prepare_branch(s, child)  # the parent has not run
    assert train.train(config(parent, evaluate=False), runs / parent.run_id) == 0
    assert (runs / parent.run_id / "branches" / "4").is_dir()
    assert sweep.prepare_branch(s, child)
    assert train.train(config(child), runs / child.run_id) == 0
    c = config(child, evaluate=False)  # the branch's length and warm-up, from step 0
    assert c.optimizer.warmup_steps == 2 and c.steps == 5
    assert train.train(c, tmp_path / "alone") == 0
    (a, step_a), (b, step_b) = final_params(runs / child.run_id), final_params(tmp_path / "alone")
    assert (
        step_a == step_b == 5
        and a.keys() == b.keys()
        and all(np.array_equal(a[k], b[k]) for k in a)
    )

    rec = results.collect(s, child, 0, "")
    assert rec["status"] == "ok" and rec["parent"] == parent.run_id and rec["branch_step"] == 4
    assert [x[0] for x in rec["train_curve"]] == [1, 2, 3, 4, 5]  # the parent's 1-4, its own 5
    assert rec["d_scenarios"] == 6 and rec["d_windows"] >= 6 and rec["loss_kind"] == "fit"
    report = json.loads((runs / child.run_id / "eval_5.json").read_text())["split_loss"]
    assert report["scenarios"] > 1 and report["fit"] == rec["val_loss"]
    assert rec["val_loss_se"] == report["fit_se"] > 0 and "past_drop" in rec["flags"]


def test_the_plan_costs_each_point_from_its_sizes_measured_rate(monkeypatch, capsys):
    """--plan: training samples (a branch: its cooldown only) plus a third of a step per evaluated
    window, at the size's timed rate, times the cores."""
    from str2_jax.scaling import sweep, timing

    monkeypatch.setattr(
        timing, "step_rate", lambda model, batch: {"samples_per_s": 10.0, "compile_s": 1.0}
    )
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1})
    s = sweep.base()
    s.train_config = str(ROOT / "configs" / "ladder.py")
    s.sizes, s.data_sizes, s.batch_size = ("ladder-0",), (0,), 8
    s.budget_samples, s.schedule, s.branches, s.eval_points = 8000, "wsd", (0.5,), 2
    s.overrides.eval__batches, s.overrides.eval__batch_size = 10, 6  # 60 windows per evaluation
    rows = sweep.plan(s, sweep.points(s))
    parent, branch = rows
    assert parent["samples"] == 8000 and branch["samples"] == 8 * (500 - 400)
    # (8000 samples + 2 evaluations x 60 windows / 3) / 10 per s x 2 cores
    assert parent["cpu_hours"] == pytest.approx((8000 + 40) / 10 * 2 / 3600)
    assert branch["cpu_hours"] == pytest.approx((800 + 20) / 10 * 2 / 3600)
    wall = ((8000 + 40) + (800 + 20)) / 10 / 3600  # one slot of both cores
    assert f"about {wall:.2f} h of wall time with 1 point(s) at a time" in capsys.readouterr().out

    # 2 points at a time: each size timed in a process pinned to one slot's core
    pinned = []

    def pinned_rate(path, size, overrides, batch, cores):
        pinned.append((size, cores, overrides["eval__batch_size"]))
        return {"samples_per_s": 6.0, "compile_s": 1.0}

    monkeypatch.setattr(timing, "pinned_step_rate", pinned_rate)
    s.parallel = 2
    parent, branch = sweep.plan(s, sweep.points(s))
    assert pinned == [("ladder-0", [0], 6)]
    assert parent["cpu_hours"] == pytest.approx((8000 + 40) / 6 * 1 / 3600)  # x 1 core
    wall = ((8000 + 40) + (800 + 20)) / 6 / 2 / 3600
    assert f"about {wall:.2f} h of wall time with 2 point(s)" in capsys.readouterr().out


def test_a_pinned_timing_runs_on_the_slots_cores():
    """The plan's timing of a parallel sweep: a child process pinned to the slot's cores."""
    from str2_jax.scaling import timing

    r = timing.pinned_step_rate(
        str(ROOT / "configs" / "ladder.py"), "ladder-00", {"model__image": 32}, 2, [0]
    )
    assert r["cores"] == 1 and r["samples_per_s"] > 0 and r["compile_s"] > 0


def test_the_bridge_runs_the_families_points_on_the_full_input(tmp_path):
    """configs/sweeps/cpu_scaling.py:bridge trains its sizes exactly as L(N) does (budget, lr of
    the rule, schedule, branches, evaluation) but for the patch: 16 px, the full input."""

    def commands(arg: str) -> dict[str, str]:
        done = subprocess.run(
            [sys.executable, "-m", "str2_jax.scaling.sweep", "--backend", "print", "--config"]
            + [f"configs/sweeps/cpu_scaling.py:{arg}", f"--config.directory={tmp_path / arg}"],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert done.returncode == 0, done.stderr
        lines = [x for x in done.stdout.splitlines() if "str2_jax.train" in x]
        return {x.split("/runs/")[1].split()[0]: x.split("/runs/")[1] for x in lines}

    family, bridge = commands("L_N"), commands("bridge")
    assert set(bridge) == {
        f"{s}_d0_s0{b}"
        for s in ("ladder-00", "ladder-01", "ladder-0")
        for b in ("", "_b750", "_b1500")
    }
    for run_id, line in bridge.items():
        assert "--config.model.patch=16" in line
        assert line.replace("patch=16", "patch=32") == family[run_id]
