"""Scene arrays: one `Scenario` as padded, fixed-shape arrays for the jitted simulator.

Built on the host once per scenario (`scene_arrays`), in float64 numpy; `jnp.asarray` casts them to
the default float type (float32, or float64 under `jax_enable_x64`). Every ragged collection is
flattened and padded to a cap of its `Bucket`, so that all scenarios of a bucket share one compiled
program:

- the log: the ego [T] and the other agents [A, T] (box centres, yaw, velocity, size, valid);
- lanes (LANE and LANE_CONNECTOR elements) as segments [S] owned by a lane, with the arc length
  at each segment's start, and lane polygons as edges [E] owned by a lane;
- the drivable area as ring edges [D] (with the Scenario's fill rule);
- per lane: speed limit (NaN = unknown), roadblock, successors, on-route, light state per step;
- the roadblocks of the lanes as polygon edges [K] owned by a roadblock (what nuPlan's progress along
  the expert route tests containment in);
- the `idm` planner's path [C] (`idm_route`), PDM-Closed's centreline (`pdm_route`), every
  lane's baseline as states [L, P] with its curvature at the start and the stop lines of a controlled
  connector, and every vehicle's snapped start lane and arc length (what `agents.py` builds nuPlan's
  IDM agents from).

A scenario that does not fit the largest bucket is refused (`SceneError`) with the cap it exceeds.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np

from str2_jax.data import geometry
from str2_jax.data.scenario import (
    HISTORY_STEPS,
    AgentType,
    DrivableRule,
    MapType,
    Scenario,
)
from str2_jax.sim import idm_route, pdm_route

SIM_STEPS = 150  # 15 s at 10 Hz after the 2 s of history (nuPlan's closed-loop horizon)
START = HISTORY_STEPS  # the first simulated step: 2 s of log history come before it
LANE_HALF_WIDTH = (
    1.75  # m: a lane without boundaries gets a polygon of its baseline buffered by this
)
STOP_PIECES = 2  # convex quads of stop-line polygons kept per lane connector (more are refused)
MAX_SUCCESSORS = 4  # successors kept per lane (more are refused)
NO_LIGHT = -1  # lane_light of a lane that no traffic light controls
#: road users nuPlan's reactive mode replays from the log (IDM drives the vehicles; bicycles leave)
OPEN_LOOP = (
    AgentType.PEDESTRIAN,
    AgentType.CONE,
    AgentType.BARRIER,
    AgentType.CONSTRUCTION_ZONE,
    AgentType.GENERIC_STATIC,
)


class SceneError(ValueError):
    """A scenario the simulator cannot take (too large for every bucket, or without a route)."""


@dataclasses.dataclass(frozen=True)
class Bucket:
    """The caps of one shape bucket."""

    name: str
    agents: int  # other road users (the ego excluded)
    steps: int  # log steps
    lanes: int
    lane_segments: int
    lane_edges: int  # lane-polygon edges
    drivable_edges: int
    centreline_points: int
    lane_points: int  # baseline states per lane
    intersection_edges: int
    roadblock_edges: int
    carpark_edges: int

    def caps(self) -> dict[str, int]:
        return {k: v for k, v in dataclasses.asdict(self).items() if k != "name"}


BUCKETS = (
    Bucket("small", 64, 208, 128, 1024, 2048, 2048, 512, 128, 512, 2048, 512),
    Bucket("medium", 256, 208, 512, 4096, 8192, 8192, 1024, 256, 2048, 8192, 2048),
    Bucket("large", 1024, 208, 2048, 16384, 32768, 32768, 2048, 512, 8192, 32768, 8192),
)


class Scene(NamedTuple):
    """One scenario's arrays (a pytree; batched scenes carry a leading [B] axis). Shapes per scene."""

    # the log
    ego_xy: np.ndarray  # [T, 2] m, box centre
    ego_yaw: np.ndarray  # [T] rad
    ego_vel: np.ndarray  # [T, 2] m/s, world frame
    agent_xy: np.ndarray  # [A, T, 2] m
    agent_yaw: np.ndarray  # [A, T] rad
    agent_vel: np.ndarray  # [A, T, 2] m/s
    agent_size: np.ndarray  # [A, T, 2] m (length, width)
    agent_valid: np.ndarray  # [A, T] bool
    agent_type: np.ndarray  # [A] int32 AgentType, -1 for padding
    num_steps: np.ndarray  # [] int32, the log's steps
    horizon: np.ndarray  # [] int32, iterations N = min(SIM_STEPS, num_steps - START): N - 1 samples
    # lanes
    seg_a: np.ndarray  # [S, 2] m, segment starts
    seg_b: np.ndarray  # [S, 2] m, segment ends
    seg_lane: np.ndarray  # [S] int32, owning lane, -1 for padding
    seg_s: np.ndarray  # [S] m, arc length of the segment start along its lane
    lane_length: np.ndarray  # [L] m
    lane_speed: np.ndarray  # [L] m/s, the limit speed compliance holds it to; NaN unknown / padding
    lane_limit: np.ndarray  # [L] m/s, its own limit (IDM agents' target); NaN unknown / padding
    lane_block: np.ndarray  # [L] int32, its roadblock (an owner in block_edge), -1: none
    lane_successors: np.ndarray  # [L, MAX_SUCCESSORS] int32 lane indices, -1 for none
    lane_on_route: np.ndarray  # [L] bool, the lane's roadblock is on the route
    lane_is_connector: np.ndarray  # [L] bool
    lane_valid: np.ndarray  # [L] bool
    lane_centroid: np.ndarray  # [L, 2] m, its polygon's centroid (PDM projects it on a path)
    lane_light: np.ndarray  # [T, L] int32 TrafficLight, NO_LIGHT where uncontrolled
    edge_a: np.ndarray  # [E, 2] m, lane-polygon edges
    edge_b: np.ndarray  # [E, 2] m
    edge_lane: np.ndarray  # [E] int32, -1 for padding
    # the drivable area
    drive_a: np.ndarray  # [D, 2] m, ring edges
    drive_b: np.ndarray  # [D, 2] m
    drive_ring: np.ndarray  # [D] int32, the ring of each edge, -1 for padding
    drive_even_odd: np.ndarray  # [] bool, DrivableRule.EVEN_ODD (else UNION)
    inter_a: np.ndarray  # [I, 2] m, intersection polygon edges
    inter_b: np.ndarray  # [I, 2] m
    inter_ring: np.ndarray  # [I] int32, the polygon of each edge, -1 for padding
    block_a: np.ndarray  # [K, 2] m, roadblock polygon edges
    block_b: np.ndarray  # [K, 2] m
    block_edge: np.ndarray  # [K] int32, the roadblock polygon of each edge (< L), -1 for padding
    park_a: np.ndarray  # [Q, 2] m, car-park polygon edges (CARPARK_AREA; PDM drives on them)
    park_b: np.ndarray  # [Q, 2] m
    park_ring: np.ndarray  # [Q] int32, the car park of each edge, -1 for padding
    # paths
    centreline: np.ndarray  # [C, 3] m, m, rad: the `idm` planner's path (`idm_route`; x, y,
    # heading), 1 m apart
    centreline_s: np.ndarray  # [C] m, arc length
    centreline_speed: np.ndarray  # [C] m/s, the speed limit along it (NaN unknown)
    centreline_lane: np.ndarray  # [C] int32, the lane under each point
    centreline_valid: np.ndarray  # [C] bool
    pdm_centreline: np.ndarray  # [C, 3] PDM-Closed's centreline (`pdm_route`), as `centreline`
    pdm_centreline_s: np.ndarray  # [C] m
    pdm_centreline_lane: np.ndarray  # [C] int32
    pdm_centreline_valid: np.ndarray  # [C] bool
    lane_points: np.ndarray  # [L, P, 3] baseline states (x, y, heading), padded with the last
    lane_npoints: np.ndarray  # [L] int32 states (>= 2 for a valid lane)
    lane_curvature: np.ndarray  # [L] 1/m, |curvature| at its start (IDM agents go straightest)
    lane_stop: np.ndarray  # [L, STOP_PIECES, 4, 2] m, its stop lines as convex quads
    lane_stop_valid: np.ndarray  # [L, STOP_PIECES] bool
    # IDM agents
    agent_lane: np.ndarray  # [A] int32, the lane a vehicle is snapped to at START, -1: no IDM agent
    agent_lane_s: np.ndarray  # [A] m, its arc length along that lane's baseline


