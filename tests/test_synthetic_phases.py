"""Each phase of the synthetic traffic step on hand-made lanes and agents, against the numbers
its rule gives (test_synthetic.py checks the behaviour that emerges from all of them together)."""

import numpy as np
import pytest

from str2_jax.data.scenario import DT, TrafficLight
from str2_jax.data.sources.synthetic import simulate as sim
from str2_jax.data.sources.synthetic.config import INBOUND, NO_LIGHT, OUTBOUND, SyntheticConfig


def world(lane_len=(100.0,), kinds=None, light=None, T=5, **kw) -> sim.World:
    """Lanes 0..G-1 of the given lengths, no connectors, no conflicts, no lights, no pedestrians
    (unless given); one arm."""
    G = len(lane_len)
    tables = dict(
        lane_len=np.asarray(lane_len, float),
        bend_speed=np.full(G, np.inf),
        lane_kind=np.asarray(kinds if kinds is not None else [OUTBOUND] * G),
        lane_arm=np.zeros(G, np.int64),
        conn_of=np.full((G, 2), -1, np.int64),
        conn_to=np.full(G, -1, np.int64),
        conn_turn=np.full(G, -1, np.int64),
        conn_from=np.full(G, -1, np.int64),
        exit_dir=np.zeros((G, 2), np.int64),
        left_nb=np.full(G, -1, np.int64),
        right_nb=np.full(G, -1, np.int64),
        pairs=np.zeros((0, 2), np.int64),
        light=np.full((T, 1), NO_LIGHT, np.int8) if light is None else light,
        signalised_arm=np.array([light is not None]),
        ped_in=np.zeros((T, 1), bool),
        ped_out=np.zeros((T, 1), bool),
        lane_offset=np.array([0, G]),
        agent_offset=np.array([0, 1]),
    )
    tables.update(kw)
    return sim.World(**tables)


def traffic(w: sim.World, s, v=None, path=None, **kw) -> sim.Traffic:
    """Active cars (4.5 m long, v0 10 m/s, a 1.5, b 2.5, headway 1.5 s) at path coordinates s."""
    s = np.asarray(s, float)
    N = len(s)
    path = np.tile([0, -1, -1], (N, 1)) if path is None else np.asarray(path, np.int64)
    starts = sim.starts_of(path, w.lane_len)
    fields = dict(
        t_enter=np.zeros(N, np.int64),
        v0=np.full(N, 10.0),
        headway=np.full(N, 1.5),
        a_max=np.full(N, 1.5),
        b_comf=np.full(N, 2.5),
        half=np.full(N, 2.25),
        is_bike=np.zeros(N, bool),
        is_ego=np.zeros(N, bool),
        out_arm=np.full(N, -1, np.int64),
        dice=np.ones((N, 10)),
        has_junction=np.zeros(N, bool),
        arm_in=np.full(N, -1, np.int64),
        arm_out=np.full(N, -1, np.int64),
        junction_arm=np.zeros(N, bool),
        signal=np.zeros(N, bool),
        all_way=np.zeros(N, bool),
        path=path,
        starts=starts,
        stop_s=np.full(N, np.inf),
        cw_in=starts[:, 1] - 5.0,
        cw_out=starts[:, 2] + 1.0,
        s=s,
        v=np.zeros(N) if v is None else np.asarray(v, float),
        active=np.ones(N, bool),
        **sim.idle_state(N),
    )
    fields.update(kw)
    return sim.Traffic(**fields)


def positions(tr):
    k = sim.lane_position(tr)
    return k, sim.current_lane(tr, k), tr.s - tr.starts[np.arange(tr.N), np.minimum(k, 2)]


def test_idm_free_road_follows_the_leader_and_stops_for_a_stop_point():
    w = world()
    tr = traffic(w, [10.0], v=[0.0])
    sim.idm(tr, np.array([np.inf]), np.zeros(1), np.array([np.inf]))
    # from rest on a free road: a = a_max (1 - (0/v0)^4) = 1.5 m/s^2 for one step
    assert tr.v[0] == pytest.approx(1.5 * DT) and tr.s[0] == pytest.approx(10.0 + 0.5 * 1.5 * DT**2)
    tr = traffic(w, [10.0, 10.0], v=[10.0, 10.0])
    # a leader 5 m ahead standing still, or a stop point 5 m ahead: both brake, equally
    sim.idm(tr, np.array([5.0, np.inf]), np.zeros(2), np.array([np.inf, 10.0 + 2.25 + 5.0]))
    s_star = 2.0 + 10.0 * 1.5 + 10.0 * 10.0 / (2 * np.sqrt(1.5 * 2.5))
    acc = max(1.5 * (1.0 - 1.0 - (s_star / 5.0) ** 2), -9.0)
    assert tr.v == pytest.approx([10.0 + acc * DT] * 2)
    idle = traffic(w, [10.0], v=[5.0], active=np.zeros(1, bool))
    sim.idm(idle, np.array([np.inf]), np.zeros(1), np.array([np.inf]))
    assert idle.s[0] == 10.0 and idle.v[0] == 5.0  # inactive agents do not move


