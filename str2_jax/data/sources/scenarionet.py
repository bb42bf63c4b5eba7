"""ScenarioNet / MetaDrive `ScenarioDescription` pickles (nuScenes; through ScenarioNet's converters
also nuPlan, Waymo, Argoverse 2).

Files are loaded with `safe_load`, a restricted unpickler that rebuilds only plain containers and
numpy arrays; any other class in the pickle is refused before anything is constructed, so a hostile
file cannot run code.

Mapping to the Scenario record:
- tracks: `state.position[:, :2]`, `heading`, `velocity`, `length`, `width`, `valid`; the ego is
  `metadata.sdc_id`. Types come from the raw category in `metadata.type` where it is a nuScenes one
  (`NUSCENES_TYPES`), else from the track `type` (`TRACK_TYPES`). Quirk fixed: nuScenes ego boxes
  have length and width swapped (1.73 x 4.08 m); they are swapped back.
- map: `LANE_*` centerlines: a lane with an outline `polygon` is a LANE (its outline a ROADBLOCK);
  one without is a LANE_CONNECTOR (its roadblock connector: the centerline buffered by 1.75 m);
  `exit_lanes` become successors where present; `speed_limit_kmh` -> m/s. `ROAD_LINE_*` and
  `ROAD_EDGE_*` are BOUNDARIES, except nuScenes' `boundary_*` rings, which outline the drivable
  area (DRIVABLE_AREA, EVEN_ODD rule). CROSSWALK, SPEED_BUMP and STOP_SIGN keep their types; other
  feature types (e.g. DRIVEWAY) are not used.
- traffic lights: `dynamic_map_states` lane states -> green / red / yellow / unknown per step.
- route: these files record none; it is derived by matching the ego's path to the non-bike lanes
  (`geometry.derive_route`).
"""

from __future__ import annotations

import collections
import io
import pickle
import pickletools
from pathlib import Path
from typing import Any

import numpy as np

from str2_jax.data import geometry
from str2_jax.data.scenario import (
    DT,
    Agents,
    AgentType,
    DrivableRule,
    MapType,
    Metadata,
    Route,
    Scenario,
    ScenarioError,
    TrafficLight,
    TrafficLights,
    build_map,
    no_traffic_lights,
    wrap_angle,
)

INDEX_FILES = {"dataset_summary.pkl", "dataset_mapping.pkl"}

TRACK_TYPES = {
    "VEHICLE": AgentType.VEHICLE,
    "PEDESTRIAN": AgentType.PEDESTRIAN,
    "CYCLIST": AgentType.BICYCLE,
    "TRAFFIC_CONE": AgentType.CONE,
    "TRAFFIC_BARRIER": AgentType.BARRIER,
    "TRAFFIC_OBJECT": AgentType.GENERIC_STATIC,
    "OTHER": AgentType.GENERIC_STATIC,
    "UNSET": AgentType.GENERIC_STATIC,
}
NUSCENES_TYPES = {  # raw nuScenes category prefixes, longest match first
    "vehicle.bicycle": AgentType.BICYCLE,
    "vehicle.motorcycle": AgentType.BICYCLE,
    "vehicle": AgentType.VEHICLE,
    "human": AgentType.PEDESTRIAN,
    "animal": AgentType.PEDESTRIAN,
    "movable_object.trafficcone": AgentType.CONE,
    "movable_object.barrier": AgentType.BARRIER,
    "movable_object": AgentType.GENERIC_STATIC,
    "static_object": AgentType.GENERIC_STATIC,
}
LIGHT_STATES = {
    "GREEN": TrafficLight.GREEN,
    "GO": TrafficLight.GREEN,
    "RED": TrafficLight.RED,
    "STOP": TrafficLight.RED,
    "YELLOW": TrafficLight.YELLOW,
    "CAUTION": TrafficLight.YELLOW,
}
CONNECTOR_HALF_WIDTH = 1.75  # m, for lanes without an outline

# ---------------------------------------------------------------------- safe loading
_ALLOWED = {
    ("numpy.core.multiarray", "_reconstruct"): ("numpy._core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "_reconstruct"): ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"): ("numpy._core.multiarray", "scalar"),
    ("numpy._core.multiarray", "scalar"): ("numpy._core.multiarray", "scalar"),
    # protocol 5 (pickle.HIGHEST_PROTOCOL) writes arrays through frombuffer + reshape
    ("numpy.core.numeric", "_frombuffer"): ("numpy._core.numeric", "_frombuffer"),
    ("numpy._core.numeric", "_frombuffer"): ("numpy._core.numeric", "_frombuffer"),
    ("numpy", "ndarray"): ("numpy", "ndarray"),
    ("numpy", "dtype"): ("numpy", "dtype"),
    ("collections", "defaultdict"): ("collections", "defaultdict"),
    ("collections", "OrderedDict"): ("collections", "OrderedDict"),
    ("builtins", "set"): ("builtins", "set"),
    ("builtins", "frozenset"): ("builtins", "frozenset"),
    ("builtins", "list"): ("builtins", "list"),
    ("builtins", "dict"): ("builtins", "dict"),
}


