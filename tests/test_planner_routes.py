"""The planners' paths on hand-made lane graphs: PDM-Closed's centreline (`sim.pdm_route`: the
garage's Dijkstra search and starting lane) and the `idm` planner's (`sim.idm_route`: nuPlan's
IDMPlanner breadth-first search and starting edge), and the scene's paths where the route changes
lanes."""

from __future__ import annotations

import numpy as np
import shapely

from str2_jax.sim import idm_route, pdm_route, route_graph
from str2_jax.sim.scene import scene_arrays
from tests.helpers.sim_world import straight_lanes


def _search(successors, length, blocks, target, start=0):
    lanes = set(length)
    return pdm_route.dijkstra(successors, start, lanes, blocks, target, length)


def test_dijkstra_takes_the_cheapest_path_to_the_target_roadblock():
    """0 -> 1 (50 m) -> 3 (10 m) costs 1 + 60; 0 -> 2 (10 m) -> 4 (100 m) costs 1 + 110; 3 and 4 are
    in the target roadblock 9. A successor outside the candidates (5) is never entered."""
    successors = {0: [5, 1, 2], 1: [3], 2: [4]}
    length = {0: 20.0, 1: 50.0, 2: 10.0, 3: 10.0, 4: 100.0}
    blocks = {0: 0, 1: 1, 2: 1, 3: 9, 4: 9}
    assert _search(successors, length, blocks, 9) == ([0, 1, 3], True)
    length[2] = 1.0  # now 0 -> 2 -> 4 costs 1 + 101 against 1 + 60: still 0 -> 1 -> 3
    assert _search(successors, length, blocks, 9) == ([0, 1, 3], True)
    length[4] = 5.0  # 1 + 6 against 1 + 60
    assert _search(successors, length, blocks, 9) == ([0, 2, 4], True)


def test_dijkstra_without_a_path_ends_at_the_cheapest_of_the_deepest_lanes():
    """No lane reaches roadblock 9: of the lanes expanded at the largest depth (3 and 4, depth 3),
    the cheaper; a start with no candidate successor is its own path."""
    successors = {0: [1, 2], 1: [3], 2: [4]}
    length = {0: 5.0, 1: 10.0, 2: 10.0, 3: 30.0, 4: 20.0}
    blocks = {e: e for e in length}
    assert _search(successors, length, blocks, 9) == ([0, 2, 4], False)
    length[3] = 15.0
    assert _search(successors, length, blocks, 9) == ([0, 1, 3], False)
    assert _search({0: [7]}, {0: 5.0}, {0: 0}, 9) == ([0], False)


def _breadth_first(successors, blocks, target, depth, start=0):
    return idm_route.breadth_first(successors, start, set(blocks), blocks, target, depth)


def test_breadth_first_wants_the_target_roadblock_at_the_route_s_depth():
    """3 is in the target roadblock 9, reached at depth 3 by 0 -> 2 -> 3 and at depth 4 by
    0 -> 1 -> 2 -> 3 (the search keeps no visited set, so 2 is queued at depths 2 and 3): with the
    target depth 4 only the longer path is found; with 3 the shorter. A successor outside the
    candidates (5) is never entered."""
    successors = {0: [1, 2, 5], 1: [2], 2: [3]}
    blocks = {0: 0, 1: 1, 2: 2, 3: 9}
    assert _breadth_first(successors, blocks, 9, 4) == ([0, 1, 2, 3], True)
    assert _breadth_first(successors, blocks, 9, 3) == ([0, 2, 3], True)


def test_breadth_first_without_a_path_ends_at_the_last_lane_queued():
    """No lane reaches roadblock 9: the path ends at the lane queued last, which is neither the
    longest path (0 -> 1 -> 3 with 3 queued before 2's successors: here 2 has none, so 3) nor
    bounded by the target depth (one lane past it)."""
    blocks = {e: e for e in range(5)}
    assert _breadth_first({0: [1, 2], 1: [3]}, blocks, 9, 5) == ([0, 1, 3], False)
    assert _breadth_first({0: [1, 2]}, blocks, 9, 5) == ([0, 2], False)
    assert _breadth_first({0: [1], 1: [2], 2: [3]}, blocks, 9, 2) == ([0, 1, 2], False)
    assert _breadth_first({0: [7]}, {0: 0}, 9, 3) == ([0], False)


def test_the_starting_edge_is_the_first_holding_the_box_centre_else_the_nearest():
    """nuPlan's IDMPlanner tests the box centre (not the rear axle) and takes the first lane that
    holds it, whatever its heading; off every lane, the one nearest the footprint."""
    scenario, a, b = _two_lanes(0.5, 1.0, first_heading=0.2)  # both hold y 0.5
    assert _start(scenario, 0.5, "idm") == a
    assert _start(scenario, 2.0, "idm") == b  # a spans y -1.75..1.75, b -0.75..2.75
    scenario, a, b = _two_lanes(6.5, 10.0)
    assert _start(scenario, 6.5, "idm") == b
    scenario, a, b = _two_lanes(3.0, 10.0)
    assert _start(scenario, 3.0, "idm") == a


