"""The one source-independent record of a driving-log segment.

Every reader (`str2_jax.data.sources.*`) returns a `Scenario`; everything downstream (cache, window
index, rasterizer) reads only this record. Conventions, fixed for all sources:

- SI units: metres, radians, seconds, m/s. float32 throughout (ids and metadata aside).
- One world frame per scenario, right-handed, x east-ish / y north-ish as the source has it, shifted by
  `metadata.origin_xy` (float64, metres) so that the ego starts near (0, 0): float32 keeps ~0.1 mm there,
  where raw city coordinates (1e4 m) would keep only ~1 mm.
- A fixed time step `DT` = 0.1 s; `timestamps[k]` = k * DT (seconds from the scenario start).
- Agent poses are box centres; `yaw` is the box heading (rad, counter-clockwise from +x).
- Map elements are stored as one flat point array with CSR offsets (like a ragged tensor), so that the
  rasterizer can draw every element of a type with one vectorized call.
"""

from __future__ import annotations

import dataclasses
import enum
import io
import json
from typing import Any

import numpy as np

DT = 0.1  # seconds between steps
HISTORY_STEPS = 20  # 2 s of history before the current step
FUTURE_STEPS = 80  # 8 s of future after it
MIN_STEPS = HISTORY_STEPS + FUTURE_STEPS + 1  # one full 10 s window
SCHEMA_VERSION = 1


class AgentType(enum.IntEnum):
    """Road-user classes; the rasterizer's agent channels 26-32 follow this order (33 is the ego)."""

    VEHICLE = 0
    PEDESTRIAN = 1
    BICYCLE = 2
    CONE = 3
    BARRIER = 4
    CONSTRUCTION_ZONE = 5
    GENERIC_STATIC = 6


class MapType(enum.IntEnum):
    """Road-element types: nuPlan's 20 semantic map layers, in nuPlan's order.

    The rasterizer draws type t in channel 2 + t (the original STR2 layout). Which types each source
    fills is listed in the README ("Map channels by source").
    """

    LANE = 0
    INTERSECTION = 1
    STOP_LINE = 2
    TURN_STOP = 3
    CROSSWALK = 4
    DRIVABLE_AREA = 5
    YIELD = 6
    TRAFFIC_LIGHT = 7
    STOP_SIGN = 8
    EXTENDED_PUDO = 9
    SPEED_BUMP = 10
    LANE_CONNECTOR = 11
    BASELINE_PATHS = 12
    BOUNDARIES = 13
    WALKWAYS = 14
    CARPARK_AREA = 15
    PUDO = 16
    ROADBLOCK = 17
    ROADBLOCK_CONNECTOR = 18
    PRECEDENCE_AREA = 19


#: Types that are closed areas (filled when drawn); every other type is an open polyline.
POLYGON_TYPES = frozenset(
    {
        MapType.INTERSECTION,
        MapType.STOP_LINE,
        MapType.TURN_STOP,
        MapType.CROSSWALK,
        MapType.DRIVABLE_AREA,
        MapType.YIELD,
        MapType.EXTENDED_PUDO,
        MapType.SPEED_BUMP,
        MapType.WALKWAYS,
        MapType.CARPARK_AREA,
        MapType.PUDO,
        MapType.ROADBLOCK,
        MapType.ROADBLOCK_CONNECTOR,
        MapType.PRECEDENCE_AREA,
    }
)
LANE_TYPES = frozenset({MapType.LANE, MapType.LANE_CONNECTOR})


class TrafficLight(enum.IntEnum):
    """Traffic-light state of a controlled lane (connector); rasterized in channels 22-25 in this order."""

    GREEN = 0
    RED = 1
    YELLOW = 2
    UNKNOWN = 3


class DrivableRule(enum.IntEnum):
    """How the DRIVABLE_AREA rings combine into one area."""

    UNION = 0  # a point is drivable inside any ring (AV2, synthetic)
    EVEN_ODD = 1  # inside an odd number of rings: outer outlines with holes (nuScenes road outline)


_SPURIOUS_AST = "AST constructor recursion depth mismatch"
SPURIOUS_RETRIES = 3


class ScenarioError(ValueError):
    """A record that cannot be used, naming the source file, the record and the offending field."""

    def __init__(self, file: str, record: str, field: str, problem: str):
        record = str(record)  # numpy strings would print as np.str_('...')
        self.file, self.record, self.field, self.problem = file, record, field, problem
        super().__init__(f"{file}: record {record!r}: field {field!r}: {problem}")

    def __reduce__(self):  # so that it crosses a process boundary (cache build workers) whole
        return type(self), (self.file, self.record, self.field, self.problem)


