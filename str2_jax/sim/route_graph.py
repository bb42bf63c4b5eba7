"""The route as graphs the planners search, built on the host: the route's roadblocks and their lanes
(`route_lanes`, the garage's `_load_route_dicts`), the lane a search starts from when no other rule
decides (`holding_else_nearest`), and the devkit's iterative breadth-first search (`breadth_first`)
that nuPlan's IDMPlanner runs over lanes and the garage's route correction over roadblocks."""

from __future__ import annotations

from collections import deque
from collections.abc import Callable

import numpy as np

from str2_jax.data.scenario import Scenario


def route_lanes(
    scenario: Scenario, roadblocks: list[int] | None = None
) -> tuple[list[int], dict[int, list[int]]]:
    """The route's roadblocks (the Scenario's, or `roadblocks`) in order, once each
    (`_load_route_dicts`), and the lanes of each (its interior edges, in map order). A route lane
    whose roadblock is not on the route stands for its own (key -1 - lane), in its place along the
    route's lanes."""
    m = scenario.map
    listed = [int(b) for b in (scenario.route.roadblocks if roadblocks is None else roadblocks)]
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


def holding_else_nearest(lanes: list[int], polygons: dict, centre: np.ndarray, footprint) -> int:
    """The first of `lanes` whose polygon holds the box centre `centre` (m), else the one nearest the
    footprint (the first of equal distances); -1 if none has an area. nuPlan's IDMPlanner starts
    there (`_get_starting_edge`), and the garage where no lane holds the rear axle."""
    import shapely

    point, best, closest = shapely.Point(*centre), -1, np.inf
    for e in lanes:
        polygon = polygons.get(e)
        if polygon is None:
            continue
        if polygon.contains(point):
            return e
        distance = polygon.distance(footprint)
        if distance < closest:
            best, closest = e, distance
    return best


def breadth_first(
    links: dict[int, list[int]], start: int, goal: Callable[[int, int], bool], max_depth: int
) -> tuple[list[int], bool]:
    """The devkit's iterative breadth-first search (`BreadthFirstSearch.search`, and the garage's
    `BreadthFirstSearchRoadBlock.search`): from `start` (depth 1) along `links`, depth by depth, to
    the first node with `goal(node, depth)`, stopping past `max_depth`. It keeps no visited set (a node
    reached at two depths is queued twice), and without a goal its path ends at the last node queued
    (which may lie one past `max_depth`). Returns the path from `start` and whether a goal was met."""
    queue: deque[int | None] = deque([start, None])
    parent: dict[tuple[int, int], int | None] = {(start, 1): None}
    end, end_depth, depth, found = start, 1, 1, False
    while queue:
        current = queue.popleft()
        if depth > max_depth:
            break
        if current is None:  # the end of a depth's nodes
            depth += 1
            queue.append(None)
            if queue[0] is None:
                break
            continue
        if goal(current, depth):
            end, end_depth, found = current, depth, True
            break
        for nxt in links.get(current, ()):
            queue.append(nxt)
            parent[(nxt, depth + 1)] = current
            end, end_depth = nxt, depth + 1
    path = [end]
    while parent[(path[-1], end_depth)] is not None:
        path.append(parent[(path[-1], end_depth)])
        end_depth -= 1
    return path[::-1], found
