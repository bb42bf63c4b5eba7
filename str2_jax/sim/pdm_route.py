"""PDM-Closed's centreline: the lanes its proposals follow, found once per scenario on the host.

The garage (tuplan_garage, `AbstractPDMClosedPlanner._update_proposal_manager`) builds its proposal
paths at the first planning iteration only and keeps them for the whole simulation: from the
starting lane (`AbstractPDMPlanner._get_starting_lane`) a Dijkstra search over the lanes of the
route's roadblocks (`utils/graph_search/dijkstra.py`) to the roadblock 29 after the starting one
(or the route's last), the lanes' baselines joined. So the path cannot change lanes: where the
Scenario's route holds a lane change, the expert's lanes and this path part.

Before the search, the route correction of the first iteration (`route_utils.
route_roadblock_correction`): the roadblock the ego starts in (`get_current_roadblock_candidates`:
the roadblocks within a 2 m square around the rear axle with a lane whose baseline's nearest point
is within 3 m and pi/4 of the ego's pose, on-route first), and three fixes by breadth-first search
over the roadblock graph (`BreadthFirstSearchRoadBlock`): an off-route start joined to the route
(backward from the route's first roadblock, else forward to one of its first three), missing
roadblocks between unlinked neighbours, and the route cut where a roadblock connector overlaps an
earlier one by more than 1 m² (a loop).

Transcribed from the garage's code, with its tie-breaks (the first of equal costs in queue order,
the first lane in route order); `scene_arrays` resamples the lanes found into the scene's
`pdm_centreline`. Departures, named: the roadblock graph is the one the lanes' successors imply
(a roadblock leads to the roadblocks of its lanes' successors, in map order); a baseline's nearest
point is the nearest on the polyline (nuPlan's discrete paths are dense, ours may have vertices
tens of metres apart); the corrected route steers the search only (the red lights PDM-Closed heeds
stay those of the Scenario's route lanes). A route lane without a listed roadblock stands for its
own, and such a route is not corrected. A map without successors (no lane graph: ScenarioNet's
nuScenes) gets the route's lanes.
"""

from __future__ import annotations

import numpy as np

from str2_jax.data.geometry import polyline_length
from str2_jax.data.scenario import MapType, Scenario
from str2_jax.sim.route_graph import breadth_first, holding_else_nearest, route_lanes

SEARCH_DEPTH = 30  # roadblocks from the starting one the search may reach (the garage's default)
# route_roadblock_correction's defaults
HEADING_LIMIT = np.pi / 4  # rad: a lane the ego may start on
DISPLACEMENT_LIMIT = 3.0  # m
PROXIMITY = 1.0  # m: half the side of the square around the rear axle
SEARCH_BACK, SEARCH_FORWARD = 15, 30  # roadblocks, the correction's searches
LOOP_AREA = 1.0  # m²: the overlap of two connectors that makes a loop


def starting_lane(
    scenario: Scenario,
    lanes: list[int],
    polygons: dict,
    rear_axle: np.ndarray,
    heading: float,
    centre: np.ndarray,
    footprint,
) -> int:
    """`_get_starting_lane`: of the route lanes whose polygon holds the rear axle, the one whose
    nearest baseline point's heading is closest to the ego's; without one, the first route lane
    holding the box centre, else the route lane nearest the footprint."""
    import shapely

    from str2_jax.sim.scene import lane_states

    axle = shapely.Point(*rear_axle)
    best, best_error = -1, np.inf
    # a lane without an area holds nothing
    lanes = [e for e in lanes if polygons.get(e) is not None]
    for e in lanes:
        if not polygons[e].intersects(axle):
            continue
        states = lane_states(scenario.map.element(e))
        k = int(np.argmin(np.linalg.norm(states[:, :2] - rear_axle, axis=-1)))
        error = abs((states[k, 2] - heading + np.pi) % (2 * np.pi) - np.pi)
        if error < best_error:
            best, best_error = e, error
    if best >= 0:
        return best
    return holding_else_nearest(lanes, polygons, centre, footprint)