def _pad(a: np.ndarray, n: int, fill) -> np.ndarray:
    out = np.full((n, *a.shape[1:]), fill, dtype=a.dtype)
    out[: len(a)] = a
    return out


def _pad_edges(edges: tuple, cap: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Polygon edges (starts, ends, owners) padded to `cap` (owner -1)."""
    a, b, owner = edges
    return _pad(a, cap, 0.0), _pad(b, cap, 0.0), _pad(owner, cap, -1)


def _ring_edges(rings: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Edges (starts [E, 2], ends [E, 2]) of closed rings (the last point joins the first)."""
    a, b = [], []
    for r in rings:
        r = np.asarray(r, np.float64)
        if len(r) >= 2 and np.allclose(r[0], r[-1]):
            r = r[:-1]
        if len(r) < 3:
            continue
        a.append(r)
        b.append(np.roll(r, -1, axis=0))
    if not a:
        return np.zeros((0, 2)), np.zeros((0, 2))
    return np.concatenate(a), np.concatenate(b)


def _polygon_edges(rings: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Edges of closed rings as starts [E, 2], ends [E, 2] and the ring of each edge [E] int32."""
    a, b, owner = [np.zeros((0, 2))], [np.zeros((0, 2))], [np.zeros(0, np.int32)]
    for r, ring in enumerate(rings):
        ea, eb = _ring_edges([ring])
        a.append(ea)
        b.append(eb)
        owner.append(np.full(len(ea), r, np.int32))
    return np.concatenate(a), np.concatenate(b), np.concatenate(owner)


def lane_polygon(scenario: Scenario, element: int) -> np.ndarray:
    """The ring [n, 2] of a lane: its left boundary then its right boundary reversed, or, without
    both boundaries, its baseline buffered by LANE_HALF_WIDTH."""
    m = scenario.map
    left, right = int(m.left_boundary[element]), int(m.right_boundary[element])
    if left >= 0 and right >= 0:
        return np.concatenate([m.element(left), m.element(right)[::-1]]).astype(np.float64)
    base = m.element(element).astype(np.float64)
    return geometry.buffer_polyline(base, LANE_HALF_WIDTH)


def choose_bucket(needs: dict[str, int], where: str) -> Bucket:
    """The smallest bucket whose every cap holds `needs`; else a SceneError naming the cap."""
    for b in BUCKETS:
        if all(needs[k] <= v for k, v in b.caps().items()):
            return b
    largest = BUCKETS[-1].caps()
    over = ", ".join(f"{k} {needs[k]} > cap {largest[k]}" for k in largest if needs[k] > largest[k])
    raise SceneError(f"{where}: too large for the simulator's largest bucket: {over}")


# ---------------------------------------------------------------------- host-side builders
def _polyline_pose(points: np.ndarray) -> np.ndarray:
    """(x, y, heading) [n, 3] of a polyline [n, 2]: each point takes the direction to the next (the
    last the one before it), as nuPlan's `compute_linestring_heading`."""
    d = np.diff(points, axis=0)
    h = np.arctan2(d[:, 1], d[:, 0])
    h = np.r_[h, h[-1:]] if len(h) else np.zeros(len(points))
    return np.c_[points, h]


def _lane_curvature_at_start(points: np.ndarray) -> float:
    """|Menger curvature| (1/m) of the points at arc lengths 0, 2 and 4 m (0, L/2, L when shorter),
    as the devkit's `get_curvature_at_arc_length(0.0)`: how IDM agents prefer the straightest
    successor."""
    length = geometry.polyline_length(points)
    if length <= 0:
        return 0.0
    s = np.array([0.0, 2.0, 4.0]) if length >= 4.0 else np.array([0.0, length / 2, length])
    cum = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=-1))]
    p = np.stack([np.interp(s, cum, points[:, 0]), np.interp(s, cum, points[:, 1])], -1)
    a, b, c = (
        np.linalg.norm(p[1] - p[0]),
        np.linalg.norm(p[2] - p[1]),
        np.linalg.norm(p[2] - p[0]),
    )
    cross = (p[1, 0] - p[0, 0]) * (p[2, 1] - p[0, 1]) - (p[1, 1] - p[0, 1]) * (p[2, 0] - p[0, 0])
    if abs(cross) < 1e-6 or a * b * c == 0:
        return 0.0
    return abs(2.0 * cross / (a * b * c))


