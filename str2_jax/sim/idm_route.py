"""The `idm` planner's path: nuPlan's IDMPlanner breadth-first search, once per scenario on the host.

nuplan-devkit's `IDMPlanner._initialize_ego_path` (at the first planning iteration): the starting
edge (`_get_starting_edge`: the first lane of the route's first two roadblocks whose polygon holds
the box centre, else the one nearest the footprint), then `BreadthFirstSearch.search` along the
lanes' successors through the lanes of the route's roadblocks, for a lane of the last roadblock at
exactly the depth of the route's length; without one, the path ends at the last lane the search
queued. The path keeps one lane per roadblock, so it cannot change lanes: where the Scenario's route
holds a lane change, the search fails and the path is the one the search last extended.

Transcribed with the devkit's quirks: the search keeps no visited set (a lane reached at two depths is
queued twice), and "the last lane queued" is the fallback, not the longest path. Where the devkit
asserts (fewer than two roadblocks), the route's one roadblock stands for both. A map without
successors (no lane graph: ScenarioNet's nuScenes) gets the route's lanes, as for PDM-Closed
(`pdm_route`): the search could not leave the starting lane there.
"""

from __future__ import annotations

import numpy as np

from str2_jax.data.scenario import Scenario
from str2_jax.sim import route_graph


def breadth_first(
    successors: dict[int, list[int]],
    start: int,
    candidates: set[int],
    lane_block: dict[int, int],
    target_block: int,
    target_depth: int,
) -> tuple[list[int], bool]:
    """`BreadthFirstSearch.search`: the lanes from `start` (depth 1) along successors within
    `candidates` to a lane of `target_block` at depth `target_depth`; if none, the path to the last
    lane queued. Returns the lanes and whether the target was met."""
    links = {e: [s for s in nxt if s in candidates] for e, nxt in successors.items()}

    def goal(lane: int, depth: int) -> bool:
        return lane_block[lane] == target_block and depth == target_depth

    return route_graph.breadth_first(links, start, goal, target_depth)


def path_lanes(scenario: Scenario, polygons: dict, centre: np.ndarray, yaw: float) -> list[int]:
    """The lanes of the `idm` planner's path for the ego box at `centre` (m) with heading `yaw`
    (rad), its state at the first planning iteration. `polygons` maps each lane to its shapely
    polygon."""
    from str2_jax.sim import dynamics
    from str2_jax.sim.scene import box_polygon

    if len(scenario.map.successors) == 0:
        return [int(e) for e in scenario.route.lanes]
    order, blocks = route_graph.route_lanes(scenario)
    first_two = order[:2] if len(order) >= 2 else order * 2
    footprint = box_polygon(*centre, yaw, dynamics.EGO_LENGTH, dynamics.EGO_WIDTH)
    # `_get_starting_edge`: the first lane of the first two roadblocks holding the box centre
    lanes = [e for b in first_two for e in blocks[b]]
    start = route_graph.holding_else_nearest(lanes, polygons, centre, footprint)
    start = start if start >= 0 else blocks[order[0]][0]  # no lane of the two has an area
    lane_block = {e: b for b in order for e in blocks[b]}
    # the target depth is one less where the search starts in the second roadblock
    offset = 1 if len(order) >= 2 and lane_block[start] == order[1] else 0
    m = scenario.map
    successors = {e: [int(s) for s in m.successors_of(e)] for e in lane_block}
    path, _ = breadth_first(
        successors, start, set(lane_block), lane_block, order[-1], len(order) - offset
    )
    return path