def test_leaders_on_the_lane_and_on_the_next_lanes():
    w = world(lane_len=(50.0, 30.0))
    path = [[0, 1, -1], [0, 1, -1], [0, 1, -1], [1, -1, -1]]
    tr = traffic(w, [10.0, 30.0, 45.0, 20.0], path=path)
    lead, gap, v_lead = sim.leaders(w, tr, *positions(tr))
    assert lead.tolist() == [1, 2, 3, -1]
    # bumper to bumper: 30 - 10 - 4.5; 45 - 30 - 4.5; across lanes: 5 m left of lane 0 + 20 - 4.5
    assert gap[:3] == pytest.approx([15.5, 10.5, 5.0 + 20.0 - 4.5]) and gap[3] == np.inf
    assert v_lead.tolist() == [0.0, 0.0, 0.0, 0.0]


def test_a_lane_changer_stays_a_ghost_on_its_old_lane():
    w = world(lane_len=(100.0, 100.0))
    path = [[0, -1, -1], [1, -1, -1]]
    # agent 1 is moving from lane 0 to lane 1: the follower on lane 0 still sees it
    tr = traffic(
        w,
        [10.0, 30.0],
        path=path,
        lc_left=np.array([0.0, 10.0]),
        lc_prev=np.array([-1, 0]),
        lc_k=np.array([-1, 0]),
    )
    lead, gap, _ = sim.leaders(w, tr, *positions(tr))
    assert lead[0] == 1 and gap[0] == pytest.approx(30.0 - 10.0 - 4.5)


def test_appear_waits_for_a_clear_lane_start_one_arrival_per_lane_per_step():
    w = world()
    tr = traffic(w, [0.0, 0.0, 40.0], active=np.array([False, False, True]))
    _, cur, s_loc = positions(tr)
    sim.appear(w, tr, 1, cur, s_loc)
    assert tr.active.tolist() == [True, False, True]  # the first of the two due; the lane is clear
    tr = traffic(w, [0.0, 8.0], active=np.array([False, True]))  # a car 8 m in: not clear
    sim.appear(w, tr, 1, *positions(tr)[1:])
    assert not tr.active[0]


def test_stop_points_red_light_yellow_and_the_route_end():
    T = 5
    light = np.full((T, 1), TrafficLight.RED, np.int8)
    light[3:] = TrafficLight.YELLOW
    w = world(lane_len=(100.0, 20.0, 100.0), kinds=[INBOUND, 1, OUTBOUND], light=light, T=T)
    path = [[0, 1, 2]] * 3
    common = dict(
        has_junction=np.ones(3, bool),
        junction_arm=np.ones(3, bool),
        signal=np.ones(3, bool),
        arm_in=np.zeros(3, np.int64),
        arm_out=np.zeros(3, np.int64),
        stop_s=np.full(3, 93.0),
    )
    # fronts at 52.25, 85.25 and 95.25: the last one is past the line
    tr = traffic(w, [50.0, 83.0, 93.0], v=[10.0, 10.0, 10.0], path=path, **common)
    w.conn_from[1] = 0
    k = sim.lane_position(tr)
    red = sim.stop_points(w, tr, 0, k)
    assert red.tolist()[:2] == [93.0, 93.0] and red[2] == np.inf
    # yellow: stop only where it can (more than v^2 / 8 = 12.5 m before the line)
    yellow = sim.stop_points(w, tr, 3, k)
    assert yellow[0] == 93.0 and yellow[1] == np.inf
    ego = traffic(w, [50.0], path=[[0, 1, 2]], is_ego=np.ones(1, bool))
    end = sim.stop_points(w, ego, 0, sim.lane_position(ego))
    assert end[0] == pytest.approx(100.0 + 20.0 + 100.0 - 2.0)  # 2 m before the route's end


