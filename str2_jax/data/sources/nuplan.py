"""nuPlan logs (SQLite `.db`) and maps (GeoPackage) into Scenarios, without nuplan-devkit.

Layout, as nuplan-devkit's NUPLAN_DATA_ROOT and NUPLAN_MAPS_ROOT:

    DATA/nuplan-v1.1/splits/{mini,trainval,test}/<log name>.db     --input: any folder above the .db files
    MAPS/nuplan-maps-v1.0.json, MAPS/<location>/<version>/map.gpkg  --maps (see nuplan_map.py)

Each log is read with the standard library's `sqlite3`, read-only, one connection per log (so per
process). The tables and columns used are those of the devkit's ORM (`nuplan/database/nuplan_db_orm/`)
and its queries (`nuplan/database/nuplan_db/nuplan_scenario_queries.py`); tokens are 8-byte BLOBs,
written here as their hex, timestamps integer microseconds, positions UTM metres of the log's map.

Scenarios are cut as the devkit's scenario builder does:
- **candidates**: the frames (lidar_pc rows of the `MergedPointCloud` lidar) of the log's valid
  scenes: ordered by name, all but the first two and the last two (`get_scenarios_from_db`), each
  with its scenario_tag type (the largest when a frame has several, as the devkit's MAX(type));
- **which**: with a token list (`ScenarioFilter.tokens`: Val14, Test14, a file), the listed frames;
  otherwise the tagged frames, at most one per `timestamp_threshold_s` (15 s, Val14's value) per
  type, as the devkit's `filter_scenarios_by_timestamp`; `ScenarioFilter.types` keeps those types;
- **extent**: nuPlan's scenario mapping for closed loop, 3 s before the tagged frame to 12 s after
  it (15 s), plus 2 s of history before that: 17 s, 171 steps at 0.1 s, clipped to the log.

Resampling 20 Hz to the 0.1 s grid: grid step k (the tagged frame's time + k * 0.1 s) takes the
frame nearest in time, as the devkit's every-second-frame subsampling does on a regular log; a
step with no frame within `MAX_FRAME_GAP_US` (two or more frames missing) is refused.

- **Ego**: `ego_pose` of the frame is the rear axle (the devkit's `build_from_rear_axle`); the box
  centre is `REAR_AXLE_TO_CENTRE` ahead, the box the Pacifica's; the logged body-frame velocity is
  turned into the world frame.
- **Agents**: `lidar_box` of the frame joined with `track` and `category`: box centre, yaw, length,
  width and the logged (world-frame) velocity; a NULL velocity is 0 (static objects).
- **Traffic lights**: `traffic_light_status` of each frame, `lane_connector_id` -> the connector,
  'green' / 'red' / 'yellow' / other -> GREEN / RED / YELLOW / UNKNOWN (the devkit's CASE); a
  controlled connector with no row at a frame is UNKNOWN there.
- **Route**: `scene.roadblock_ids` of the tagged frame's scene (space-separated ids of roadblocks or
  roadblock connectors), not map matching; its lanes are the lanes inside those roadblocks, in order.
- **Map**: the elements within `MAP_MARGIN_M` of the ego's path (past the low-res canvas's 145.5 m).

The per-scenario queries select boxes and lights by `lidar_pc_token`; a log without an index on it
(the test logs have one) costs a scan of the table per scenario.
- `Metadata.scenario_type` is the tag; `location` the map's (log.map_version).
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import re
import sqlite3
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from str2_jax.data import geometry
from str2_jax.data.scenario import (
    DT,
    Agents,
    AgentType,
    MapType,
    Metadata,
    Route,
    Scenario,
    ScenarioError,
    TrafficLight,
    TrafficLights,
)
from str2_jax.data.sources import nuplan_map

LIDAR_CHANNEL = "MergedPointCloud"
HISTORY_S = 2.0
EXTRACTION_OFFSET_S = -3.0  # nuPlan's scenario mapping: [15.0, -3.0] for every listed type
DURATION_S = 15.0
TIMESTAMP_THRESHOLD_S = 15.0
MAX_FRAME_GAP_US = 50_000  # a grid step may take a frame up to one 20 Hz frame away
MAP_MARGIN_M = 150.0
REAR_AXLE_TO_CENTRE = 1.461  # m, Pacifica (the devkit's get_pacifica_parameters)
EGO_BOX = (5.176, 2.297)  # length, width (m)
SPLITS_DIR = Path(__file__).parent / "nuplan_splits"
SPLITS = ("val14", "test14_hard", "test14_random")

CATEGORIES = {
    "vehicle": AgentType.VEHICLE,
    "pedestrian": AgentType.PEDESTRIAN,
    "bicycle": AgentType.BICYCLE,
    "traffic_cone": AgentType.CONE,
    "barrier": AgentType.BARRIER,
    "czone_sign": AgentType.CONSTRUCTION_ZONE,
    "generic_object": AgentType.GENERIC_STATIC,
}
LIGHTS = {"green": TrafficLight.GREEN, "red": TrafficLight.RED, "yellow": TrafficLight.YELLOW}

#: table -> the columns read
TABLES: dict[str, tuple[str, ...]] = {
    "log": ("token", "logfile", "map_version"),
    "lidar": ("token", "log_token", "channel"),
    "lidar_pc": ("token", "next_token", "prev_token", "ego_pose_token", "lidar_token", "scene_token", "timestamp"),
    "ego_pose": ("token", "x", "y", "qw", "qx", "qy", "qz", "vx", "vy"),
    "lidar_box": ("token", "lidar_pc_token", "track_token", "x", "y", "yaw", "width", "length", "vx", "vy"),
    "track": ("token", "category_token"),
    "category": ("token", "name"),
    "scene": ("token", "name", "roadblock_ids"),
    "scenario_tag": ("lidar_pc_token", "type"),
    "traffic_light_status": ("lidar_pc_token", "lane_connector_id", "status"),
}  # fmt: skip


# ---------------------------------------------------------------------- scenario filter
@dataclasses.dataclass(frozen=True)
class ScenarioFilter:
    """Which scenarios of each log: listed tokens and / or scenario types (None: all)."""

    name: str | None = None  # a shipped split or the token file's path
    tokens: frozenset[str] | None = None
    types: frozenset[str] | None = None
    timestamp_threshold_s: float = TIMESTAMP_THRESHOLD_S

    def identity(self) -> dict:
        tokens = None if self.tokens is None else sorted(self.tokens)
        return {
            "name": self.name,
            "num_tokens": None if tokens is None else len(tokens),
            "tokens_sha256": None
            if tokens is None
            else hashlib.sha256("\n".join(tokens).encode()).hexdigest(),
            "types": None if self.types is None else sorted(self.types),
            "timestamp_threshold_s": self.timestamp_threshold_s,
        }

    @classmethod
    def from_args(
        cls,
        scenario_filter: str | None,
        scenario_types: str | None,
        timestamp_threshold_s: float = TIMESTAMP_THRESHOLD_S,
    ) -> ScenarioFilter:
        """From --scenario-filter (a split name or a token file), --scenario-types (a,b,c) and
        --timestamp-threshold-s."""
        tokens, name = None, None
        if scenario_filter:
            path = SPLITS_DIR / f"{scenario_filter}.txt"
            if scenario_filter in SPLITS:
                name = scenario_filter
            elif Path(scenario_filter).is_file():
                path, name = Path(scenario_filter), str(Path(scenario_filter).resolve())
            else:
                raise SystemExit(
                    f"error: --scenario-filter {scenario_filter}: neither a split "
                    f"({', '.join(SPLITS)}) nor a file of scenario tokens"
                )
            tokens = frozenset(read_tokens(path))
        types = None
        if scenario_types:
            types = frozenset(t.strip() for t in scenario_types.split(",") if t.strip())
        if not timestamp_threshold_s >= 0:
            raise SystemExit("error: --timestamp-threshold-s must be >= 0")
        return cls(
            name=name, tokens=tokens, types=types, timestamp_threshold_s=timestamp_threshold_s
        )


def read_tokens(path: Path) -> list[str]:
    """The tokens of a split file: one lower-case hex token per line; '#' starts a comment."""
    tokens = []
    for n, line in enumerate(Path(path).read_text().splitlines(), 1):
        text = line.split("#", 1)[0].strip()
        if not text:
            continue
        if not re.fullmatch(r"[0-9a-f]+", text) or len(text) % 2:
            raise SystemExit(f"error: {path}: line {n}: {text!r} is not a hex token")
        tokens.append(text)
    return tokens


# ---------------------------------------------------------------------- reading
def find_inputs(root: str | Path) -> list[Path]:
    """The log files (*.db) under root, sorted by path."""
    return sorted(p for p in Path(root).rglob("*.db") if p.is_file())


def read_log(
    db: str | Path, maps_root: str | Path, scenario_filter: ScenarioFilter | None = None
) -> Iterator[tuple[str, Scenario | ScenarioError]]:
    """(name, Scenario or the error that refused it) for each selected scenario of a log; a log
    that cannot be read at all gives one (db, error)."""
    db = str(db)
    try:
        log, nmap, selected = _open(db, maps_root, scenario_filter or ScenarioFilter())
    except ScenarioError as e:
        yield db, e
        return
    try:
        for frame, scenario_type in selected:
            token = log.frames.token[frame]
            try:
                with _named(db, "log", f"lidar_pc {token}"):
                    scenario: Scenario | ScenarioError = log.scenario(frame, scenario_type, nmap)
            except ScenarioError as e:
                scenario = e
            yield f"{db}:{token}", scenario
    finally:
        log.close()


def _open(
    db: str, maps_root: str | Path, scenario_filter: ScenarioFilter
) -> tuple[Log, nuplan_map.NuPlanMap, list[tuple[int, str]]]:
    """(the open log, its map, its selected (frame, type)); a ScenarioError naming the log or the
    map for anything that refuses it."""
    with _named(db, "log"):
        log = Log(db)
    try:
        map_file = str(nuplan_map.find_map(maps_root, log.location, (db, f"log {log.token}")))
        with _named(map_file, "map"):
            nmap = nuplan_map.load_map(map_file, log.location)
        with _named(db, "log"):
            selected = log.select(scenario_filter)
    except BaseException:
        log.close()
        raise
    return log, nmap, selected


@contextlib.contextmanager
def _named(file: str, what: str, record: str = "-") -> Iterator[None]:
    """A ScenarioError passes; any other `MALFORMED` error becomes one naming `file`."""
    try:
        yield
    except ScenarioError:
        raise
    except MALFORMED as e:
        raise _malformed(file, record, what, e) from e


#: what a damaged file can raise past the checks (a value of the wrong type in a column, a broken
#: geometry, a page SQLite finds malformed mid-query): each becomes a ScenarioError naming the file
MALFORMED = (
    TypeError,
    ValueError,
    KeyError,
    IndexError,
    OverflowError,
    AttributeError,
    sqlite3.Error,
)


def _malformed(file: str, record: str, what: str, e: BaseException) -> ScenarioError:
    return ScenarioError(file, record, f"<{what}>", f"malformed {what}: {type(e).__name__}: {e}")


def read(db: str | Path, maps_root: str | Path, token: str) -> Scenario:
    """The scenario of one tagged frame `token` (hex) of a log."""
    for _, item in read_log(db, maps_root, ScenarioFilter(tokens=frozenset([token]))):
        if isinstance(item, ScenarioError):
            raise item
        return item
    raise ScenarioError(
        str(db), token, "lidar_pc.token", "no such frame in a valid scene of the log"
    )


@dataclasses.dataclass(frozen=True)
class Frames:
    """The log's frames in time order (lidar_pc rows of the merged lidar, with their ego poses)."""

    token: np.ndarray  # [F] str, hex
    timestamp: np.ndarray  # [F] int64, us
    scene: np.ndarray  # [F] str, hex of scene_token
    pose: np.ndarray  # [F, 8] float64: x, y, qw, qx, qy, qz, vx, vy (rear axle, body-frame v)


