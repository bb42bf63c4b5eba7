"""A seeded fuzzer over the log readers: it damages copies of the real fixtures and records what
each reader makes of them. Every case must end in a Scenario that validates or in a
ScenarioError naming the damaged file; a crash (any other exception), a hang or an executed
payload is a defect. Used by tests/test_faults.py (a few dozen cases) and bench/fault_bench.py
(thousands).

Damage kinds: file level (truncation, bit flips), table level (a dropped column, NaN / inf
values, a column of the wrong dtype, shuffled or rescaled timestamps), JSON level (a deleted key,
a value of the wrong type), pickle level (hostile pickles whose payload would create a marker
file, deleted keys, wrong dtypes, NaN, a wrong sample rate, shuffled timestamps), SQLite level
(nuPlan logs and GeoPackage maps: a dropped table, NULLs, text where numbers belong, shuffled
timestamps) and cache records (bit flips in a stored record).
"""

from __future__ import annotations

import dataclasses
import json
import pickle
import shutil
import signal
import sqlite3
import sys
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.feather as feather
import pyarrow.parquet as pq

from str2_jax.data.scenario import Scenario, ScenarioError
from str2_jax.data.sources import av2, nuplan, scenarionet

sys.path.insert(0, str(Path(__file__).parent))
import nuplan_fixture

ROOT = Path(__file__).resolve().parents[2]
REAL = ROOT / "tests" / "fixtures" / "real"
FORECASTING = REAL / "argoverse2/forecasting/0a1e6f0a-1817-4a98-b02e-db8c9327d151"
SENSOR = REAL / "argoverse2/sensor/adcf7d18-0510-35b0-a2fa-b4cea13a6d76"
NUSCENES = sorted((REAL / "nuscenes-mini-scenarionet").rglob("*.pkl"))
OUTCOMES = ("valid", "error", "unnamed error", "crash", "hang", "payload")


@dataclasses.dataclass
class Case:
    target: str
    damage: str
    prepare: Callable[[Path], tuple[Path, str]]  # workdir -> (what to read, the damaged file)
    read: Callable[[Path], Scenario]


class _Timeout(Exception):
    pass


def run_case(case: Case, workdir: Path, timeout_s: int = 30) -> tuple[str, str]:
    """(outcome, detail) of one case (see OUTCOMES)."""
    workdir.mkdir(parents=True, exist_ok=True)
    marker = workdir / "PAYLOAD_RAN"
    path, damaged = case.prepare(workdir)

    def alarm(signum, frame):
        raise _Timeout

    old = signal.signal(signal.SIGALRM, alarm)
    signal.alarm(timeout_s)
    try:
        scenario = case.read(path)
        outcome, detail = "valid", scenario.metadata.scenario_id
    except _Timeout:
        outcome, detail = "hang", f"over {timeout_s} s"
    except ScenarioError as e:
        named = Path(damaged).name in str(e) or Path(damaged).parent.name in str(e)
        outcome, detail = ("error" if named else "unnamed error"), str(e)[:300]
    except Exception as e:
        outcome, detail = "crash", f"{type(e).__name__}: {str(e)[:300]}"
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)
    if marker.exists():
        outcome, detail = "payload", "a hostile pickle's payload ran"
    return outcome, detail


# ---------------------------------------------------------------------- damage
def _truncate(rng: np.random.Generator, file: Path) -> None:
    data = file.read_bytes()
    file.write_bytes(data[: int(rng.integers(0, max(len(data) - 1, 1)))])


def _flip_bits(rng: np.random.Generator, file: Path) -> None:
    data = bytearray(file.read_bytes())
    for i in rng.integers(0, len(data), int(rng.integers(1, 17))):
        data[i] ^= 1 << int(rng.integers(8))
    file.write_bytes(bytes(data))


