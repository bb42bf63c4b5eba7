"""Scaling sweeps over model size N and data size D:
`python -m str2_jax.scaling.sweep --config configs/sweeps/X.py [--backend local|slurm|print] [--config.key=value]`.

A sweep config names a training config whose `get_config(size)` takes a model size, the sizes, the
data sizes D (training windows = samples; tokens = D x sequence length), the seeds, a step rule and
the overrides shared by every point. Each point (size, D, seed) is one run of the train CLI in
`<directory>/runs/<run_id>`, with the stable id `<size>_d<D>_s<seed>`.

"Converged" loss: every run trains `steps = clip(epochs x D / batch, min_steps, max_steps)` steps
(or, with `budget_samples` > 0, `budget_samples / batch` steps whatever its D: the budget is set by
the samples, not by D), evaluates on the validation split every `eval_points`-th of them, and reports the minimum of its
validation curve of the trajectory L2 loss (the MSE of x, y in m^2: the paper's test loss), i.e.
early stopping on validation; `val_ade` / `val_fde` are the 8 s ADE / FDE of that same evaluation.
With `schedule = "wsd"` every point trains on warmup-stable-decay with no restarts and a warm-up of
`warmup_fraction` of its steps, at most `warmup_cap` (optim.wsd); "" keeps the train config's.

Backends:
- `local`: the points one after another, or `parallel` at a time, each pinned to its share of the
  cores (sched_setaffinity). Finished points (a status "ok" line in results.jsonl) are skipped;
  failed ones are reported and rerun with `--retry_failed`. A killed sweep reruns where it stopped
  (the train CLI resumes the interrupted point from its last checkpoint).
- `slurm`: writes `<directory>/sweep.sbatch`, a job array with one task per pending point that runs
  this CLI with `--only` (the same code path); `--submit` passes it to sbatch.
- `print`: the train commands, for any other scheduler.

Each finished point appends one JSON line to `<directory>/results.jsonl` (under a file lock).
"""

from __future__ import annotations

import dataclasses
import fcntl
import json
import os
import shlex
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import ml_collections

from str2_jax import cli
from str2_jax.model import counting


@dataclasses.dataclass(frozen=True)
class Point:
    size: str
    d: int
    seed: int
    steps: int
    eval_every: int

    @property
    def run_id(self) -> str:
        return f"{self.size}_d{self.d}_s{self.seed}"


def base() -> ml_collections.ConfigDict:
    """Every key of a sweep config, with its default (configs/sweeps/*.py start from this)."""
    c = ml_collections.ConfigDict()
    c.directory = "sweeps/unnamed"  # results.jsonl and runs/<run_id>/ go here
    c.train_config = "configs/ladder.py"  # its get_config(size) takes the size name
    # tuples, so that the command line can override them: --config.data_sizes='(250, 1000)'
    c.sizes = ("ladder-0", "ladder-1")
    c.data_sizes = (1000, 4000)  # D: training windows (samples)
    c.points = ()  # instead of the grid: explicit (size, D) pairs
    c.seeds = (0,)
    c.batch_size = 8
    c.epochs = 4.0  # passes over D per run ...
    c.min_steps = 100  # ... but at least this many steps
    c.max_steps = 2000  # ... and at most this many
    c.budget_samples = (
        0  # > 0: every point trains budget_samples / batch_size steps, whatever its D
    )
    c.eval_points = 4  # evaluations per run (the minimum is the reported loss)
    c.schedule = ""  # "wsd": warmup-stable-decay for every point; "": the train config's schedule
    c.warmup_fraction = 0.05  # wsd: warm-up steps as a fraction of the point's steps ...
    c.warmup_cap = 500  # ... and at most this many
    c.overrides = ml_collections.ConfigDict()  # train-config keys for every point; "__" for "."
    c.backend = "local"
    c.parallel = 1
    c.slurm_cpus = 8
    c.slurm_time = "04:00:00"
    return c


