"""Reading the scenario cache: `ScenarioCache` (scenarios by record) and `WindowSource`, a grain
`RandomAccessDataSource` of sample windows `(scenario, t0, plan)` for one split.

Both hold only paths and tables, open the ArrayRecord shards lazily (through grain's thread-safe
`ArrayRecordDataSource`) and pickle cheaply, so grain worker processes reopen them on their side.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq
from grain.sources import ArrayRecordDataSource

from str2_jax.data.cache import CACHE_FORMAT, CACHE_VERSION, TRAIN, VAL
from str2_jax.data.raster import PreparedMap
from str2_jax.data.scenario import Scenario, ScenarioError

SPLITS = {"train": TRAIN, "val": VAL, "all": None}  # "all": both (e.g. a held-out real dataset)


class CacheError(ValueError):
    """A cache folder that is missing, incomplete or not of this format."""


class ScenarioCache:
    """The stored scenarios of a cache folder, by global record index."""

    def __init__(self, directory: str | Path):
        self.directory = Path(directory)
        manifest_file = self.directory / "manifest.json"
        if not manifest_file.exists():
            raise CacheError(
                f"{self.directory}: no manifest.json (not a cache, or an unfinished build)"
            )
        try:
            self.manifest = json.loads(manifest_file.read_text())
        except json.JSONDecodeError as e:
            raise CacheError(f"{manifest_file}: unreadable manifest: {e}") from e
        if (
            self.manifest.get("format") != CACHE_FORMAT
            or self.manifest.get("format_version") != CACHE_VERSION
        ):
            raise CacheError(f"{manifest_file}: not a {CACHE_FORMAT} v{CACHE_VERSION} manifest")
        for shard in self.manifest["shards"]:
            path = self.directory / shard["file"]
            if not path.exists() or path.stat().st_size != shard["bytes"]:
                raise CacheError(
                    f"{path}: missing or of the wrong size (manifest says {shard['bytes']} bytes)"
                )
        table = pq.read_table(self.directory / "scenarios.parquet")
        self.scenario_ids = np.asarray(table.column("scenario_id").to_pylist(), dtype=str)
        self.shard = table.column("shard").to_numpy()
        self.index = table.column("index").to_numpy()
        self.split = table.column("split").to_numpy()
        self._source: ArrayRecordDataSource | None = None

    def __len__(self) -> int:
        return len(self.scenario_ids)

    def _records(self) -> ArrayRecordDataSource:
        if self._source is None:
            self._source = ArrayRecordDataSource(
                [str(self.directory / s["file"]) for s in self.manifest["shards"]]
            )
        return self._source

    def raw(self, record: int) -> bytes:
        """The stored bytes of a record (records are stored in global order across shards)."""
        return self._records()[int(record)]

    def scenario(self, record: int) -> Scenario:
        """The decoded Scenario of a record; a bad record raises ScenarioError naming shard and index."""
        return self.scenario_and_plan(record)[0]

    def scenario_and_plan(self, record: int) -> tuple[Scenario, PreparedMap | None]:
        """The Scenario of a record and its stored raster plan (None if the record has none)."""
        record = int(record)
        shard = self.manifest["shards"][self.shard[record]]["file"]
        where = f"{self.directory / shard}[{self.index[record]}]"
        try:
            data = self.raw(record)
        except Exception as e:  # array_record raises plain RuntimeErrors on corrupt chunks
            raise ScenarioError(
                where, str(self.scenario_ids[record]), "<record>", f"unreadable: {e}"
            ) from e
        scenario, extra = Scenario.split_bytes(data, where=where)
        return scenario.validate(), PreparedMap.from_arrays(extra)

    def verify(self) -> None:
        """Checks every shard's sha256 against the manifest (reads everything)."""
        import hashlib

        for shard in self.manifest["shards"]:
            path = self.directory / shard["file"]
            if hashlib.sha256(path.read_bytes()).hexdigest() != shard["sha256"]:
                raise CacheError(f"{path}: contents differ from the manifest's sha256")

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_source"] = None  # reopened lazily in the receiving process
        return state