def box_polygon(x: float, y: float, yaw: float, length: float, width: float):
    """The shapely polygon of a box centred at (x, y) m with heading yaw rad and size length x width m."""
    import shapely

    c, s_ = np.cos(yaw), np.sin(yaw)
    u, v = np.array([c, s_]) * length / 2, np.array([-s_, c]) * width / 2
    p = np.array([x, y])
    return shapely.Polygon([p + u + v, p - u + v, p - u - v, p + u - v])


def lane_states(base: np.ndarray) -> np.ndarray:
    """A baseline's states [n, 3] (x, y, heading): repeated points dropped, headings by
    `_polyline_pose` (the devkit's discrete path)."""
    base = np.asarray(base, np.float64)
    keep = np.r_[True, np.linalg.norm(np.diff(base, axis=0), axis=-1) > 1e-8]
    base = base[keep]
    if len(base) < 2:
        base = np.r_[base, base[-1:]]
    return _polyline_pose(base)


def state_on(states: np.ndarray, s: float) -> np.ndarray:
    """The state (x, y, heading) at arc length s along states [n, 3] (clamped): x, y linearly, the
    heading unwrapped and wrapped back (as `agents.state_at` and the devkit's InterpolatedPath)."""
    cum = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(states[:, :2], axis=0), axis=-1))]
    s = min(max(s, 0.0), cum[-1])
    k = int(np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(cum) - 2))
    w = (s - cum[k]) / (cum[k + 1] - cum[k]) if cum[k + 1] > cum[k] else 0.0
    xy = states[k, :2] + w * (states[k + 1, :2] - states[k, :2])
    dh = (states[k + 1, 2] - states[k, 2] + np.pi) % (2 * np.pi) - np.pi
    h = (states[k, 2] + w * dh + np.pi) % (2 * np.pi) - np.pi
    return np.r_[xy, h]


