"""The closed-loop simulator: each metric on a crafted history scored by hand, the tracker against
a float64 transcription of the devkit's, IDM behaviour, and batching that does not change scores."""

from __future__ import annotations

import types
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import shapely
from scipy.signal import savgol_filter

from str2_jax.data.scenario import AgentType, TrafficLight
from str2_jax.sim import (
    agents,
    corridor,
    dynamics,
    geometry,
    metrics,
    pdm,
    planners,
    reference,
    world,
)
from str2_jax.sim.scene import START, scene_arrays
from str2_jax.sim.world import PLAN_STEPS
from tests.helpers.sim_world import (
    fork,
    history,
    road,
    straight_lanes,
    synthetic_cache,
    to_device,
)

score = jax.jit(metrics.score)


def scored(scenario, samples):
    scene, _ = scene_arrays(scenario)
    S = samples.ego.x.shape[0]
    scene = scene._replace(horizon=np.int32(S + 1))
    assert samples.agents.valid.shape[1] == scene.agent_type.shape[0], "history and scene slots"
    return {k: float(v) for k, v in score(to_device(scene), to_device(samples))._asdict().items()}


def forward(S=151, speed=10.0):
    return np.arange(S) * speed * 0.1


# ---------------------------------------------------------------------- metrics by hand
def test_speed_limit_one_metre_per_second_over_for_five_of_fifteen_seconds():
    speed = np.where(np.arange(151) < 50, 11.0, 10.0)
    x = np.r_[0.0, np.cumsum(speed[:-1] * 0.1)]
    s = scored(road(speed_limit=10.0), history(x, speed=speed))
    assert s["speed_limit"] == pytest.approx(1 - 5 / (2.23 * 15), abs=1e-6)  # 0.8505
    assert s["no_collisions"] == s["drivable_area"] == s["driving_direction"] == 1.0


def test_cls_is_the_product_of_multipliers_times_the_weighted_mean():
    assert float(metrics.combine(1, 1, 1, 1, 0.5, 1, 1, 0)) == pytest.approx(0.71875)
    assert float(metrics.combine(0.5, 1, 1, 1, 1, 1, 1, 1)) == pytest.approx(0.5)


def test_a_stopped_ego_rear_ended_is_not_at_fault():
    S = 60
    follower = dict(
        x=30.0 + np.minimum(np.arange(S) * 0.5, 16.0), y=0.0, vx=5.0, type=AgentType.VEHICLE
    )
    others = [dict(x=0.0, type=AgentType.VEHICLE)]
    s = scored(road(others=others), history(np.full(S, 50.0), speed=0.0, agents=[follower]))
    assert s["no_collisions"] == 1.0 and s["ttc"] == 1.0


def test_a_moving_ego_into_a_stopped_vehicle_is_at_fault():
    S = 60
    parked = dict(x=40.0, y=0.0, vx=0.0)
    s = scored(
        road(others=[dict(x=0.0, type=AgentType.VEHICLE)]), history(forward(S), agents=[parked])
    )
    assert s["no_collisions"] == 0.0 and s["ttc"] == 0.0 and s["cls"] == 0.0


def test_one_cone_touched_for_ten_steps_halves_the_score_two_zero_it():
    S = 80
    x = forward(S)
    cone = dict(x=x[30] + 3.0, y=1.2, static=True, length=0.5, width=0.5,
                valid=(np.arange(S) >= 30) & (np.arange(S) < 40))  # fmt: skip
    cones = [dict(x=0.0, type=AgentType.CONE)]
    one = scored(road(others=cones), history(x, y=0.0, agents=[cone]))
    assert one["no_collisions"] == 0.5
    second = dict(cone, x=x[60] + 3.0, valid=np.arange(S) >= 60)
    two = scored(road(others=cones * 2), history(x, agents=[cone, second]))
    assert two["no_collisions"] == 0.0


@pytest.mark.parametrize(("outside", "expected"), [(0.5, 0.0), (0.2, 1.0)])
def test_a_corner_outside_the_drivable_area(outside, expected):
    y = 1.75 + outside - dynamics.EGO_WIDTH / 2
    s = scored(road(), history(forward(80), y=y))
    assert s["drivable_area"] == expected


@pytest.mark.parametrize(("back", "expected"), [(3.0, 0.5), (1.5, 1.0), (7.0, 0.0)])
def test_driving_backwards_within_one_second(back, expected):
    x = np.r_[
        forward(40),
        forward(40)[-1] - np.linspace(0, back, 11)[1:],
        np.full(30, forward(40)[-1] - back),
    ]
    s = scored(road(), history(x))
    assert s["driving_direction"] == expected


def test_progress_is_the_ratio_to_the_expert_and_making_progress_needs_a_fifth():
    half = scored(road(ego_speed=10.0), history(forward(149, 5.0)))
    assert half["progress"] == pytest.approx(74.0 / 149.0, abs=2e-3)  # expert: 149 x 1 m
    assert half["making_progress"] == 1.0
    slow = scored(road(ego_speed=10.0), history(forward(149, 1.0)))
    assert slow["progress"] < 0.2 and slow["making_progress"] == 0.0


def _expert_log(x0: float = 0.5):
    """The ego's log: 1 m a step along y = 0 from x = x0 at START (the expert's 150 poses)."""
    return x0 + (np.arange(START + 151) - START).astype(np.float64)


def test_progress_runs_along_the_expert_roadblocks_and_a_skipped_one_counts_its_baseline():
    """Roadblocks R0 (lane a, x 0..100), R1 (connector b, 100..110), R2 (x 110..300, whose lane
    c starts at 112). The expert, 1 m a step from 0.5 to 149.5: 99 in R0, 1 + 9 in R1 (from the end
    of a), 0.5 into R2 (the rest of b; c's baseline is first reached at 112) and 37.5 on c: 147.
    The ego drives the same to 99.5, is at 110.5 on the next sample and stays: R1 skipped, so
    0.5 (the rest of a) + 10 (b, from a's end to c's start) + 0 (on c); 109.5 in all."""
    lanes = [
        dict(name="a", x=(-100.0, 100.0), successors=["b"]),
        dict(name="b", x=(100.0, 110.0), connector=True, successors=["c"]),
        dict(name="c", x=(112.0, 300.0), block=(110.0, 300.0)),
    ]
    ego = np.r_[0.5 + np.arange(100.0), np.full(49, 110.5)]
    s = scored(straight_lanes(lanes, _expert_log()), history(ego))
    assert s["progress"] == pytest.approx(109.5 / 147.0, abs=1e-5)