def _two_lanes(ego_y: float, second_y: float, first_heading: float = 0.0):
    """Lanes a (y 0, its baseline turned by first_heading about its start) and b (at second_y),
    both from x 0 to 100 (their polygons from the unturned boundaries); the ego's box centre at
    x 10."""
    scenario = straight_lanes(
        [{"name": "a", "x": (0, 100)}, {"name": "b", "x": (0, 100), "y": second_y}],
        10.0 + np.zeros(101),
        ego_y,
    )
    m = scenario.map
    lo, hi = m.offsets[0], m.offsets[1]  # lane a is element 0, b element 3
    d = m.points[hi - 1] - m.points[lo]
    c, s = np.cos(first_heading), np.sin(first_heading)
    m.points[hi - 1] = m.points[lo] + np.array([c * d[0] - s * d[1], s * d[0] + c * d[1]])
    return scenario, 0, 3


def _start(scenario, ego_y, planner="pdm_closed"):
    from str2_jax.sim import dynamics
    from str2_jax.sim.scene import box_polygon, lane_polygon

    lanes = [0, 3]
    polygons = {e: shapely.Polygon(lane_polygon(scenario, e)) for e in lanes}
    centre = np.array([10.0, ego_y])
    rear = centre - np.array([dynamics.REAR_AXLE_TO_CENTRE, 0.0])
    footprint = box_polygon(*centre, 0.0, dynamics.EGO_LENGTH, dynamics.EGO_WIDTH)
    if planner == "idm":
        return route_graph.holding_else_nearest(lanes, polygons, centre, footprint)
    return pdm_route.starting_lane(scenario, lanes, polygons, rear, 0.0, centre, footprint)


def test_the_starting_lane_is_the_one_holding_the_rear_axle_with_the_smallest_heading_error():
    """a and b overlap (b 1 m to the left of a): the rear axle at y 0.5 is in both. With a's
    baseline turned 0.2 rad, b (heading 0, the ego's) is the start though a comes first; with
    equal errors the first in route order, a."""
    scenario, a, b = _two_lanes(0.5, 1.0, first_heading=0.2)
    assert _start(scenario, 0.5) == b
    scenario, a, b = _two_lanes(0.5, 1.0)
    assert _start(scenario, 0.5) == a


def test_the_starting_lane_without_one_holding_the_rear_axle_is_the_nearest_to_the_footprint():
    """The ego at y 6.5 is off both lanes (a: y -1.75..1.75, b at y 10: 8.25..11.75): b's polygon
    is 0.6 m from the footprint (whose left side is at 7.65), a's 3.6 m."""
    scenario, a, b = _two_lanes(6.5, 10.0)
    assert _start(scenario, 6.5) == b
    scenario, a, b = _two_lanes(3.0, 10.0)  # now a is 0.1 m away, b 4.1 m
    assert _start(scenario, 3.0) == a


def _lane_change_scene(through_on_route: bool):
    """Roadblocks R0 = {a (y 0), b (y 3.5)} on x 0..100 and R1 = {c (y 0), d (y 3.5)} on 100..200;
    a -> c, b -> d. The ego starts in a; the route's lanes are a, b, d (a lane change in R0). With
    c in R1 the garage's search goes a -> c; without c in R1 (c its own roadblock, off the route)
    a has no successor on the route and the path is a alone."""
    lanes = [
        {"name": "a", "x": (0, 100), "successors": ["c"]},
        {"name": "b", "x": (0, 100), "y": 3.5, "successors": ["d"], "block_with": "a"},
        {"name": "d", "x": (100, 200), "y": 3.5},
        {"name": "c", "x": (100, 200), "route": False}
        | ({"block_with": "d"} if through_on_route else {}),
    ]
    scenario = straight_lanes(lanes, 10.0 + np.arange(101.0))
    scene, _ = scene_arrays(scenario)
    return scene


def _points(scene, prefix):
    n = int(getattr(scene, prefix + "_valid").sum())
    return np.asarray(getattr(scene, prefix))[:n]


def test_both_paths_keep_the_starting_lane_where_the_route_changes_lanes():
    """The route's lanes a, b, d change lanes in R0; PDM-Closed's and the `idm` planner's paths
    (where the latter followed the route's lanes before IDM_VERSION 2) stay on a."""
    scene = _lane_change_scene(through_on_route=True)
    for path in ("pdm_centreline", "centreline"):
        points = _points(scene, path)
        np.testing.assert_allclose(points[:, 0], np.arange(201.0))  # a then c, 1 m apart
        np.testing.assert_allclose(points[:, 1:], 0.0)

    scene = _lane_change_scene(through_on_route=False)
    for path in ("pdm_centreline", "centreline"):
        points = _points(scene, path)
        np.testing.assert_allclose(points[:, 0], np.arange(101.0))  # a alone
        np.testing.assert_allclose(points[:, 1], 0.0)


def test_both_paths_on_a_map_without_successors_are_the_route():
    """A map with no lane graph (ScenarioNet's nuScenes) gets the route's lanes: the searches
    could not leave the starting lane."""
    lanes = [{"name": "a", "x": (0, 100)}, {"name": "b", "x": (100, 200)}]
    scene, _ = scene_arrays(straight_lanes(lanes, 10.0 + np.arange(101.0)))
    for path in ("pdm_centreline", "centreline"):
        points = _points(scene, path)
        np.testing.assert_allclose(points[:, 0], np.arange(201.0))


