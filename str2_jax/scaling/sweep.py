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

Cooldown branches (`branches`, WSD with a sample budget): for each fraction f < 1, a child of the
full-budget run `<run_id>` trains f x budget samples. Up to its cooldown, at step
t_f = f S - round(cooldown_fraction x f S), its WSD lr equals the parent's (the same warm-up, the
same peak), so the parent keeps its checkpoint of step t_f (`checkpoint.branch_steps`) and the
child `<run_id>_b<steps>` starts from a copy of it and runs only its cooldown: one run per size
gives annealed losses at several budgets for 1 + sum_f cooldown_fraction f of its cost. A child
starts as soon as its parent has passed t_f.

D: training windows, or with `d_unit = "scenarios"` the windows of D scenarios (nested subsets);
D = 0 trains on the whole training split ("fresh data" while the budget is under one epoch: the
results say how many epochs each point saw). Every results line carries D in both units.

Loss: with `loss = "fit"` (the default) the reported `val_loss` is the teacher-forced
trajectory_xy + key_points pooled over the validation windows evaluated (the whole split with
`eval__batches = 0`), with its bootstrap standard error over scenarios (`val_loss_se`); "trajectory_xy"
is the older batch-mean trajectory loss. `--plan` times each size's train step on this machine
and prints the cost of every pending point in CPU-hours before anything runs.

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
import itertools
import json
import math
import os
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import ml_collections

from str2_jax import cli
from str2_jax.scaling.results import append_result, collect, read_results


@dataclasses.dataclass(frozen=True)
class Point:
    size: str
    d: int
    seed: int
    steps: int
    eval_every: int
    warmup: int = -1  # WSD warm-up steps (-1: the schedule rule's own)
    branch_step: int = 0  # a cooldown branch: starts from its parent's checkpoint of this step
    branch_steps: tuple[int, ...] = ()  # a parent: the steps whose checkpoints its branches take
    lr: float = 0.0  # > 0: this peak lr (an lr calibration point); 0: the sweep's rule or config

    @property
    def base_id(self) -> str:
        lr = f"_lr{self.lr:g}" if self.lr else ""
        return f"{self.size}_d{self.d}_s{self.seed}{lr}"

    @property
    def run_id(self) -> str:
        return f"{self.base_id}_b{self.steps}" if self.branch_step else self.base_id

    @property
    def parent_id(self) -> str:
        return self.base_id if self.branch_step else ""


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
    c.extra_seeds = ()  # ((size, (seed, ...)), ...): more seeds for these sizes' points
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
    c.cooldown_fraction = 0.2  # wsd: the cooldown's share of each run
    c.branches = ()  # wsd + budget: budget fractions < 1 trained as cooldown branches of the full run
    c.d_unit = "windows"  # D counts training windows, or "scenarios" (the windows of D scenarios)
    c.loss = "fit"  # val_loss: "fit" (trajectory_xy + key_points, pooled) or "trajectory_xy"
    c.checkpoint_every = 0  # steps between checkpoints (0: at every evaluation)
    c.lrs = ()  # an lr calibration: every point at each of these peak lrs
    # the lr per width, lr = exp(a) d_model^b (scaling/lr_rule.py fits it on a calibration); ():
    # the train config's lr for every size
    c.lr_rule = ()
    c.overrides = ml_collections.ConfigDict()  # train-config keys for every point; "__" for "."
    c.backend = "local"
    c.parallel = 1
    c.slurm_cpus = 8
    c.slurm_time = "04:00:00"
    return c