@pytest.mark.parametrize(("offset", "over"), [(3.5, 0.0), (7.5, 29 * 5.0)])
def test_the_route_keeps_a_lane_connector_within_five_metres(offset, over):
    """Connectors k1 (limit 20 from its lanes) and k2 beside it (limit 5, polygon from y = 1.75).
    The ego, at 10 m/s, moves from k1 into k2 at x = 120 with its centre at y = `offset`: 1.75 m
    from k1, the route keeps k1 (no overspeed); 5.75 m from it, it takes k2 (29 samples 5 m/s
    over)."""
    side = dict(y=5.5, y_range=(1.75, 9.25), limit=5.0, route=False)
    lanes = [
        dict(name="a", x=(-100.0, 100.0), successors=["k1"]),
        dict(name="k1", x=(100.0, 150.0), connector=True, successors=["d"]),
        dict(name="d", x=(150.0, 400.0)),
        dict(name="a2", x=(-100.0, 100.0), successors=["k2"], **side),
        dict(name="k2", x=(100.0, 150.0), connector=True, successors=["d2"], **side),
        dict(name="d2", x=(150.0, 400.0), **side),
    ]
    x = 0.5 + np.arange(149.0)
    s = scored(straight_lanes(lanes, _expert_log()), history(x, y=np.where(x > 120, offset, 0.0)))
    assert s["speed_limit"] == pytest.approx(1.0 - over / (2.23 * 148), abs=1e-6)


def test_connectors_the_ego_was_in_together_are_culled_to_the_one_it_ends_up_in():
    """Lane a (limit 20) leads into overlapping connectors k1 (no limit: its next lane has none)
    and k2 (20). The ego, at 20.5 m/s, runs 12 samples in a, 50 where both hold it and 87 in k2
    alone. `remove_extra_lane_connectors` turns the 50 [k1, k2] entries into [k2], so every
    sample is 0.5 m/s over (without it, k1 would be the first of them, and only 99 over)."""
    lanes = [
        dict(name="a", x=(-100.0, 100.0), successors=["k1", "k2"]),
        dict(name="k1", x=(100.0, 200.0), connector=True, successors=["d"], route=False),
        dict(name="d", x=(200.0, 400.0), limit=float("nan"), route=False),
        dict(name="k2", x=(100.0, 200.0), y=1.5, y_range=(-0.25, 3.25), connector=True,
             successors=["d2"]),
        dict(name="d2", x=(200.0, 400.0), y=1.5, y_range=(-0.25, 3.25)),
    ]  # fmt: skip
    x = 95.5 + 0.4 * np.arange(149)
    assert (x < 100).sum() == 12 and ((x > 100) & (x < 120)).sum() == 50
    h = history(x, y=np.where(x < 120, 1.0, 2.5), speed=20.5)
    s = scored(straight_lanes(lanes, _expert_log()), h)
    assert s["speed_limit"] == pytest.approx(1.0 - 149 * 0.5 / (2.23 * 148), abs=1e-6)


class _Lanes(NamedTuple):
    lane_is_connector: jax.Array


class _FakePolygon:
    """A lane polygon whose distance to the point (i, 0) is table[i, lane]."""

    def __init__(self, table, lane):
        self.table, self.lane = table, lane

    def distance(self, point):
        return float(self.table[int(point.x), self.lane])


