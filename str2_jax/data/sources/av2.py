"""Argoverse 2 readers: motion-forecasting scenarios and sensor-dataset logs.

Forecasting scenario directory: `scenario_<id>.parquet` (one row per track per step, city frame) and
`log_map_archive_<id>.json`. There are no box sizes in forecasting data; `FORECASTING_BOX` gives the
documented per-type defaults (length, width in m).

Sensor log directory: `annotations.feather` or `annotations_with_ego.feather` (cuboids in the ego
frame at each lidar sweep), `city_SE3_egovehicle.feather` (ego poses, ~200 Hz) and
`map/log_map_archive_*.json`. Boxes are moved to the city frame with the ego pose at their sweep,
then every track is interpolated linearly (yaw unwrapped) onto the exact 0.1 s grid starting at the
first sweep; a track is valid at a grid step when sweeps of it lie within 0.15 s on both sides. The
ego box is placed `EGO_REAR_AXLE_TO_CENTRE` ahead of the pose (AV2 poses are at the rear axle).

Map: lane centerlines (LANE, or LANE_CONNECTOR when `is_intersection`), built as the mid-line of the
two boundaries when the archive has no centerline; both boundaries (BOUNDARIES); roadblocks derived
by grouping lanes with their same-direction left/right neighbours (ROADBLOCK, or ROADBLOCK_CONNECTOR
inside intersections), the polygon running along the leftmost lane's left boundary and back along the
rightmost lane's right boundary; crosswalks (edge1 + reversed edge2); drivable areas (UNION).
AV2 has no route: it is derived by matching the ego's path to the vehicle and bus lanes
(`geometry.derive_route`). No speed limits and no traffic-light states exist in AV2.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.feather as feather
import pyarrow.parquet as pq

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
    build_map,
    no_traffic_lights,
)

FORECASTING_TYPES = {
    "vehicle": AgentType.VEHICLE,
    "bus": AgentType.VEHICLE,
    "pedestrian": AgentType.PEDESTRIAN,
    "motorcyclist": AgentType.BICYCLE,
    "cyclist": AgentType.BICYCLE,
    "riderless_bicycle": AgentType.BICYCLE,
    "static": AgentType.GENERIC_STATIC,
    "background": AgentType.GENERIC_STATIC,
    "construction": AgentType.CONSTRUCTION_ZONE,
    "unknown": AgentType.GENERIC_STATIC,
}
#: (length, width) in m for forecasting tracks, which carry no sizes.
FORECASTING_BOX = {
    "vehicle": (4.5, 2.0),
    "bus": (12.0, 2.6),
    "pedestrian": (0.7, 0.7),
    "motorcyclist": (2.2, 0.8),
    "cyclist": (1.9, 0.7),
    "riderless_bicycle": (1.8, 0.6),
    "static": (1.0, 1.0),
    "background": (1.0, 1.0),
    "construction": (1.0, 1.0),
    "unknown": (1.0, 1.0),
}
AV_BOX = (4.877, 2.0)  # the AV2 recording vehicle (EGO_VEHICLE rows of the sensor dataset)
EGO_REAR_AXLE_TO_CENTRE = 1.42  # m, pose origin (rear axle) to box centre, along the heading

SENSOR_TYPES = {
    **dict.fromkeys(
        [
            "REGULAR_VEHICLE",
            "LARGE_VEHICLE",
            "BUS",
            "BOX_TRUCK",
            "TRUCK",
            "VEHICULAR_TRAILER",
            "TRUCK_CAB",
            "SCHOOL_BUS",
            "ARTICULATED_BUS",
            "MESSAGE_BOARD_TRAILER",
            "RAILED_VEHICLE",
        ],
        AgentType.VEHICLE,
    ),
    **dict.fromkeys(
        ["PEDESTRIAN", "STROLLER", "WHEELCHAIR", "OFFICIAL_SIGNALER", "DOG", "ANIMAL"],
        AgentType.PEDESTRIAN,
    ),
    **dict.fromkeys(
        ["BICYCLE", "BICYCLIST", "MOTORCYCLE", "MOTORCYCLIST", "WHEELED_DEVICE", "WHEELED_RIDER"],
        AgentType.BICYCLE,
    ),
    "CONSTRUCTION_CONE": AgentType.CONE,
    "CONSTRUCTION_BARREL": AgentType.BARRIER,
    "BOLLARD": AgentType.BARRIER,
    **dict.fromkeys(
        ["SIGN", "STOP_SIGN", "MOBILE_PEDESTRIAN_CROSSING_SIGN", "TRAFFIC_LIGHT_TRAILER"],
        AgentType.GENERIC_STATIC,
    ),
}
ROUTE_LANE_TYPES = ("VEHICLE", "BUS")


# ---------------------------------------------------------------------- discovery
# what malformed input (a JSON value of the wrong type, a damaged table) raises deep in a reader
MALFORMED = (KeyError, TypeError, AttributeError, ValueError, IndexError, pa.ArrowException)


def find_inputs(root: str | Path) -> list[Path]:
    """Every forecasting-scenario or sensor-log directory below `root`, sorted."""
    root = Path(root)
    dirs = {p.parent for p in root.rglob("scenario_*.parquet")}
    dirs |= {p.parent for p in root.rglob("city_SE3_egovehicle.feather")}
    return sorted(dirs)


def read(path: str | Path) -> Scenario:
    """One Scenario from a forecasting-scenario or sensor-log directory; any malformed input is a
    ScenarioError naming the file (or the directory, when the damage is not tied to one file)."""
    path = Path(path)
    if list(path.glob("scenario_*.parquet")):
        reader = read_forecasting
    elif (path / "city_SE3_egovehicle.feather").exists():
        reader = read_sensor_log
    else:
        raise ScenarioError(
            str(path), path.name, "<directory>", "neither an AV2 scenario nor a sensor log"
        )
    try:
        return reader(path)
    except ScenarioError:
        raise
    except MALFORMED as e:
        raise ScenarioError(
            str(path), path.name, "<data>", f"malformed input: {type(e).__name__}: {e}"
        ) from e


# ---------------------------------------------------------------------- forecasting
def read_forecasting(directory: str | Path) -> Scenario:
    directory = Path(directory)
    parquets = sorted(directory.glob("scenario_*.parquet"))
    if len(parquets) != 1:
        raise ScenarioError(
            str(directory), directory.name, "<files>", "expected one scenario_*.parquet"
        )
    file = parquets[0]
    record = file.stem.removeprefix("scenario_")
    try:
        table = pq.read_table(file)
        table.validate(full=True)  # as _read_feather: damaged buffers must not reach numpy
    except (pa.ArrowException, OSError) as e:
        raise ScenarioError(str(file), record, "<parquet>", f"unreadable parquet: {e}") from e
    cols = _columns(
        table,
        file,
        record,
        ["track_id", "object_type", "timestep", "position_x", "position_y", "heading"]
        + ["velocity_x", "velocity_y", "num_timestamps", "city", "scenario_id"],
    )
    T = int(cols["num_timestamps"][0])
    track_ids, inverse = np.unique(cols["track_id"], return_inverse=True)
    if "AV" not in set(track_ids.tolist()):
        raise ScenarioError(str(file), record, "track_id", "no ego: no track 'AV'")
    ego = int(np.flatnonzero(track_ids == "AV")[0])
    step = cols["timestep"].astype(np.int64)
    if step.min() < 0 or step.max() >= T:
        raise ScenarioError(str(file), record, "timestep", f"steps outside 0..{T - 1}")

    A = len(track_ids)
    object_type = np.empty(A, object)
    object_type[inverse] = cols["object_type"]
    unknown = sorted({str(t) for t in object_type if t not in FORECASTING_TYPES})
    if unknown:
        raise ScenarioError(str(file), record, "object_type", f"unknown types {unknown}")

    origin = (
        float(cols["position_x"][inverse == ego][0]),
        float(cols["position_y"][inverse == ego][0]),
    )
    grid = {}
    for name, src, shift in (
        ("x", "position_x", origin[0]),
        ("y", "position_y", origin[1]),
        ("yaw", "heading", 0.0),
        ("vx", "velocity_x", 0.0),
        ("vy", "velocity_y", 0.0),
    ):
        g = np.zeros((A, T), np.float32)
        g[inverse, step] = (cols[src] - shift).astype(np.float32)
        grid[name] = g
    valid = np.zeros((A, T), bool)
    valid[inverse, step] = True
    box = np.array([AV_BOX if i == ego else FORECASTING_BOX[t] for i, t in enumerate(object_type)])
    types = np.array([FORECASTING_TYPES[t] for t in object_type], np.int8)
    agents = Agents(
        **grid,
        length=np.where(valid, box[:, :1], 0).astype(np.float32),
        width=np.where(valid, box[:, 1:], 0).astype(np.float32),
        valid=valid,
        types=types,
        ids=track_ids.astype(str),
        ego=ego,
    )
    maps = sorted(directory.glob("log_map_archive_*.json"))
    if not maps:
        raise ScenarioError(str(directory), record, "<files>", "no log_map_archive_*.json")
    md = Metadata(
        source="av2-forecasting",
        scenario_id=str(cols["scenario_id"][0]),
        log_id=str(cols["scenario_id"][0]),
        location=str(cols["city"][0]),
        source_file=str(file),
        origin_xy=origin,
    )
    return _assemble(agents, maps[0], record, md, T)


# ---------------------------------------------------------------------- sensor logs
def read_sensor_log(directory: str | Path) -> Scenario:
    directory = Path(directory)
    record = directory.name
    ann_files = [
        f
        for f in (directory / "annotations.feather", directory / "annotations_with_ego.feather")
        if f.exists()
    ]
    if not ann_files:
        raise ScenarioError(str(directory), record, "<files>", "no annotations*.feather")
    ann_file, pose_file = ann_files[0], directory / "city_SE3_egovehicle.feather"
    ann = _columns(
        _read_feather(ann_file, record),
        ann_file,
        record,
        ["timestamp_ns", "track_uuid", "category", "length_m", "width_m"]
        + ["qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m"],
    )
    pose = _columns(
        _read_feather(pose_file, record),
        pose_file,
        record,
        ["timestamp_ns", "qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m"],
    )
    keep = ann["category"] != "EGO_VEHICLE"  # the ego comes from the poses
    ann = {k: v[keep] for k, v in ann.items()}
    unknown = sorted(set(np.unique(ann["category"]).tolist()) - set(SENSOR_TYPES))
    if unknown:
        raise ScenarioError(str(ann_file), record, "category", f"unknown categories {unknown}")

    order = np.argsort(pose["timestamp_ns"], kind="stable")
    pose = {k: v[order] for k, v in pose.items()}
    pose_t = pose["timestamp_ns"]
    sweeps = np.unique(ann["timestamp_ns"])
    if len(sweeps) < 2:
        raise ScenarioError(str(ann_file), record, "timestamp_ns", "fewer than two sweeps")
    if sweeps[0] < pose_t[0] or sweeps[-1] > pose_t[-1]:
        raise ScenarioError(str(pose_file), record, "timestamp_ns", "poses do not cover the sweeps")

    # Boxes to the city frame with the ego pose at each box's sweep (every sweep has a pose row).
    k = np.clip(np.searchsorted(pose_t, ann["timestamp_ns"]), 0, len(pose_t) - 1)
    if np.any(pose_t[k] != ann["timestamp_ns"]):
        raise ScenarioError(str(pose_file), record, "timestamp_ns", "a sweep has no exact ego pose")
    rot = geometry.rotation_from_quaternion(
        pose["qw"][k], pose["qx"][k], pose["qy"][k], pose["qz"][k]
    )
    p_ego = np.stack([ann["tx_m"], ann["ty_m"], ann["tz_m"]], -1)
    p_city = np.einsum("nij,nj->ni", rot, p_ego)[:, :2] + np.stack(
        [pose["tx_m"][k], pose["ty_m"][k]], -1
    )
    yaw_city = geometry.yaw_from_quaternion(
        pose["qw"][k], pose["qx"][k], pose["qy"][k], pose["qz"][k]
    ) + geometry.yaw_from_quaternion(ann["qw"], ann["qx"], ann["qy"], ann["qz"])

    t0 = int(sweeps[0])
    T = int(np.floor((sweeps[-1] - t0) / 1e9 / DT + 1e-6)) + 1
    grid_ns = t0 + np.round(np.arange(T) * DT * 1e9).astype(np.int64)
    tracks, inverse = np.unique(ann["track_uuid"], return_inverse=True)
    A = len(tracks) + 1
    ego = len(tracks)
    out = {n: np.zeros((A, T), np.float64) for n in ("x", "y", "yaw", "length", "width")}
    valid = np.zeros((A, T), bool)
    types = np.zeros(A, np.int8)
    for i in range(len(tracks)):
        rows = np.flatnonzero(inverse == i)
        rows = rows[np.argsort(ann["timestamp_ns"][rows], kind="stable")]
        t = (ann["timestamp_ns"][rows] - t0) / 1e9
        g = (grid_ns - t0) / 1e9
        j = np.searchsorted(t, g)
        near = (j > 0) & (j < len(t))
        lo, hi = np.clip(j - 1, 0, len(t) - 1), np.clip(j, 0, len(t) - 1)
        exact = np.isclose(t[hi], g, atol=1e-6) | np.isclose(t[lo], g, atol=1e-6)
        ok = (near & (g - t[lo] <= 0.15) & (t[hi] - g <= 0.15)) | exact
        valid[i] = ok
        out["x"][i] = np.interp(g, t, p_city[rows, 0])
        out["y"][i] = np.interp(g, t, p_city[rows, 1])
        out["yaw"][i] = np.interp(g, t, np.unwrap(yaw_city[rows]))
        out["length"][i] = np.interp(g, t, ann["length_m"][rows])
        out["width"][i] = np.interp(g, t, ann["width_m"][rows])
        types[i] = SENSOR_TYPES[str(ann["category"][rows[0]])]

    # The ego from its ~200 Hz poses.
    g = (grid_ns - t0) / 1e9
    tp = (pose_t - t0) / 1e9
    ego_yaw = np.interp(
        g,
        tp,
        np.unwrap(geometry.yaw_from_quaternion(pose["qw"], pose["qx"], pose["qy"], pose["qz"])),
    )
    out["x"][ego] = np.interp(g, tp, pose["tx_m"]) + EGO_REAR_AXLE_TO_CENTRE * np.cos(ego_yaw)
    out["y"][ego] = np.interp(g, tp, pose["ty_m"]) + EGO_REAR_AXLE_TO_CENTRE * np.sin(ego_yaw)
    out["yaw"][ego] = ego_yaw
    out["length"][ego], out["width"][ego] = AV_BOX
    valid[ego] = True
    types[ego] = AgentType.VEHICLE

    origin = (float(out["x"][ego, 0]), float(out["y"][ego, 0]))
    out["x"] -= origin[0]
    out["y"] -= origin[1]
    out["yaw"] = (out["yaw"] + np.pi) % (2 * np.pi) - np.pi
    vx = geometry.finite_difference(out["x"], valid)
    vy = geometry.finite_difference(out["y"], valid)
    f32 = {
        n: np.where(valid, v, 0).astype(np.float32) for n, v in {**out, "vx": vx, "vy": vy}.items()
    }
    agents = Agents(
        **f32, valid=valid, types=types, ids=np.array([*tracks.tolist(), "ego"], str), ego=ego
    )
    maps = sorted((directory / "map").glob("log_map_archive_*.json"))
    if not maps:
        raise ScenarioError(str(directory), record, "<files>", "no map/log_map_archive_*.json")
    city = maps[0].stem.split("____")[-1].split("_")[0] if "____" in maps[0].stem else ""
    md = Metadata(
        source="av2-sensor",
        scenario_id=record,
        log_id=record,
        location=city,
        source_file=str(ann_file),
        origin_xy=origin,
    )
    return _assemble(agents, maps[0], record, md, T)


# ---------------------------------------------------------------------- map
def read_map(file: Path, record: str, origin: tuple[float, float]):
    """The map archive as (MapData, route-candidate lane elements)."""
    try:
        archive = json.loads(Path(file).read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ScenarioError(str(file), record, "<json>", f"unreadable map json: {e}") from e
    o = np.asarray(origin, np.float64)

    def get(d: dict, key: str, where: str):
        if not isinstance(d, dict) or key not in d:
            raise ScenarioError(str(file), record, f"{where}.{key}", "missing key")
        return d[key]

    def pts(seq, where: str) -> np.ndarray:
        try:
            p = np.array([[q["x"], q["y"]] for q in seq], np.float64)
        except (KeyError, TypeError) as e:
            raise ScenarioError(str(file), record, where, f"malformed point list: {e}") from e
        if p.ndim != 2 or len(p) < 2:
            raise ScenarioError(str(file), record, where, "needs at least 2 points")
        return p - o

    elements: list[tuple[MapType, str, np.ndarray]] = []
    left_b, right_b, parent, succ = {}, {}, {}, {}
    lanes = get(archive, "lane_segments", "map")
    index_of: dict[str, int] = {}
    info = {}
    for lid, lane in lanes.items():
        where = f"lane_segments[{lid}]"
        left = pts(get(lane, "left_lane_boundary", where), f"{where}.left_lane_boundary")
        right = pts(get(lane, "right_lane_boundary", where), f"{where}.right_lane_boundary")
        center = (
            pts(lane["centerline"], f"{where}.centerline")
            if "centerline" in lane
            else geometry.centerline_from_boundaries(left, right)
        )
        is_int = bool(get(lane, "is_intersection", where))
        m = len(elements)
        index_of[str(lid)] = m
        elements.append((MapType.LANE_CONNECTOR if is_int else MapType.LANE, str(lid), center))
        elements.append((MapType.BOUNDARIES, f"{lid}:left", left))
        elements.append((MapType.BOUNDARIES, f"{lid}:right", right))
        left_b[m], right_b[m] = m + 1, m + 2
        info[str(lid)] = (lane, left, right, center, is_int)

    for lid, (lane, *_rest) in info.items():
        succ[index_of[lid]] = [
            index_of[str(s)]
            for s in get(lane, "successors", f"lane_segments[{lid}]")
            if str(s) in index_of
        ]

    # Roadblocks: same-direction neighbour groups (union-find), ordered left to right.
    group = {lid: lid for lid in info}

    def find(a):
        while group[a] != a:
            group[a] = group[group[a]]
            a = group[a]
        return a

    def same_direction(a: str, b: str) -> bool:
        return np.cos(geometry.heading_of(info[a][3]) - geometry.heading_of(info[b][3])) > 0.5

    for lid, (lane, *_r) in info.items():
        for key in ("left_neighbor_id", "right_neighbor_id"):
            nb = lane.get(key)
            if nb is not None and str(nb) in info and same_direction(lid, str(nb)):
                group[find(lid)] = find(str(nb))
    members: dict[str, list[str]] = {}
    for lid in info:
        members.setdefault(find(lid), []).append(lid)
    for gid, lids in sorted(members.items(), key=lambda kv: index_of[kv[0]]):
        lids = sorted(lids, key=lambda x: index_of[x])
        leftmost = next(
            (x for x in lids if _neighbour(info[x][0], "left_neighbor_id", lids) is None), lids[0]
        )
        rightmost = next(
            (x for x in lids if _neighbour(info[x][0], "right_neighbor_id", lids) is None), lids[-1]
        )
        ring = np.concatenate([info[leftmost][1], info[rightmost][2][::-1]])
        kind = MapType.ROADBLOCK_CONNECTOR if any(info[x][4] for x in lids) else MapType.ROADBLOCK
        rb = len(elements)
        elements.append((kind, f"roadblock:{gid}", ring))
        for x in lids:
            parent[index_of[x]] = rb

    for cid, cw in get(archive, "pedestrian_crossings", "map").items():
        where = f"pedestrian_crossings[{cid}]"
        e1 = pts(get(cw, "edge1", where), f"{where}.edge1")
        e2 = pts(get(cw, "edge2", where), f"{where}.edge2")
        elements.append((MapType.CROSSWALK, str(cid), np.concatenate([e1, e2[::-1]])))
    for did, da in get(archive, "drivable_areas", "map").items():
        where = f"drivable_areas[{did}]"
        elements.append(
            (
                MapType.DRIVABLE_AREA,
                str(did),
                pts(get(da, "area_boundary", where), f"{where}.area_boundary"),
            )
        )

    map_data = build_map(
        elements,
        left_boundary=left_b,
        right_boundary=right_b,
        parent=parent,
        successors=succ,
        drivable_rule=DrivableRule.UNION,
    )
    route_lanes = np.array(
        [index_of[lid] for lid, v in info.items() if v[0].get("lane_type") in ROUTE_LANE_TYPES],
        np.int64,
    )
    return map_data, route_lanes


def _neighbour(lane: dict, key: str, group: list[str]) -> str | None:
    nb = lane.get(key)
    return str(nb) if nb is not None and str(nb) in group else None


# ---------------------------------------------------------------------- helpers
def _assemble(agents: Agents, map_file: Path, record: str, md: Metadata, T: int) -> Scenario:
    try:
        map_data, candidates = read_map(map_file, record, md.origin_xy)
    except ScenarioError:
        raise
    except MALFORMED as e:
        raise ScenarioError(
            str(map_file), record, "<map>", f"malformed map: {type(e).__name__}: {e}"
        ) from e
    e = agents.ego
    xy = np.stack([agents.x[e], agents.y[e]], -1)
    lanes, roadblocks = geometry.derive_route(map_data, xy, agents.yaw[e], candidates)
    return Scenario(
        timestamps=(np.arange(T) * DT).astype(np.float32),
        agents=agents,
        map=map_data,
        route=Route(lanes=lanes, roadblocks=roadblocks),
        traffic_lights=no_traffic_lights(T),
        metadata=md,
    ).validate()


def _read_feather(file: Path, record: str) -> pa.Table:
    try:
        table = feather.read_table(file)
        # a damaged offset buffer reads without complaint and crashes the process on use
        # (found by the fuzzer): check every buffer first
        table.validate(full=True)
        return table
    except (pa.ArrowException, OSError) as e:
        raise ScenarioError(str(file), record, "<feather>", f"unreadable feather: {e}") from e


TEXT_COLUMNS = frozenset(
    {"track_id", "object_type", "city", "scenario_id", "track_uuid", "category"}
)


def _columns(table: pa.Table, file: Path, record: str, names: list[str]) -> dict[str, np.ndarray]:
    """The named columns as numpy arrays; every column but TEXT_COLUMNS must hold finite numbers."""
    missing = [n for n in names if n not in table.column_names]
    if missing:
        raise ScenarioError(str(file), record, missing[0], f"missing column (needs {names})")
    out = {}
    for n in names:
        col = table.column(n)
        if col.null_count:
            raise ScenarioError(str(file), record, n, f"{col.null_count} null values")
        try:
            out[n] = col.to_numpy(zero_copy_only=False)
        except pa.ArrowException as e:  # a damaged buffer that the reader did not notice
            raise ScenarioError(str(file), record, n, f"undecodable column: {e}") from e
        if n not in TEXT_COLUMNS and out[n].dtype.kind not in "fiub":
            raise ScenarioError(str(file), record, n, f"expected numbers, got {col.type}")
        if out[n].dtype.kind == "f" and not np.isfinite(out[n]).all():
            raise ScenarioError(str(file), record, n, "non-finite values")
    return out