def points(sweep: ml_collections.ConfigDict) -> list[Point]:
    """The grid (or `sweep.points`, an explicit list of [size, D]) x seeds, in a stable order; with
    `branches`, each full-budget point followed by its cooldown branches."""
    pairs = (
        [tuple(p) for p in sweep.points]
        if sweep.get("points")
        else [(s, d) for s in sweep.sizes for d in sweep.data_sizes]
    )
    fractions = sorted(float(f) for f in sweep.get("branches", ()))
    if fractions and not (sweep.get("schedule") == "wsd" and sweep.get("budget_samples", 0) > 0):
        raise SystemExit("error: sweep branches need schedule='wsd' and budget_samples > 0")
    if any(not 0 < f < 1 for f in fractions):
        raise SystemExit(f"error: sweep branches {fractions}: fractions of the budget in (0, 1)")
    out = []
    for size, d in pairs:
        if sweep.get("budget_samples", 0) > 0:
            steps = max(int(sweep.budget_samples // sweep.batch_size), 1)
        else:
            steps = int(
                min(max(sweep.epochs * d / sweep.batch_size, sweep.min_steps), sweep.max_steps)
            )
        every = max(steps // sweep.eval_points, 1)
        warmup = warmup_steps(sweep, steps) if sweep.get("schedule") == "wsd" else -1
        children = []
        for f in fractions:
            child = round(f * steps)
            start = child - round(float(sweep.cooldown_fraction) * child)
            if start <= max(warmup, 0):
                raise SystemExit(
                    f"error: branch {f} of {size}: its cooldown would start at step {start}, "
                    f"inside the {warmup}-step warm-up; use a larger budget or fraction"
                )
            children.append((child, start))
        more = dict((k, tuple(v)) for k, v in sweep.get("extra_seeds", ())).get(size, ())
        seeds = tuple(sweep.seeds) + tuple(x for x in more if x not in sweep.seeds)
        for lr, seed in itertools.product(sweep.get("lrs", ()) or (0.0,), seeds):
            kept = tuple(t for _, t in children)
            out.append(Point(size, int(d), int(seed), steps, every, -1, 0, kept, float(lr)))
            out += [
                Point(size, int(d), int(seed), c, c, warmup, t, (), float(lr)) for c, t in children
            ]
    return out


def warmup_steps(sweep: ml_collections.ConfigDict, steps: int) -> int:
    """min(warmup_cap, round(warmup_fraction x steps))."""
    return min(int(sweep.warmup_cap), round(float(sweep.warmup_fraction) * steps))


def run_dir(sweep: ml_collections.ConfigDict, p: Point) -> Path:
    """A point's run folder (its train CLI's --workdir)."""
    return Path(sweep.directory) / "runs" / p.run_id


# overrides that do not change what a run computes (so a resumed run may differ in them)
BOOKKEEPING_KEYS = ("eval.every", "checkpoint.every", "log.progress", "checkpoint.branch_steps")


def run_overrides(sweep: ml_collections.ConfigDict, p: Point) -> dict[str, Any]:
    """The train CLI's `--config.key=value` overrides of a point ("a__b" keys as "a.b")."""
    d_key = (
        "data.train_scenarios"
        if sweep.get("d_unit", "windows") == "scenarios"
        else ("data.train_windows")
    )
    over = {
        "seed": p.seed,
        "steps": p.steps,
        "batch_size": sweep.batch_size,
        d_key: p.d,
        # a branch evaluates once, at the end of its cooldown
        "eval.every": 0 if p.branch_step else p.eval_every,
        "checkpoint.every": sweep.get("checkpoint_every", 0) or p.eval_every,
        "log.progress": False,
        **schedule_overrides(sweep, p.steps, p.warmup),
        **({"checkpoint.branch_steps": tuple(p.branch_steps)} if p.branch_steps else {}),
        **sweep.overrides.to_dict(),
        **lr_override(sweep, p),
    }
    return {k.replace("__", "."): v for k, v in over.items()}


def train_command(sweep: ml_collections.ConfigDict, p: Point) -> list[str]:
    workdir = run_dir(sweep, p)
    return [
        sys.executable,
        "-m",
        "str2_jax.train",
        "--config",
        f"{sweep.train_config}:{p.size}",
        "--workdir",
        str(workdir),
        *[f"--config.{k}={_value(v)}" for k, v in run_overrides(sweep, p).items()],
    ]


def changed_setting(sweep: ml_collections.ConfigDict, p: Point) -> str | None:
    """Why a point's run folder (finished or part-way) does not belong to the sweep as configured
    now: the first override whose value differs from the run's saved config.json, e.g. a raised
    budget (`steps`) or another lr rule. None when they agree, or the point has not started.
    Resuming it, or skipping it as finished, would mix two schedules or report the old one."""
    saved = run_dir(sweep, p) / "config.json"
    if not saved.exists():
        return None
    before = json.loads(saved.read_text())
    for key, want in run_overrides(sweep, p).items():
        if key in BOOKKEEPING_KEYS:
            continue
        node: Any = before
        for name in key.split("."):
            node = node.get(name) if isinstance(node, dict) else None
        want = list(want) if isinstance(want, tuple) else want
        same = node == want or (
            isinstance(node, int | float)
            and isinstance(want, int | float)
            and math.isclose(node, want, rel_tol=1e-9)
        )
        if not same:
            return f"{key} was {node!r}, the sweep now asks {want!r}"
    return None


def lr_override(sweep: ml_collections.ConfigDict, p: Point) -> dict[str, float]:
    """The point's peak lr: its own (a calibration point), else the sweep's rule
    exp(a) d_model^b for its size, else none (the train config's)."""
    if p.lr:
        return {"optimizer.lr": p.lr}
    rule = tuple(sweep.get("lr_rule", ()))
    if not rule:
        return {}
    from str2_jax.model import sizes

    a, b = (float(x) for x in rule)
    return {"optimizer.lr": float(f"{math.exp(a) * sizes.get(p.size).d_model ** b:.4g}")}


def _value(v: Any) -> str:
    """A command-line value ml_collections parses back: tuples as '(a, b)'."""
    if isinstance(v, tuple):
        return "(" + "".join(f"{x}, " for x in v) + ")"
    return str(v)


def schedule_overrides(sweep: ml_collections.ConfigDict, steps: int, warmup: int = -1) -> dict:
    """The optimizer keys a point of `steps` steps trains with: for `schedule = "wsd"`, WSD with no
    restarts and min(warmup_cap, round(warmup_fraction x steps)) warm-up steps (`warmup` >= 0: that
    many, a branch's parent's); else none."""
    kind = sweep.get("schedule", "")
    if not kind:
        return {}
    if kind != "wsd":
        raise SystemExit(f"error: sweep schedule {kind!r}: '' or 'wsd'")
    return {
        "optimizer.schedule": "wsd",
        "optimizer.warmup_steps": warmup if warmup >= 0 else warmup_steps(sweep, steps),
        "optimizer.restart_period": 0,
        "optimizer.cooldown_fraction": float(sweep.get("cooldown_fraction", 0.2)),
    }


def prepare_branch(sweep: ml_collections.ConfigDict, p: Point) -> bool:
    """A branch's start: a copy of its parent's kept checkpoint of `branch_step` as the branch's
    first checkpoint (the train CLI resumes from it). False while the parent has not reached it."""
    runs = Path(sweep.directory) / "runs"
    own = runs / p.run_id / "checkpoints"
    if own.is_dir() and any(x.name.isdigit() for x in own.iterdir()):
        return True  # started before: it resumes from its own latest checkpoint
    kept = runs / p.parent_id / "branches" / str(p.branch_step)
    if not kept.is_dir():
        return False
    own.mkdir(parents=True, exist_ok=True)
    tmp = own / f".{p.branch_step}.partial"
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(kept, tmp)
    tmp.rename(own / str(p.branch_step))
    return True


def train_config(path: str, size: str, overrides: dict[str, Any]) -> ml_collections.ConfigDict:
    """A training config file's `get_config(size)` with the sweep's overrides ("a__b" for "a.b")."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("train_config", path)
    if spec is None or spec.loader is None:
        raise SystemExit(f"error: train_config {path}: not a Python config file")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    config = module.get_config(size)
    for key, value in overrides.items():
        *parents, leaf = key.split("__")
        node = config
        for name in parents:
            node = node[name]
        node[leaf] = value
    return config


def check_dropless(sweep: ml_collections.ConfigDict) -> None:
    """Sweeps need a dropless MoE (the original's): a token-dropping router trains and reports
    another N than the one counted. Raises SystemExit naming the size whose config drops."""
    for size in sorted({p.size for p in points(sweep)}):
        config = train_config(sweep.train_config, size, sweep.overrides.to_dict())
        if config.model.moe_strategy == "capacity":
            raise SystemExit(
                f"error: {size}: model.moe_strategy='capacity' drops tokens; sweeps need a "
                "dropless MoE (leave it at 'dropless')"
            )


def plan(sweep: ml_collections.ConfigDict, todo: list[Point]) -> list[dict[str, Any]]:
    """The cost of each pending point from its size's train step timed here (scaling/timing.py)
    as the local backend will run it: with `parallel` points at a time, in a process pinned to one
    slot's share of the cores. Training (a branch: its cooldown only) plus its evaluations'
    forward passes (counted FLOPs: a forward is a third of a train step; generation left out), in
    CPU-hours (seconds x the slot's cores) and the wall time of `parallel` slots. Prints a table;
    returns its rows."""
    from str2_jax import config as cfg
    from str2_jax.scaling import timing

    cores = sorted(os.sched_getaffinity(0))
    parallel = max(1, min(int(sweep.get("parallel", 1)), len(cores)))
    share = cores[::parallel]  # the first slot's, as run_local deals them out
    rates, rows = {}, []
    for size in dict.fromkeys(p.size for p in todo):
        overrides = sweep.overrides.to_dict()
        config = train_config(sweep.train_config, size, overrides)
        if parallel == 1:
            rates[size] = timing.step_rate(cfg.model_config(config), sweep.batch_size)
        else:
            rates[size] = timing.pinned_step_rate(
                sweep.train_config, size, overrides, sweep.batch_size, share
            )
        rates[size]["eval_windows"] = config.eval.batches * config.eval.batch_size or _val_windows(
            config
        )
        print(
            f"timed {size}: {rates[size]['samples_per_s']:.2f} samples/s on {len(share)} of "
            f"{len(cores)} cores (compile {rates[size]['compile_s']:.0f} s)",
            file=sys.stderr,
        )
    for p in todo:
        r = rates[p.size]
        trained = (p.steps - p.branch_step) * sweep.batch_size
        evals = 1 if p.branch_step else max(p.steps // p.eval_every, 1)
        eval_windows = r["eval_windows"] or 0
        seconds = (trained + evals * eval_windows / 3) / r["samples_per_s"]
        rows.append(
            {
                "run_id": p.run_id,
                "samples": trained,
                "seconds": seconds,
                "cpu_hours": seconds * len(share) / 3600,
            }
        )
    total = sum(r["cpu_hours"] for r in rows)
    wall = sum(r["seconds"] for r in rows) / parallel / 3600
    for r in rows:
        print(f"{r['run_id']:28s} {r['samples']:>9d} samples  {r['cpu_hours']:7.2f} CPU-h")
    print(
        f"total {total:.2f} CPU-hours on this machine: about {wall:.2f} h of wall time with "
        f"{parallel} point(s) at a time on {len(share)} core(s) each (a lower bound: the slots "
        "are not always full; generation in the evaluations not counted)"
    )
    return rows


def _val_windows(config: ml_collections.ConfigDict) -> int:
    """The validation split's windows (what eval.batches = 0 evaluates); 0 if its cache is not
    built yet."""
    from str2_jax import config as cfg
    from str2_jax.data.cache_source import CacheError, WindowSource

    try:
        return len(WindowSource(cfg.cache_dir(config), "val"))
    except CacheError:
        return 0


def run_local(sweep, todo: list[Point], parallel: int) -> int:
    """Runs the points, `parallel` at a time, each on its share of the cores; returns #failed. A
    branch waits for its parent's kept checkpoint; one whose parent ended without it fails."""
    results = Path(sweep.directory) / "results.jsonl"
    cores = sorted(os.sched_getaffinity(0))
    parallel = max(1, min(parallel, len(cores), len(todo) or 1))
    share = [cores[i::parallel] for i in range(parallel)]
    free = list(range(parallel))
    running: list[tuple[subprocess.Popen, Point, int, Any]] = []
    failed = 0
    queue = list(todo)
    while queue or running:
        for p in [q for q in queue if q.branch_step]:
            parent_live = any(r[1].run_id == p.parent_id for r in running) or any(
                q.run_id == p.parent_id for q in queue
            )
            if not parent_live and not prepare_branch(sweep, p):
                queue.remove(p)
                append_result(
                    results,
                    {
                        "run_id": p.run_id,
                        "size": p.size,
                        "status": "failed",
                        "parent": p.parent_id,
                        "error": f"its parent {p.parent_id} ended without a checkpoint of step "
                        f"{p.branch_step}",
                    },
                )
                failed += 1
                print(f"done {p.run_id}: FAILED (no parent checkpoint)", file=sys.stderr)
        ready = [q for q in queue if not q.branch_step or prepare_branch(sweep, q)]
        while ready and free:
            p, slot = ready.pop(0), free.pop(0)
            queue.remove(p)
            workdir = run_dir(sweep, p)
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
            stderr = (run_dir(sweep, p) / "stderr.log").read_text()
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
    flags.DEFINE_bool("plan", False, "time each size here and print the pending points' cost")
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
        changed = [(p, why) for p in every if (why := changed_setting(sweep, p))]
        if changed:
            p, why = changed[0]
            raise SystemExit(
                f"error: {sweep.directory}/runs/{p.run_id}: {why} ({len(changed)} point(s) "
                "differ); give the sweep a new `directory` (the old runs are kept as they are)"
            )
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
        if F.plan:
            plan(sweep, todo)
            return 0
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