@dataclasses.dataclass(frozen=True)
class Agents:
    """Road users over time. A = agents, T = steps; entries where `valid` is False are zero."""

    x: np.ndarray  # [A, T] float32, m
    y: np.ndarray  # [A, T] float32, m
    yaw: np.ndarray  # [A, T] float32, rad
    vx: np.ndarray  # [A, T] float32, m/s
    vy: np.ndarray  # [A, T] float32, m/s
    length: np.ndarray  # [A, T] float32, m (box extent along yaw)
    width: np.ndarray  # [A, T] float32, m
    valid: np.ndarray  # [A, T] bool
    types: np.ndarray  # [A] int8, AgentType
    ids: np.ndarray  # [A] str, the source's track ids
    ego: int  # index of the ego (recording vehicle)

    @property
    def num(self) -> int:
        return self.x.shape[0]


@dataclasses.dataclass(frozen=True)
class MapData:
    """Typed polylines and polygons, flat: element m owns points[offsets[m]:offsets[m + 1]]."""

    points: np.ndarray  # [P, 2] float32, m
    offsets: np.ndarray  # [M + 1] int32, starts at 0, ends at P
    types: np.ndarray  # [M] int8, MapType
    ids: np.ndarray  # [M] str, the source's element ids
    speed_limit: np.ndarray  # [M] float32, m/s; NaN where unknown or not a lane
    left_boundary: np.ndarray  # [M] int32, element index of a lane's left boundary, -1 if none
    right_boundary: np.ndarray  # [M] int32, element index of its right boundary, -1 if none
    parent: np.ndarray  # [M] int32, a lane's roadblock (connector) element, -1 if none
    left_neighbour: (
        np.ndarray
    )  # [M] int32, the lane beside it to the left, same direction; -1 if none or unknown
    right_neighbour: np.ndarray  # [M] int32, the lane beside it to the right; -1 if none or unknown
    successor_offsets: np.ndarray  # [M + 1] int32, CSR into `successors`
    successors: np.ndarray  # [S] int32, element indices of lanes following each lane
    drivable_rule: int  # DrivableRule

    @property
    def num(self) -> int:
        return self.types.shape[0]

    def element(self, m: int) -> np.ndarray:
        """Points [n, 2] (m) of element m."""
        return self.points[self.offsets[m] : self.offsets[m + 1]]

    def of_type(self, *types: MapType) -> np.ndarray:
        """Indices [k] of the elements of the given types."""
        return np.flatnonzero(np.isin(self.types, np.asarray(types, np.int8)))

    def successors_of(self, m: int) -> np.ndarray:
        return self.successors[self.successor_offsets[m] : self.successor_offsets[m + 1]]


@dataclasses.dataclass(frozen=True)
class Route:
    """What the ego drives, in order (element indices into MapData)."""

    lanes: np.ndarray  # [R] int32, LANE / LANE_CONNECTOR elements
    roadblocks: np.ndarray  # [B] int32, ROADBLOCK / ROADBLOCK_CONNECTOR elements holding them


@dataclasses.dataclass(frozen=True)
class TrafficLights:
    """Per-step state of controlled lanes."""

    lanes: np.ndarray  # [K] int32, controlled LANE_CONNECTOR (or LANE) elements
    states: np.ndarray  # [T, K] int8, TrafficLight


@dataclasses.dataclass(frozen=True)
class Metadata:
    source: str  # "synthetic" | "av2-forecasting" | "av2-sensor" | "scenarionet:<dataset>" | ...
    scenario_id: str  # unique within a source
    log_id: str
    location: str
    source_file: str  # where it was read from (for error messages)
    origin_xy: tuple[float, float]  # world frame = source frame - origin_xy, metres (float64)
    scenario_type: str = ""  # the source's scenario tag (nuPlan's scenario_tag type), if any


