"""Fault injection: kills of a training, of a cache build and of a sweep at seeded moments, and
a full disk under a checkpoint save; each compares what survives with an uninterrupted run.
Used by tests/test_faults.py (a few faults) and bench/fault_bench.py (many)."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
TINY = str(ROOT / "configs" / "tiny.py")


def xla_flags(devices: int) -> str:
    """The inherited XLA_FLAGS (the suite's compile settings, conftest.py) with `devices` fake CPU
    devices."""
    kept = re.sub(
        r"--xla_force_host_platform_device_count=\d+", "", os.environ.get("XLA_FLAGS", "")
    )
    return f"{' '.join(kept.split())} --xla_force_host_platform_device_count={devices}".strip()


def env(devices: int = 1) -> dict:
    """The environment of a subprocess that runs on `devices` CPU devices."""
    return {**os.environ, "XLA_FLAGS": xla_flags(devices), "JAX_PLATFORMS": "cpu"}


def train_cmd(workdir: Path, cache: str, steps: int = 8, every: int = 2, **kw) -> list[str]:
    over = {
        "data.cache_dir": cache,
        "data.synthetic_scenarios": 24,
        "steps": steps,
        "checkpoint.every": every,
        "eval.every": -1,
        "log.every": 1,
        "log.progress": False,
        **kw,
    }
    return [
        sys.executable,
        "-m",
        "str2_jax.train",
        "--config",
        TINY,
        "--workdir",
        str(workdir),
        *[f"--config.{k}={v}" for k, v in over.items()],
    ]


def checkpoint_items(workdir: Path, step: int | None = None) -> tuple[int, dict[str, object]]:
    """(step, every item of a checkpoint as plain values): params, opt_state, train (step)
    as numpy arrays by path, and the data (iterator state) and meta items as parsed JSON."""
    import jax
    import orbax.checkpoint as ocp
    from absl import logging

    logging.set_verbosity(logging.ERROR)  # reading items one by one: orbax notes a missing index
    directory = workdir / "checkpoints"
    steps = sorted(int(p.name) for p in directory.iterdir() if p.name.isdigit())
    step = steps[-1] if step is None else step
    items: dict[str, object] = {}
    for name in ("params", "opt_state", "train"):
        with ocp.StandardCheckpointer() as ckptr:
            meta = ckptr.metadata(directory / str(step) / name).item_metadata
            tree = ckptr.restore(
                directory / str(step) / name,
                jax.tree.map(lambda m: jax.ShapeDtypeStruct(m.shape, m.dtype), meta),
            )
        for path, leaf in jax.tree_util.tree_leaves_with_path(tree):
            items[f"{name}{jax.tree_util.keystr(path)}"] = np.asarray(leaf)
    for f in sorted((directory / str(step) / "data").glob("process_*.json")):
        items[f"data/{f.name}"] = json.loads(f.read_text())
    items["meta"] = json.loads((directory / str(step) / "meta" / "metadata").read_text())
    return step, items


def differences(a: dict[str, object], b: dict[str, object]) -> list[str]:
    """The item names whose values differ (bit for bit), and the ones only one side has."""
    out = [f"{k}: only in one" for k in sorted(set(a) ^ set(b))]
    for k in sorted(set(a) & set(b)):
        x, y = a[k], b[k]
        same = (
            np.array_equal(x, y) and np.asarray(x).dtype == np.asarray(y).dtype
            if isinstance(x, np.ndarray)
            else x == y
        )
        if not same:
            out.append(k)
    return out


def kill_at(cmd: list[str], delay_s: float, cwd: Path = ROOT) -> int:
    """Starts `cmd`, SIGKILLs it after `delay_s` (if still running); returns its exit code."""
    proc = subprocess.Popen(
        cmd, env=env(), cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    try:
        proc.wait(timeout=delay_s)
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    return proc.returncode


def run(cmd: list[str], cwd: Path = ROOT, timeout: int = 900) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, env=env(), cwd=cwd, capture_output=True, text=True, timeout=timeout)


def train_kills(cache: str, workdir: Path, delays_s: list[float], steps: int = 8) -> list[str]:
    """Trains `steps` steps uninterrupted, and again with a SIGKILL after each of `delays_s`
    (seconds from the start of each attempt, each attempt resuming the last), then to the end;
    returns the differences of the final checkpoints' items (empty: none)."""
    ref = run(train_cmd(workdir / "ref", cache, steps))
    if ref.returncode != 0:
        raise RuntimeError(ref.stderr[-2000:])
    killed = workdir / "killed"
    for d in delays_s:
        kill_at(train_cmd(killed, cache, steps, **{"checkpoint.async_save": True}), d)
    final = run(train_cmd(killed, cache, steps))
    if final.returncode != 0:
        raise RuntimeError(final.stderr[-2000:])
    (sa, a), (sb, b) = checkpoint_items(workdir / "ref"), checkpoint_items(killed)
    lines = [json.loads(x) for x in (killed / "metrics.jsonl").read_text().splitlines()]
    problems = differences(a, b) + ([] if sa == sb == steps else [f"final steps {sa} / {sb}"])
    if [r["step"] for r in lines] != list(range(1, steps + 1)):
        problems.append("metrics.jsonl does not hold each step once, in order")
    return problems


def cache_cmd(output: Path, scenarios: int, workers: int = 1) -> list[str]:
    return [
        sys.executable,
        "-m",
        "str2_jax.data.cache",
        "--source",
        "synthetic",
        "--num-scenarios",
        str(scenarios),
        "--output",
        str(output),
        "--no-progress",
        "--workers",
        str(workers),
    ]


def cache_files(directory: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(directory.iterdir()) if p.is_file()}


def cache_kills(
    workdir: Path, delays_s: list[float], scenarios: int = 200, workers: int = 1
) -> list[str]:
    """Builds a cache uninterrupted with one process, and again with `workers` processes and
    SIGKILLs of the parent at `delays_s`, then to the end; returns the files that differ (the
    manifest's build time aside: none is written)."""
    if run(cache_cmd(workdir / "ref", scenarios)).returncode != 0:
        raise RuntimeError("the reference cache build failed")
    for d in delays_s:
        kill_at(cache_cmd(workdir / "killed", scenarios, workers), d)
    done = run(cache_cmd(workdir / "killed", scenarios, workers))
    if done.returncode != 0:
        raise RuntimeError(done.stderr[-2000:])
    a, b = cache_files(workdir / "ref"), cache_files(workdir / "killed")
    return [n for n in sorted(set(a) | set(b)) if a.get(n) != b.get(n)]


SWEEP = """
from str2_jax.scaling.sweep import base

def get_config():
    c = base()
    c.directory = {directory!r}
    c.train_config = {train!r}
    c.sizes = ("ladder-0",)
    c.data_sizes = (16, 24)
    c.epochs = 1.0
    c.min_steps = {min_steps}
    c.max_steps = {max_steps}
    c.eval_points = {eval_points}
    c.overrides.data__cache_dir = {cache!r}
    c.overrides.data__synthetic_scenarios = 24
    c.overrides.eval__batches = 1
    # a schedule that does not depend on the point's steps: every point compiles one train step
    c.overrides.optimizer__warmup_steps = 0
    c.overrides.optimizer__restart_period = 1000
    return c
"""


def sweep_config(
    directory: Path, cache: str, min_steps: int = 3, max_steps: int = 4, eval_points: int = 2
) -> str:
    """A sweep config file's text: ladder-0 at 16 and 24 training windows of a synthetic cache."""
    return SWEEP.format(
        directory=str(directory),
        train=str(ROOT / "configs" / "ladder.py"),
        cache=cache,
        min_steps=min_steps,
        max_steps=max_steps,
        eval_points=eval_points,
    )


def sweep_kills(cache: str, workdir: Path, delays_s: list[float]) -> list[str]:
    """A 2-point sweep uninterrupted and again with SIGKILLs at `delays_s`, then to the end;
    returns the run ids whose results differ (val_loss, the steps and the status)."""
    results = {}
    workdir.mkdir(parents=True, exist_ok=True)
    for name, delays in (("ref", []), ("killed", delays_s)):
        config = workdir / f"{name}.py"
        config.write_text(sweep_config(workdir / name, cache))
        cmd = [sys.executable, "-m", "str2_jax.scaling.sweep", "--config", str(config)]
        for d in delays:
            kill_at(cmd, d)
        done = run(cmd)
        if done.returncode != 0:
            raise RuntimeError(done.stderr[-2000:])
        lines = (workdir / name / "results.jsonl").read_text().splitlines()
        results[name] = {
            r["run_id"]: (r["status"], r["steps"], r["val_loss"]) for r in map(json.loads, lines)
        }
    a, b = results["ref"], results["killed"]
    return [k for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]


def disk_full(cache: str, mount: Path, size: str = "3m") -> dict[str, object]:
    """A training whose workdir lives on a tmpfs of `size`: the first checkpoint fits, a later
    one does not. Returns what happened: the exit code, the last line of stderr, the steps on
    disk, and whether the latest one restores. Needs permission to mount (root)."""
    mount.mkdir(parents=True, exist_ok=True)
    subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(mount)], check=True)
    try:
        workdir = mount / "run"
        t = time.perf_counter()
        r = run(
            train_cmd(
                workdir,
                cache,
                steps=12,
                every=2,
                **{"checkpoint.keep": 10, "log.tensorboard": False},
            )
        )
        steps = sorted(int(p.name) for p in (workdir / "checkpoints").iterdir() if p.name.isdigit())
        restores = True
        try:
            checkpoint_items(workdir)
        except Exception:
            restores = False
        last = (r.stderr.strip().splitlines() or [""])[-1]
        return {
            "exit": r.returncode,
            "last_line": last,
            "steps_on_disk": steps,
            "latest_restores": restores,
            "seconds": round(time.perf_counter() - t, 1),
        }
    finally:
        subprocess.run(["umount", str(mount)], check=False)
