"""The scenario cache: ArrayRecord shards of serialized Scenarios, a window index, a manifest.

    python -m str2_jax.data.cache --source synthetic --num-scenarios N --seed S --output DIR
    python -m str2_jax.data.cache --source av2 --input DIR --output DIR --workers 8
    python -m str2_jax.data.cache --source scenarionet --input DIR --output DIR
    python -m str2_jax.data.cache --source nuplan --input DB_DIR --maps MAP_DIR --output DIR \
        --scenario-filter val14 --workers 8

Layout of DIR:
- `scenarios-SSSSS-of-NNNNN.array_record`: one `Scenario.to_bytes()` per record (npz, no pickle),
  one record per chunk (`group_size:1`) for random access, zstd-compressed. Each record also
  carries the scenario's raster draw plan (`raster.PreparedMap`: the map simplified and grouped
  into OpenCV calls), work done once per scenario here instead of once per sample in training.
- `scenarios.parquet`: one row per stored scenario: `record` (global index), `shard`, `index` (in
  the shard), `scenario_id`, `source`, `num_steps`, `num_agents`, `split` (0 train, 1 val).
- `windows.parquet`: one row per sample window: `record`, `t0` (the current step; the window spans
  t0 - 20 ... t0 + 80), `split`. Windows start every `WINDOW_STRIDE` steps (1 s); a window is
  dropped when the ego stays within `STATIC_EGO_M` of where it was at t0 - 20 for all 10 s.
- `manifest.json`: source, settings, counts, shard sizes and sha256, rejected inputs, version.

The split is by scenario id (a hash, so it does not depend on the other scenarios).

How a build runs. The inputs are listed in a fixed order and shard k takes the contiguous range
of inputs i with floor(i * shards / inputs) = k, so what a shard holds never depends on who builds
it: 1 worker, N worker processes (`--workers`), a Slurm array (`--task I --num-tasks T`, then
`--merge`) or a Beam pipeline (`--beam`, `cache_beam.py`) write the same bytes. Shards are built in
a hidden sibling folder `.DIR.partial`: each shard file and its summary (`part-SSSSS.json`) are
written as temp files and renamed into place, so a finished shard survives a kill and the next run
skips it. The merge writes the parquet index and the manifest from the summaries and renames the
folder to DIR at the very end: an interrupted build never leaves anything at DIR. Same arguments,
same bytes; re-running a finished build does nothing.
"""

from __future__ import annotations

import argparse
import concurrent.futures as futures
import dataclasses
import hashlib
import json
import multiprocessing
import os
import queue
import shutil
import sys
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from array_record.python.array_record_module import ArrayRecordWriter
from tqdm import tqdm

import str2_jax
from str2_jax import cli
from str2_jax.data.cache_inputs import SOURCES, Inputs, list_inputs
from str2_jax.data.raster import PLAN_VERSION, RasterConfig, prepare_map
from str2_jax.data.scenario import (
    FUTURE_STEPS,
    HISTORY_STEPS,
    SCHEMA_VERSION,
    Scenario,
    ScenarioError,
)
from str2_jax.data.sources.synthetic.config import WORLD_VERSION

CACHE_FORMAT = "str2_jax-scenario-cache"
CACHE_VERSION = 1
WINDOW_STRIDE = 10  # steps (1 s) between window starts
STATIC_EGO_M = 0.5  # an ego that never leaves this radius over the 10 s window is "still"
WRITER_OPTIONS = "group_size:1,zstd:3"
TRAIN, VAL = 0, 1


# ---------------------------------------------------------------------- windows and splits
def split_of(scenario_id: str, val_fraction: float) -> int:
    """TRAIN or VAL for a scenario id, stable across runs and datasets."""
    h = int.from_bytes(hashlib.blake2b(scenario_id.encode(), digest_size=8).digest(), "little")
    return VAL if h / 2**64 < val_fraction else TRAIN


def windows_of(scenario: Scenario) -> tuple[np.ndarray, int]:
    """Current steps t0 [n] of the usable 10 s windows of a scenario, and how many were static."""
    xy = scenario.ego_xy().astype(np.float64)
    t0s = np.arange(HISTORY_STEPS, scenario.num_steps - FUTURE_STEPS, WINDOW_STRIDE)
    keep = []
    for t0 in t0s:
        span = xy[t0 - HISTORY_STEPS : t0 + FUTURE_STEPS + 1]
        keep.append(np.linalg.norm(span - span[0], axis=-1).max() >= STATIC_EGO_M)
    keep = np.asarray(keep, bool)
    return t0s[keep], int((~keep).sum())