def _convex_quads(ring: np.ndarray) -> list[np.ndarray]:
    """A polygon's convex hull as convex quads [4, 2] that cover it (a fan; a triangle repeats a
    corner)."""
    import shapely

    hull = shapely.Polygon(ring).convex_hull
    if hull.geom_type != "Polygon":
        return []
    pts = np.asarray(hull.exterior.coords, np.float64)[:-1]
    quads = []
    for i in range(1, len(pts) - 1, 2):
        corner = [pts[0], pts[i], pts[i + 1], pts[min(i + 2, len(pts) - 1)]]
        quads.append(np.array(corner))
    return quads


def _start_lane(scenario, polygons, lanes, xy, yaw) -> tuple[int, float] | None:
    """The lane (element) an agent starts on and its arc length there: among the lane polygons that
    hold its centre, the one whose nearest baseline heading is closest to its yaw (nuPlan's
    `get_starting_segment`; it compares unwrapped headings, this wraps them). None: on no lane."""
    import shapely

    point = shapely.Point(xy)
    best, best_cost = None, np.inf
    for e, poly in zip(lanes, polygons, strict=True):
        if poly is None or not poly.contains(point):
            continue
        base = scenario.map.element(int(e)).astype(np.float64)
        line = shapely.LineString(base)
        s = line.project(point)
        cum = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(base, axis=0), axis=-1))]
        k = int(np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(base) - 2))
        d = base[k + 1] - base[k]
        cost = abs((np.arctan2(d[1], d[0]) - yaw + np.pi) % (2 * np.pi) - np.pi)
        if cost < best_cost:
            best, best_cost = (int(e), float(s)), cost
    return best