class _RestrictedUnpickler(pickle.Unpickler):
    def __init__(self, file, where: str):
        super().__init__(file)
        self.where = where

    def find_class(self, module: str, name: str) -> Any:
        target = _ALLOWED.get((module, name))
        if target is None:
            raise ScenarioError(
                self.where,
                Path(self.where).stem,
                "<pickle>",
                f"refused to load class {module}.{name}: only plain containers and numpy arrays "
                "are allowed in scenario pickles",
            )
        mod, attr = target
        if mod == "collections":
            return getattr(collections, attr)
        if mod == "builtins":
            return {"set": set, "frozenset": frozenset, "list": list, "dict": dict}[attr]
        import numpy._core.multiarray as multiarray
        import numpy._core.numeric as numeric

        known = {
            "_reconstruct": multiarray._reconstruct,
            "scalar": multiarray.scalar,
            "_frombuffer": numeric._frombuffer,
        }
        return known.get(attr, getattr(np, attr, None))


_MEMO_STORES = {"MEMOIZE", "PUT", "BINPUT", "LONG_BINPUT"}


def _check_opcodes(data: bytes, where: str) -> None:
    """Walks the pickle's opcodes before anything is built: unknown opcodes are refused, and so
    are memo slots beyond the objects stored so far. pickle writes them in sequence; a damaged
    `LONG_BINPUT 1149583431` would make the C unpickler allocate a 9 GB memo table (found by
    the fuzzer as a hang)."""
    stored = 0
    for op, arg, pos in pickletools.genops(data):
        if op.name in _MEMO_STORES:
            if op.name != "MEMOIZE" and arg > stored:
                raise ScenarioError(
                    where,
                    Path(where).stem,
                    "<pickle>",
                    f"damaged pickle: memo slot {arg} at byte {pos}, after {stored} objects",
                )
            stored += 1


def safe_load(file: str | Path) -> Any:
    """Unpickles `file` allowing only dict/list/set containers and numpy arrays/scalars/dtypes."""
    try:
        data = Path(file).read_bytes()
        _check_opcodes(data, str(file))
        return _RestrictedUnpickler(io.BytesIO(data), str(file)).load()
    except ScenarioError:
        raise
    except Exception as e:  # truncated or corrupt pickles raise many types
        raise ScenarioError(
            str(file), Path(file).stem, "<pickle>", f"unreadable pickle: {e}"
        ) from e


# ---------------------------------------------------------------------- discovery
def find_inputs(root: str | Path) -> list[Path]:
    """Every scenario pickle below `root` (ScenarioNet's index files excluded), sorted."""
    return sorted(p for p in Path(root).rglob("*.pkl") if p.name not in INDEX_FILES)


# ---------------------------------------------------------------------- reader
# what a malformed (but safely unpickled) structure raises deep in the reader
MALFORMED = (KeyError, TypeError, AttributeError, ValueError, IndexError)


def read(file: str | Path) -> Scenario:
    """One Scenario from a ScenarioNet pickle; any malformed input is a ScenarioError naming it."""
    file = Path(file)
    try:
        return _read(file)
    except ScenarioError:
        raise
    except MALFORMED as e:
        raise ScenarioError(
            str(file), file.stem, "<structure>", f"malformed scenario: {type(e).__name__}: {e}"
        ) from e