# ---------------------------------------------------------------------- settings and plan
@dataclasses.dataclass(frozen=True)
class Settings:
    source: str
    input: str | None
    num_scenarios: int | None
    seed: int | None
    shards: int
    val_fraction: float
    on_error: str
    maps: str | None = None  # nuplan: the maps root (NUPLAN_MAPS_ROOT)
    scenario_filter: Any = None  # nuplan: a `nuplan.ScenarioFilter`

    def identity(self) -> dict[str, Any]:
        """What makes two builds the same (with the code and schema versions)."""
        d = dataclasses.asdict(self)
        if self.source == "nuplan":
            d["scenario_filter"] = self.scenario_filter.identity() if self.scenario_filter else None
        else:  # the fields of one source only; the identity of older caches is unchanged
            del d["maps"], d["scenario_filter"]
        if self.source == "synthetic":  # absent: version 1, which predates the field
            d["synthetic_world"] = WORLD_VERSION
        d.update(
            package_version=str2_jax.__version__,
            schema=SCHEMA_VERSION,
            window_stride=WINDOW_STRIDE,
            static_ego_m=STATIC_EGO_M,
            raster_plan={"version": PLAN_VERSION, "style": list(RasterConfig().plan_style)},
        )
        return d

    def inputs(self) -> Inputs:
        return list_inputs(
            self.source,
            input=self.input,
            num_scenarios=self.num_scenarios,
            seed=self.seed,
            maps=self.maps,
            scenario_filter=self.scenario_filter,
        )


