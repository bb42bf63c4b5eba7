"""The scenario cache: ArrayRecord shards of serialized Scenarios, a window index, a manifest.

    python -m str2_jax.data.cache --source synthetic --num-scenarios N --seed S --output DIR
    python -m str2_jax.data.cache --source av2 --input DIR --output DIR
    python -m str2_jax.data.cache --source scenarionet --input DIR --output DIR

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

The split is by scenario id (a hash, so it does not depend on the other scenarios). The build writes
into a hidden sibling folder, each file as a temp file renamed into place, and renames the folder to
DIR at the very end: an interrupted build never leaves anything at DIR. Same arguments, same bytes;
re-running a finished build does nothing.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import shutil
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from array_record.python.array_record_module import ArrayRecordWriter
from tqdm import tqdm

import str2_jax
from str2_jax import cli
from str2_jax.data.raster import PLAN_VERSION, RasterConfig, prepare_map
from str2_jax.data.scenario import (
    FUTURE_STEPS,
    HISTORY_STEPS,
    SCHEMA_VERSION,
    Scenario,
    ScenarioError,
)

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


# ---------------------------------------------------------------------- inputs
@dataclasses.dataclass(frozen=True)
class Settings:
    source: str
    input: str | None
    num_scenarios: int | None
    seed: int | None
    shards: int
    val_fraction: float
    on_error: str

    def identity(self) -> dict[str, Any]:
        """What makes two builds the same (with the code and schema versions)."""
        d = dataclasses.asdict(self)
        d.update(
            package_version=str2_jax.__version__,
            schema=SCHEMA_VERSION,
            window_stride=WINDOW_STRIDE,
            static_ego_m=STATIC_EGO_M,
            raster_plan={"version": PLAN_VERSION, "style": list(RasterConfig().plan_style)},
        )
        return d


def _inputs(settings: Settings) -> tuple[list[str], Any]:
    """(names of the inputs, a function name -> Scenario batch iterator)."""
    if settings.source == "synthetic":
        from str2_jax.data.sources import synthetic

        n = int(settings.num_scenarios or 0)
        if n <= 0:
            raise SystemExit("error: --source synthetic needs --num-scenarios > 0")
        names = [f"synthetic-{settings.seed}-{k}" for k in range(n)]

        def produce() -> Iterator[tuple[str, Scenario | ScenarioError]]:
            yield from zip(names, synthetic.iterate(n, int(settings.seed)), strict=True)

        return names, produce
    if settings.input is None or not Path(settings.input).is_dir():
        raise SystemExit(
            f"error: --source {settings.source} needs --input DIR (got {settings.input})"
        )
    if settings.source == "av2":
        from str2_jax.data.sources import av2 as module
    elif settings.source == "scenarionet":
        from str2_jax.data.sources import scenarionet as module
    else:
        raise SystemExit(f"error: unknown source {settings.source!r}")
    paths = module.find_inputs(settings.input)
    if not paths:
        raise SystemExit(f"error: no {settings.source} inputs under {settings.input}")
    names = [str(p) for p in paths]

    def produce() -> Iterator[tuple[str, Scenario | ScenarioError]]:
        for p in paths:
            try:
                yield str(p), module.read(p)
            except ScenarioError as e:
                yield str(p), e

    return names, produce


# ---------------------------------------------------------------------- build
def build(
    settings: Settings, output: str | Path, *, overwrite: bool = False, progress: bool = True
) -> dict:
    """Builds the cache at `output`; returns the manifest. See the module docstring."""
    output = Path(output)
    identity = settings.identity()
    manifest_path = output / "manifest.json"
    if manifest_path.exists():
        existing = json.loads(manifest_path.read_text())
        if existing.get("settings") == identity:
            print(f"{output}: already built with these settings; nothing to do", file=sys.stderr)
            return existing
        if not overwrite:
            raise SystemExit(
                f"error: {output} holds a cache built with other settings; pass --overwrite to replace it"
            )
    elif output.exists() and any(output.iterdir()) and not overwrite:
        raise SystemExit(
            f"error: {output} exists and is not a cache; pass --overwrite to replace it"
        )

    names, produce = _inputs(settings)
    output.parent.mkdir(parents=True, exist_ok=True)
    for stale in output.parent.glob(f".{output.name}.partial-*"):
        shutil.rmtree(stale, ignore_errors=True)  # left by an interrupted build
    work = output.parent / f".{output.name}.partial-{os.getpid()}"
    work.mkdir()
    try:
        manifest = _write(settings, identity, names, produce, work, progress)
        _atomic_replace_dir(work, output)
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        raise
    return manifest


def _write(settings, identity, names, produce, work: Path, progress: bool) -> dict:
    n_inputs = len(names)
    n_shards = max(1, min(settings.shards, n_inputs))
    shard_of_input = (np.arange(n_inputs) * n_shards) // n_inputs
    shard_names = [f"scenarios-{k:05d}-of-{n_shards:05d}.array_record" for k in range(n_shards)]
    rows, windows, rejected = [], [], []
    static_dropped = 0
    writer, current = None, -1
    shard_records = [0] * n_shards
    bar = tqdm(total=n_inputs, desc=f"cache {settings.source}", unit="scn", disable=not progress)
    try:
        for k, (name, item) in enumerate(produce()):
            shard = int(shard_of_input[k])
            if shard != current:
                if writer is not None:
                    writer.close()
                    os.replace(work / (shard_names[current] + ".tmp"), work / shard_names[current])
                writer, current = (
                    ArrayRecordWriter(str(work / (shard_names[shard] + ".tmp")), WRITER_OPTIONS),
                    shard,
                )
            bar.update(1)
            if isinstance(item, ScenarioError):
                if settings.on_error == "raise":
                    raise item
                rejected.append({"input": name, "reason": str(item)})
                print(f"skipped {name}: {item}", file=sys.stderr)
                continue
            scenario: Scenario = item
            t0s, n_static = windows_of(scenario)
            static_dropped += n_static
            record = len(rows)
            split = split_of(scenario.metadata.scenario_id, settings.val_fraction)
            writer.write(scenario.to_bytes(extra=prepare_map(scenario).to_arrays()))
            rows.append(
                {
                    "record": record,
                    "shard": shard,
                    "index": shard_records[shard],
                    "scenario_id": scenario.metadata.scenario_id,
                    "source": scenario.metadata.source,
                    "num_steps": scenario.num_steps,
                    "num_agents": scenario.agents.num,
                    "split": split,
                }
            )
            shard_records[shard] += 1
            windows.extend((record, int(t0), split) for t0 in t0s)
    finally:
        bar.close()
        if writer is not None:
            writer.close()
    os.replace(work / (shard_names[current] + ".tmp"), work / shard_names[current])

    ids = [r["scenario_id"] for r in rows]
    if len(set(ids)) != len(ids):
        dup = next(i for i in ids if ids.count(i) > 1)
        raise ScenarioError(
            str(settings.input), dup, "metadata.scenario_id", "duplicate scenario id"
        )
    scen_table = pa.table(
        {k: pa.array([r[k] for r in rows], type=t) for k, t in _SCENARIO_COLUMNS.items()}
    )
    win = np.asarray(windows, np.int64).reshape(-1, 3)
    win_table = pa.table(
        {
            "record": pa.array(win[:, 0], pa.int32()),
            "t0": pa.array(win[:, 1], pa.int32()),
            "split": pa.array(win[:, 2], pa.int8()),
        }
    )
    _write_parquet(scen_table, work / "scenarios.parquet")
    _write_parquet(win_table, work / "windows.parquet")
    shards = []
    for name in shard_names:
        data = (work / name).read_bytes()
        shards.append(
            {
                "file": name,
                "records": shard_records[shard_names.index(name)],
                "bytes": len(data),
                "sha256": hashlib.sha256(data).hexdigest(),
            }
        )
    counts_split = lambda col, v: int(np.sum(col == v))  # noqa: E731
    manifest = {
        "format": CACHE_FORMAT,
        "format_version": CACHE_VERSION,
        "settings": identity,
        "counts": {
            "inputs": n_inputs,
            "scenarios": len(rows),
            "scenarios_train": counts_split(np.array([r["split"] for r in rows]), TRAIN),
            "scenarios_val": counts_split(np.array([r["split"] for r in rows]), VAL),
            "rejected": len(rejected),
            "windows_train": counts_split(win[:, 2], TRAIN),
            "windows_val": counts_split(win[:, 2], VAL),
            "static_windows_dropped": static_dropped,
        },
        "bytes": sum(s["bytes"] for s in shards),
        "shards": shards,
        "rejected": rejected,
    }
    tmp = work / "manifest.json.tmp"
    tmp.write_text(json.dumps(manifest, indent=2) + "\n")
    os.replace(tmp, work / "manifest.json")
    return manifest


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
    p = argparse.ArgumentParser(
        prog="python -m str2_jax.data.cache", description=__doc__.split("\n\n")[0]
    )
    p.add_argument("--source", required=True, choices=["synthetic", "av2", "scenarionet"])
    p.add_argument("--input", help="folder of real logs (av2, scenarionet)")
    p.add_argument("--num-scenarios", type=int, help="synthetic: how many scenarios")
    p.add_argument("--seed", type=int, default=0, help="synthetic: dataset seed")
    p.add_argument("--output", required=True)
    p.add_argument("--shards", type=int, default=8)
    p.add_argument("--val-fraction", type=float, default=0.1)
    p.add_argument("--on-error", choices=["raise", "skip"], default="raise")
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--verbose", action="store_true", help=cli.VERBOSE_HELP)
    a = p.parse_args(argv)
    if not 0.0 <= a.val_fraction < 1.0:
        p.error("--val-fraction must be in [0, 1)")
    settings = Settings(
        source=a.source,
        input=str(Path(a.input).resolve()) if a.input else None,
        num_scenarios=a.num_scenarios if a.source == "synthetic" else None,
        seed=a.seed if a.source == "synthetic" else None,
        shards=a.shards,
        val_fraction=a.val_fraction,
        on_error=a.on_error,
    )
    try:
        manifest = build(settings, a.output, overwrite=a.overwrite, progress=not a.no_progress)
    except ScenarioError as e:
        hint = "(pass --on-error skip to leave out bad inputs and count them)"
        return cli.bad_input(e, a.verbose, hint)
    except SystemExit as e:  # the checks of the settings: one "error: ..." line
        if not isinstance(e.code, str):
            raise
        return cli.bad_input(e, a.verbose)
    c = manifest["counts"]
    print(
        f"{a.output}: {c['scenarios']} scenarios ({c['rejected']} rejected), "
        f"{c['windows_train']} train / {c['windows_val']} val windows, "
        f"{c['static_windows_dropped']} static windows dropped, {manifest['bytes'] / 1e6:.1f} MB"
    )
    for split in ("train", "val"):
        if c[f"windows_{split}"] == 0 and (split == "train" or a.val_fraction > 0):
            print(
                f"warning: the {split} split has no windows (the split hashes each scenario id, "
                f"val fraction {a.val_fraction}); training on this cache needs --config.eval.every=-1 "
                "or a larger --val-fraction; evaluate every window with --split all",
                file=sys.stderr,
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