@dataclasses.dataclass(frozen=True)
class Scenario:
    timestamps: np.ndarray  # [T] float32, s: k * DT
    agents: Agents
    map: MapData
    route: Route
    traffic_lights: TrafficLights
    metadata: Metadata

    @property
    def num_steps(self) -> int:
        return self.timestamps.shape[0]

    def ego_xy(self) -> np.ndarray:
        """[T, 2] float32 ego box-centre positions, m."""
        e = self.agents.ego
        return np.stack([self.agents.x[e], self.agents.y[e]], axis=-1)

    # ------------------------------------------------------------------ validation
    def validate(self, min_steps: int = MIN_STEPS) -> Scenario:
        """Checks every invariant above; raises ScenarioError naming file, record and field.

        Returns self so readers can end with `return Scenario(...).validate()`.
        """
        fail = _failer(self.metadata)
        T = self.timestamps.shape[0] if self.timestamps.ndim == 1 else -1
        _check_array(fail, "timestamps", self.timestamps, np.float32, (T,))
        if T < min_steps:
            fail(
                "timestamps",
                f"{T} steps ({max(T - 1, 0) * DT:.1f} s) is shorter than the {min_steps} steps "
                f"({(min_steps - 1) * DT:.1f} s) one sample window needs",
            )
        grid = np.arange(T, dtype=np.float64) * DT
        off = np.abs(self.timestamps.astype(np.float64) - grid)
        if off.size and off.max() > 1e-3:
            k = int(off.argmax())
            fail("timestamps", f"step {k} is at {self.timestamps[k]:.4f} s, not on the {DT} s grid")

        a = self.agents
        A = a.types.shape[0] if a.types.ndim == 1 else -1
        for name in ("x", "y", "yaw", "vx", "vy", "length", "width"):
            _check_array(fail, f"agents.{name}", getattr(a, name), np.float32, (A, T))
        _check_array(fail, "agents.valid", a.valid, np.bool_, (A, T))
        _check_array(fail, "agents.types", a.types, np.int8, (A,))
        if a.ids.shape != (A,) or a.ids.dtype.kind != "U":
            fail(
                "agents.ids", f"expected str array of shape {(A,)}, got {a.ids.dtype}{a.ids.shape}"
            )
        _check_enum(fail, "agents.types", a.types, AgentType)
        if not (0 <= a.ego < A):
            fail("agents.ego", f"no ego: index {a.ego} is outside the {A} agents")
        if not a.valid[a.ego].all():
            missing = np.flatnonzero(~a.valid[a.ego])
            fail(
                "agents.valid", f"the ego is missing at {missing.size} steps (first: {missing[0]})"
            )
        if a.types[a.ego] != AgentType.VEHICLE:
            fail("agents.types", f"the ego has type {AgentType(a.types[a.ego]).name}, not VEHICLE")
        for name in ("length", "width"):
            v = getattr(a, name)[a.valid]
            if v.size and v.min() <= 0:
                fail(f"agents.{name}", "box sizes must be positive where valid")

        m = self.map
        M = m.types.shape[0] if m.types.ndim == 1 else -1
        if M <= 0:
            fail("map", "the map is empty: no road elements")
        _check_array(fail, "map.types", m.types, np.int8, (M,))
        _check_enum(fail, "map.types", m.types, MapType)
        P = m.points.shape[0] if m.points.ndim == 2 else -1
        _check_array(fail, "map.points", m.points, np.float32, (P, 2))
        _check_array(fail, "map.offsets", m.offsets, np.int32, (M + 1,))
        if m.offsets[0] != 0 or m.offsets[-1] != P or np.any(np.diff(m.offsets) < 1):
            fail("map.offsets", "offsets must start at 0, end at the point count, and grow")
        if m.ids.shape != (M,) or m.ids.dtype.kind != "U":
            fail("map.ids", f"expected str array of shape {(M,)}, got {m.ids.dtype}{m.ids.shape}")
        _check_array(fail, "map.speed_limit", m.speed_limit, np.float32, (M,), finite=False)
        for name in (
            "left_boundary",
            "right_boundary",
            "parent",
            "left_neighbour",
            "right_neighbour",
        ):
            ref = getattr(m, name)
            _check_array(fail, f"map.{name}", ref, np.int32, (M,))
            _check_index(fail, f"map.{name}", ref, M, allow_missing=True)
        _check_array(fail, "map.successor_offsets", m.successor_offsets, np.int32, (M + 1,))
        S = m.successors.shape[0]
        _check_array(fail, "map.successors", m.successors, np.int32, (S,))
        if m.successor_offsets[0] != 0 or m.successor_offsets[-1] != S:
            fail("map.successor_offsets", "CSR offsets must start at 0 and end at len(successors)")
        _check_index(fail, "map.successors", m.successors, M)
        if m.drivable_rule not in set(DrivableRule):
            fail("map.drivable_rule", f"{m.drivable_rule} is not a DrivableRule")

        r = self.route
        _check_array(fail, "route.lanes", r.lanes, np.int32, (r.lanes.shape[0],))
        _check_index(fail, "route.lanes", r.lanes, M)
        if (
            r.lanes.size
            and not np.isin(m.types[r.lanes], [MapType.LANE, MapType.LANE_CONNECTOR]).all()
        ):
            fail("route.lanes", "route lanes must be LANE or LANE_CONNECTOR elements")
        _check_array(fail, "route.roadblocks", r.roadblocks, np.int32, (r.roadblocks.shape[0],))
        _check_index(fail, "route.roadblocks", r.roadblocks, M)

        tl = self.traffic_lights
        K = tl.lanes.shape[0]
        _check_array(fail, "traffic_lights.lanes", tl.lanes, np.int32, (K,))
        _check_index(fail, "traffic_lights.lanes", tl.lanes, M)
        _check_array(fail, "traffic_lights.states", tl.states, np.int8, (T, K))
        _check_enum(fail, "traffic_lights.states", tl.states, TrafficLight)
        return self

    # ------------------------------------------------------------------ serialization
    def to_bytes(self, extra: dict[str, np.ndarray] | None = None) -> bytes:
        """A compact, pickle-free byte string (numpy .npz, uncompressed) of this record, with
        optional derived arrays stored beside it under `extra.<name>` (see `split_bytes`)."""
        arrays = {"timestamps": self.timestamps}
        for k, v in (extra or {}).items():
            arrays[f"extra.{k}"] = v
        for group, obj in (
            ("agents", self.agents),
            ("map", self.map),
            ("route", self.route),
            ("traffic_lights", self.traffic_lights),
        ):
            for f in dataclasses.fields(obj):
                value = getattr(obj, f.name)
                if isinstance(value, np.ndarray):
                    arrays[f"{group}.{f.name}"] = value
        header = {
            "schema": SCHEMA_VERSION,
            "ego": int(self.agents.ego),
            "drivable_rule": int(self.map.drivable_rule),
            "metadata": dataclasses.asdict(self.metadata),
        }
        arrays["header"] = np.frombuffer(json.dumps(header).encode(), np.uint8)
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        return buf.getvalue()

    @classmethod
    def from_bytes(cls, data: bytes, where: str = "<bytes>") -> Scenario:
        """Inverse of `to_bytes` (never unpickles); `where` names the record in errors."""
        return cls.split_bytes(data, where)[0]

    @classmethod
    def split_bytes(
        cls, data: bytes, where: str = "<bytes>"
    ) -> tuple[Scenario, dict[str, np.ndarray]]:
        """(Scenario, the extra arrays stored with it) from `to_bytes` output."""
        for attempt in range(SPURIOUS_RETRIES + 1):
            try:
                with np.load(io.BytesIO(data), allow_pickle=False) as z:
                    arrays = {k: z[k] for k in z.files}
                header = json.loads(arrays.pop("header").tobytes())
                break
            except SystemError as e:
                # CPython < 3.11.8 / 3.12.1 (gh-106905): ast.literal_eval, which numpy uses to read
                # each array's header, can fail spuriously while other threads parse too (grain's
                # read threads do). Seen once in ~50k training windows; the same bytes decode on
                # a retry, so it is not the record's fault
                if _SPURIOUS_AST not in str(e) or attempt == SPURIOUS_RETRIES:
                    raise ScenarioError(where, "?", "<record>", f"undecodable record: {e}") from e
            except Exception as e:  # zipfile / json / numpy format errors all mean "not a record"
                raise ScenarioError(where, "?", "<record>", f"undecodable record: {e}") from e
        extra = {
            k.removeprefix("extra."): arrays.pop(k) for k in list(arrays) if k.startswith("extra.")
        }
        if header.get("schema") != SCHEMA_VERSION:
            raise ScenarioError(
                where, "?", "schema", f"schema {header.get('schema')} != {SCHEMA_VERSION}"
            )
        md = header["metadata"]
        md["origin_xy"] = tuple(md["origin_xy"])
        try:
            M = arrays["map.types"].shape[0] if "map.types" in arrays else 0
            added = {  # fields added after records were first written: their defaults
                "map.left_neighbour": np.full(M, -1, np.int32),
                "map.right_neighbour": np.full(M, -1, np.int32),
            }

            def group(name: str, klass: type, **extra: Any) -> Any:
                kw = {}
                for f in dataclasses.fields(klass):
                    if f.name not in extra:
                        key = f"{name}.{f.name}"
                        kw[f.name] = (
                            arrays[key] if key in arrays or key not in added else added[key]
                        )
                return klass(**kw, **extra)

            scenario = cls(
                timestamps=arrays["timestamps"],
                agents=group("agents", Agents, ego=header["ego"]),
                map=group("map", MapData, drivable_rule=header["drivable_rule"]),
                route=group("route", Route),
                traffic_lights=group("traffic_lights", TrafficLights),
                metadata=Metadata(**md),
            )
            return scenario, extra
        except KeyError as e:
            raise ScenarioError(where, md.get("scenario_id", "?"), str(e), "missing field") from e