def points(sweep: ml_collections.ConfigDict) -> list[Point]:
    """The grid (or `sweep.points`, an explicit list of [size, D]) x seeds, in a stable order."""
    pairs = (
        [tuple(p) for p in sweep.points]
        if sweep.get("points")
        else [(s, d) for s in sweep.sizes for d in sweep.data_sizes]
    )
    out = []
    for size, d in pairs:
        if sweep.get("budget_samples", 0) > 0:
            steps = max(int(sweep.budget_samples // sweep.batch_size), 1)
        else:
            steps = int(
                min(max(sweep.epochs * d / sweep.batch_size, sweep.min_steps), sweep.max_steps)
            )
        every = max(steps // sweep.eval_points, 1)
        out += [Point(size, int(d), int(seed), steps, every) for seed in sweep.seeds]
    return out


def train_command(sweep: ml_collections.ConfigDict, p: Point) -> list[str]:
    workdir = Path(sweep.directory) / "runs" / p.run_id
    over = {
        "seed": p.seed,
        "steps": p.steps,
        "batch_size": sweep.batch_size,
        "data.train_windows": p.d,
        "eval.every": p.eval_every,
        "checkpoint.every": p.eval_every,
        "log.progress": False,
        **schedule_overrides(sweep, p.steps),
        **sweep.overrides.to_dict(),
    }
    return [
        sys.executable,
        "-m",
        "str2_jax.train",
        "--config",
        f"{sweep.train_config}:{p.size}",
        "--workdir",
        str(workdir),
        *[f"--config.{k.replace('__', '.')}={v}" for k, v in over.items()],
    ]


def schedule_overrides(sweep: ml_collections.ConfigDict, steps: int) -> dict[str, Any]:
    """The optimizer keys a point of `steps` steps trains with: for `schedule = "wsd"`, WSD with no
    restarts and min(warmup_cap, round(warmup_fraction x steps)) warm-up steps; else none."""
    kind = sweep.get("schedule", "")
    if not kind:
        return {}
    if kind != "wsd":
        raise SystemExit(f"error: sweep schedule {kind!r}: '' or 'wsd'")
    warmup = min(int(sweep.warmup_cap), round(float(sweep.warmup_fraction) * steps))
    return {
        "optimizer.schedule": "wsd",
        "optimizer.warmup_steps": warmup,
        "optimizer.restart_period": 0,
    }


def check_dropless(sweep: ml_collections.ConfigDict) -> None:
    """Sweeps need a dropless MoE (the original's): a token-dropping router trains and reports
    another N than the one counted. Raises SystemExit naming the size whose config drops."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("train_config", sweep.train_config)
    if spec is None or spec.loader is None:
        raise SystemExit(f"error: train_config {sweep.train_config}: not a Python config file")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    override = sweep.overrides.to_dict().get("model__moe_strategy")
    for size in sorted({p.size for p in points(sweep)}):
        strategy = override or module.get_config(size).model.moe_strategy
        if strategy == "capacity":
            raise SystemExit(
                f"error: {size}: model.moe_strategy='capacity' drops tokens; sweeps need a "
                "dropless MoE (leave it at 'dropless')"
            )


def read_results(path: Path) -> dict[str, dict]:
    """run_id -> its last line."""
    out = {}
    if path.exists():
        for line in path.read_text().splitlines():
            if line.strip():
                r = json.loads(line)
                out[r["run_id"]] = r
    return out


def append_result(path: Path, record: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        f.write(json.dumps(record) + "\n")


def collect(sweep: ml_collections.ConfigDict, p: Point, returncode: int, stderr: str) -> dict:
    """The results line of a finished (or failed) point."""
    from str2_jax.model import sizes

    workdir = Path(sweep.directory) / "runs" / p.run_id
    model = sizes.get(p.size)
    n = counting.counts(model)
    rec: dict[str, Any] = {
        "run_id": p.run_id,
        "size": p.size,
        "n_params_total": n["total"],
        "n_params_active": n["active"],
        "n_params_nonembed": n["nonembed"],
        "d_samples": p.d,
        "d_tokens": p.d * model.seq_len,
        "steps": p.steps,
        "seed": p.seed,
        "compute_flops": p.steps
        * sweep.batch_size
        * counting.flops_per_sample(model)["forward_backward"],
        "workdir": str(workdir),
    }
    evals = []
    log = workdir / "metrics.jsonl"
    if log.exists():
        for line in log.read_text().splitlines():
            r = json.loads(line)
            if r["kind"] == "eval":
                evals.append(r)
    if returncode != 0 or not evals:
        rec.update(status="failed", returncode=returncode, error=stderr[-2000:])
        return rec
    best = min(evals, key=lambda r: r["val/loss/trajectory_xy"])
    rec.update(
        status="ok",
        val_loss=best["val/loss/trajectory_xy"],
        val_loss_step=best["step"],
        val_ade=best["val/ade_8s"],
        val_fde=best["val/fde_8s"],
        val_cv_ade=best["val/cv_ade_8s"],
        val_curve=[[r["step"], r["val/loss/trajectory_xy"]] for r in evals],
    )
    config_file = workdir / "config.json"
    if config_file.exists():
        rec["config"] = json.loads(config_file.read_text())
    return rec


def run_local(sweep, todo: list[Point], parallel: int) -> int:
    """Runs the points, `parallel` at a time, each on its share of the cores; returns #failed."""
    results = Path(sweep.directory) / "results.jsonl"
    cores = sorted(os.sched_getaffinity(0))
    parallel = max(1, min(parallel, len(cores), len(todo) or 1))
    share = [cores[i::parallel] for i in range(parallel)]
    free = list(range(parallel))
    running: list[tuple[subprocess.Popen, Point, int, Any]] = []
    failed = 0
    queue = list(todo)
    while queue or running:
        while queue and free:
            p, slot = queue.pop(0), free.pop(0)
            workdir = Path(sweep.directory) / "runs" / p.run_id
            workdir.mkdir(parents=True, exist_ok=True)
            err = (workdir / "stderr.log").open("w")
            env = dict(os.environ, OMP_NUM_THREADS=str(len(share[slot])))
            proc = subprocess.Popen(
                train_command(sweep, p),
                stdout=subprocess.DEVNULL,
                stderr=err,
                env=env,
                preexec_fn=lambda s=share[slot]: os.sched_setaffinity(0, s),
            )
            print(f"start {p.run_id} ({p.steps} steps) on cores {share[slot]}", file=sys.stderr)
            running.append((proc, p, slot, err))
        time.sleep(0.5)
        for item in list(running):
            proc, p, slot, err = item
            if proc.poll() is None:
                continue
            running.remove(item)
            free.append(slot)
            err.close()
            stderr = (Path(sweep.directory) / "runs" / p.run_id / "stderr.log").read_text()
            rec = collect(sweep, p, proc.returncode, stderr)
            append_result(results, rec)
            failed += rec["status"] != "ok"
            tail = (
                f"val_loss {rec['val_loss']:.3f}"
                if rec["status"] == "ok"
                else f"FAILED (exit {proc.returncode})"
            )
            print(f"done {p.run_id}: {tail}", file=sys.stderr)
    return failed


def write_slurm(sweep, todo: list[Point], config_path: str) -> Path:
    """A job array over the pending points; each task runs this CLI for one point."""
    directory = Path(sweep.directory)
    directory.mkdir(parents=True, exist_ok=True)
    ids = " ".join(p.run_id for p in todo)
    script = f"""#!/bin/bash
#SBATCH --job-name=str2-sweep
#SBATCH --array=0-{len(todo) - 1}
#SBATCH --nodes=1
#SBATCH --ntasks=1
#SBATCH --cpus-per-task={sweep.slurm_cpus}
#SBATCH --time={sweep.slurm_time}
#SBATCH --output={directory.absolute()}/slurm-%A_%a.out
# written by python -m str2_jax.scaling.sweep --backend slurm (see launch/slurm.sbatch for multi-node runs)
set -euo pipefail
cd {shlex.quote(str(Path.cwd()))}
IDS=({ids})
exec {shlex.quote(sys.executable)} -m str2_jax.scaling.sweep --config {shlex.quote(config_path)} --backend local --only "${{IDS[$SLURM_ARRAY_TASK_ID]}}"
"""
    path = directory / "sweep.sbatch"
    path.write_text(script)
    return path


def main(argv: list[str] | None = None) -> int:
    from absl import flags
    from ml_collections import config_flags

    config_flags.DEFINE_config_file(
        "config", None, "sweep config (configs/sweeps/*.py)", lock_config=True
    )
    flags.DEFINE_enum("backend", None, ["local", "slurm", "print"], "default: the config's")
    flags.DEFINE_integer("parallel", None, "local: points at a time (default: the config's)")
    flags.DEFINE_bool("retry_failed", False, "rerun the points whose last result is a failure")
    flags.DEFINE_bool("submit", False, "slurm: also sbatch the job array")
    flags.DEFINE_string("only", None, "run only this run_id (what each slurm task does)")
    flags.mark_flags_as_required(["config"])

    def body() -> int:
        F = flags.FLAGS
        sweep = F.config
        backend = F.backend or sweep.backend
        check_dropless(sweep)
        results = read_results(Path(sweep.directory) / "results.jsonl")
        every = points(sweep)
        if F.only:
            every = [p for p in every if p.run_id == F.only]
            if not every:
                raise SystemExit(f"error: no point {F.only!r} in this sweep")
        todo = []
        for p in every:
            r = results.get(p.run_id)
            if r and r["status"] == "ok":
                print(f"skip {p.run_id}: finished (val_loss {r['val_loss']:.3f})", file=sys.stderr)
            elif r and not F.retry_failed:
                print(
                    f"skip {p.run_id}: failed before (pass --retry_failed to rerun)",
                    file=sys.stderr,
                )
            else:
                todo.append(p)
        if backend == "print":
            for p in todo:
                print(shlex.join(train_command(sweep, p)))
            return 0
        if backend == "slurm":
            if not todo:
                print(f"{sweep.directory}: nothing pending")
                return 0
            path = write_slurm(sweep, todo, config_flags.get_config_filename(F["config"]))
            print(f"{path}: {len(todo)} array tasks")
            if F.submit and todo:
                subprocess.run(["sbatch", str(path)], check=True)
            return 0
        failed = run_local(sweep, todo, F.parallel or sweep.parallel)
        total = read_results(Path(sweep.directory) / "results.jsonl")
        ok = sum(r["status"] == "ok" for r in total.values())
        print(
            f"{sweep.directory}: {ok} of {len(points(sweep))} points finished, {failed} failed in this run"
        )
        return 1 if failed else 0

    return cli.run(body, argv)


if __name__ == "__main__":
    sys.exit(main())