class Log:
    """One open log: its frames, scenes and tags read once; scenarios cut from them on demand."""

    def __init__(self, db: str):
        self.db = db
        if not Path(db).is_file():
            raise ScenarioError(db, "-", "<file>", "no such file")
        try:
            self.con = sqlite3.connect(f"file:{Path(db).resolve()}?mode=ro", uri=True)
            self._check_tables()
            self._read_log()
        except sqlite3.DatabaseError as e:
            raise ScenarioError(db, "-", "<database>", f"not a readable nuPlan log: {e}") from e

    def close(self) -> None:
        self.con.close()

    def _query(self, sql: str, args=()) -> list[tuple]:
        try:
            return self.con.execute(sql, args).fetchall()
        except sqlite3.DatabaseError as e:
            raise ScenarioError(
                self.db, "-", "<database>", f"not a readable nuPlan log: {e}"
            ) from e

    def _check_tables(self) -> None:
        tables = {r[0] for r in self._query("SELECT name FROM sqlite_master WHERE type='table'")}
        for table, columns in TABLES.items():
            if table not in tables:
                raise ScenarioError(self.db, "-", f"table {table}", "missing table")
            have = {r[1] for r in self._query(f"PRAGMA table_info('{table}')")}
            for c in columns:
                if c not in have:
                    raise ScenarioError(self.db, "-", f"{table}.{c}", "missing column")

    def _read_log(self) -> None:
        logs = self._query("SELECT token, logfile, map_version FROM log")
        if len(logs) != 1:
            raise ScenarioError(self.db, "-", "table log", f"{len(logs)} rows, expected one")
        token, logfile, map_version = logs[0]
        self.token = _hex(token)
        self.log_name = str(logfile or Path(self.db).stem)
        if not map_version:
            raise ScenarioError(self.db, f"log {self.token}", "log.map_version", "empty")
        self.location = str(map_version).removesuffix(".gpkg")
        lidars = self._query("SELECT token FROM lidar WHERE channel = ?", (LIDAR_CHANNEL,))
        if len(lidars) != 1:
            raise ScenarioError(
                self.db,
                "-",
                "lidar.channel",
                f"{len(lidars)} lidars named {LIDAR_CHANNEL!r}, expected one",
            )
        rows = self._query(
            "SELECT lp.token, lp.next_token, lp.prev_token, lp.timestamp, lp.scene_token, "
            "ep.x, ep.y, ep.qw, ep.qx, ep.qy, ep.qz, ep.vx, ep.vy, lp.ego_pose_token "
            "FROM lidar_pc AS lp LEFT JOIN ego_pose AS ep ON ep.token = lp.ego_pose_token "
            "WHERE lp.lidar_token = ?",
            (lidars[0][0],),
        )
        if not rows:
            raise ScenarioError(self.db, "-", "table lidar_pc", "no frames of the merged lidar")
        self.frames = self._chain(rows)
        self.categories = dict(
            self._query(
                "SELECT t.token, c.name FROM track AS t "
                "LEFT JOIN category AS c ON c.token = t.category_token"
            )
        )
        scenes = self._query("SELECT token, name, roadblock_ids FROM scene ORDER BY name ASC")
        self.scene_names = [_hex(r[0]) for r in scenes]
        self.roadblock_ids = {_hex(r[0]): r[2] for r in scenes}

    def _chain(self, rows: list[tuple]) -> Frames:
        """The frames in next_token order; timestamps must grow along it."""
        by_token = {_hex(r[0]): r for r in rows}
        firsts = [t for t, r in by_token.items() if not r[2] or _hex(r[2]) not in by_token]
        if len(firsts) != 1:
            raise ScenarioError(
                self.db,
                "-",
                "lidar_pc.prev_token",
                f"{len(firsts)} first frames, expected one chain",
            )
        order, token = [], firsts[0]
        while token is not None:
            if len(order) > len(by_token):
                raise ScenarioError(self.db, f"lidar_pc {token}", "lidar_pc.next_token", "a cycle")
            row = by_token[token]
            order.append(row)
            token = _hex(row[1]) if row[1] and _hex(row[1]) in by_token else None
        if len(order) != len(by_token):
            raise ScenarioError(
                self.db,
                "-",
                "lidar_pc.next_token",
                f"the chain reaches {len(order)} of {len(by_token)} frames",
            )
        for r in order:
            if r[5] is None:
                raise ScenarioError(
                    self.db,
                    f"lidar_pc {_hex(r[0])}",
                    "lidar_pc.ego_pose_token",
                    f"no ego_pose {_hex(r[13])}",
                )
            if any(v is None or not np.isfinite(v) for v in r[5:11]) or r[3] is None:
                raise ScenarioError(
                    self.db, f"ego_pose {_hex(r[13])}", "ego_pose.x", "NULL or non-finite pose"
                )
        timestamp = np.array([r[3] for r in order], np.int64)
        bad = np.flatnonzero(np.diff(timestamp) <= 0)
        if bad.size:
            k = int(bad[0]) + 1
            raise ScenarioError(
                self.db,
                f"lidar_pc {_hex(order[k][0])}",
                "lidar_pc.timestamp",
                f"timestamps not increasing along the frames: {timestamp[k]} us after {timestamp[k - 1]} us",
            )
        return Frames(
            token=np.array([_hex(r[0]) for r in order]),
            timestamp=timestamp,
            scene=np.array([_hex(r[4]) for r in order]),
            pose=np.array([[0.0 if v is None else v for v in r[5:13]] for r in order], np.float64),
        )

    # ------------------------------------------------------------------ which scenarios
    def select(self, f: ScenarioFilter) -> list[tuple[int, str]]:
        """(frame index, scenario type) of the selected scenarios, in time order."""
        valid_scenes = set(self.scene_names[2:-2])
        tags: dict[str, str] = {}
        for token, kind in self._query("SELECT lidar_pc_token, type FROM scenario_tag"):
            if kind is not None:
                tags[_hex(token)] = max(tags.get(_hex(token), ""), str(kind))
        out, last = [], {}
        for k, token in enumerate(self.frames.token):
            if self.frames.scene[k] not in valid_scenes:
                continue
            kind = tags.get(token, "unknown")
            if f.types is not None and kind not in f.types:
                continue
            if f.tokens is not None:
                if token in f.tokens:
                    out.append((k, kind))
                continue
            if token not in tags:
                continue
            t = self.frames.timestamp[k]
            if kind in last and t - last[kind] < f.timestamp_threshold_s * 1e6:
                continue
            last[kind] = t
            out.append((k, kind))
        return out

    # ------------------------------------------------------------------ one scenario
    def scenario(self, anchor: int, scenario_type: str, nmap: nuplan_map.NuPlanMap) -> Scenario:
        fr = self.frames
        token = fr.token[anchor]
        record = f"lidar_pc {token}"
        ts = fr.timestamp
        step_us = round(DT * 1e6)
        lo = round((EXTRACTION_OFFSET_S - HISTORY_S) / DT)
        hi = round((EXTRACTION_OFFSET_S + DURATION_S) / DT)
        k = np.arange(lo, hi + 1)
        grid = ts[anchor] + k * step_us
        inside = (grid >= ts[0] - MAX_FRAME_GAP_US // 2) & (grid <= ts[-1] + MAX_FRAME_GAP_US // 2)
        grid = grid[inside]
        j = np.clip(np.searchsorted(ts, grid), 1, len(ts) - 1)
        j = np.where(np.abs(ts[j - 1] - grid) <= np.abs(ts[j] - grid), j - 1, j)
        gap = np.abs(ts[j] - grid)
        if gap.max() > MAX_FRAME_GAP_US:
            g = int(gap.argmax())
            raise ScenarioError(
                self.db, record, "lidar_pc.timestamp",
                f"no frame within {MAX_FRAME_GAP_US / 1e3:.0f} ms of {grid[g]} us (nearest {ts[j[g]]} us): frames missing",
            )  # fmt: skip
        T = len(grid)
        frames = fr.token[j]

        # ego: rear axle -> box centre; body-frame velocity -> world
        x, y, qw, qx, qy, qz, bvx, bvy = fr.pose[j].T
        yaw = geometry.yaw_from_quaternion(qw, qx, qy, qz)
        c, s = np.cos(yaw), np.sin(yaw)
        ego_xy = np.stack([x + REAR_AXLE_TO_CENTRE * c, y + REAR_AXLE_TO_CENTRE * s], -1)
        origin = ego_xy[0].copy()

        agents = self._agents(frames, record, origin)
        A = len(agents["ids"]) + 1
        ego = A - 1
        out = {
            n: np.zeros((A, T), np.float64)
            for n in ("x", "y", "yaw", "vx", "vy", "length", "width")
        }
        valid = np.zeros((A, T), bool)
        for n in out:
            if n in agents:
                out[n][:-1] = agents[n]
        valid[:-1] = agents["valid"]
        out["x"][ego], out["y"][ego] = (ego_xy - origin).T
        out["yaw"][ego] = yaw
        out["vx"][ego], out["vy"][ego] = c * bvx - s * bvy, s * bvx + c * bvy
        out["length"][ego], out["width"][ego] = EGO_BOX
        valid[ego] = True
        f32 = {n: np.where(valid, v, 0).astype(np.float32) for n, v in out.items()}
        f32["yaw"] = np.where(valid, geometry.wrap_angle(out["yaw"]), 0).astype(np.float32)
        types = np.array([*agents["types"], AgentType.VEHICLE], np.int8)
        ids = np.array([*agents["ids"], "ego"], dtype=str)

        import shapely

        (x0, y0), (x1, y1) = ego_xy.min(0) - MAP_MARGIN_M, ego_xy.max(0) + MAP_MARGIN_M
        cropped = nuplan_map.crop(nmap, shapely.box(x0, y0, x1, y1), origin)
        route = self._route(fr.scene[anchor], cropped, nmap, record)
        lights = self._lights(frames, cropped)
        return Scenario(
            timestamps=(np.arange(T) * DT).astype(np.float32),
            agents=Agents(**f32, valid=valid, types=types, ids=ids, ego=ego),
            map=cropped.map,
            route=route,
            traffic_lights=lights,
            metadata=Metadata(
                source="nuplan",
                scenario_id=str(token),
                log_id=self.log_name,
                location=self.location,
                source_file=self.db,
                origin_xy=(float(origin[0]), float(origin[1])),
                scenario_type=scenario_type,
            ),
        ).validate()

    def _agents(self, frames: np.ndarray, record: str, origin: np.ndarray) -> dict:
        """Tracks [A] on the grid: x, y, yaw, vx, vy, length, width [A, T], valid, types, ids."""
        T = len(frames)
        rows, steps_of = self._rows_of_frames(
            "SELECT lidar_pc_token, track_token, x, y, yaw, length, width, vx, vy FROM lidar_box",
            frames,
        )
        # one (row, step) pair per box and grid step (a frame serves two steps only at a gap)
        pairs = [(n, k) for n, r in enumerate(rows) for k in steps_of[r[0]]]
        row, step = (
            (np.array(c, np.int64).reshape(-1) for c in zip(*pairs, strict=True))
            if pairs
            else (np.zeros(0, np.int64),) * 2
        )
        track_tokens = sorted({r[1] for r in rows})
        index = {t: i for i, t in enumerate(track_tokens)}
        A = len(track_tokens)
        types = np.zeros(A, np.int8)
        for i, t in enumerate(track_tokens):
            if t not in self.categories:
                box = self._query("SELECT token FROM lidar_box WHERE track_token = ?", (t,))[0][0]
                raise ScenarioError(
                    self.db,
                    f"lidar_box {_hex(box)}",
                    "lidar_box.track_token",
                    f"no track {_hex(t)}",
                )
            name = self.categories[t]
            if name not in CATEGORIES:
                raise ScenarioError(
                    self.db, f"track {_hex(t)}", "category.name",
                    f"unknown category {name!r} (known: {', '.join(CATEGORIES)})",
                )  # fmt: skip
            types[i] = CATEGORIES[name]
        values = np.array([r[2:9] for r in rows], np.float64).reshape(-1, 7)  # NULL -> NaN
        bad = ~np.isfinite(values[:, :5]).all(axis=1)
        if bad.any():
            r = rows[int(np.flatnonzero(bad)[0])]
            (box,) = self._query(
                "SELECT token FROM lidar_box WHERE lidar_pc_token = ? AND track_token = ?", r[:2]
            )[0]
            raise ScenarioError(
                self.db, f"lidar_box {_hex(box)}", "lidar_box.x", "NULL or non-finite box values"
            )
        values[:, 5:] = np.nan_to_num(values[:, 5:], nan=0.0)  # no velocity logged: 0 (static)
        values[:, 0] -= origin[0]
        values[:, 1] -= origin[1]
        track = np.array([index[r[1]] for r in rows], np.int64)[row]
        out = {}
        for c, name in enumerate(("x", "y", "yaw", "length", "width", "vx", "vy")):
            out[name] = np.zeros((A, T))
            out[name][track, step] = values[row, c]
        valid = np.zeros((A, T), bool)
        valid[track, step] = True
        tracks = [t.hex() for t in track_tokens]
        return {**out, "valid": valid, "types": types, "ids": tracks}

    def _rows_of_frames(
        self, select: str, frames: np.ndarray
    ) -> tuple[list[tuple], dict[bytes, list[int]]]:
        """The rows of `select` (whose first column is lidar_pc_token) at the grid's frames [T]
        (hex), and the grid steps of each frame token."""
        steps_of: dict[bytes, list[int]] = {}
        for k, t in enumerate(frames):
            steps_of.setdefault(bytes.fromhex(t), []).append(k)
        rows = self._query(
            f"{select} WHERE lidar_pc_token IN ({','.join('?' * len(steps_of))})",
            sorted(steps_of),
        )
        return rows, steps_of

    def _lights(self, frames: np.ndarray, cropped: nuplan_map.CroppedMap) -> TrafficLights:
        rows, steps_of = self._rows_of_frames(
            "SELECT lidar_pc_token, lane_connector_id, status FROM traffic_light_status", frames
        )
        element = cropped.element
        lanes = sorted({int(r[1]) for r in rows if ("lane_connector", int(r[1])) in element})
        column = {c: k for k, c in enumerate(lanes)}
        states = np.full((len(frames), len(lanes)), TrafficLight.UNKNOWN, np.int8)
        for token, connector, status in rows:
            if int(connector) in column:
                state = LIGHTS.get(str(status), TrafficLight.UNKNOWN)
                for k in steps_of[token]:
                    states[k, column[int(connector)]] = state
        return TrafficLights(
            lanes=np.array([element[("lane_connector", c)] for c in lanes], np.int32), states=states
        )

    def _route(
        self, scene: str, cropped: nuplan_map.CroppedMap, nmap: nuplan_map.NuPlanMap, record: str
    ) -> Route:
        text = self.roadblock_ids.get(scene)
        where = f"scene {scene}"
        if text is None:
            raise ScenarioError(self.db, record, "lidar_pc.scene_token", f"no scene {scene}")
        element, blocks = cropped.element, []
        for rid in str(text).split():
            if not rid.lstrip("-").isdigit():
                raise ScenarioError(self.db, where, "scene.roadblock_ids", f"{rid!r} is not an id")
            layer = nmap.roadblock_layer.get(int(rid))
            if layer is None:
                raise ScenarioError(
                    self.db,
                    where,
                    "scene.roadblock_ids",
                    f"roadblock {rid} is not in the map {nmap.file}",
                )
            if (layer, int(rid)) in element:  # else beyond the crop around the ego's path
                blocks.append(element[(layer, int(rid))])
        m = cropped.map
        lanes_of = {b: [] for b in blocks}
        for lane in m.of_type(MapType.LANE, MapType.LANE_CONNECTOR):
            if int(m.parent[lane]) in lanes_of:
                lanes_of[int(m.parent[lane])].append(int(lane))
        lanes = [lane for b in blocks for lane in lanes_of[b]]
        return Route(lanes=np.array(lanes, np.int32), roadblocks=np.array(blocks, np.int32))


def _hex(token) -> str:
    return bytes(token).hex() if isinstance(token, (bytes, bytearray, memoryview)) else str(token)