def dijkstra(
    successors: dict[int, list[int]],
    start: int,
    candidates: set[int],
    lane_block: dict[int, int],
    target_block: int,
    length: dict[int, float],
) -> tuple[list[int], bool]:
    """The garage's `Dijkstra.search`: the cheapest path of lanes (cost 1 + the baseline lengths after
    the start, m) from `start` through `candidates` to a lane of `target_block`; if none reaches it,
    the cheapest of the deepest lanes expanded. Returns the lanes and whether the target was met."""
    queue, dist, depth = [start], [1.0], [1]
    parent: dict[int, int | None] = {start: None}
    expanded: list[int] = []
    expanded_dist: list[float] = []
    expanded_depth: list[int] = []
    end, found = start, False
    while queue:
        idx = min(range(len(dist)), key=lambda i: (dist[i], i))
        current, d, k = queue.pop(idx), dist.pop(idx), depth.pop(idx)
        if lane_block[current] == target_block:
            end, found = current, True
            break
        expanded.append(current)
        expanded_dist.append(d)
        expanded_depth.append(k)
        for nxt in successors.get(current, ()):
            if nxt not in candidates:
                continue
            alt = d + length[nxt]
            if nxt not in expanded and nxt not in queue:
                parent[nxt] = current
                queue.append(nxt)
                dist.append(alt)
                depth.append(k + 1)
            elif nxt in queue:
                j = queue.index(nxt)
                if alt < dist[j]:
                    parent[nxt] = current
                    dist[j] = alt
                    depth[j] = k + 1
    if not found:
        deepest = max(expanded_depth)
        at_depth = [i for i, k in enumerate(expanded_depth) if k == deepest]
        end = expanded[min(at_depth, key=lambda i: (expanded_dist[i], i))]
    path = [end]
    while parent[path[-1]] is not None:
        path.append(parent[path[-1]])
    return path[::-1], found


def roadblock_links(scenario: Scenario) -> tuple[dict[int, list[int]], dict[int, list[int]]]:
    """Each roadblock's outgoing and incoming roadblocks: those of its lanes' successors and
    predecessors, in map order, once each."""
    m = scenario.map
    outgoing: dict[int, dict[int, None]] = {}
    incoming: dict[int, dict[int, None]] = {}
    for e in m.of_type(MapType.LANE, MapType.LANE_CONNECTOR):
        b = int(m.parent[e])
        for nxt in m.successors_of(int(e)):
            c = int(m.parent[nxt])
            if b >= 0 and c >= 0:
                outgoing.setdefault(b, {})[c] = None
                incoming.setdefault(c, {})[b] = None
    return {b: list(v) for b, v in outgoing.items()}, {b: list(v) for b, v in incoming.items()}


def roadblock_search(
    links: dict[int, list[int]], start: int, targets: list[int], max_depth: int, forward: bool
) -> tuple[list[int], bool]:
    """`BreadthFirstSearchRoadBlock.search`: from `start` (depth 1) along `links` (outgoing when
    searching forward, incoming backward) to any of `targets` within `max_depth`; if none, the path
    to the last roadblock queued. The path runs from the start forward, or from the end found to the
    start backward (so in driving order both ways). Returns it and whether a target was met."""
    path, found = breadth_first(links, start, lambda b, _: b in targets, max_depth)
    return (path if forward else path[::-1]), found


def starting_roadblock(
    scenario: Scenario, route: list[int], rear_axle: np.ndarray, heading: float
) -> tuple[int, list[int]]:
    """`get_current_roadblock_candidates`: the roadblock the ego starts in and the candidates
    (roadblocks and connectors meeting the 2 m square around the rear axle, else the nearest of
    each layer); of those with a lane whose baseline's nearest point lies within DISPLACEMENT_LIMIT
    and HEADING_LIMIT of the pose, the on-route ones first, the nearest; else the nearest of all."""
    import shapely

    from str2_jax.sim.scene import lane_states, state_on

    m = scenario.map
    layers = [m.of_type(MapType.ROADBLOCK), m.of_type(MapType.ROADBLOCK_CONNECTOR)]
    polygons = {int(b): _polygon(m.element(int(b))) for layer in layers for b in layer}
    polygons = {b: p for b, p in polygons.items() if p is not None}
    point = shapely.Point(*rear_axle)
    square = shapely.box(*(rear_axle - PROXIMITY), *(rear_axle + PROXIMITY))
    candidates = [int(b) for layer in layers for b in layer if int(b) in polygons]
    near = [b for b in candidates if polygons[b].intersects(square)]
    if not near:  # the nearest of each layer
        for layer in layers:
            inside = [int(b) for b in layer if int(b) in polygons]
            if inside:
                near.append(min(inside, key=lambda b: polygons[b].distance(point)))
    on_route, off_route, errors = [], [], []
    for b in near:
        best = np.inf
        for e in np.flatnonzero(m.parent == b):
            base = m.element(int(e)).astype(np.float64)
            line = shapely.LineString(base) if len(base) >= 2 else shapely.Point(base[0])
            displacement = line.distance(point)
            lane_heading = state_on(lane_states(base), line.project(point))[2]
            heading_error = abs((lane_heading - heading + np.pi) % (2 * np.pi) - np.pi)
            best = min(best, displacement)
            if heading_error < HEADING_LIMIT and displacement < DISPLACEMENT_LIMIT:
                (on_route if b in route else off_route).append((displacement, b))
        errors.append(best)
    for found in (on_route, off_route):
        if found:
            return found[int(np.argmin([d for d, _ in found]))][1], [b for _, b in found]
    return near[int(np.argmin(errors))], near