# ---------------------------------------------------------------------- builders
def build_map(
    elements: list[tuple[MapType, str, np.ndarray]],
    *,
    speed_limit: dict[int, float] | None = None,
    left_boundary: dict[int, int] | None = None,
    right_boundary: dict[int, int] | None = None,
    parent: dict[int, int] | None = None,
    successors: dict[int, list[int]] | None = None,
    left_neighbour: dict[int, int] | None = None,
    right_neighbour: dict[int, int] | None = None,
    drivable_rule: DrivableRule = DrivableRule.UNION,
) -> MapData:
    """Packs (type, id, points [n, 2]) elements and per-element attributes (keyed by element index)."""
    M = len(elements)
    lengths = np.array([len(p) for _, _, p in elements], np.int64)
    offsets = np.zeros(M + 1, np.int32)
    np.cumsum(lengths, out=offsets[1:])
    points = (
        np.concatenate([np.asarray(p, np.float32).reshape(-1, 2) for _, _, p in elements])
        if M
        else np.zeros((0, 2), np.float32)
    )

    def column(d: dict | None, fill: float, dtype: type) -> np.ndarray:
        out = np.full(M, fill, dtype)
        for k, v in (d or {}).items():
            out[k] = v
        return out

    succ = successors or {}
    succ_lists = [list(succ.get(m, [])) for m in range(M)]
    succ_offsets = np.zeros(M + 1, np.int32)
    np.cumsum([len(s) for s in succ_lists], out=succ_offsets[1:])
    return MapData(
        points=points,
        offsets=offsets,
        types=np.array([t for t, _, _ in elements], np.int8),
        ids=np.array([i for _, i, _ in elements], dtype=str) if M else np.zeros(0, "U1"),
        speed_limit=column(speed_limit, np.nan, np.float32),
        left_boundary=column(left_boundary, -1, np.int32),
        right_boundary=column(right_boundary, -1, np.int32),
        parent=column(parent, -1, np.int32),
        left_neighbour=column(left_neighbour, -1, np.int32),
        right_neighbour=column(right_neighbour, -1, np.int32),
        successor_offsets=succ_offsets,
        successors=np.array([s for ss in succ_lists for s in ss], np.int32),
        drivable_rule=int(drivable_rule),
    )