def _read(file: Path) -> Scenario:
    sd = safe_load(file)
    record = str(sd.get("id", file.stem)) if isinstance(sd, dict) else file.stem

    def fail(field: str, problem: str):
        raise ScenarioError(str(file), record, field, problem)

    def get(d: Any, key: str, where: str) -> Any:
        if not isinstance(d, dict) or key not in d:
            fail(f"{where}.{key}" if where else key, "missing key")
        return d[key]

    meta = get(sd, "metadata", "")
    T = int(get(sd, "length", ""))
    dataset = str(meta.get("dataset", "unknown"))
    rate = float(meta.get("sample_rate", DT))
    if abs(rate - DT) > 1e-6:
        fail("metadata.sample_rate", f"{rate} s; only {DT} s logs are supported")
    ts = np.asarray(meta.get("ts", np.arange(T) * DT), np.float64)
    if ts.shape != (T,):
        fail("metadata.ts", f"shape {ts.shape}, expected ({T},)")
    sdc = str(get(meta, "sdc_id", "metadata"))
    tracks = get(sd, "tracks", "")
    if sdc not in tracks:
        fail("metadata.sdc_id", f"no ego: track {sdc!r} is not in tracks")

    ids = [sdc] + sorted(k for k in tracks if k != sdc)  # ego first, then a stable order
    A = len(ids)
    arrays = {
        n: np.zeros((A, T), np.float64) for n in ("x", "y", "yaw", "vx", "vy", "length", "width")
    }
    valid = np.zeros((A, T), bool)
    types = np.zeros(A, np.int8)
    for i, tid in enumerate(ids):
        where = f"tracks[{tid}].state"
        state = get(get(tracks, tid, "tracks"), "state", f"tracks[{tid}]")
        pos = _array(state, "position", (T, None), where, fail)
        arrays["x"][i], arrays["y"][i] = pos[:, 0], pos[:, 1]
        arrays["yaw"][i] = _array(state, "heading", (T,), where, fail).reshape(T)
        vel = _array(state, "velocity", (T, 2), where, fail)
        arrays["vx"][i], arrays["vy"][i] = vel[:, 0], vel[:, 1]
        arrays["length"][i] = _array(state, "length", (T,), where, fail).reshape(T)
        arrays["width"][i] = _array(state, "width", (T,), where, fail).reshape(T)
        valid[i] = _array(state, "valid", (T,), where, fail).reshape(T) > 0
        types[i] = _agent_type(tracks[tid], tid, fail)
        for n in arrays:
            bad = valid[i] & ~np.isfinite(arrays[n][i])
            if bad.any():
                fail(f"{where}.{n}", f"non-finite value at step {int(np.flatnonzero(bad)[0])}")
    if dataset == "nuscenes":  # ScenarioNet's nuScenes converter swaps the ego's length and width
        ego_l, ego_w = arrays["length"][0].copy(), arrays["width"][0].copy()
        swap = ego_l < ego_w
        arrays["length"][0] = np.where(swap, ego_w, ego_l)
        arrays["width"][0] = np.where(swap, ego_l, ego_w)

    origin = (float(arrays["x"][0, 0]), float(arrays["y"][0, 0]))
    arrays["x"] -= origin[0]
    arrays["y"] -= origin[1]
    arrays["yaw"] = wrap_angle(arrays["yaw"])
    agents = Agents(
        **{n: np.where(valid, v, 0).astype(np.float32) for n, v in arrays.items()},
        valid=valid,
        types=types,
        ids=np.array(ids, str),
        ego=0,
    )

    map_data, candidates, lane_index = _read_map(get(sd, "map_features", ""), origin, dataset, fail)
    lights = _read_lights(sd.get("dynamic_map_states", {}) or {}, lane_index, T, fail)
    xy = np.stack([agents.x[0], agents.y[0]], -1)
    lanes, roadblocks = geometry.derive_route(map_data, xy, agents.yaw[0], candidates)
    step_grid = np.round(ts / DT)
    if np.abs(ts - step_grid * DT).max(initial=0) > 1e-3 or np.any(step_grid != np.arange(T)):
        fail("metadata.ts", "timestamps are not k * 0.1 s")
    return Scenario(
        timestamps=(np.arange(T) * DT).astype(np.float32),
        agents=agents,
        map=map_data,
        route=Route(lanes=lanes, roadblocks=roadblocks),
        traffic_lights=lights,
        metadata=Metadata(
            source=f"scenarionet:{dataset}",
            scenario_id=record,
            log_id=str(meta.get("scenario_token", record)),
            location=str(meta.get("map", "")),
            source_file=str(file),
            origin_xy=origin,
        ),
    ).validate()


def _array(state: dict, key: str, shape: tuple, where: str, fail) -> np.ndarray:
    if key not in state:
        fail(f"{where}.{key}", "missing key")
    a = np.asarray(state[key], np.float64)
    if a.ndim == len(shape) + 1 and a.shape[-1] == 1:
        a = a[..., 0]
    if a.ndim != len(shape) or any(s is not None and a.shape[k] != s for k, s in enumerate(shape)):
        fail(f"{where}.{key}", f"shape {a.shape}, expected {shape}")
    return a


def _agent_type(track: dict, tid: str, fail) -> int:
    raw = str((track.get("metadata") or {}).get("type", ""))
    for prefix, t in NUSCENES_TYPES.items():
        if raw == prefix or raw.startswith(prefix + "."):
            return int(t)
    kind = str(track.get("type", ""))
    if kind not in TRACK_TYPES:
        fail(f"tracks[{tid}].type", f"unknown type {kind!r} (raw category {raw!r})")
    return int(TRACK_TYPES[kind])