SCENARIO_SUBSET_SEED = 20_240_102


def nested_scenarios(records: np.ndarray, k: int, where: str) -> np.ndarray:
    """The first `k` of the distinct records of `records` in one fixed permutation (not the run's
    seed): the scenario subsets of an L(D) sweep nest, each in the next larger one."""
    distinct = np.unique(records)
    if k > len(distinct):
        raise CacheError(f"{where}: {k} scenarios asked, the split has {len(distinct)}")
    return np.random.default_rng(SCENARIO_SUBSET_SEED).permutation(distinct)[:k]


class WindowSource:
    """grain RandomAccessDataSource of sample windows: item i -> {"scenario", "t0", "record", "plan"}.

    Deterministic (a fixed table, in build order) and thread-safe (no mutable state but the lazily
    opened, thread-safe ArrayRecord source and a skip counter). `on_error="skip"` replaces a window
    whose record cannot be decoded or validated by the next window of another record (so batches
    keep their shape and the order stays deterministic), logs each bad record once (per process)
    with its shard and index, counts the replaced windows in `skipped` (per worker process) and in
    each item's "skipped" (which travels with the batch to the training loop); "raise" (the
    default) raises the ScenarioError, naming the record and the `data.on_error=skip` way out.
    """

    def __init__(
        self,
        directory: str | Path,
        split: str = "train",
        on_error: str = "raise",
        scenarios: int = 0,
    ):
        if split not in SPLITS:
            raise CacheError(f"unknown split {split!r}; choose from {sorted(SPLITS)}")
        if on_error not in ("raise", "skip"):
            raise CacheError(f"on_error must be 'raise' or 'skip', not {on_error!r}")
        self.on_error = on_error
        self.skipped = 0
        self._logged: set[int] = set()
        self.cache = ScenarioCache(directory)
        win = pq.read_table(self.cache.directory / "windows.parquet")
        split_col = win.column("split").to_numpy()
        sel = (
            split_col == SPLITS[split]
            if SPLITS[split] is not None
            else np.ones_like(split_col, bool)
        )
        self.records = win.column("record").to_numpy()[sel]
        self.t0 = win.column("t0").to_numpy()[sel]
        self.split = split
        if len(self.records) == 0:
            raise CacheError(f"{directory}: the {split!r} split has no windows")
        if scenarios:
            keep = nested_scenarios(self.records, scenarios, f"{directory} ({split!r} split)")
            sel = np.isin(self.records, keep)
            self.records, self.t0 = self.records[sel], self.t0[sel]

    def __len__(self) -> int:
        return len(self.records)

    def __getitem__(self, i: int) -> dict[str, Any]:
        k = int(i) % len(self)
        passed = 0
        for _ in range(len(self)):
            record = int(self.records[k])
            try:
                scenario, plan = self.cache.scenario_and_plan(record)
            except ScenarioError as e:
                if self.on_error == "raise":
                    raise ScenarioError(
                        e.file,
                        e.record,
                        e.field,
                        f"{e.problem} (data.on_error=skip leaves out bad records and counts them)",
                    ) from e
                self.skipped += 1
                passed += 1
                if record not in self._logged:
                    self._logged.add(record)
                    print(f"skipping record {record} (bad record): {e}", file=sys.stderr)
                while int(self.records[k]) == record:  # past every window of the bad record
                    k = (k + 1) % len(self)
                continue
            return {
                "scenario": scenario,
                "t0": int(self.t0[k]),
                "record": record,
                "plan": plan,
                "skipped": passed,
            }
        raise CacheError(
            f"{self.cache.directory}: no window of the {self.split!r} split could be read"
        )

    def __repr__(self) -> str:
        return f"WindowSource({str(self.cache.directory)!r}, split={self.split!r}, windows={len(self)})"