def _table_damage(rng: np.random.Generator, table: pa.Table, time_col: str) -> tuple[pa.Table, str]:
    """One table-level damage: drop a column, NaN / inf, wrong dtype, shuffled / rescaled time."""
    names = table.column_names
    kind = rng.choice(["drop", "nan", "inf", "dtype", "shuffle_time", "scale_time"])
    col = names[int(rng.integers(len(names)))]
    if kind == "drop":
        return table.drop_columns([col]), f"drop column {col}"
    if kind == "dtype":
        strings = pa.array([str(v) for v in table.column(col).to_pylist()], pa.string())
        return table.set_column(names.index(col), col, strings), f"column {col} as strings"
    if kind in ("shuffle_time", "scale_time") and time_col in names:
        t = table.column(time_col).to_numpy().copy()
        t = rng.permutation(t) if kind == "shuffle_time" else t * 2
        return table.set_column(names.index(time_col), time_col, pa.array(t)), kind
    numeric = [n for n in names if pa.types.is_floating(table.schema.field(n).type)]
    if not numeric:
        return table, "no-op"
    col = numeric[int(rng.integers(len(numeric)))]
    v = table.column(col).to_numpy().copy()
    rows = rng.integers(0, len(v), max(1, len(v) // 50))
    v[rows] = np.nan if kind == "nan" else np.inf
    return table.set_column(names.index(col), col, pa.array(v)), f"{kind} in {col}"


def _json_damage(rng: np.random.Generator, obj):
    """Deletes a random key, or gives a random value the wrong type, somewhere in a JSON tree."""
    path, node = [], obj
    while isinstance(node, (dict, list)) and node and rng.random() < 0.8:
        key = (
            list(node)[int(rng.integers(len(node)))]
            if isinstance(node, dict)
            else int(rng.integers(len(node)))
        )
        path.append(key)
        parent, node = node, node[key]
    if not path:
        return {"not": "a map"}, "replaced the whole map"
    if isinstance(parent, dict) and rng.random() < 0.5:
        del parent[path[-1]]
        return obj, f"deleted {'/'.join(map(str, path))}"
    wrong = {str: 3.5, int: "x", float: "nan", list: {"a": 1}, dict: [1, 2]}.get(type(node), None)
    parent[path[-1]] = wrong
    return obj, f"{'/'.join(map(str, path))} -> {wrong!r}"


class _Payload:
    """A pickle whose load would call a function with the marker file: it must never run."""

    def __init__(self, call: Callable, marker: Path, how: str):
        self.call, self.marker, self.how = call, marker, how

    def __reduce__(self):
        if self.how == "exec":
            return (self.call, (f"open({str(self.marker)!r}, 'w').close()",))
        if self.how == "system":
            return (self.call, (f"touch {self.marker}",))
        return (self.call, ([f"touch {self.marker}"],))


def _hostile(rng: np.random.Generator, file: Path, marker: Path) -> str:
    import builtins
    import os
    import subprocess

    how = rng.choice(["exec", "eval", "system", "popen"])
    call = {
        "exec": builtins.exec,
        "eval": builtins.eval,
        "system": os.system,
        "popen": subprocess.Popen,
    }[how]
    payload = _Payload(call, marker, "exec" if how in ("exec", "eval") else how)
    sd = scenarionet.safe_load(NUSCENES[0])
    where = rng.choice(["top", "nested"])
    obj = payload if where == "top" else {**sd, "metadata": {**sd["metadata"], "x": payload}}
    file.write_bytes(pickle.dumps(obj))
    return f"hostile pickle ({how}, {where})"


def _pickle_damage(rng: np.random.Generator, sd: dict) -> str:
    kind = rng.choice(["delete", "dtype", "nan", "rate", "shuffle_ts", "length"])
    tracks = sd["tracks"]
    tid = list(tracks)[int(rng.integers(len(tracks)))]
    state = tracks[tid]["state"]
    if kind == "delete":
        key = rng.choice(["metadata", "tracks", "map_features", "length"])
        if rng.random() < 0.5:
            key = rng.choice(list(state))
            del state[key]
            return f"deleted tracks[{tid}].state.{key}"
        del sd[key]
        return f"deleted {key}"
    if kind == "dtype":
        key = rng.choice(list(state))
        state[key] = np.asarray(state[key]).astype(str)
        return f"tracks[{tid}].state.{key} as strings"
    if kind == "nan":
        pos = np.asarray(state["position"], np.float64).copy()
        pos[int(rng.integers(len(pos)))] = np.nan
        state["position"] = pos
        return f"NaN in tracks[{tid}].state.position"
    if kind == "rate":
        sd["metadata"]["sample_rate"] = 0.05
        return "sample rate 0.05 s"
    if kind == "shuffle_ts":
        ts = np.asarray(sd["metadata"].get("ts", np.arange(sd["length"]) * 0.1))
        sd["metadata"]["ts"] = rng.permutation(ts)
        return "shuffled timestamps"
    sd["length"] = int(sd["length"]) + int(rng.integers(-5, 6)) or 1
    return f"length {sd['length']}"


# ---------------------------------------------------------------------- cases
def cases(seed: int, per_target: int) -> Iterator[Case]:
    """`per_target` cases for each of the 7 targets, drawn from `seed`."""
    makers = (_forecasting_case, _sensor_case, _map_case, _pickle_case, _record_case)
    makers += (_nuplan_case("log"), _nuplan_case("map"))
    for i in range(per_target):
        for j, make in enumerate(makers):  # each case its own generator: reproducible alone
            yield make(np.random.default_rng([seed, i, j]), i)


def _copy(src: Path, workdir: Path) -> Path:
    dst = workdir / src.name
    shutil.copytree(src, dst) if src.is_dir() else shutil.copy(src, dst)
    return dst


def _forecasting_case(r: np.random.Generator, i: int) -> Case:
    kind = r.choice(["truncate", "bits", "table"])
    label = {"kind": kind}

    def prepare(workdir: Path) -> tuple[Path, str]:
        d = _copy(FORECASTING, workdir)
        f = next(d.glob("scenario_*.parquet"))
        if kind == "truncate":
            _truncate(r, f)
        elif kind == "bits":
            _flip_bits(r, f)
        else:
            table, label["kind"] = _table_damage(r, pq.read_table(f), "timestep")
            pq.write_table(table, f)
        return d, str(f)

    return Case("av2 forecasting parquet", kind, prepare, av2.read)


def _sensor_case(r: np.random.Generator, i: int) -> Case:
    kind = r.choice(["truncate", "bits", "table"])
    name = r.choice(["annotations.feather", "city_SE3_egovehicle.feather"])

    def prepare(workdir: Path) -> tuple[Path, str]:
        d = _copy(SENSOR, workdir)
        f = d / name
        if kind == "truncate":
            _truncate(r, f)
        elif kind == "bits":
            _flip_bits(r, f)
        else:
            table, _ = _table_damage(r, feather.read_table(f), "timestamp_ns")
            feather.write_feather(table, f)
        return d, str(f)

    return Case(f"av2 sensor {name}", kind, prepare, av2.read)


def _map_case(r: np.random.Generator, i: int) -> Case:
    kind = r.choice(["truncate", "bits", "json"])

    def prepare(workdir: Path) -> tuple[Path, str]:
        d = _copy(FORECASTING, workdir)
        f = next(d.glob("log_map_archive_*.json"))
        if kind == "truncate":
            _truncate(r, f)
        elif kind == "bits":
            _flip_bits(r, f)
        else:
            obj, _ = _json_damage(r, json.loads(f.read_text()))
            f.write_text(json.dumps(obj))
        return d, str(f)

    return Case("av2 map json", kind, prepare, av2.read)


def _pickle_case(r: np.random.Generator, i: int) -> Case:
    kind = r.choice(["truncate", "bits", "structure", "hostile"])

    def prepare(workdir: Path) -> tuple[Path, str]:
        f = _copy(NUSCENES[i % len(NUSCENES)], workdir)
        if kind == "truncate":
            _truncate(r, f)
        elif kind == "bits":
            _flip_bits(r, f)
        elif kind == "hostile":
            _hostile(r, f, workdir / "PAYLOAD_RAN")
        else:
            sd = scenarionet.safe_load(f)
            _pickle_damage(r, sd)
            f.write_bytes(pickle.dumps(sd))
        return f, str(f)

    return Case("scenarionet pickle", kind, prepare, scenarionet.read)


def _record_case(r: np.random.Generator, i: int) -> Case:
    """A cached record's bytes with bits flipped, decoded as the cache reader does."""

    def prepare(workdir: Path) -> tuple[Path, str]:
        f = workdir / "record.bin"
        sc = scenarionet.read(NUSCENES[i % len(NUSCENES)])
        f.write_bytes(sc.to_bytes())
        _flip_bits(r, f)
        return f, str(f)

    def read(f: Path) -> Scenario:
        return Scenario.split_bytes(f.read_bytes(), where=str(f))[0].validate()

    return Case("cache record", "bits", prepare, read)


def _sql_damage(r: np.random.Generator, file: Path, tables: dict[str, tuple[str, ...]]) -> str:
    """One SQL-level damage of a SQLite file: a dropped table, NULLs or text in a column, or (for
    a log) shuffled frame timestamps; returns what was done."""
    con = sqlite3.connect(file)
    present = {row[0] for row in con.execute("SELECT name FROM sqlite_master WHERE type='table'")}
    table = str(r.choice(sorted(set(tables) & present)))
    columns = [c for c in tables[table] if c not in ("token", "fid")]  # keys stay keys
    column = str(r.choice(columns))
    how = str(
        r.choice(
            ["drop table", "nulls", "text", "shuffle"]
            if "timestamp" in tables.get("lidar_pc", ())
            else ["drop table", "nulls", "text"]
        )
    )
    try:
        if how == "nulls":
            con.execute(
                f'UPDATE "{table}" SET "{column}" = NULL WHERE rowid % 7 = {int(r.integers(7))}'
            )
        elif how == "text":
            con.execute(
                f'UPDATE "{table}" SET "{column}" = \'x\' WHERE rowid % 5 = {int(r.integers(5))}'
            )
        elif how == "shuffle":
            table, column = "lidar_pc", "timestamp"
            rows = [row[0] for row in con.execute("SELECT rowid FROM lidar_pc")]
            a, b = (int(v) for v in r.choice(rows, 2, replace=False))
            con.execute(
                "UPDATE lidar_pc SET timestamp = CASE rowid WHEN ? THEN (SELECT timestamp FROM "
                "lidar_pc WHERE rowid = ?) ELSE (SELECT timestamp FROM lidar_pc WHERE rowid = ?) "
                "END WHERE rowid IN (?, ?)",
                (a, b, a, a, b),
            )
    except sqlite3.IntegrityError:  # a NOT NULL column: the table goes instead
        how = "drop table"
    if how == "drop table":
        con.execute(f'DROP TABLE "{table}"')
    con.commit()
    con.close()
    return f"{how} {table}.{column}"


def _nuplan_files(workdir: Path) -> tuple[Path, Path]:
    """A made log and map (tests/helpers/nuplan_fixture.py) in workdir."""
    return nuplan_fixture.write_log(workdir / "data" / "log.db"), nuplan_fixture.write_maps(
        workdir / "maps"
    )


def _read_nuplan(db: Path) -> Scenario:
    for _, item in nuplan.read_log(db, db.parent.parent / "maps"):
        if isinstance(item, ScenarioError):
            raise item
        return item
    raise ScenarioError(str(db), "-", "<log>", "no scenario selected")


def _nuplan_case(which: str) -> Callable[[np.random.Generator, int], Case]:
    """Cases that damage a made nuPlan log (`which` = "log") or its map ("map")."""
    from str2_jax.data.sources import nuplan_map

    tables = (
        nuplan.TABLES
        if which == "log"
        else {k: ("fid", "geom", *v) for k, v in nuplan_map.LAYERS.items()}
    )

    def make(r: np.random.Generator, i: int) -> Case:
        kind = r.choice(["truncate", "bits", "sql"])

        def prepare(workdir: Path) -> tuple[Path, str]:
            db, maps = _nuplan_files(workdir)
            f = db if which == "log" else next(maps.rglob("map.gpkg"))
            if kind == "truncate":
                _truncate(r, f)
            elif kind == "bits":
                _flip_bits(r, f)
            else:
                _sql_damage(r, f, tables)
            nuplan_map.load_map.cache_clear()  # each case reads its own map file
            return db, str(f)

        return Case(
            f"nuplan {which} {'db' if which == 'log' else 'gpkg'}", kind, prepare, _read_nuplan
        )

    return make


def run(
    seed: int, per_target: int, workdir: Path
) -> tuple[Counter, list[tuple[str, str, str, str]]]:
    """Counts of (target, outcome) and the list of every (target, damage, outcome, detail)."""
    counts: Counter = Counter()
    rows = []
    for k, case in enumerate(cases(seed, per_target)):
        outcome, detail = run_case(case, workdir / f"case-{k}")
        shutil.rmtree(workdir / f"case-{k}", ignore_errors=True)
        counts[(case.target, outcome)] += 1
        rows.append((case.target, case.damage, outcome, detail))
    return counts, rows
