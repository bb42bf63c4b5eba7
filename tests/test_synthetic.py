import numpy as np
import pytest

from str2_jax.data import geometry
from str2_jax.data.scenario import AgentType, MapType, TrafficLight
from str2_jax.data.sources import synthetic

SEEDS = [synthetic.scenario_seed(11, k) for k in range(48)]


@pytest.fixture(scope="module")
def world():
    return synthetic.simulate_batch(SEEDS, synthetic.SyntheticConfig())


def test_deterministic_per_seed_and_different_across_seeds():
    a, b = synthetic.generate(123), synthetic.generate(123)
    assert a.to_bytes() == b.to_bytes()
    assert synthetic.generate(124).to_bytes() != a.to_bytes()
    assert synthetic.scenario_seed(0, 1) != synthetic.scenario_seed(1, 0)


def test_a_scenario_does_not_depend_on_its_batch():
    alone = synthetic.generate(SEEDS[5]).to_bytes()
    batched = synthetic.generate_batch([SEEDS[9], SEEDS[5], SEEDS[2]])[1].to_bytes()
    assert alone == batched


def test_every_layout_and_map_channel_source_appears(world):
    scenarios, _, _ = world
    locations = {s.metadata.location for s in scenarios}
    assert locations == {"straight", "curve", "t-junction", "four-way"}
    types = set(np.concatenate([s.map.types for s in scenarios]).tolist())
    for t in (
        MapType.LANE, MapType.LANE_CONNECTOR, MapType.INTERSECTION, MapType.STOP_LINE,
        MapType.CROSSWALK, MapType.WALKWAYS, MapType.CARPARK_AREA, MapType.ROADBLOCK,
        MapType.ROADBLOCK_CONNECTOR, MapType.DRIVABLE_AREA, MapType.BOUNDARIES,
    ):  # fmt: skip
        assert t in types, MapType(t).name
    agent_types = set(np.concatenate([s.agents.types for s in scenarios]).tolist())
    assert agent_types == set(range(len(AgentType)))
    assert any(s.traffic_lights.lanes.size for s in scenarios)


def test_ego_drives_its_route_on_the_road(world):
    scenarios, _, _ = world
    for s in scenarios:
        assert geometry.points_in_drivable_area(s.map, s.ego_xy()).mean() >= 0.95
        assert len(s.route.lanes) >= 1 and len(s.route.roadblocks) >= 1
        route_types = s.map.types[s.route.lanes]
        assert set(route_types.tolist()) <= {MapType.LANE, MapType.LANE_CONNECTOR}


def test_no_vehicle_enters_the_junction_on_red(world):
    scenarios, _, layouts = world
    checked = 0
    for s, lay in zip(scenarios, layouts, strict=True):
        if not lay.signalised:
            continue
        a = s.agents
        veh = (a.types == AgentType.VEHICLE) & (np.hypot(a.vx, a.vy).max(1) > 0.5)
        for arm in range(lay.K):
            u = lay.arms_u[arm]
            n = np.array([-u[1], u[0]])
            half = a.length[veh] / 2  # the front bumper is what must not pass the line
            fx = a.x[veh] + half * np.cos(a.yaw[veh])
            fy = a.y[veh] + half * np.sin(a.yaw[veh])
            radial = fx * u[0] + fy * u[1]
            lateral = fx * n[0] + fy * n[1]
            line = lay.r_junction + 7.0  # the stop line's far edge, 7 m out along the arm
            on_inbound = (lateral[:, 1:] > 0) & (lateral[:, 1:] < lay.n_in[arm] * 3.5)
            valid = a.valid[veh][:, 1:] & a.valid[veh][:, :-1]
            crossed = (radial[:, :-1] > line) & (radial[:, 1:] <= line) & on_inbound & valid
            red = lay.light[1:, arm] == TrafficLight.RED
            checked += int(crossed.sum())
            assert not (crossed & red[None]).any(), (s.metadata.scenario_id, arm)
    assert checked > 20  # the check saw real crossings


def test_vehicles_rarely_come_close(world):
    """A bound on the world's quality: near misses (box centres within 2.5 m) between moving
    vehicles; the few left are merges inside junctions."""
    scenarios, _, _ = world
    close = pairs = 0
    for s in scenarios:
        a = s.agents
        veh = np.flatnonzero((a.types == AgentType.VEHICLE) & (np.hypot(a.vx, a.vy).max(1) > 0.5))
        x, y, v = a.x[veh], a.y[veh], a.valid[veh]
        i, j = np.triu_indices(len(veh), 1)
        d = np.hypot(x[i] - x[j], y[i] - y[j])
        close += int(((d < 2.5) & v[i] & v[j]).any(axis=1).sum())
        pairs += len(i)
    assert pairs > 10_000
    assert close / pairs < 5e-4


def test_vehicles_move_as_cars_can(world):
    """Headings continuous along the lanes, turns taken below a comfortable lateral acceleration,
    no sideways motion. World version 1 broke all three (yaw rates to 17 rad/s at lane-change
    starts and low-speed changes, 90 m/s^2 in turns, slip to 1.4 rad), which kept log replay off
    the drivable area in closed loop."""
    scenarios, _, _ = world
    kin = [synthetic.kinematics(s) for s in scenarios]
    stat = {k: np.concatenate([x[k] for x in kin]) for k in kin[0]}
    assert len(stat["yaw_rate"]) > 1000
    assert stat["yaw_rate"].max() < 1.2  # rad/s
    assert stat["lateral_accel"].max() < 7.0  # m/s^2 (the bend speed keeps 3, the IDM lags it)
    assert stat["slip"].max() < 0.15  # rad
    assert np.quantile(stat["lateral_accel"], 0.99) < 4.5


def test_the_world_asks_more_than_extrapolation():
    r = synthetic.behaviour_report(num=64, base_seed=5)
    assert r["windows"] > 500
    assert r["ade8_constant_velocity_m"] > 3.0  # a planner reading the scene has room to win
    assert r["share_brake"] > 0.25 and r["share_turn"] > 0.05 and r["share_lane_change"] > 0.01


def test_ego_stops_for_a_red_light_ahead():
    """Scenario-level: among signalised scenarios, the ego sits still at some point with its
    light red, near its stop line (and never rolls through it on red, see the test above)."""
    seeds = [synthetic.scenario_seed(21, k) for k in range(64)]
    scenarios, ego_lanes, layouts = synthetic.simulate_batch(seeds, synthetic.SyntheticConfig())
    waits = 0
    for s, lanes, lay in zip(scenarios, ego_lanes, layouts, strict=True):
        if not lay.signalised:
            continue
        first = lanes[0]
        arm = lay.arm[first]
        speed = np.hypot(s.agents.vx[0], s.agents.vy[0])
        on_inbound = np.asarray(lay.kind)[lanes] == synthetic.INBOUND
        still_on_red = on_inbound & (speed < 0.2) & (lay.light[:, arm] == TrafficLight.RED)
        waits += bool(still_on_red.any())
    assert waits >= 3
