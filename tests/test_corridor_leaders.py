"""The IDM planners' leaders along their corridors (`sim.corridor`): the corridor's geometry
against shapely's square-capped buffer of the garage's and nuPlan's cut of the path; PDM-Closed's
proposals (`sim.pdm_leader`) on a crafted road against the reference's literal port of the garage's
PDMGenerator, with the fields its proposals share; and nuPlan's IDMPlanner's plan
(`planners.idm_planner`) against the reference's port of its occupancy-map leader."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import shapely

from str2_jax.data.scenario import AgentType, TrafficLight
from str2_jax.sim import corridor, dynamics, geometry, pdm, planners, reference, world
from str2_jax.sim.scene import START, scene_arrays
from tests.helpers.sim_world import road, to_device


def _bent_path(rng, n: int, spacing: float) -> np.ndarray:
    """A path [n, 3] of points `spacing` m apart whose heading drifts (up to 0.25 rad a point)."""
    heading = np.cumsum(rng.uniform(-0.25, 0.25, n))
    xy = np.cumsum(spacing * np.stack([np.cos(heading), np.sin(heading)], -1), 0)
    return np.c_[xy, heading]


@pytest.mark.parametrize("trim", ["garage", "devkit"])
def test_the_corridor_meets_what_shapelys_square_capped_buffer_intersects(trim):
    """Random bent paths (1 m apart, as the centreline; 0.3 m, as a slow model path), stretches
    of them (the garage's substring, `corridor`'s `box_meets` and `segment_meets`; nuPlan's
    `trim_path`, `trim_stretch`'s `stretch_meets_boxes` and `stretch_meets_segments`), and boxes
    and segments scattered around: against `LineString(stretch).buffer(w / 2,
    cap_style="square").intersects`, the boxes and segments placed mostly within a metre of the
    corridor's edge, where the two could disagree."""
    rng = np.random.default_rng(0)
    r = 0.5 * 2.297

    def garage(path, s, valid, s0, length, corners, p, q):
        c = corridor.corridor(path, s, valid, s0, length, r)
        boxes = jax.vmap(corridor.box_meets, in_axes=(None, 0))(c, corners)
        return boxes, jax.vmap(corridor.segment_meets, in_axes=(None, 0, 0))(c, p, q)

    def devkit(path, s, valid, s0, length, corners, p, q):
        st = corridor.trim_stretch(path, s, valid, s0, length, r)
        near_boxes = corridor.boxes_near_path(path, valid, corners, r)
        near_segments = corridor.edges_near_path(path, valid, p, q, r)
        boxes = corridor.stretch_meets_boxes(st, near_boxes, corners)
        return boxes, corridor.stretch_meets_segments(st, near_segments, p, q)

    meets = jax.jit(garage if trim == "garage" else devkit)
    got, want = [], []
    with jax.enable_x64(True):
        for trial in range(8):
            path = _bent_path(rng, 64, (1.0, 0.3)[trial % 2])
            s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(path[:, :2], axis=0), axis=-1))]
            s0, length = rng.uniform(0, s[-1] / 3), rng.uniform(2.0, s[-1])
            if trim == "garage":
                stretch = path[(s >= s0) & (s <= min(s0 + length, s[-1])), :2]
            else:
                stretch = reference.idm_trim_path(reference.Path(path[:, :2], s), s0, length)
            buffer = shapely.LineString(stretch).buffer(r, cap_style="square")
            # points near the buffer's boundary, on either side
            edge = np.asarray(shapely.get_coordinates(buffer.exterior))
            anchor = edge[rng.integers(0, len(edge), 200)] + rng.normal(0, 0.6, (200, 2))
            yaw = rng.uniform(-np.pi, np.pi, 200)
            size = rng.uniform(0.2, 2.5, (200, 2))
            corners = np.stack(
                [
                    reference.box_corners(*p, h, *d)
                    for p, h, d in zip(anchor, yaw, size, strict=True)
                ]
            )
            q = anchor + rng.uniform(-1.0, 1.0, (200, 2))
            boxes, segments = meets(
                *map(jnp.asarray, (path, s, np.ones(64, bool), s0, length, corners, anchor, q))
            )
            got += [np.asarray(boxes), np.asarray(segments)]
            want.append([buffer.intersects(shapely.Polygon(q)) for q in corners])
            want.append(
                [
                    buffer.intersects(shapely.LineString([a, b]))
                    for a, b in zip(anchor, q, strict=True)
                ]
            )
    got, want = np.concatenate(got), np.concatenate(want)
    assert 0.2 < want.mean() < 0.8  # both sides of the boundary are sampled
    # GEOS draws a round join's arc as a polygon (16 segments a quarter): at most 5.5 mm inside
    # the disc; a shape that close to a join's arc may differ
    assert (got != want).sum() <= 2, np.flatnonzero(got != want)


def _crafted_road():
    """The test road (limit 10 m/s, the ego at 8 m/s, its rear axle at x 14.5) with a red
    connector from x 60 and a vehicle at 8 m/s at the lane's left edge (its box 0.05 m into the
    centre path's corridor, 1.05 m into the left one's), level with the ego: it draws ahead of
    the slower proposals and falls behind the faster ones, which then follow the red lane."""
    t = np.arange(201) * 0.1
    beside = dict(x=12.0 + 8.0 * (t - 2.0), y=2.1, vx=8.0, width=2.0, type=AgentType.VEHICLE)
    red = np.full(201, TrafficLight.RED)
    return road(ego_speed=8.0, others=[beside], length=260.0, lights=red)


