"""PDM-Closed's centreline: the lanes its proposals follow, found once per scenario on the host.

The garage (tuplan_garage, `AbstractPDMClosedPlanner._update_proposal_manager`) builds its proposal
paths at the first planning iteration only and keeps them for the whole simulation: from the
starting lane (`AbstractPDMPlanner._get_starting_lane`) a Dijkstra search over the lanes of the
route's roadblocks (`utils/graph_search/dijkstra.py`) to the roadblock 29 after the starting one
(or the route's last), the lanes' baselines joined. So the path cannot change lanes: where the
Scenario's route holds a lane change, the expert's lanes and this path part.

Transcribed from the garage's code, with its tie-breaks (the first of equal costs in queue order,
the first lane in route order); `scene_arrays` resamples the lanes found into the scene's
`pdm_centreline`. Not reproduced: the route correction of the first iteration
(`route_roadblock_correction`: its breadth-first searches for an off-route start, unlinked
roadblocks and loops), so the route's roadblocks are the Scenario's as given; a route lane without
a roadblock stands for its own. A map without successors (no lane graph: ScenarioNet's nuScenes)
gets the route's lanes.
"""

from __future__ import annotations

import numpy as np

from str2_jax.data.geometry import polyline_length
from str2_jax.data.scenario import Scenario

SEARCH_DEPTH = 30  # roadblocks from the starting one the search may reach (the garage's default)


def route_lanes(scenario: Scenario) -> tuple[list[int], dict[int, list[int]]]:
    """The route's roadblocks in order, once each (`_load_route_dicts`), and the lanes of each (its
    interior edges, in map order). A route lane whose roadblock is not on the route stands for its own
    (key -1 - lane), in its place along the route's lanes."""
    m = scenario.map
    listed = [int(b) for b in scenario.route.roadblocks]
    keys = []
    for e in (int(e) for e in scenario.route.lanes):
        parent = int(m.parent[e])
        keys.append(parent if parent in listed else -1 - e)
    # the garage's order is the route's roadblocks'; with a lane of its own, the lanes' order
    order = list(dict.fromkeys(listed if min(keys, default=0) >= 0 else keys + listed))
    blocks = {
        b: [-1 - b] if b < 0 else [int(e) for e in np.flatnonzero(m.parent == b)] for b in order
    }
    return order, blocks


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
    point, closest = shapely.Point(*centre), np.inf
    for e in lanes:
        if polygons[e].contains(point):
            return e
        distance = polygons[e].distance(footprint)
        if distance < closest:
            best, closest = e, distance
    return best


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


def centreline_lanes(
    scenario: Scenario, polygons: dict, centre: np.ndarray, yaw: float
) -> list[int]:
    """The lanes of PDM-Closed's centreline for the ego box at `centre` (m) with heading `yaw` (rad),
    its state at the first planning iteration. `polygons` maps each route lane to its shapely
    polygon."""
    from str2_jax.sim import dynamics
    from str2_jax.sim.scene import box_polygon

    if len(scenario.map.successors) == 0:
        # a map without a lane graph (ScenarioNet's nuScenes): the search could not leave the
        # starting lane, so the path is the route's lanes, as for the other centreline planners
        return [int(e) for e in scenario.route.lanes]
    order, blocks = route_lanes(scenario)
    lanes = [e for b in order for e in blocks[b]]
    lane_block = {e: b for b in order for e in blocks[b]}
    direction = np.array([np.cos(yaw), np.sin(yaw)])
    rear_axle = np.asarray(centre, np.float64) - dynamics.REAR_AXLE_TO_CENTRE * direction
    footprint = box_polygon(*centre, yaw, dynamics.EGO_LENGTH, dynamics.EGO_WIDTH)
    start = starting_lane(scenario, lanes, polygons, rear_axle, yaw, centre, footprint)
    start = start if start >= 0 else lanes[0]  # no route lane has an area
    window = order[order.index(lane_block[start]) :][:SEARCH_DEPTH]
    m = scenario.map
    length = {e: polyline_length(m.element(e)) for e in lanes}
    successors = {e: [int(s) for s in m.successors_of(e)] for e in lanes}
    path, _ = dijkstra(successors, start, set(lanes), lane_block, window[-1], length)
    return path