def no_traffic_lights(num_steps: int) -> TrafficLights:
    return TrafficLights(lanes=np.zeros(0, np.int32), states=np.zeros((num_steps, 0), np.int8))


def wrap_angle(a):
    """Angles wrapped to [-pi, pi), radians (numpy or jax arrays, or floats)."""
    return (a + np.pi) % (2 * np.pi) - np.pi


# ---------------------------------------------------------------------- checks
def _failer(md: Metadata):
    def fail(field: str, problem: str):
        raise ScenarioError(md.source_file, md.scenario_id, field, problem)

    return fail


def _check_array(fail, field, arr, dtype, shape, finite=True):
    if not isinstance(arr, np.ndarray):
        fail(field, f"expected a numpy array, got {type(arr).__name__}")
    if arr.dtype != dtype:
        fail(field, f"dtype {arr.dtype}, expected {np.dtype(dtype)}")
    if arr.shape != tuple(shape) or -1 in shape:
        fail(field, f"shape {arr.shape}, expected {tuple(shape)}")
    if finite and arr.dtype.kind == "f" and not np.isfinite(arr).all():
        bad = np.argwhere(~np.isfinite(arr))[0]
        fail(field, f"non-finite value {arr[tuple(bad)]} at index {tuple(int(i) for i in bad)}")


def _check_enum(fail, field, arr, enum_type):
    allowed = np.array([int(e) for e in enum_type])
    bad = ~np.isin(arr, allowed)
    if bad.any():
        value = arr[bad].flat[0]
        fail(
            field, f"value {value} is not a {enum_type.__name__} ({allowed.min()}..{allowed.max()})"
        )


def _check_index(fail, field, arr, n, allow_missing=False):
    lo = -1 if allow_missing else 0
    bad = (arr < lo) | (arr >= n)
    if bad.any():
        fail(field, f"index {arr[bad][0]} is out of range for {n} elements")