def scene_arrays(scenario: Scenario, bucket: Bucket | None = None) -> tuple[Scene, Bucket]:
    """The scene arrays of a validated scenario, in the smallest bucket that holds it (or `bucket`)."""
    import shapely

    where = f"{scenario.metadata.source_file}: record {scenario.metadata.scenario_id!r}"
    m, a, T = scenario.map, scenario.agents, scenario.num_steps
    iterations = min(SIM_STEPS, T - START)
    if iterations < 2:
        raise SceneError(
            f"{where}: {T} steps leave no closed-loop horizon after {START} of history"
        )
    lanes = m.of_type(MapType.LANE, MapType.LANE_CONNECTOR)
    lane_of = {int(e): i for i, e in enumerate(lanes)}
    if len(scenario.route.lanes) == 0:
        raise SceneError(
            f"{where}: the scenario has no route (the simulator scores progress on it)"
        )

    # lanes: baseline segments and polygon edges
    seg_a, seg_b, seg_lane, seg_s, lane_length = [], [], [], [], []
    rings, polygons = [], []
    states = []
    for i, e in enumerate(lanes):
        base = m.element(int(e)).astype(np.float64)
        states.append(lane_states(base))
        step = np.linalg.norm(np.diff(base, axis=0), axis=-1)
        seg_a.append(base[:-1])
        seg_b.append(base[1:])
        seg_lane.append(np.full(len(step), i))
        seg_s.append(np.r_[0.0, np.cumsum(step)[:-1]] if len(step) else np.zeros(0))
        lane_length.append(step.sum())
        ring = lane_polygon(scenario, int(e))
        rings.append(ring)
        poly = shapely.Polygon(ring) if len(ring) >= 3 else None
        polygons.append(poly if poly is not None and poly.is_valid else shapely.make_valid(poly))
    cat = lambda xs, shape: np.concatenate(xs) if xs else np.zeros(shape)  # noqa: E731
    seg_a, seg_b = cat(seg_a, (0, 2)), cat(seg_b, (0, 2))
    seg_lane, seg_s = cat(seg_lane, (0,)).astype(np.int32), cat(seg_s, (0,))
    edge_a, edge_b, edge_lane = _polygon_edges(rings)
    centroids = np.array(
        [[p.centroid.x, p.centroid.y] if p is not None and not p.is_empty else r.mean(0)
         for p, r in zip(polygons, rings, strict=True)], np.float64,
    ).reshape(-1, 2)  # fmt: skip
    drive_a, drive_b, drive_ring = _polygon_edges(
        [m.element(int(e)) for e in m.of_type(MapType.DRIVABLE_AREA)]
    )
    inter_a, inter_b, inter_ring = _polygon_edges(
        [m.element(int(e)) for e in m.of_type(MapType.INTERSECTION)]
    )
    # the lanes' roadblocks, numbered in order of first use; a lane whose roadblock has no polygon
    # (fewer than 3 points) gets -1, and the metrics take its own polygon in the roadblock's place
    block_of: dict[int, int] = {}
    lane_block = np.full(len(lanes), -1, np.int32)
    for i, e in enumerate(lanes):
        parent = int(m.parent[e])
        if parent >= 0 and len(_ring_edges([m.element(parent)])[0]):
            lane_block[i] = block_of.setdefault(parent, len(block_of))
    block_a, block_b, block_edge = _polygon_edges([m.element(b) for b in block_of])
    park_a, park_b, park_ring = _polygon_edges(
        [m.element(int(e)) for e in m.of_type(MapType.CARPARK_AREA)]
    )

    # lane attributes
    L = len(lanes)
    successors = np.full((L, MAX_SUCCESSORS), -1, np.int32)
    for i, e in enumerate(lanes):
        succ = [lane_of[int(s)] for s in m.successors_of(int(e)) if int(s) in lane_of]
        if len(succ) > MAX_SUCCESSORS:
            raise SceneError(
                f"{where}: lane {m.ids[e]!r} has {len(succ)} successors > cap {MAX_SUCCESSORS}"
            )
        successors[i, : len(succ)] = succ
    route_blocks = set(int(b) for b in scenario.route.roadblocks)
    route_lanes = set(int(e) for e in scenario.route.lanes)
    on_route = np.array(
        [int(e) in route_lanes or int(m.parent[e]) in route_blocks for e in lanes], bool
    )
    lane_light = np.full((T, L), NO_LIGHT, np.int32)
    for k, e in enumerate(scenario.traffic_lights.lanes):
        if int(e) in lane_of:
            lane_light[:, lane_of[int(e)]] = scenario.traffic_lights.states[:, k]

    # the `idm` planner's path (nuPlan's IDMPlanner: its breadth-first path) and PDM-Closed's
    # centreline (its Dijkstra path), both from the ego at START, 1 m apart
    lane_polygons = {int(e): polygons[i] for i, e in enumerate(lanes)}
    ego_centre = np.array([a.x[a.ego, START], a.y[a.ego, START]])
    ego_yaw = float(a.yaw[a.ego, START])
    idm_lanes = idm_route.path_lanes(scenario, lane_polygons, ego_centre, ego_yaw)
    centre, s, centre_owner = _centreline(m, idm_lanes, lane_of)
    centre_speed = m.speed_limit[lanes[centre_owner]].astype(np.float64)
    pdm_lanes = pdm_route.centreline_lanes(scenario, lane_polygons, ego_centre, ego_yaw)
    pdm_centre, pdm_s, pdm_owner = _centreline(m, pdm_lanes, lane_of)

    # the other agents' log and IDM paths
    others = np.array([k for k in range(a.num) if k != a.ego], np.int64)
    A = len(others)
    e = a.ego
    needs = {
        "agents": A,
        "steps": T,
        "lanes": L,
        "lane_segments": len(seg_a),
        "lane_edges": len(edge_a),
        "drivable_edges": len(drive_a),
        "centreline_points": max(len(centre), len(pdm_centre)),
        "lane_points": max(len(st) for st in states),
        "intersection_edges": len(inter_a),
        "roadblock_edges": len(block_a),
        "carpark_edges": len(park_a),
    }
    bucket = bucket or choose_bucket(needs, where)
    for k, v in bucket.caps().items():
        if needs[k] > v:
            raise SceneError(f"{where}: {k} {needs[k]} > cap {v} of bucket {bucket.name!r}")
    lane_points = np.zeros((bucket.lanes, bucket.lane_points, 3))
    lane_npoints = np.zeros(bucket.lanes, np.int32)
    lane_curvature = np.zeros(bucket.lanes)
    for i, st in enumerate(states):
        lane_points[i, : len(st)] = st
        lane_points[i, len(st) :] = st[-1]
        lane_npoints[i] = len(st)
        lane_curvature[i] = _lane_curvature_at_start(st[:, :2])
    lane_stop = np.zeros((bucket.lanes, STOP_PIECES, 4, 2))
    lane_stop_valid = np.zeros((bucket.lanes, STOP_PIECES), bool)
    # a lane connector's stop lines (nuPlan's `stop_lines`): the STOP_LINE polygons that meet its
    # polygon or that of a lane entering it
    stops = [shapely.Polygon(m.element(int(k))) for k in m.of_type(MapType.STOP_LINE)]
    stops = [(g if g.is_valid else shapely.make_valid(g)) for g in stops]
    entering: dict[int, list[int]] = {}
    for i in range(L):
        for j in successors[i]:
            if j >= 0:
                entering.setdefault(int(j), []).append(i)
    for i, element in enumerate(lanes):
        if m.types[element] != MapType.LANE_CONNECTOR or not stops:
            continue
        near = [polygons[i], *(polygons[j] for j in entering.get(i, []))]
        quads = [
            q
            for k, g in enumerate(stops)
            if any(p is not None and g.intersects(p) for p in near)
            for q in _convex_quads(m.element(int(m.of_type(MapType.STOP_LINE)[k])))
        ]
        if len(quads) > STOP_PIECES:
            raise SceneError(
                f"{where}: lane connector {m.ids[element]!r} has stop lines of {len(quads)} convex "
                f"pieces > cap {STOP_PIECES}"
            )
        for k, q in enumerate(quads):
            lane_stop[i, k], lane_stop_valid[i, k] = q, True

    # nuPlan builds IDM agents in log order and drops a vehicle whose box, snapped to its lane,
    # overlaps the ego, an open-loop object or a vehicle accepted before it
    occupied = [
        box_polygon(
            a.x[e, START], a.y[e, START], a.yaw[e, START], a.length[e, START], a.width[e, START]
        )
    ]
    for k in others:
        if a.valid[k, START] and a.types[k] in OPEN_LOOP:
            occupied.append(
                box_polygon(
                    a.x[k, START],
                    a.y[k, START],
                    a.yaw[k, START],
                    a.length[k, START],
                    a.width[k, START],
                )
            )
    agent_lane = np.full(bucket.agents, -1, np.int32)
    agent_lane_s = np.zeros(bucket.agents)
    for j, k in enumerate(others):
        if a.types[k] != AgentType.VEHICLE or not a.valid[k, START]:
            continue
        xy = np.array([a.x[k, START], a.y[k, START]], np.float64)
        start = _start_lane(scenario, polygons, lanes, xy, float(a.yaw[k, START]))
        if start is None:
            continue
        lane = lane_of[start[0]]
        pose = state_on(states[lane], start[1])
        snapped = box_polygon(pose[0], pose[1], pose[2], a.length[k, START], a.width[k, START])
        if any(snapped.intersects(o) for o in occupied):
            continue
        occupied.append(snapped)
        agent_lane[j], agent_lane_s[j] = lane, start[1]

    def log(x):
        return np.asarray(x, np.float64)

    edge_a, edge_b, edge_lane = _pad_edges((edge_a, edge_b, edge_lane), bucket.lane_edges)
    drive_a, drive_b, drive_ring = _pad_edges((drive_a, drive_b, drive_ring), bucket.drivable_edges)
    inter_a, inter_b, inter_ring = _pad_edges(
        (inter_a, inter_b, inter_ring), bucket.intersection_edges
    )
    block_a, block_b, block_edge = _pad_edges(
        (block_a, block_b, block_edge), bucket.roadblock_edges
    )
    park_a, park_b, park_ring = _pad_edges((park_a, park_b, park_ring), bucket.carpark_edges)
    Ac, Tc = bucket.agents, bucket.steps
    pad_at = lambda x, fill=0.0: _pad(_pad(x.T, Tc, fill).T, Ac, fill) if x.ndim == 2 else x  # noqa: E731
    scene = Scene(
        ego_xy=_pad(np.stack([log(a.x[e]), log(a.y[e])], -1), Tc, 0.0),
        ego_yaw=_pad(log(a.yaw[e]), Tc, 0.0),
        ego_vel=_pad(np.stack([log(a.vx[e]), log(a.vy[e])], -1), Tc, 0.0),
        agent_xy=np.stack([pad_at(log(a.x[others])), pad_at(log(a.y[others]))], -1),
        agent_yaw=pad_at(log(a.yaw[others])),
        agent_vel=np.stack([pad_at(log(a.vx[others])), pad_at(log(a.vy[others]))], -1),
        agent_size=np.stack([pad_at(log(a.length[others])), pad_at(log(a.width[others]))], -1),
        agent_valid=pad_at(a.valid[others], False),
        agent_type=_pad(a.types[others].astype(np.int32), Ac, -1),
        num_steps=np.int32(T),
        horizon=np.int32(iterations),
        seg_a=_pad(seg_a, bucket.lane_segments, 0.0),
        seg_b=_pad(seg_b, bucket.lane_segments, 0.0),
        seg_lane=_pad(seg_lane, bucket.lane_segments, -1),
        seg_s=_pad(seg_s, bucket.lane_segments, 0.0),
        lane_length=_pad(np.asarray(lane_length, np.float64), bucket.lanes, 0.0),
        lane_speed=_pad(_metric_speed_limits(scenario, lanes, lane_of), bucket.lanes, np.nan),
        lane_limit=_pad(m.speed_limit[lanes].astype(np.float64), bucket.lanes, np.nan),
        lane_block=_pad(lane_block, bucket.lanes, -1),
        lane_successors=_pad(successors, bucket.lanes, -1),
        lane_on_route=_pad(on_route, bucket.lanes, False),
        lane_is_connector=_pad(m.types[lanes] == MapType.LANE_CONNECTOR, bucket.lanes, False),
        lane_valid=_pad(np.ones(L, bool), bucket.lanes, False),
        lane_centroid=_pad(centroids, bucket.lanes, 0.0),
        lane_light=_pad(_pad(lane_light.T, bucket.lanes, NO_LIGHT).T, Tc, NO_LIGHT),
        edge_a=edge_a,
        edge_b=edge_b,
        edge_lane=edge_lane,
        drive_a=drive_a,
        drive_b=drive_b,
        drive_ring=drive_ring,
        drive_even_odd=np.bool_(m.drivable_rule == DrivableRule.EVEN_ODD),
        inter_a=inter_a,
        inter_b=inter_b,
        inter_ring=inter_ring,
        block_a=block_a,
        block_b=block_b,
        block_edge=block_edge,
        park_a=park_a,
        park_b=park_b,
        park_ring=park_ring,
        centreline=_pad(_polyline_pose(centre), bucket.centreline_points, 0.0),
        centreline_s=_pad(s, bucket.centreline_points, s[-1]),
        centreline_speed=_pad(centre_speed, bucket.centreline_points, np.nan),
        centreline_lane=_pad(centre_owner.astype(np.int32), bucket.centreline_points, -1),
        centreline_valid=_pad(np.ones(len(centre), bool), bucket.centreline_points, False),
        pdm_centreline=_pad(_polyline_pose(pdm_centre), bucket.centreline_points, 0.0),
        pdm_centreline_s=_pad(pdm_s, bucket.centreline_points, pdm_s[-1]),
        pdm_centreline_lane=_pad(pdm_owner.astype(np.int32), bucket.centreline_points, -1),
        pdm_centreline_valid=_pad(np.ones(len(pdm_centre), bool), bucket.centreline_points, False),
        lane_points=lane_points,
        lane_npoints=lane_npoints,
        lane_curvature=lane_curvature,
        lane_stop=lane_stop,
        lane_stop_valid=lane_stop_valid,
        agent_lane=agent_lane,
        agent_lane_s=agent_lane_s,
    )
    return scene, bucket


