"""PDM-Closed's centreline (`sim.pdm_route`): the garage's Dijkstra search and starting lane on
hand-made lane graphs, and the scene's `pdm_centreline` where the route changes lanes."""

from __future__ import annotations

import numpy as np
import shapely

from str2_jax.sim import pdm_route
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


def _start(scenario, ego_y):
    from str2_jax.sim import dynamics
    from str2_jax.sim.scene import box_polygon, lane_polygon

    lanes = [0, 3]
    polygons = {e: shapely.Polygon(lane_polygon(scenario, e)) for e in lanes}
    centre = np.array([10.0, ego_y])
    rear = centre - np.array([dynamics.REAR_AXLE_TO_CENTRE, 0.0])
    footprint = box_polygon(*centre, 0.0, dynamics.EGO_LENGTH, dynamics.EGO_WIDTH)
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


def test_pdm_centreline_keeps_the_starting_lane_where_the_route_changes_lanes():
    scene = _lane_change_scene(through_on_route=True)
    pdm = _points(scene, "pdm_centreline")
    np.testing.assert_allclose(pdm[:, 0], np.arange(201.0))  # a then c, 1 m apart
    np.testing.assert_allclose(pdm[:, 1:], 0.0)
    route = _points(scene, "centreline")
    assert route[-1, 1] == 3.5 and len(route) != len(pdm)  # the route's lanes end on d

    scene = _lane_change_scene(through_on_route=False)
    pdm = _points(scene, "pdm_centreline")
    np.testing.assert_allclose(pdm[:, 0], np.arange(101.0))  # a alone
    np.testing.assert_allclose(pdm[:, 1], 0.0)


def test_pdm_centreline_on_a_map_without_successors_is_the_route():
    """A map with no lane graph (ScenarioNet's nuScenes) gets the route's lanes: the search
    could not leave the starting lane."""
    lanes = [{"name": "a", "x": (0, 100)}, {"name": "b", "x": (100, 200)}]
    scene, _ = scene_arrays(straight_lanes(lanes, 10.0 + np.arange(101.0)))
    np.testing.assert_array_equal(_points(scene, "pdm_centreline"), _points(scene, "centreline"))
    assert len(_points(scene, "centreline")) == 201


def test_a_route_lane_without_a_listed_roadblock_stands_for_its_own_in_its_place():
    """Lanes a -> b -> c, the route's roadblocks listing a's and c's only: b is a roadblock of its own
    between them, and the search goes a, b, c."""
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
    order, blocks = pdm_route.route_lanes(scenario)
    assert order == [int(listed[0]), -1 - b, int(listed[1])]
    assert blocks[-1 - b] == [b]
    pdm = _points(scene_arrays(scenario)[0], "pdm_centreline")
    np.testing.assert_allclose(pdm[:, 0], np.arange(251.0))