def corrected_roadblocks(scenario: Scenario, rear_axle: np.ndarray, heading: float) -> list[int]:
    """`route_roadblock_correction`: the Scenario's route roadblocks (once each, in order) with an
    off-route start joined, missing links filled and loops cut, for the ego's rear axle at
    `rear_axle` (m) with `heading` (rad)."""
    m = scenario.map
    route = list(dict.fromkeys(int(b) for b in scenario.route.roadblocks))
    outgoing, incoming = roadblock_links(scenario)
    start, start_candidates = starting_roadblock(scenario, route, rear_axle, heading)
    if start not in route:  # fix 1: the ego starts off the route
        path, found = roadblock_search(incoming, route[0], start_candidates, SEARCH_BACK, False)
        if found:
            route = path[:-1] + route
        else:
            path, found = roadblock_search(outgoing, start, route[:3], SEARCH_FORWARD, True)
            if found:
                route = path + route[route.index(path[-1]) + 1 :]
    inserts = {}  # fix 2: neighbours not linked
    for i in range(len(route) - 1):
        if route[i] in incoming.get(route[i + 1], ()):
            continue
        path, found = roadblock_search(outgoing, route[i], [route[i + 1]], SEARCH_FORWARD, True)
        if found and len(path) >= 3:
            inserts[i] = path[1:-1]
    for i in sorted(inserts, reverse=True):
        route[i + 1 : i + 1] = inserts[i]
    seen = []  # fix 3: a connector overlapping an earlier one ends the route there
    for k, b in enumerate(route):
        if m.types[b] != MapType.ROADBLOCK_CONNECTOR:
            continue
        polygon = _polygon(m.element(b))
        if polygon is None:
            continue
        if any(polygon.intersection(p).area > LOOP_AREA for p in seen):
            return route[:k]
        seen.append(polygon)
    return route


def _polygon(ring: np.ndarray):
    """A roadblock's shapely polygon (made valid), None without an area."""
    import shapely

    if len(ring) < 3:
        return None
    polygon = shapely.Polygon(ring)
    return polygon if polygon.is_valid else shapely.make_valid(polygon)


def centreline_lanes(
    scenario: Scenario, polygons: dict, centre: np.ndarray, yaw: float
) -> list[int]:
    """The lanes of PDM-Closed's centreline for the ego box at `centre` (m) with heading `yaw` (rad),
    its state at the first planning iteration. `polygons` maps each lane to its shapely polygon."""
    from str2_jax.sim import dynamics
    from str2_jax.sim.scene import box_polygon

    if len(scenario.map.successors) == 0:
        # a map without a lane graph (ScenarioNet's nuScenes): the search could not leave the
        # starting lane, so the path is the route's lanes, as for the other centreline planners
        return [int(e) for e in scenario.route.lanes]
    direction = np.array([np.cos(yaw), np.sin(yaw)])
    rear_axle = np.asarray(centre, np.float64) - dynamics.REAR_AXLE_TO_CENTRE * direction
    order, blocks = route_lanes(scenario)
    if min(order) >= 0:  # every route lane has its roadblock listed: the garage's correction
        order, blocks = route_lanes(scenario, corrected_roadblocks(scenario, rear_axle, yaw))
    lanes = [e for b in order for e in blocks[b]]
    lane_block = {e: b for b in order for e in blocks[b]}
    footprint = box_polygon(*centre, yaw, dynamics.EGO_LENGTH, dynamics.EGO_WIDTH)
    start = starting_lane(scenario, lanes, polygons, rear_axle, yaw, centre, footprint)
    start = start if start >= 0 else lanes[0]  # no route lane has an area
    window = order[order.index(lane_block[start]) :][:SEARCH_DEPTH]
    m = scenario.map
    length = {e: polyline_length(m.element(e)) for e in lanes}
    successors = {e: [int(s) for s in m.successors_of(e)] for e in lanes}
    path, _ = dijkstra(successors, start, set(lanes), lane_block, window[-1], length)
    return path