def test_a_route_lane_without_a_listed_roadblock_stands_for_its_own_in_its_place():
    """Lanes a -> b -> c, the route's roadblocks listing a's and c's only: b is a roadblock of its own
    between them, and both searches go a, b, c."""
    import dataclasses

    lanes = [
        {"name": "a", "x": (0, 100), "successors": ["b"]},
        {"name": "b", "x": (100, 150), "successors": ["c"]},
        {"name": "c", "x": (150, 250)},
    ]
    scenario = straight_lanes(lanes, 10.0 + np.arange(101.0))
    b = int(scenario.route.lanes[1])
    listed = scenario.route.roadblocks[[0, 2]]
    scenario = dataclasses.replace(
        scenario, route=dataclasses.replace(scenario.route, roadblocks=listed)
    )
    order, blocks = route_graph.route_lanes(scenario)
    assert order == [int(listed[0]), -1 - b, int(listed[1])]
    assert blocks[-1 - b] == [b]
    scene = scene_arrays(scenario)[0]
    for path in ("pdm_centreline", "centreline"):
        np.testing.assert_allclose(_points(scene, path)[:, 0], np.arange(251.0))


def _corrected(scenario):
    """The garage's corrected route roadblocks for the ego at START (heading 0 along +x)."""
    from str2_jax.sim import dynamics
    from str2_jax.sim.scene import START

    a = scenario.agents
    axle = np.array([a.x[0, START] - dynamics.REAR_AXLE_TO_CENTRE, a.y[0, START]], np.float64)
    return pdm_route.corrected_roadblocks(scenario, axle, 0.0)


def _blocks(scenario, *lanes):
    return [int(scenario.map.parent[3 * k]) for k in lanes]  # straight_lanes: lane k is element 3k


def test_the_route_correction_fills_a_missing_roadblock_between_unlinked_neighbours():
    """a -> b -> c with b's roadblock missing from the route: the search inserts it, and the
    centreline runs a, b, c (without the correction, a has no successor on the route: a alone)."""
    lanes = [
        {"name": "a", "x": (0, 100), "successors": ["b"]},
        {"name": "b", "x": (100, 150), "successors": ["c"], "route": False},
        {"name": "c", "x": (150, 250)},
    ]
    scenario = straight_lanes(lanes, 10.0 + np.arange(101.0))
    assert _corrected(scenario) == _blocks(scenario, 0, 1, 2)
    pdm = _points(scene_arrays(scenario)[0], "pdm_centreline")
    np.testing.assert_allclose(pdm[:, 0], np.arange(251.0))


def test_the_route_correction_joins_an_off_route_start():
    """The ego starts on z, off the route a -> b. z leads into a: the backward search from a finds
    z, prepended (the centreline starts under the ego, not 80 m ahead on a). z leading into b
    instead (a unreachable backward): the forward search from z meets b, and the route is z, b."""
    ego = 10.0 + np.arange(101.0)
    lanes = [
        {"name": "z", "x": (0, 100), "successors": ["a"], "route": False},
        {"name": "a", "x": (100, 200), "successors": ["b"]},
        {"name": "b", "x": (200, 300)},
    ]
    scenario = straight_lanes(lanes, ego)
    assert _corrected(scenario) == _blocks(scenario, 0, 1, 2)
    pdm = _points(scene_arrays(scenario)[0], "pdm_centreline")
    np.testing.assert_allclose(pdm[:, 0], np.arange(301.0))

    lanes = [
        {"name": "z", "x": (0, 100), "successors": ["b"], "route": False},
        {"name": "a", "x": (0, 100), "y": 10.0, "successors": ["b"]},
        {"name": "b", "x": (100, 200)},
    ]
    scenario = straight_lanes(lanes, ego)
    assert _corrected(scenario) == _blocks(scenario, 0, 2)


def test_the_route_correction_cuts_the_route_at_a_connector_overlapping_an_earlier_one():
    """Connectors c1 (x 100..120) and c2 (x 110..130, overlapping c1 by 10 x 3.5 m²) on the route
    a, c1, b, c2: the route ends before c2. Overlapping by 1 m² or less is no loop."""

    def route(c2_x):
        lanes = [
            {"name": "a", "x": (0, 100), "successors": ["c1"]},
            {"name": "c1", "x": (100, 120), "connector": True, "successors": ["b"]},
            {"name": "b", "x": (120, 200), "successors": ["c2"]},
            {"name": "c2", "x": c2_x, "connector": True, "y": 0.0},
        ]
        scenario = straight_lanes(lanes, 10.0 + np.arange(101.0))
        return _corrected(scenario), _blocks(scenario, 0, 1, 2, 3)

    corrected, blocks = route((110, 130))
    assert corrected == blocks[:3]
    corrected, blocks = route((119.8, 130))  # 0.2 x 3.5 = 0.7 m²
    assert corrected == blocks