def _jax_proposals(scenario):
    with jax.enable_x64(True):
        scene = to_device(scene_arrays(scenario)[0])
        view = world.view(scene, world.initial_state(scene), False)
        # a new function each time: pdm.PROPOSAL_STEPS is read when the proposals are traced
        poses, _, _ = jax.jit(lambda s, v: pdm.pdm_proposals(s, v))(scene, view)
        return np.asarray(poses)


def test_the_proposals_follow_the_garages_leaders_and_share_their_fields(monkeypatch):
    """The 15 proposals equal the reference's literal port of PDMGenerator, whose one leader
    record per path the proposals write in turn: on the centre and left paths the fastest
    proposals, past the vehicle, follow the red lane with the speed of the slower proposal that
    follows the vehicle (8 m/s), and the fastest drives past the stop line. Each proposal alone
    (as the best one's continuation past 4 s) stops before it."""
    scenario = _crafted_road()
    w = reference.World(scenario)
    ego = reference.initial_ego(w)
    boxes = reference.observe(w, START, reference.init_agents(w), False)
    detail: dict = {}
    reference.plan_pdm_closed(w, START, ego, boxes, detail)
    want = np.array(detail["poses"])  # [15, 81, 3], proposal = lateral * 5 + speed
    got = _jax_proposals(scenario)
    assert got.shape == want.shape
    np.testing.assert_allclose(got[..., :2], want[..., :2], atol=1e-6)
    np.testing.assert_allclose(reference.principal_value(got[..., 2] - want[..., 2]), 0, atol=1e-9)
    stop = 60.0 - 4.049  # the rear axle where the ego's front meets the red connector
    reach = got[..., 0].max(-1)
    assert reach[4] > stop and reach[14] > stop  # the centre and left paths' fastest
    assert reach[5:10].max() < stop  # the right path's corridor misses the vehicle
    monkeypatch.setattr(pdm, "PROPOSAL_STEPS", 0)
    alone = _jax_proposals(scenario)
    assert alone[..., 0].max() < stop
    np.testing.assert_array_equal(alone[5:10], got[5:10])


@pytest.mark.parametrize("within", [True, False])
def test_the_red_lanes_observed_are_the_route_lanes_red_now_but_those_the_ego_was_within(within):
    red = np.full(201, TrafficLight.RED)
    with jax.enable_x64(True):
        scene = to_device(scene_arrays(road(ego_speed=8.0, length=200.0, lights=red))[0])
        L = scene.lane_valid.shape[0]
        ignored = jnp.zeros(L, bool).at[1].set(within)  # lane 1: the connector (x 0 .. 100)
        lanes = corridor.red_route_lanes(scene, jnp.asarray(START), ignored, jnp.zeros(2))
        valid = np.asarray(lanes.valid)
        assert valid.sum() == (0 if within else 1)
        if not within:
            k = int(np.flatnonzero(valid)[0])
            np.testing.assert_allclose(np.asarray(lanes.centroid[k]), [50.0, 0.0], atol=1e-9)
            ring = np.asarray(lanes.owner) == k
            assert ring.sum() == 4  # its polygon's four edges
            inside = geometry.inside_polygons(
                jnp.asarray([50.0, 0.0]), lanes.a, lanes.b, lanes.owner, valid.shape[0]
            )
            assert bool(inside[k])


def _idm_plans(scenario):
    """The IDMPlanner's plan at the first step: (JAX, reference) rear-axle poses [81, 3]."""
    w = reference.World(scenario)
    want = reference.plan_idm(
        w,
        START,
        reference.initial_ego(w),
        reference.observe(w, START, reference.init_agents(w), False),
    )
    with jax.enable_x64(True):
        scene = to_device(scene_arrays(scenario)[0])
        view = world.view(scene, world.initial_state(scene), False)
        got = np.asarray(jax.jit(planners.idm_planner)(scene, view).poses)
    return got, want


@pytest.mark.parametrize("case", ["nosing in", "red connector"])
def test_the_idm_planner_stops_for_what_meets_its_corridor(case):
    """nuPlan's IDMPlanner follows the nearest of what meets its corridor, by polygon distance: a
    stopped vehicle across the lane's edge whose box reaches 0.15 m into the corridor (its centre
    3.5 m off the path, which a rule on centres within half the widths, 2.15 m, would miss), or the
    polygon of the red connector from x 60. The plan equals the reference's port of
    `_get_leading_object` (shapely's buffer, union, intersects and distance) and ends with the
    ego's front short of the obstacle."""
    if case == "nosing in":
        across = dict(x=35.0, y=3.5, yaw=np.pi / 2, vx=0.0, length=5.0, width=2.0,
                      type=AgentType.VEHICLE)  # fmt: skip
        scenario, obstacle = road(ego_speed=8.0, others=[across], length=400.0), 34.0
    else:
        red = np.full(201, TrafficLight.RED)
        scenario, obstacle = road(ego_speed=8.0, length=260.0, lights=red), 60.0
    got, want = _idm_plans(scenario)
    np.testing.assert_allclose(got[:, :2], want[:, :2], atol=1e-6)
    np.testing.assert_allclose(reference.principal_value(got[:, 2] - want[:, 2]), 0, atol=1e-9)
    front = got[-1, 0] + dynamics.EGO_LENGTH / 2 + dynamics.REAR_AXLE_TO_CENTRE
    assert obstacle - 3.0 < front < obstacle  # it stops, about the IDM's 1 m minimum gap short