def _read_map(features: dict, origin, dataset: str, fail):
    o = np.asarray(origin, np.float64)
    elements, parent, speed, succ_ids = [], {}, {}, {}
    lane_index: dict[str, int] = {}
    candidates = []
    even_odd = False

    def pts(a, where, min_points):
        p = np.asarray(a, np.float64)
        if p.ndim != 2 or p.shape[1] < 2:
            fail(where, f"expected points [n, 2 or 3], got shape {p.shape}")
        p = p[:, :2] - o
        if not np.isfinite(p).all():
            fail(where, "non-finite coordinates")
        return p if len(p) >= min_points else None

    for fid in sorted(features, key=str):
        f = features[fid]
        kind = str(f.get("type", ""))
        where = f"map_features[{fid}]"
        if kind.startswith("LANE_"):
            if "polyline" not in f:
                fail(f"{where}.polyline", "missing key")
            center = pts(f["polyline"], f"{where}.polyline", 2)
            if center is None:
                continue
            m = len(elements)
            lane_index[str(fid)] = m
            outline = pts(f["polygon"], f"{where}.polygon", 3) if "polygon" in f else None
            elements.append(
                (MapType.LANE if outline is not None else MapType.LANE_CONNECTOR, str(fid), center)
            )
            if outline is None:
                outline = geometry.buffer_polyline(center, CONNECTOR_HALF_WIDTH)
                rb_type = MapType.ROADBLOCK_CONNECTOR
            else:
                rb_type = MapType.ROADBLOCK
            parent[m] = len(elements)
            elements.append((rb_type, f"{fid}:area", outline))
            limit = f.get("speed_limit_kmh", f.get("speed_limit_mph"))
            if limit is not None and np.isfinite(float(limit)):
                speed[m] = float(limit) / (3.6 if "speed_limit_kmh" in f else 2.2369363)
            succ_ids[m] = [str(s) for s in f.get("exit_lanes", [])]
            if kind != "LANE_BIKE_LANE":
                candidates.append(m)
        elif kind.startswith(("ROAD_LINE_", "ROAD_EDGE_")):
            if "polyline" not in f:
                fail(f"{where}.polyline", "missing key")
            is_ring = dataset == "nuscenes" and str(fid).startswith("boundary_")
            line = pts(f["polyline"], f"{where}.polyline", 3 if is_ring else 2)
            if line is None:
                continue
            elements.append(
                (MapType.DRIVABLE_AREA if is_ring else MapType.BOUNDARIES, str(fid), line)
            )
            even_odd |= is_ring
        elif kind in ("CROSSWALK", "SPEED_BUMP"):
            if "polygon" not in f:
                fail(f"{where}.polygon", "missing key")
            ring = pts(f["polygon"], f"{where}.polygon", 3)
            if ring is not None:
                elements.append((MapType[kind], str(fid), ring))
        elif kind == "STOP_SIGN":
            if "position" not in f:
                fail(f"{where}.position", "missing key")
            p = pts(np.asarray(f["position"], np.float64).reshape(1, -1), f"{where}.position", 1)
            elements.append((MapType.STOP_SIGN, str(fid), p))
    successors = {m: [lane_index[s] for s in ss if s in lane_index] for m, ss in succ_ids.items()}
    map_data = build_map(
        elements,
        speed_limit=speed,
        parent=parent,
        successors=successors,
        drivable_rule=DrivableRule.EVEN_ODD if even_odd else DrivableRule.UNION,
    )
    return map_data, np.array(candidates, np.int64), lane_index


def _read_lights(states: dict, lane_index: dict, T: int, fail) -> TrafficLights:
    lanes, columns = [], []
    for sid in sorted(states, key=str):
        s = states[sid]
        lane = str(s.get("lane", (s.get("metadata") or {}).get("lane", "")))
        if lane not in lane_index:
            continue
        raw = (s.get("state") or {}).get("object_state")
        if raw is None or len(raw) != T:
            fail(f"dynamic_map_states[{sid}].state.object_state", f"expected {T} states")
        col = np.full(T, TrafficLight.UNKNOWN, np.int8)
        for k, name in enumerate(raw):
            text = str(name).upper()
            for key, value in LIGHT_STATES.items():
                if key in text:
                    col[k] = value
                    break
        lanes.append(lane_index[lane])
        columns.append(col)
    if not lanes:
        return no_traffic_lights(T)
    return TrafficLights(lanes=np.array(lanes, np.int32), states=np.stack(columns, axis=1))