def test_a_mandatory_lane_change_reroutes_and_blends_over_a_distance():
    cfg = SyntheticConfig()
    w = world(lane_len=(100.0, 100.0), kinds=[INBOUND, INBOUND], T=10)
    w.left_nb[1] = 0
    w.exit_dir[1, 0] = -1  # lane 1 does not allow exit arm 0: go left
    change = dict(path=[[1, -1, -1]], has_junction=np.ones(1, bool), out_arm=np.zeros(1, np.int64))
    tr = traffic(w, [30.0], v=[8.0], **change)
    _, cur, s_loc = positions(tr)
    no_gap, none = np.array([np.inf]), np.zeros(1)
    sim.lane_changes(w, tr, 0, cfg, no_gap, none, cur, s_loc, moved=np.zeros(1))
    length = cfg.lane_change_s * 8.0  # 24 m: the time at the starting speed, over 20 m
    assert tr.path[0, 0] == 0 and tr.lc_prev[0] == 1 and tr.lc_left[0] == tr.lc_len[0] == length
    # starts 3.5 m to the right of its new lane (lateral is to the lane's left), blends to 0
    assert tr.lateral[0] == pytest.approx(-cfg.lane_width) and tr.lateral_slope[0] == 0.0
    # halfway: the smoothstep's middle, lateral -1.75 m at the slope 1.5 * 3.5 / 24
    sim.lane_changes(w, tr, 1, cfg, no_gap, none, cur, s_loc, moved=np.array([length / 2]))
    assert tr.lateral[0] == pytest.approx(-cfg.lane_width / 2)
    assert tr.lateral_slope[0] == pytest.approx(1.5 * cfg.lane_width / length)
    # standing still, it does not slide sideways
    sim.lane_changes(w, tr, 2, cfg, no_gap, none, cur, s_loc, moved=np.zeros(1))
    assert tr.lateral[0] == pytest.approx(-cfg.lane_width / 2)
    sim.lane_changes(w, tr, 3, cfg, no_gap, none, cur, s_loc, moved=np.array([length / 2]))
    assert tr.lateral[0] == pytest.approx(0.0) and tr.lateral_slope[0] == pytest.approx(0.0)
    # from a crawl, the change still takes lane_change_min_m of travel
    slow = traffic(w, [30.0], v=[0.5], **change)
    sim.lane_changes(w, slow, 0, cfg, no_gap, none, cur, s_loc, moved=np.zeros(1))
    assert slow.lc_len[0] == cfg.lane_change_min_m
    # a car alongside in the target lane blocks the change
    tr = traffic(
        w,
        [30.0, 32.0],
        v=[8.0, 8.0],
        path=[[1, -1, -1], [0, -1, -1]],
        has_junction=np.array([True, False]),
        out_arm=np.array([0, -1]),
    )
    _, cur, s_loc = positions(tr)
    sim.lane_changes(w, tr, 0, cfg, np.full(2, np.inf), np.zeros(2), cur, s_loc, np.zeros(2))
    assert tr.path[0, 0] == 1 and tr.lc_left[0] <= 0


def test_bend_speeds_slow_drivers_before_and_in_a_bend():
    cfg = SyntheticConfig()
    # lane 0 inbound (100 m), lane 1 a connector whose bend allows 5 m/s, lane 2 outbound
    w = world(lane_len=(100.0, 20.0, 100.0), bend_speed=np.array([np.inf, 5.0, np.inf]))
    path = [[0, 1, 2]] * 4
    # far before the bend, 10 m before it (front at 90 m), in it, and past it
    tr = traffic(w, [10.0, 87.75, 110.0, 150.0], v=[10.0] * 4, path=path)
    v_target = sim.bend_speeds(w, tr, sim.lane_position(tr), cfg)
    assert v_target[0] == 10.0  # v0: sqrt(25 + 2 * 1.0 * 87.75) > 10
    assert v_target[1] == pytest.approx(np.sqrt(25.0 + 2.0 * cfg.curve_decel * 10.0))
    assert v_target[2] == 5.0 and v_target[3] == 10.0
    # the IDM's free-road term brakes toward it (1.5 (1 - 2^4) = -22.5 m/s^2, clipped to -9)
    sim.idm(tr, np.full(4, np.inf), np.zeros(4), np.full(4, np.inf), v_target)
    assert tr.v[1] == pytest.approx(10.0 + 1.5 * (1.0 - (10.0 / v_target[1]) ** 4) * DT)
    assert tr.v[2] == pytest.approx(10.0 - 9.0 * DT)
    assert tr.v[3] == pytest.approx(10.0)


def test_exits_remove_agents_past_their_path_but_hold_the_ego():
    w = world()
    tr = traffic(w, [99.8, 99.8, 50.0], is_ego=np.array([True, False, False]))
    sim.exits(tr)
    assert tr.active.tolist() == [True, False, True] and tr.done.tolist() == [False, True, False]