@dataclasses.dataclass(frozen=True)
class Plan:
    """One build: its inputs, how they map onto shards, and the folder the shards go to."""

    settings: Settings
    inputs: Inputs
    work: str  # the hidden partial folder beside the output
    num_shards: int

    def shard_range(self, k: int) -> tuple[int, int]:
        """The inputs [start, stop) of shard k: those i with floor(i * shards / inputs) == k."""
        n, s = len(self.inputs), self.num_shards
        return -(-k * n // s), -(-(k + 1) * n // s)

    def shard_file(self, k: int) -> str:
        return f"scenarios-{k:05d}-of-{self.num_shards:05d}.array_record"

    def part_file(self, k: int) -> Path:
        return Path(self.work) / f"part-{k:05d}.json"

    def missing(self) -> list[int]:
        """The shards not built yet."""
        return [k for k in range(self.num_shards) if not self.part_file(k).exists()]


def plan(settings: Settings, output: str | Path, *, overwrite: bool = False) -> Plan | dict:
    """Prepares a build of `settings` into `output`: the manifest of `output` when it is already
    built with these settings, else the Plan, with its partial folder made (a partial folder of
    other settings is removed; one of these settings is kept, so that its finished shards count)."""
    output = Path(output)
    identity = settings.identity()
    manifest_path = output / "manifest.json"
    if manifest_path.exists():
        existing = json.loads(manifest_path.read_text())
        if existing.get("settings") == identity:
            return existing
        if not overwrite:
            raise SystemExit(
                f"error: {output} holds a cache built with other settings; pass --overwrite to replace it"
            )
    elif output.exists() and any(output.iterdir()) and not overwrite:
        raise SystemExit(
            f"error: {output} exists and is not a cache; pass --overwrite to replace it"
        )

    inputs = settings.inputs()
    num_shards = max(1, min(settings.shards, len(inputs)))
    output.parent.mkdir(parents=True, exist_ok=True)
    for stale in output.parent.glob(f".{output.name}.partial-*"):
        shutil.rmtree(stale, ignore_errors=True)  # left by an interrupted build of version <= 0.4
    work = output.parent / f".{output.name}.partial"
    header = {
        "settings": identity,
        "num_shards": num_shards,
        "inputs_sha256": hashlib.sha256("\n".join(inputs.names).encode()).hexdigest(),
    }
    header_path = work / "build.json"
    if header_path.exists() and json.loads(header_path.read_text()) != header:
        print(
            f"{work}: left by a build with other settings or inputs; removing it", file=sys.stderr
        )
        shutil.rmtree(work)
    work.mkdir(exist_ok=True)
    if not header_path.exists():
        _write_text(header_path, json.dumps(header, indent=2) + "\n")
    return Plan(settings, inputs, str(work), num_shards)


# ---------------------------------------------------------------------- one shard
def write_shard(
    path: Path,
    items: Iterable[tuple[str, Scenario | ScenarioError]],
    settings: Settings,
    report: Callable[[int], None] = lambda n: None,
) -> dict[str, Any]:
    """Writes the scenarios of `items` to the ArrayRecord file `path` (through `path`.tmp);
    returns the shard's summary: its rows, windows (local record, t0), rejected inputs, counts."""
    rows, windows, rejected = [], [], []
    static_dropped = 0
    tmp = path.with_name(
        f"{path.name}.tmp-{os.getpid()}"
    )  # a writer of its own, even beside a stray one
    writer = ArrayRecordWriter(str(tmp), WRITER_OPTIONS)
    try:
        for name, item in items:
            report(1)
            if isinstance(item, ScenarioError):
                if settings.on_error == "raise":
                    raise item
                rejected.append({"input": name, "reason": str(item)})
                print(f"skipped {name}: {item}", file=sys.stderr)
                continue
            t0s, n_static = windows_of(item)
            static_dropped += n_static
            split = split_of(item.metadata.scenario_id, settings.val_fraction)
            writer.write(item.to_bytes(extra=prepare_map(item).to_arrays()))
            windows.extend([len(rows), int(t0)] for t0 in t0s)
            rows.append(
                {
                    "scenario_id": item.metadata.scenario_id,
                    "source": item.metadata.source,
                    "num_steps": item.num_steps,
                    "num_agents": item.agents.num,
                    "split": split,
                }
            )
    finally:
        writer.close()
    data = tmp.read_bytes()
    os.replace(tmp, path)
    return {
        "file": path.name,
        "records": len(rows),
        "bytes": len(data),
        "sha256": hashlib.sha256(data).hexdigest(),
        "rows": rows,
        "windows": windows,
        "rejected": rejected,
        "static_windows_dropped": static_dropped,
    }


def build_shard(p: Plan, k: int, report: Callable[[int], None] | None = None) -> int:
    """Builds shard k of the plan (its file and `part-k.json`); returns how many records it has."""
    start, stop = p.shard_range(k)
    part = write_shard(
        Path(p.work) / p.shard_file(k),
        p.inputs.read(start, stop),
        p.settings,
        report or _report_to_parent,
    )
    part["inputs"] = [start, stop]
    _write_text(p.part_file(k), json.dumps(part) + "\n")
    return part["records"]


_progress: Any = None  # in a worker process: the queue that counts scenarios for the parent's bar


def _init_worker(progress_queue: Any) -> None:
    global _progress
    _progress = progress_queue
    if sys.platform == "linux":  # die with the parent, even a SIGKILLed one: no stray writers
        import ctypes
        import signal

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG


def _report_to_parent(n: int) -> None:
    if _progress is not None:
        _progress.put(n)


# ---------------------------------------------------------------------- build, tasks, merge
def build(
    settings: Settings,
    output: str | Path,
    *,
    overwrite: bool = False,
    progress: bool = True,
    workers: int = 1,
) -> dict:
    """Builds the cache at `output` with `workers` processes; returns the manifest. Finished
    shards of an interrupted build of the same settings are kept. See the module docstring."""
    p = plan(settings, output, overwrite=overwrite)
    if isinstance(p, dict):
        print(f"{output}: already built with these settings; nothing to do", file=sys.stderr)
        return p
    build_shards(p, p.missing(), workers=workers, progress=progress)
    return merge(p, output)


def task_shards(p: Plan, task: int, num_tasks: int) -> list[int]:
    """The shards of task `task` of `num_tasks` (a contiguous range, as Slurm array tasks take)."""
    if not 0 <= task < num_tasks:
        raise SystemExit(f"error: --task {task} is outside 0..{num_tasks - 1}")
    return list(range(task * p.num_shards // num_tasks, (task + 1) * p.num_shards // num_tasks))


def build_shards(p: Plan, shards: list[int], *, workers: int = 1, progress: bool = True) -> None:
    """Builds the given shards of the plan, in this process or in `workers` processes."""
    done_before = p.num_shards - len(p.missing())
    ranges = [p.shard_range(k) for k in shards]
    total = sum(stop - start for start, stop in ranges) if p.inputs.one_scenario_each else None
    desc = f"cache {p.settings.source}"
    if done_before:
        desc += f" ({done_before} of {p.num_shards} shards kept)"
    bar = tqdm(total=total, desc=desc, unit="scn", disable=not progress, smoothing=0.1)
    started = time.perf_counter()
    try:
        if workers <= 1 or len(shards) <= 1:
            for k in shards:
                build_shard(p, k, report=bar.update)
        else:
            _build_in_processes(p, shards, workers, bar)
    finally:
        bar.close()
    if progress and shards:
        n = bar.n
        seconds = time.perf_counter() - started
        print(
            f"{len(shards)} shard{'s' * (len(shards) != 1)}, {n} scenarios read in {seconds:.1f} s "
            f"({n / max(seconds, 1e-9):.1f} scenarios/s, {workers} workers)",
            file=sys.stderr,
        )


def _build_in_processes(p: Plan, shards: list[int], workers: int, bar: tqdm) -> None:
    # spawn, not fork: the parent may hold threads (grain, XLA) that fork would copy half-way
    context = multiprocessing.get_context("spawn")
    counts = context.Queue()

    def drain() -> None:
        try:
            while True:
                bar.update(counts.get_nowait())
        except queue.Empty:
            pass

    with futures.ProcessPoolExecutor(
        min(workers, len(shards)), mp_context=context, initializer=_init_worker, initargs=(counts,)
    ) as pool:
        pending = {pool.submit(build_shard, p, k) for k in shards}
        try:
            while pending:
                finished, pending = futures.wait(
                    pending, timeout=0.25, return_when=futures.FIRST_COMPLETED
                )
                drain()
                for f in finished:
                    f.result()  # a worker's ScenarioError is raised here
        except BaseException:
            for f in pending:
                f.cancel()
            raise
    drain()


def merge(p: Plan, output: str | Path) -> dict:
    """Writes the index and the manifest from the shard summaries and moves the finished cache
    to `output`; returns the manifest. Every shard must be built."""
    output = Path(output)
    work = Path(p.work)
    if (work / "manifest.json").exists():  # merged before a kill, not yet moved
        manifest = json.loads((work / "manifest.json").read_text())
        _finish(work, output)
        return manifest
    missing = p.missing()
    if missing:
        shown = ", ".join(map(str, missing[:10])) + (" ..." if len(missing) > 10 else "")
        raise SystemExit(
            f"error: {len(missing)} of {p.num_shards} shards are not built yet ({shown}); "
            "run their tasks again, or this command without --merge to build them here"
        )
    parts = [json.loads(p.part_file(k).read_text()) for k in range(p.num_shards)]
    rows, windows, rejected, shards = [], [], [], []
    for k, part in enumerate(parts):
        for index, row in enumerate(part["rows"]):
            rows.append({"record": len(rows), "shard": k, "index": index, **row})
        first = len(rows) - len(part["rows"])
        windows += [(first + i, t0, rows[first + i]["split"]) for i, t0 in part["windows"]]
        rejected += part["rejected"]
        shards.append({key: part[key] for key in ("file", "records", "bytes", "sha256")})
    ids = [r["scenario_id"] for r in rows]
    if len(set(ids)) != len(ids):
        dup = next(i for i in ids if ids.count(i) > 1)
        raise ScenarioError(
            str(p.settings.input), dup, "metadata.scenario_id", "duplicate scenario id"
        )
    _write_parquet(
        pa.table({k: pa.array([r[k] for r in rows], type=t) for k, t in _SCENARIO_COLUMNS.items()}),
        work / "scenarios.parquet",
    )
    win = np.asarray(windows, np.int64).reshape(-1, 3)
    _write_parquet(
        pa.table(
            {
                "record": pa.array(win[:, 0], pa.int32()),
                "t0": pa.array(win[:, 1], pa.int32()),
                "split": pa.array(win[:, 2], pa.int8()),
            }
        ),
        work / "windows.parquet",
    )
    splits = np.array([r["split"] for r in rows], np.int64)
    manifest = {
        "format": CACHE_FORMAT,
        "format_version": CACHE_VERSION,
        "settings": p.settings.identity(),
        "counts": {
            "inputs": len(p.inputs),
            "scenarios": len(rows),
            "scenarios_train": int(np.sum(splits == TRAIN)),
            "scenarios_val": int(np.sum(splits == VAL)),
            "rejected": len(rejected),
            "windows_train": int(np.sum(win[:, 2] == TRAIN)),
            "windows_val": int(np.sum(win[:, 2] == VAL)),
            "static_windows_dropped": sum(part["static_windows_dropped"] for part in parts),
        },
        "bytes": sum(s["bytes"] for s in shards),
        "shards": shards,
        "rejected": rejected,
    }
    _write_text(work / "manifest.json", json.dumps(manifest, indent=2) + "\n")
    _finish(work, output)
    return manifest


def _finish(work: Path, output: Path) -> None:
    """Drops the build's bookkeeping (and temp files of killed writers) from `work` and moves it
    to `output`."""
    for f in [work / "build.json", *work.glob("part-*.json"), *work.glob("*.tmp-*")]:
        f.unlink(missing_ok=True)
    _atomic_replace_dir(work, output)


_SCENARIO_COLUMNS = {
    "record": pa.int32(),
    "shard": pa.int32(),
    "index": pa.int32(),
    "scenario_id": pa.string(),
    "source": pa.string(),
    "num_steps": pa.int32(),
    "num_agents": pa.int32(),
    "split": pa.int8(),
}


def _write_text(path: Path, text: str) -> None:
    tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


def _write_parquet(table: pa.Table, path: Path) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    pq.write_table(table, tmp)
    os.replace(tmp, path)


def _atomic_replace_dir(src: Path, dst: Path) -> None:
    if dst.exists():
        old = dst.parent / f".{dst.name}.old-{os.getpid()}"
        os.replace(dst, old)
        os.replace(src, dst)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(src, dst)


# ---------------------------------------------------------------------- CLI
def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    beam_args = argv[argv.index("--") + 1 :] if "--" in argv else []
    argv = argv[: argv.index("--")] if "--" in argv else argv
    p = argparse.ArgumentParser(
        prog="python -m str2_jax.data.cache",
        description=__doc__.split("\n\n")[0],
        epilog="With --beam, the arguments after -- are Beam pipeline options "
        "(for example -- --runner=DirectRunner --direct_num_workers=4).",
    )
    p.add_argument("--source", required=True, choices=SOURCES)
    p.add_argument("--input", help="folder of real logs (av2, scenarionet; nuplan: the .db files)")
    p.add_argument("--maps", help="nuplan: the maps root (NUPLAN_MAPS_ROOT)")
    p.add_argument(
        "--scenario-filter",
        help="nuplan: a split (val14, test14_hard, test14_random) or a file of scenario tokens",
    )
    p.add_argument(
        "--scenario-types", help="nuplan: comma-separated scenario types to keep (scenario_tag)"
    )
    p.add_argument(
        "--timestamp-threshold-s",
        type=float,
        default=15.0,
        help="nuplan, without a token list: at most one scenario per type in this many seconds",
    )
    p.add_argument("--num-scenarios", type=int, help="synthetic: how many scenarios")
    p.add_argument("--seed", type=int, default=0, help="synthetic: dataset seed")
    p.add_argument("--output", required=True)
    p.add_argument("--shards", type=int, default=8)
    p.add_argument("--val-fraction", type=float, default=0.1)
    p.add_argument("--on-error", choices=["raise", "skip"], default="raise")
    p.add_argument("--workers", type=int, default=1, help="processes building shards")
    p.add_argument("--task", type=int, help="Slurm array: build only this task's shards")
    p.add_argument("--num-tasks", type=int, help="Slurm array: the number of tasks")
    p.add_argument("--merge", action="store_true", help="after the tasks: write index, manifest")
    p.add_argument(
        "--beam", action="store_true", help="build the shards with an Apache Beam pipeline"
    )
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--verbose", action="store_true", help=cli.VERBOSE_HELP)
    a = p.parse_args(argv)
    if not 0.0 <= a.val_fraction < 1.0:
        p.error("--val-fraction must be in [0, 1)")
    if (a.task is None) != (a.num_tasks is None):
        p.error("--task and --num-tasks go together")
    if sum([a.task is not None, a.merge, a.beam]) > 1:
        p.error("--task, --merge and --beam are different ways to run a build: pick one")
    if beam_args and not a.beam:
        p.error("arguments after -- are Beam options: add --beam")
    try:
        settings = settings_from_args(a)
        manifest = _run(a, settings, beam_args)
    except ScenarioError as e:
        hint = "(pass --on-error skip to leave out bad inputs and count them)"
        return cli.bad_input(e, a.verbose, hint)
    except SystemExit as e:  # the checks of the settings: one "error: ..." line
        if not isinstance(e.code, str):
            raise
        return cli.bad_input(e, a.verbose)
    if manifest is None:
        return 0
    c = manifest["counts"]
    print(
        f"{a.output}: {c['scenarios']} scenarios ({c['rejected']} rejected), "
        f"{c['windows_train']} train / {c['windows_val']} val windows, "
        f"{c['static_windows_dropped']} static windows dropped, {manifest['bytes'] / 1e6:.1f} MB"
    )
    if c["scenarios"] == 0:
        hint = ""
        if a.source == "nuplan" and (a.scenario_filter or a.scenario_types):
            hint = " matched --scenario-filter / --scenario-types" if c["rejected"] == 0 else ""
        print(
            f"warning: no scenario of the {c['inputs']} inputs{hint or ' was stored'}; "
            "this cache cannot be trained on",
            file=sys.stderr,
        )
        return 0
    for split in ("train", "val"):
        if c[f"windows_{split}"] == 0 and (split == "train" or a.val_fraction > 0):
            print(
                f"warning: the {split} split has no windows (the split hashes each scenario id, "
                f"val fraction {a.val_fraction}); training on this cache needs --config.eval.every=-1 "
                "or a larger --val-fraction; evaluate every window with --split all",
                file=sys.stderr,
            )
    return 0


def settings_from_args(a: argparse.Namespace) -> Settings:
    scenario_filter = None
    if a.source == "nuplan":
        from str2_jax.data.sources import nuplan

        scenario_filter = nuplan.ScenarioFilter.from_args(
            a.scenario_filter, a.scenario_types, a.timestamp_threshold_s
        )
    elif a.scenario_filter or a.scenario_types or a.maps:
        raise SystemExit(
            "error: --maps, --scenario-filter and --scenario-types are for --source nuplan"
        )
    return Settings(
        source=a.source,
        input=str(Path(a.input).resolve()) if a.input else None,
        num_scenarios=a.num_scenarios if a.source == "synthetic" else None,
        seed=a.seed if a.source == "synthetic" else None,
        shards=a.shards,
        val_fraction=a.val_fraction,
        on_error=a.on_error,
        maps=str(Path(a.maps).resolve()) if a.maps else None,
        scenario_filter=scenario_filter,
    )


def _run(a: argparse.Namespace, settings: Settings, beam_args: list[str]) -> dict | None:
    progress = not a.no_progress
    if a.beam:
        from str2_jax.data import cache_beam

        return cache_beam.build(settings, a.output, beam_args, overwrite=a.overwrite)
    if a.task is None and not a.merge:
        return build(
            settings, a.output, overwrite=a.overwrite, progress=progress, workers=a.workers
        )
    p = plan(settings, a.output, overwrite=a.overwrite)
    if isinstance(p, dict):
        print(f"{a.output}: already built with these settings; nothing to do", file=sys.stderr)
        return p
    if a.merge:
        return merge(p, a.output)
    mine = task_shards(p, a.task, a.num_tasks)
    todo = [k for k in mine if not p.part_file(k).exists()]
    build_shards(p, todo, workers=a.workers, progress=progress)
    print(
        f"task {a.task} of {a.num_tasks}: shards {mine[0] if mine else '-'}..{mine[-1] if mine else '-'} "
        f"built ({len(mine) - len(todo)} were already); {len(p.missing())} of {p.num_shards} shards "
        "left in all; when none is, run the same command with --merge instead of --task",
        file=sys.stderr,
    )
    return None


if __name__ == "__main__":
    sys.exit(main())