def _centreline(m, chain_lanes, lane_of: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The baselines of lanes `chain_lanes` (map elements, in order) joined and resampled 1 m apart:
    points [C, 2] m, arc lengths [C] m and the lane (scene index) under each point [C]."""
    chain = [m.element(int(e)).astype(np.float64) for e in chain_lanes]
    owner = np.concatenate(
        [np.full(len(c), lane_of[int(e)]) for c, e in zip(chain, chain_lanes, strict=True)]
    )
    pts = np.concatenate(chain)
    keep = np.r_[True, np.linalg.norm(np.diff(pts, axis=0), axis=-1) > 1e-6]
    pts, owner = pts[keep], owner[keep]
    cum = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=-1))]
    s = np.arange(0.0, cum[-1] + 1e-9, 1.0)
    centre = np.stack([np.interp(s, cum, pts[:, 0]), np.interp(s, cum, pts[:, 1])], -1)
    return centre, s, owner[np.clip(np.searchsorted(cum, s, side="right"), 1, len(owner) - 1)]


def _metric_speed_limits(scenario: Scenario, lanes: np.ndarray, lane_of: dict) -> np.ndarray:
    """The limit [L] (m/s) speed compliance holds a lane to: a lane's own; for a lane connector the
    largest of the lanes entering and leaving it (nuPlan's rule), NaN if one of those is unknown."""
    m = scenario.map
    own = m.speed_limit[lanes].astype(np.float64)
    own[own == 0] = np.nan  # nuPlan's `if all(speed_limits)`: a 0 limit is no limit
    incoming: dict[int, list[int]] = {}
    for i, e in enumerate(lanes):
        for s in m.successors_of(int(e)):
            if int(s) in lane_of:
                incoming.setdefault(lane_of[int(s)], []).append(i)
    out = own.copy()
    for i, e in enumerate(lanes):
        if m.types[e] != MapType.LANE_CONNECTOR:
            continue
        near = incoming.get(i, []) + [
            lane_of[int(s)] for s in m.successors_of(int(e)) if int(s) in lane_of
        ]
        limits = own[near] if near else np.array([np.nan])
        out[i] = np.nan if (np.isnan(limits).any() or (limits == 0).any()) else limits.max()
    return out


def in_float64(scene: Scene) -> Scene:
    """The scene with its float arrays in float64: under `jax_enable_x64` the world, the planners
    and the metrics then compute in float64 (`simulate --float64`; README, "`--batch` and the
    scores")."""
    return Scene(
        *(
            a.astype(np.float64) if np.issubdtype(np.asarray(a).dtype, np.floating) else a
            for a in scene
        )
    )


def stack(scenes: list[Scene]) -> Scene:
    """Scenes of one bucket as one batched Scene [B, ...]."""
    return Scene(*(np.stack(xs) for xs in zip(*scenes, strict=True)))