def test_get_route_and_the_corners_route_equal_the_devkit_transcription_on_random_lane_graphs():
    """`metrics.lane_route` (both passes) and `metrics.corner_route` against `sim.reference`'s
    line-by-line transcriptions of nuPlan's `get_route` and `extract_corners_route`, over random
    lane graphs, connector flags and sequences of the lanes holding each pose (and corner)."""
    rng = np.random.default_rng(0)
    cases, L, S = 200, 6, 30
    conn = rng.random((cases, L)) < 0.5
    adj = rng.random((cases, L, L)) < 0.3
    holding = rng.random((cases, S, L)) < 0.25
    holding |= np.roll(holding, 1, axis=1) & (rng.random((cases, S, L)) < 0.5)  # lanes persist
    corners = rng.random((cases, S, 4, L)) < 0.3
    dist = rng.random((cases, S, L)) * 10.0
    junction = rng.random((cases, S)) < 0.3
    n = rng.integers(S // 2, S + 1, cases)
    with jax.enable_x64(False):
        route = jax.jit(
            jax.vmap(lambda c, h, near, j, k, a: metrics.lane_route(_Lanes(c), h, near, j, k, a))
        )(conn, holding, dist < metrics.CONNECTOR_STICKINESS, junction, n, adj)
        corner = jax.jit(jax.vmap(lambda c, h, a: metrics.corner_route(_Lanes(c), h, a)))(
            conn, corners, adj
        )
    for b in range(cases):
        successors = [sorted(np.flatnonzero(adj[b, i]).tolist()) for i in range(L)]
        w = types.SimpleNamespace(
            is_connector=conn[b].tolist(),
            successors=successors,
            predecessors=[[i for i in range(L) if j in successors[i]] for j in range(L)],
            polygons=[_FakePolygon(dist[b], k) for k in range(L)],
            in_intersection=lambda p, b=b: bool(junction[b, int(p[0])]),
        )
        points = np.stack([np.arange(S), np.zeros(S)], -1)[: n[b]]
        expected = reference.get_route(w, points, holding[b, : n[b]])
        got = [np.flatnonzero(r).tolist() for r in np.asarray(route[b, : n[b]])]
        assert got == expected, f"case {b}"
        expected = reference.corners_route(w, corners[b])
        got = [[set(np.flatnonzero(c).tolist()) for c in r] for r in np.asarray(corner[b])]
        assert got == expected, f"case {b}"


@pytest.mark.parametrize(("junction", "ttc"), [(False, 1.0), (True, 0.0)])
def test_pdm_ttc_counts_a_road_user_beside_the_ego_only_with_the_rear_axle_in_an_intersection(
    junction, ttc
):
    """The garage's `_calculate_ttc`: a still 1 m box at (2, 1.2), 31 degrees off the heading of a
    rear axle at the origin (neither ahead nor behind), meets the ego's box. In its lane it is
    ignored; with the rear axle inside an intersection polygon it fails TTC."""
    ring = [[-5.0, -5.0], [5.0, -5.0], [5.0, 5.0], [-5.0, 5.0]]
    scenario = straight_lanes(
        [dict(name="a", x=(-100.0, 100.0))], _expert_log(), intersections=[ring] if junction else []
    )
    scene = to_device(scene_arrays(scenario)[0])
    N = pdm.PROPOSAL_STEPS + 1
    z = jnp.zeros((1, N))
    states = dynamics.EgoState(
        x=z, y=z, heading=z, velocity=z + 10.0, acceleration=z, steering_angle=z,
        steering_rate=z, yaw_rate=z, yaw_acceleration=z,
    )  # fmt: skip
    one = lambda v: jnp.asarray([v])  # noqa: E731
    fc = pdm.Forecast(
        xy=jnp.tile(jnp.asarray([[[2.0, 1.2]]]), (PLAN_STEPS + 1, 1, 1)), yaw=one(0.0),
        speed=one(0.0), length=one(1.0), width=one(1.0), valid=one(True), static=one(False),
    )  # fmt: skip
    centreline = (scene.centreline, scene.centreline_s, scene.centreline_valid)
    scores = jax.jit(pdm.score_proposals)(scene, states, fc, centreline)
    assert float(scores.ttc[0]) == ttc


def _pdm_scores(scenario, x, y):
    """The PDM scorer on one proposal of rear-axle states at x, y [41] (heading 0, 10 m/s)."""
    scene = to_device(scene_arrays(scenario)[0])
    z = jnp.zeros((1, pdm.PROPOSAL_STEPS + 1))
    states = dynamics.EgoState(
        x=z + jnp.asarray(x), y=z + jnp.asarray(y), heading=z, velocity=z + 10.0, acceleration=z,
        steering_angle=z, steering_rate=z, yaw_rate=z, yaw_acceleration=z,
    )  # fmt: skip
    one = lambda v: jnp.asarray([v])  # noqa: E731
    fc = pdm.Forecast(
        xy=jnp.zeros((PLAN_STEPS + 1, 1, 2)), yaw=one(0.0), speed=one(0.0), length=one(1.0),
        width=one(1.0), valid=one(False), static=one(False),
    )  # fmt: skip
    centreline = (scene.centreline, scene.centreline_s, scene.centreline_valid)
    return jax.jit(pdm.score_proposals)(scene, states, fc, centreline)


@pytest.mark.parametrize(("split", "multiplier"), [(45.0, 1.0), (55.0, 0.0)])
def test_pdm_drives_on_the_lanes_of_roadblocks_meeting_nuplans_100_m_square(split, multiplier):
    """The garage's drivable-area map holds the lanes of the roadblocks that meet the square of
    half-side 50 m around the ego centre. A proposal to x = 60 m (front 64 m) from the origin
    ends in the second of two roadblocks split at `split`: inside the square at 45, drivable; wholly
    beyond it at 55, not (its corners are in a lane, but not one on the map)."""
    lanes = [
        dict(name="a", x=(-100.0, split), successors=["b"]),
        dict(name="b", x=(split, 300.0)),
    ]
    scores = _pdm_scores(straight_lanes(lanes, _expert_log()), 1.5 * np.arange(41), 0.0)
    assert float(scores.multiplier[0]) == multiplier


@pytest.mark.parametrize(("park", "multiplier"), [(True, 1.0), (False, 0.0)])
def test_pdm_counts_a_car_park_as_drivable(park, multiplier):
    """The garage's map adds the car parks (CARPARK_AREA) near the ego: a proposal that leaves its
    lane sideways onto one keeps the drivable multiplier; without it, it loses it. (Its centre stays
    in the lane, 1.5 m left of the baseline: off the route lanes it would lose driving direction.)"""
    ring = [[-20.0, 1.0], [80.0, 1.0], [80.0, 12.0], [-20.0, 12.0]]
    scenario = straight_lanes(
        [dict(name="a", x=(-100.0, 300.0))], _expert_log(), carparks=[ring] if park else []
    )
    y = np.clip(0.2 * np.arange(41), 0.0, 1.5)  # the left corners over the lane's edge at 1.75
    scores = _pdm_scores(scenario, 0.5 * np.arange(41), y)
    assert float(scores.multiplier[0]) == multiplier


def test_segments_meet_a_square_as_shapely_says():
    rng = np.random.default_rng(2)
    a, b = rng.uniform(-3, 3, (500, 2)), rng.uniform(-3, 3, (500, 2))
    b[:50, 0] = a[:50, 0]  # vertical
    b[50:100, 1] = a[50:100, 1]  # horizontal
    got = np.asarray(
        geometry.segments_meet_square(jnp.asarray(a), jnp.asarray(b), jnp.zeros(2), 1.0)
    )
    square = shapely.box(-1.0, -1.0, 1.0, 1.0)
    want = [square.intersects(shapely.LineString([p, q])) for p, q in zip(a, b, strict=True)]
    np.testing.assert_array_equal(got, want)


def test_pdm_observes_the_nearest_50_vehicles_25_pedestrians_10_bicycles_and_50_objects():
    """PDMObjectManager's caps per group, within 50 m of the ego centre: of 60 vehicles, 30
    pedestrians, 12 bicycles and 55 cones in random places (some beyond 50 m), the nearest of
    each group up to its cap."""
    rng = np.random.default_rng(1)
    types = np.repeat(
        [AgentType.VEHICLE, AgentType.PEDESTRIAN, AgentType.BICYCLE, AgentType.CONE],
        [60, 30, 12, 55],
    ).astype(np.int32)
    A = len(types)
    xy = rng.uniform(-45.0, 45.0, (A, 2))
    d = np.linalg.norm(xy, axis=-1)
    z = np.zeros(A)
    boxes = world.Boxes(
        xy=xy, yaw=z, velocity=np.zeros((A, 2)), length=z + 4.0, width=z + 2.0,
        valid=np.ones(A, bool), static=types == AgentType.CONE,
    )  # fmt: skip
    seen = jax.jit(pdm.nearest)(to_device(boxes), jnp.zeros(2), jnp.asarray(types))
    picked = {int(k) for k in np.flatnonzero(np.asarray(seen.valid))}
    got_xy = {tuple(np.round(v, 4)) for v in np.asarray(seen.xy)[np.asarray(seen.valid)]}
    expected = set()
    for kind, cap in ((AgentType.VEHICLE, 50), (AgentType.PEDESTRIAN, 25),
                      (AgentType.BICYCLE, 10), (AgentType.CONE, 50)):  # fmt: skip
        members = [j for j in np.argsort(d) if types[j] == kind and d[j] <= 50.0]
        expected |= {tuple(np.round(xy[j].astype(np.float32), 4)) for j in members[:cap]}
    assert len(picked) == len(expected) and got_xy == expected


def test_pdm_idm_brakes_on_its_first_step_behind_the_generators_zeroed_leader():
    """The garage's PDMGenerator holds a zeroed leader (arc length 0, still) at the first step and
    searches at even steps: on a free straight 200 m path from s = 10 m at the target 10 m/s the
    first step brakes at b = 3 m/s^2, then the IDM runs against the path's end. Written out by
    hand (PDM's IDM: a 1.5, b 3 m/s^2, exponent 10, s0 1 m, T 1.5 s)."""
    x = np.arange(201.0)
    with jax.enable_x64(True):
        path = jnp.asarray(np.stack([x, 0 * x, 0 * x], -1))
        none = jnp.zeros(1)
        fc = pdm.Forecast(
            xy=jnp.zeros((PLAN_STEPS + 1, 1, 2)), yaw=none, speed=none, length=none + 4.0,
            width=none + 2.0, valid=jnp.zeros(1, bool), static=jnp.zeros(1, bool),
        )  # fmt: skip
        no_red = corridor.RedLanes(
            a=jnp.zeros((1, 2)), b=jnp.zeros((1, 2)), owner=jnp.full(1, -1),
            centroid=jnp.zeros((1, 2)), valid=jnp.zeros(1, bool),
        )  # fmt: skip
        args = (path, jnp.asarray(x), jnp.ones(201, bool), jnp.asarray(10.0), jnp.asarray(10.0))
        got = np.asarray(pdm.unroll_path(*args, jnp.asarray([10.0]), fc, no_red, 10))[0]
    s, v, lead, want = 10.0, 10.0, 0.0, [10.0]
    for k in range(1, 11):
        if k % 2 == 0:
            lead = 200.0 - dynamics.EGO_LENGTH / 2  # the path's end: free driving
        s_star = 1.0 + 1.5 * v + v * v / (2.0 * np.sqrt(1.5 * 3.0))
        acc = 1.5 * (1.0 - (v / 10.0) ** 10 - (s_star / max(lead - s, 1.0)) ** 2)
        s, v = s + 0.1 * v, v + 0.1 * min(max(acc, -3.0), 1.5)
        want.append(s)
    np.testing.assert_allclose(got, want, atol=1e-9)
    assert want[2] - want[1] == pytest.approx(0.97)  # 9.7 m/s after the first step


def test_ttc_fails_for_a_vehicle_0_5_s_ahead_at_closing_speed():
    S = 60
    x = forward(S)
    ahead = dict(x=x + 5.176 / 2 + 4.5 / 2 + 4.0 - 8.0 * np.arange(S) * 0.1 * 0, vx=2.0, y=0.0)
    ahead["x"] = np.where(np.arange(S) < 20, x + 40.0, x + 40.0)  # constant gap: no collision
    s = scored(road(others=[dict(x=0.0, type=AgentType.VEHICLE)]), history(x, agents=[ahead]))
    assert s["ttc"] == 1.0  # 40 m ahead at 8 m/s closing: TTC 4 s
    near = dict(x=x + 2.588 + 2.25 + 3.0, vx=2.0)  # 3 m gap, 8 m/s closing: TTC 0.4 s
    s = scored(road(others=[dict(x=0.0, type=AgentType.VEHICLE)]), history(x, agents=[near]))
    assert s["ttc"] == 0.0 and s["no_collisions"] == 1.0


def test_comfort_fails_on_a_yaw_rate_above_the_bound():
    S = 100
    calm = scored(road(), history(forward(S)))
    assert calm["comfort"] == 1.0
    t = np.arange(S) * 0.1
    yaw = np.where(t > 4, 1.2 * np.minimum(t - 4, 0.5), 0.0)  # 1.2 rad/s for 0.5 s
    assert scored(road(), history(forward(S), yaw=yaw))["comfort"] == 0.0


@pytest.mark.parametrize(
    ("window", "order", "deriv"), [(8, 2, 0), (15, 2, 1), (5, 2, 1), (5, 3, 2)]
)
def test_savgol_equals_scipy_with_nuplans_windows(window, order, deriv):
    rng = np.random.default_rng(window)
    x = rng.normal(size=149)
    n = 131
    got = metrics.savgol(jnp.asarray(x), jnp.asarray(n), window, order, deriv, 0.1)
    want = savgol_filter(x[:n], window, order, deriv=deriv, delta=0.1)
    np.testing.assert_allclose(np.asarray(got)[:n], want, rtol=1e-5, atol=1e-5)
    assert np.all(np.asarray(got)[n:] == 0)


# ---------------------------------------------------------------------- the tracker
def devkit_step(state, poses, dt=0.1):
    """One TwoStageController step transcribed from nuplan-devkit (lqr.py, tracker_utils.py,
    kinematic_bicycle.py) in float64 with numpy loops and pinv."""
    x, y, h, v, a, steer, _omega = state
    L, hz = 3.089, 10
    wrap = lambda t: (t + np.pi) % (2 * np.pi) - np.pi  # noqa: E731
    D = np.diff(poses, axis=0)
    M = len(D)
    theta = poses[:-1, 2]
    A = np.zeros((2 * M, M))
    for k in range(M):
        A[2 * k : 2 * k + 2, 0] = [np.cos(theta[k]) * dt, np.sin(theta[k]) * dt]
        if k > 0:
            A[2 * k : 2 * k + 2, 1 : 1 + k] = np.array(
                [[np.cos(theta[k]) * dt**2], [np.sin(theta[k]) * dt**2]]
            )
    Dm = np.zeros((M - 2, M - 1))
    for i in range(M - 2):
        Dm[i, i], Dm[i, i + 1] = -1.0, 1.0
    R = np.hstack([np.zeros((M - 2, 1)), Dm])
    z = np.linalg.pinv(A.T @ A + 1e-4 * R.T @ R) @ A.T @ D[:, :2].flatten()
    vp = z[0] + np.insert(np.cumsum(z[1:] * dt), 0, 0.0)
    A2 = np.tri(M)
    A2[:, 0] = vp * dt
    for k in range(1, M):
        A2[k, 1:] *= vp[k] * dt**2
    Q = 1e-2 * np.eye(M)
    Q[0, 0] = 1e-10
    w = np.linalg.pinv(A2.T @ A2 + Q) @ A2.T @ wrap(D[:, 2])
    kp = w[0] + np.insert(np.cumsum(w[1:] * dt), 0, 0.0)
    xr, yr, hr = poses[0]
    e_lat = -(x - xr) * np.sin(hr) + (y - yr) * np.cos(hr)
    e_h = wrap(h - hr)
    v_ref = vp[min(hz, M - 1)]
    k_ref = kp[np.minimum(np.arange(hz), M - 1)]
    if v_ref <= 0.2 and v <= 0.2:
        u_a, u_d = -0.5 * (v - v_ref), 0.0
    else:
        u_a = -(10 / 11) * (v - v_ref)
        v_lin = (v + np.insert(np.cumsum(np.full(hz, u_a) * dt), 0, 0))[:hz]
        Am, B, g = np.eye(3), np.zeros(3), np.zeros(3)
        for k in range(hz):
            phi = np.array([[1, v_lin[k] * dt, 0], [0, 1, v_lin[k] * dt / L], [0, 0, 1]])
            Am, B, g = phi @ Am, phi @ B + [0, 0, dt], phi @ g + [0, -v_lin[k] * k_ref[k] * dt, 0]
        e = Am @ [e_lat, e_h, steer] + g
        e[1], e[2] = wrap(e[1]), wrap(e[2])
        u_d = -(B[0] * e[0] + 10 * B[1] * e[1]) / (B[0] ** 2 + 10 * B[1] ** 2 + 1)
    a_f = dt / (dt + 0.2) * (u_a - a) + a
    d_f = dt / (dt + 0.05) * ((dt * u_d + steer) - steer) + steer
    rate = (d_f - steer) / dt
    nx, ny, nh = (
        x + v * np.cos(h) * dt,
        y + v * np.sin(h) * dt,
        wrap(h + v * np.tan(steer) / L * dt),
    )
    nv = v + a_f * dt
    ns = np.clip(steer + rate * dt, -np.pi / 3, np.pi / 3)
    return np.array([nx, ny, nh, nv, a_f, ns, nv * np.tan(ns) / L])


def test_tracker_and_bicycle_equal_the_devkit_transcription():
    rng = np.random.default_rng(0)
    with jax.enable_x64(True):
        step = jax.jit(dynamics.track_and_propagate)
        for case in range(12):
            n = 81 if case % 2 else 41
            v = rng.uniform(0.0, 15.0)
            curv = rng.uniform(-0.05, 0.05)
            acc = rng.uniform(-2, 2)
            s = np.maximum(v * np.arange(n) * 0.1 + 0.5 * acc * (np.arange(n) * 0.1) ** 2, 0)
            heading = curv * s + rng.normal(0, 0.01)
            dx = np.diff(s, prepend=0.0)
            poses = np.stack(
                [np.cumsum(dx * np.cos(heading)), np.cumsum(dx * np.sin(heading)), heading], -1
            )
            if case == 0:
                v, poses = 0.1, np.repeat(poses[:1], n, 0)  # stopping branch
            state = np.array([rng.normal(0, 0.3), rng.normal(0, 0.3), heading[0] + rng.normal(0, 0.05),
                              v + rng.normal(0, 0.5), rng.normal(0, 0.5), rng.normal(0, 0.05), 0.0])  # fmt: skip
            ego = dynamics.EgoState(
                *(jnp.asarray(q) for q in state[:6]),
                jnp.asarray(0.0),
                jnp.asarray(state[6]),
                jnp.asarray(0.0),
            )
            got = step(ego, jnp.asarray(poses), jnp.asarray(n))
            got = np.array(
                [
                    got.x,
                    got.y,
                    got.heading,
                    got.velocity,
                    got.acceleration,
                    got.steering_angle,
                    got.yaw_rate,
                ]
            )
            np.testing.assert_allclose(
                got, devkit_step(state, poses), rtol=1e-9, atol=1e-9, err_msg=f"case {case}"
            )


@pytest.mark.parametrize("kind", ["devkit", "garage"])
def test_the_jerk_difference_is_each_codes_banded_matrix(kind):
    """The profile fit's jerk operator on (v_0, a_0 ..): [0 | banded] with the devkit's banded
    matrix, or with tuplan_garage's, whose slicing bug leaves a ridge (PDM-Closed's fit)."""
    banded = {
        "devkit": reference._banded_difference_matrix,
        "garage": reference._garage_banded_difference_matrix,
    }[kind]
    for m in (5, 12, 40):
        want = np.block([np.zeros((m - 2, 1)), banded(m - 2)])
        np.testing.assert_array_equal(np.asarray(dynamics.jerk_difference(m, kind)), want)


def test_a_straight_reference_is_tracked_to_within_five_centimetres():
    scenario = road(ego_speed=10.0)
    scene, _ = scene_arrays(scenario)
    out = jax.jit(lambda s: world.rollout(s, planners.log_replay, reactive=False))(to_device(scene))
    c = np.asarray(out.ego.centre())
    n = int(scene.horizon) - 1
    np.testing.assert_allclose(c[:n, :2], scene.ego_xy[20 : 20 + n], atol=0.05)


# ---------------------------------------------------------------------- IDM agents
def test_buffered_paths_and_their_distances_match_shapely():
    # nuPlan's agents measure gaps to flat-capped, round-joined shapely buffers of their paths:
    # geometry.Shape builds them from quads and capsules; over random bent paths and boxes its
    # distances equal shapely's on the same pieces (the reference's) to 1e-9 and GEOS's own buffer
    # to its arc polygons and input simplification (a few mm)
    from str2_jax.sim import geometry

    rng = np.random.default_rng(0)
    r = 1.1
    paths, boxes = [], []
    for _ in range(40):
        n = int(rng.integers(2, 12))
        heading = np.cumsum(rng.normal(0, 0.15, n))
        step = rng.uniform(0.3, 2.0, n)
        d = np.stack([step * np.cos(heading), step * np.sin(heading)], -1)
        paths.append(np.r_[[[0.0, 0.0]], np.cumsum(d, 0)])
        c = paths[-1][rng.integers(len(paths[-1]))] + rng.normal(0, 2.5, 2)
        boxes.append((c, rng.uniform(-3, 3)))
    with jax.enable_x64(True):

        def distance(pts, n, c, yaw):
            shape, cut = geometry.buffered_polyline(pts, n, jnp.asarray(r))
            corners = geometry.box_corners(c, yaw, jnp.asarray(4.5), jnp.asarray(2.0))
            return geometry.shape_distance(
                geometry.box_shape(corners, jnp.asarray(True)), shape
            ), cut

        padded = np.stack([np.r_[p, np.repeat(p[-1:], 12 - len(p), 0)] for p in paths])
        got, cut = jax.jit(jax.vmap(distance))(
            padded, np.array([len(p) for p in paths]), np.stack([c for c, _ in boxes]),
            np.array([y for _, y in boxes]),
        )  # fmt: skip
    cut = np.asarray(cut)  # more segments within the end zone than the slots (0.3 m ones)
    assert 0 < cut.sum() <= 4
    for p, (c, yaw), g, short in zip(paths, boxes, np.asarray(got), cut, strict=True):
        box = reference.box(c[0], c[1], yaw, 4.5, 2.0)
        pieces = reference.Pieces(*reference.buffered(p, r))
        assert g == pytest.approx(
            reference.pieces_distance(pieces, reference.Pieces([box], [])), abs=1e-9
        )
        geos = shapely.LineString(p).buffer(r, cap_style="flat").distance(box)
        assert short or g == pytest.approx(geos, abs=5e-3)


#: rollouts run long at the suite's XLA setting (LLVM optimisation off, conftest): compiled with it on
FAST = {"xla_backend_optimization_level": 1}


def run(scenario, planner=planners.log_replay, reactive=True, sequential=True, steps=None):
    scene, _ = scene_arrays(scenario)
    steps = steps or int(scene.horizon) - 1
    fn = jax.jit(lambda s: world.rollout(s, planner, reactive, sequential, steps=steps))
    out = fn.lower(to_device(scene)).compile(FAST)(to_device(scene))
    return scene, jax.tree.map(np.asarray, out)


def test_an_idm_follower_settles_at_the_equilibrium_gap():
    v = 5.0
    # the lane limit (the IDM target) far above v: the equilibrium gap is s0 + v T, measured as nuPlan
    # does from the follower's projected footprint, which reaches v T beyond its box: so the boxes
    # settle s0 + 2 v T apart
    behind = dict(x=-12.0 + v * np.arange(201) * 0.1, vx=v, type=AgentType.VEHICLE)
    _scene, out = run(road(ego_speed=v, others=[behind], speed_limit=1000.0))
    ego_x = out.ego.centre()[:, 0]
    gap = ego_x - out.agents.xy[:, 0, 0] - dynamics.EGO_LENGTH / 2 - 4.5 / 2
    assert gap[-1] == pytest.approx(1.0 + 2 * v * 1.5, abs=0.2)


def test_a_braking_leader_causes_no_collision():
    t = np.arange(201) * 0.1
    speed = np.where(t < 4, 10.0, np.maximum(10.0 - 4.0 * (t - 4), 0.0))
    x = np.r_[0.0, np.cumsum(speed[:-1] * 0.1)]
    behind = dict(x=x - 20.0, vx=10.0, type=AgentType.VEHICLE)
    scenario = road(ego_speed=10.0, others=[behind])
    scenario = scenario.__class__(**{**scenario.__dict__})
    scenario.agents.x[0] = x.astype(np.float32)
    scenario.agents.vx[0] = speed.astype(np.float32)
    _scene, out = run(scenario)
    ego_x = out.ego.centre()[:, 0]
    gap = ego_x - out.agents.xy[:, 0, 0] - dynamics.EGO_LENGTH / 2 - 4.5 / 2
    # nuPlan measures the gap from the follower's footprint (v T ahead of its box), which shrinks
    # as it slows: it creeps up on the stopped ego, still at 0.2 m/s 12 s after the ego stopped
    assert gap.min() > 0.5 and out.agents.velocity[-1, 0, 0] == pytest.approx(0.0, abs=0.25)


def test_idm_agents_stop_at_red_and_go_on_green():
    t = np.arange(201) * 0.1
    lights = np.where(t < 12, TrafficLight.RED, TrafficLight.GREEN)
    # the connector at x = 100; the agent 60 m before it at the first step; the ego within 100 m
    agent = dict(x=20.0 + 10 * t, vx=10.0, type=AgentType.VEHICLE)
    _scene, out = run(road(ego_speed=1.0, others=[agent], lights=lights, length=300.0))
    ax = out.agents.xy[:, 0, 0]
    red = np.arange(len(ax)) < 100  # samples before t = 12 s (sample i is t = 2 + i / 10)
    assert out.agents.valid[red, 0].all()
    assert ax[red].max() < 100.0 - 4.5 / 2
    assert ax[~red & out.agents.valid[:, 0]].max() > 110.0  # then gone, 100 m from the ego


@pytest.mark.parametrize("stop_line", [True, False])
def test_a_light_turning_red_on_an_agents_route_stops_it_at_the_stop_line(stop_line):
    # the agent 30 m before the connector: its route takes the connector at once (20 m + its
    # target 10 m/s x 1.5 s ahead), on green; the light turns red 0.5 s later. nuPlan's agents then stop for the
    # connector's stop line; a connector without one (AV2's maps have none) they drive through
    t = np.arange(201) * 0.1
    lights = np.where(t < 2.5, TrafficLight.GREEN, TrafficLight.RED)
    agent = dict(x=58.0 + 6 * t, vx=6.0, type=AgentType.VEHICLE)  # 9 m to stop at b = 2 m/s^2
    scenario = road(ego_speed=5.0, others=[agent], lights=lights, length=300.0, stop_line=stop_line)
    with jax.enable_x64(True):
        _scene, out = run(scenario)
    ax, v = out.agents.xy[:, 0, 0], out.agents.velocity[:, 0]
    if stop_line:  # it creeps up to it (the footprint's gap shrinks with the speed)
        assert ax.max() + 4.5 / 2 < 99.0 and np.hypot(*v[-1]) < 0.5
    else:
        assert ax.max() > 110.0
    history = reference.rollout(scenario, "log_replay", reactive=True)
    n = min(len(ax), len(history["agent_xy"]))
    np.testing.assert_allclose(ax[:n], history["agent_xy"][:n, 0, 0], atol=1e-9)


@pytest.mark.parametrize(
    "straight, left, turns",
    [
        (TrafficLight.GREEN, TrafficLight.GREEN, False),  # the straightest lane
        (TrafficLight.RED, TrafficLight.GREEN, True),  # the one that may be entered
        (TrafficLight.YELLOW, TrafficLight.RED, None),  # none: the route ends, it stops there
    ],
)
def test_an_idm_agents_route_grows_into_the_straightest_lane_it_may_enter(straight, left, turns):
    scenario = fork(straight, left)
    with jax.enable_x64(True):
        _scene, out = run(scenario)
    x, y = out.agents.xy[:, 0, 0], out.agents.xy[:, 0, 1]
    if turns is None:
        assert x.max() + 4.5 / 2 < 100.0 and np.abs(y).max() < 1e-9
    elif turns:
        assert y.max() > 15.0
    else:
        assert x.max() > 130.0 and np.abs(y).max() < 1e-9
    history = reference.rollout(scenario, "log_replay", reactive=True)
    n = min(len(x), len(history["agent_xy"]))
    np.testing.assert_allclose(out.agents.xy[:n, 0], history["agent_xy"][:n, 0], atol=1e-9)


def test_sequential_and_parallel_agents_agree_on_a_free_road_and_differ_in_a_queue(monkeypatch):
    queue = [
        dict(x=-10.0 - 8.0 * k + 10 * np.arange(201) * 0.1, vx=10.0, type=AgentType.VEHICLE)
        for k in range(4)
    ]
    scenario = road(ego_speed=8.0, others=queue)
    # 8 s: the parallel update runs every slot's turn (64), the costly part of the CPU run; the two
    # updates move the queue alike for its first 4 s (measured) and apart later
    _, seq = run(scenario, sequential=True, steps=80)
    _, par = run(scenario, sequential=False, steps=80)
    assert np.all(seq.agents.valid[:, :4])
    lead_seq, lead_par = seq.agents.xy[:, 0, 0], par.agents.xy[:, 0, 0]
    np.testing.assert_allclose(lead_seq, lead_par)  # the first one sees no agent moved before it
    assert np.abs(seq.agents.xy[:, 3, 0] - par.agents.xy[:, 3, 0]).max() > 1e-6
    # the parallel update as one vmap over every slot (accelerators' default) equals the loop (CPU's)
    monkeypatch.setattr(agents, "VECTORIZE_PARALLEL", True)
    _, vmapped = run(scenario, sequential=False, steps=12)
    np.testing.assert_array_equal(vmapped.agents.valid, par.agents.valid[:12])
    for field in ("xy", "yaw", "velocity"):
        got, want = getattr(vmapped.agents, field), getattr(par.agents, field)[:12]
        np.testing.assert_allclose(got, want, atol=1e-5, err_msg=field)


# ---------------------------------------------------------------------- batching
def test_a_scenario_alone_equals_it_inside_a_padded_batch_without_recompiling():
    from str2_jax import simulate
    from str2_jax.data.sources import synthetic

    scenarios = [synthetic.generate(s) for s in (3, 5, 6)]
    built = [scene_arrays(s) for s in scenarios]
    scenes, buckets = [b[0] for b in built], [b[1] for b in built]
    assert len({b.name for b in buckets}) == 1
    kw = dict(planner="constant_velocity", reactive=True, steps=15, compiler_options=FAST)
    with jax.enable_x64(True):  # float32 programs of other batch sizes round differently (1e-7)
        alone, _, _, _ = simulate.simulate(scenes[2:], buckets[2:], batch=1, **kw)
        # batches of 2: the third scene runs beside a padding copy of itself
        batched, _, _, _ = simulate.simulate(scenes, buckets, batch=2, **kw)
    for k, v in alone.items():
        np.testing.assert_allclose(v[0], batched[k][2], rtol=0, atol=1e-12, err_msg=k)
    # one program per bucket: other scenes of the bucket reuse it
    run = jax.jit(jax.vmap(lambda s: world.rollout(s, planners.constant_velocity, False, steps=5)))
    for s in scenes:
        run(to_device(jax.tree.map(lambda x: x[None], s)))
    assert run._cache_size() == 1


def test_the_world_remembers_the_road_users_the_ego_touched_and_pdm_stops_seeing_them():
    """PDMObservation's collided tracks: a vehicle passing through the ego's box at START (1 m/s
    faster, its rear 0.6 m inside the ego's front) is in `touched` from the next step on, and stays
    there after it has left; a vehicle 30 m ahead never is. PDM's observation leaves the touched
    one out (its forecast slot invalid) and keeps the other."""
    t = np.arange(201) * 0.1
    through = dict(x=19.0 + 9.0 * (t - 2.0), vx=9.0, type=AgentType.VEHICLE)
    ahead = dict(x=46.0 + 8.0 * (t - 2.0), vx=8.0, type=AgentType.VEHICLE)
    scene = to_device(scene_arrays(road(ego_speed=8.0, others=[through, ahead]))[0])

    @jax.jit
    def advance(state):
        plan = planners.log_replay(scene, world.view(scene, state, False))
        return world.step(scene, state, plan, False)

    state = world.initial_state(scene)
    assert not np.asarray(state.touched).any()
    seen = []
    for _ in range(30):  # 3 s: `through` is 9 m past the ego's box after it
        state = advance(state)
        seen.append(np.asarray(state.touched[:2]))
    np.testing.assert_array_equal(np.array(seen), np.broadcast_to([True, False], (30, 2)))
    view = world.view(scene, state, False)
    assert np.asarray(view.agents.valid[:2]).all()  # both still observed by the world
    fc = pdm.observation(scene, view)
    kept = np.asarray(fc.xy[0][np.asarray(fc.valid)])
    assert len(kept) == 1 and abs(kept[0, 0] - (46.0 + 8.0 * 3.0)) < 1e-3


def test_quad_within_polygons_is_shapelys_within():
    """Random boxes against random polygons, convex and not (stars), near their boundaries."""
    rng = np.random.default_rng(3)
    polygons, edges = [], []
    for k in range(12):
        n = int(rng.integers(3, 9))
        angle = np.sort(rng.uniform(0, 2 * np.pi, n))
        radius = rng.uniform(2.0, 6.0, n) if k % 2 else np.full(n, 5.0)
        ring = np.stack([radius * np.cos(angle), radius * np.sin(angle)], -1)
        polygons.append(shapely.Polygon(ring))
        edges += [(ring[i], ring[(i + 1) % n], k) for i in range(n)]
    a, b, owner = (np.array([e[i] for e in edges]) for i in range(3))
    fn = jax.jit(lambda q: geometry.quad_within_polygons(q, a, b, owner, len(polygons)))
    got, want = [], []
    for _ in range(300):
        c, yaw, size = rng.uniform(-3, 3, 2), rng.uniform(-np.pi, np.pi), rng.uniform(0.3, 3.0, 2)
        quad = reference.box_corners(*c, yaw, *size)
        got.append(np.asarray(fn(jnp.asarray(quad))))
        want.append([shapely.Polygon(quad).within(p) for p in polygons])
    got, want = np.array(got), np.array(want)
    assert want.any() and not want.all()
    np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize(("ego_speed", "within"), [(10.0, True), (0.0, False)])
def test_the_world_remembers_the_red_lanes_that_held_the_ego_and_pdm_ignores_their_lights(
    ego_speed, within
):
    """The garage's observation drops a red light once the ego's footprint is within its lane
    connector's polygon. A red connector from x 0 to 100 (after the lane from -100): at 10 m/s the
    ego's box at START (x 17.4 .. 22.6) is within it, and from the next step PDM sees no red there;
    standing at x 0, its box straddles the lane and the connector, and the light stays."""
    red = np.full(201, TrafficLight.RED)
    scene = to_device(scene_arrays(road(ego_speed=ego_speed, length=200.0, lights=red))[0])
    state = world.initial_state(scene)
    assert not np.asarray(state.red_within).any()
    state = jax.jit(world.step, static_argnums=3)(
        scene, state, planners.log_replay(scene, world.view(scene, state, False)), False
    )
    connector = 1  # the scene's lanes: the lane, then the connector
    assert bool(state.red_within[connector]) == within
    assert int(np.asarray(state.red_within).sum()) == int(within)
    # PDM's observation (the route's red lanes) leaves the connector out from then on
    seen = pdm.observed_red_lanes(scene, world.view(scene, state, False))
    assert int(np.asarray(seen.valid).sum()) == (0 if within else 1)


def test_pdm_closed_plans_and_scores_on_a_free_road():
    scenario = road(ego_speed=8.0)
    _scene, out = run(scenario, planners.PLANNERS["pdm_closed"], reactive=False, steps=20)
    v = out.ego.velocity
    assert np.all(np.isfinite(v)) and v[-1] > 7.0  # keeps going at about the limit (10 m/s)
    c = out.ego.centre()
    assert np.abs(c[:, 1]).max() < 0.3  # on the centreline


# ---------------------------------------------------------------------- the CLI
def test_simulate_cli_reports_scores_per_scenario_and_a_video(tmp_path, capsys):
    import json

    import pyarrow.parquet as pq

    from str2_jax import simulate

    cache = synthetic_cache(tmp_path / "cache", 3)
    out = tmp_path / "cls.json"
    code = simulate.main(
        ["--cache", str(cache), "--split", "all", "--planner", "constant_velocity", "--limit", "2",
         "--batch", "2", "--no-baselines", "--out", str(out), "--per-scenario", str(tmp_path / "cls.parquet"),
         "--video", str(tmp_path / "video"), "--video-limit", "1"]
    )  # fmt: skip
    assert code == 0
    report = json.loads(out.read_text())
    rows = report["per_scenario"]
    assert len(rows) == 2 and report["score"] == "NR-CLS"
    assert report["cls"] == pytest.approx(np.mean([r["cls"] for r in rows]))
    assert all(r["horizon"] == 150 for r in rows) and report["deviations"]
    assert pq.read_table(tmp_path / "cls.parquet").num_rows == 2
    assert len(list((tmp_path / "video").glob("*.gif"))) == 1
    assert "NR-CLS" in capsys.readouterr().out


def test_simulate_cli_in_float64_scores_a_scene_alone_as_in_a_batch(tmp_path):
    """`--float64`: the scenes' float arrays in float64 under jax_enable_x64 (which the CLI leaves
    off behind it), so a scene's scores at --batch 1 and beside another at --batch 2 agree (in
    float32 the first scene's progress differs by 1.2e-6 between the two here)."""
    import json

    from str2_jax import simulate

    cache = synthetic_cache(tmp_path / "cache", 2)
    reports = []
    for batch in ("1", "2"):
        out = tmp_path / f"cls{batch}.json"
        argv = ["--cache", str(cache), "--split", "all", "--planner", "constant_velocity",
                "--agents", "log_replay", "--steps", "15", "--batch", batch, "--no-baselines", "--float64",
                "--out", str(out)]  # fmt: skip
        assert simulate.main(argv) == 0
        reports.append(json.loads(out.read_text()))
    assert not jax.config.jax_enable_x64
    assert reports[0]["float64"] and reports[0]["batch"] == 1 and reports[1]["batch"] == 2
    for alone, beside in zip(reports[0]["per_scenario"], reports[1]["per_scenario"], strict=True):
        for k, v in alone.items():
            if isinstance(v, float):
                assert beside[k] == pytest.approx(v, rel=0, abs=1e-12), k


def test_in_float64_casts_the_float_arrays_and_keeps_the_rest():
    from str2_jax.data.sources import synthetic
    from str2_jax.sim.scene import in_float64

    scene, _ = scene_arrays(synthetic.generate(3))
    wide = in_float64(scene)
    for name, a, b in zip(scene._fields, scene, wide, strict=True):
        a, b = np.asarray(a), np.asarray(b)
        floating = np.issubdtype(a.dtype, np.floating)
        assert b.dtype == (np.float64 if floating else a.dtype), name
        np.testing.assert_array_equal(a, b, err_msg=name)


def test_the_closed_loop_table_marks_scores_planned_with_older_code(tmp_path, monkeypatch):
    """results/closed_loop/table.py: an idm score that is only a baseline made before IDM_VERSION 2
    gets a double dagger; the idm planner's own report of today replaces it, unmarked; a report of
    older metrics gets a dagger whatever its planner."""
    import importlib.util
    import json

    from str2_jax import simulate
    from str2_jax.sim.metrics import VERSION

    spec = importlib.util.spec_from_file_location(
        "closed_loop_table", Path(__file__).parents[1] / "results/closed_loop/table.py"
    )
    table = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(table)
    monkeypatch.setattr(table, "HERE", tmp_path)

    def report(planner, cls, version, baselines=None, metrics=VERSION):
        return {"planner": planner, "cls": cls, "planner_version": version, "metrics_version": metrics,
                "baselines": baselines or {}}  # fmt: skip

    today = simulate.planner_version("pdm_closed")
    old_idm = {"idm": {"cls": 0.5}, "log_replay": {"cls": 0.9}}  # no planner_version: version 1
    (tmp_path / "r-log_replay-pdm_closed.json").write_text(
        json.dumps(report("pdm_closed", 0.8, today, old_idm))
    )
    assert table.cls("r", "log_replay", "idm") == (0.5, "‡")
    assert table.cls("r", "log_replay", "pdm_closed") == (0.8, "")
    assert table.cls("r", "log_replay", "log_replay") == (0.9, "")  # no version: never marked
    idm = report("idm", 0.7, simulate.planner_version("idm"))
    (tmp_path / "r-log_replay-idm.json").write_text(json.dumps(idm))
    assert table.cls("r", "log_replay", "idm") == (0.7, "")
    stale = report("pdm_closed", 0.6, today - 1, metrics=VERSION - 1)
    (tmp_path / "s-log_replay-pdm_closed.json").write_text(json.dumps(stale))
    assert table.cls("s", "log_replay", "pdm_closed") == (0.6, "†‡")


def test_simulate_cli_says_a_missing_cache_in_one_line(tmp_path, capsys):
    from str2_jax import simulate

    assert (
        simulate.main(["--cache", str(tmp_path / "nope"), "--out", str(tmp_path / "x.json")]) == 2
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error:") and "manifest.json" in err[0]
    assert not (tmp_path / "x.json").exists()
