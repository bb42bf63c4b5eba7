"""The road users of one scenario at the start: lane-following vehicles, cyclists and arrivals
(with their IDM parameters and routes), pedestrians with their whole walks, and static objects."""

from __future__ import annotations

import dataclasses

import numpy as np

from str2_jax.data.scenario import DT, AgentType, TrafficLight
from str2_jax.data.sources.synthetic.config import CONNECTOR, INBOUND, SyntheticConfig
from str2_jax.data.sources.synthetic.layout import Layout, arm_frame, left_normal


@dataclasses.dataclass
class Actors:
    """Initial state of one scenario's lane-following agents (vehicles and cyclists)."""

    path: np.ndarray  # [N, 3] local lanes (-1 padded)
    s: np.ndarray  # [N] m along the path
    v: np.ndarray  # [N] m/s
    t_enter: np.ndarray  # [N] step at which the agent appears
    v0: np.ndarray
    headway: np.ndarray
    a_max: np.ndarray
    b_comf: np.ndarray
    length: np.ndarray
    width: np.ndarray
    types: np.ndarray  # AgentType
    out_arm: np.ndarray  # [N] arm the agent leaves by (-1: already leaving)
    dice: np.ndarray  # [N, T // 5 + 1] uniforms for discretionary lane changes
    pedestrians: np.ndarray  # [P, T, 3] x, y, yaw
    ped_valid: np.ndarray  # [P, T]
    ped_cross: np.ndarray  # [P, T, 2] bool: on the (inbound, outbound) half of the crossing of ...
    ped_arm: np.ndarray  # [P] ... this arm (-1: walkway)
    statics: np.ndarray  # [S, 5] x, y, yaw, length, width
    static_types: np.ndarray  # [S]


def spawn(rng, lay: Layout, cfg: SyntheticConfig) -> Actors:
    T, L = cfg.num_steps, cfg.arm_length
    rows = []  # path, s, v, t_enter, type, out_arm

    def permitted(lin):
        return [b for b in range(lay.K) if (lin, b) in lay.conn_table]

    def path_for(lin, b):
        c = lay.conn_table[(lin, b)]
        return [lin, c, lay.conn_to[c]]

    # The ego: an inbound lane of a random arm, a random exit; maybe in the wrong lane for it.
    a = int(rng.integers(lay.K))
    lin = lay.lane_of[(INBOUND, a, int(rng.integers(lay.n_in[a])))]
    exits = sorted({b for i in range(lay.n_in[a]) for b in permitted(lay.lane_of[(INBOUND, a, i)])})
    b = int(rng.choice(exits))
    if (lin, b) not in lay.conn_table:  # start in a lane that must change toward the exit
        ok = [
            lay.lane_of[(INBOUND, a, i)]
            for i in range(lay.n_in[a])
            if (lay.lane_of[(INBOUND, a, i)], b) in lay.conn_table
        ]
        path = [lin, *path_for(ok[0], b)[1:]]
    else:
        path = path_for(lin, b)
    v_lim = lay.speed_limit
    ego_s = float(rng.uniform(35.0, L - 60.0))
    rows.append((path, ego_s, v_lim * rng.uniform(0.4, 1.0), 0, AgentType.VEHICLE, b))

    def place(n, lane, exclude):
        s = np.sort(rng.uniform(8.0, L - 8.0, n))
        keep = []
        for x in s:
            if all(abs(x - y) > 12.0 for y in keep + exclude):
                keep.append(x)
        return keep

    density = rng.uniform(*cfg.vehicle_density)
    rate = rng.uniform(*cfg.arrival_rate)
    for lane, k in enumerate(lay.kind):
        if k == CONNECTOR:
            continue
        exclude = [ego_s] if lane == path[0] else []
        for s in place(rng.poisson(density * L / 100.0), lane, exclude):
            if k == INBOUND:
                ex = permitted(lane)
                b = int(rng.choice(ex))
                rows.append(
                    (path_for(lane, b), s, v_lim * rng.uniform(0.3, 1.0), 0, AgentType.VEHICLE, b)
                )
            else:
                rows.append(
                    ([lane, -1, -1], s, v_lim * rng.uniform(0.5, 1.0), 0, AgentType.VEHICLE, -1)
                )
        if k == INBOUND:  # arrivals at the far end during the scenario
            n_arr = rng.poisson(rate * cfg.duration_s)
            for t in np.sort(rng.uniform(0, cfg.duration_s, n_arr)):
                b = int(rng.choice(permitted(lane)))
                rows.append(
                    (
                        path_for(lane, b),
                        0.0,
                        v_lim * rng.uniform(0.6, 1.0),
                        int(t / DT),
                        AgentType.VEHICLE,
                        b,
                    )
                )
    for _ in range(rng.integers(cfg.cyclists[0], cfg.cyclists[1] + 1)):
        a = int(rng.integers(lay.K))
        lane = lay.lane_of[(INBOUND, a, int(lay.n_in[a]) - 1)]
        b = int(rng.choice(permitted(lane)))
        rows.append(
            (path_for(lane, b), float(rng.uniform(5.0, L - 30.0)), 4.5, 0, AgentType.BICYCLE, b)
        )

    N = len(rows)
    is_bike = np.array([r[4] == AgentType.BICYCLE for r in rows])
    v0 = np.where(is_bike, rng.uniform(3.5, 6.0, N), v_lim * rng.uniform(0.85, 1.1, N))
    v_init = np.minimum(np.array([r[2] for r in rows]), v0)
    # Start slow enough to stop at the stop line (7 m before the lane end) braking at 2.5 m/s^2.
    s_init = np.array([r[1] for r in rows])
    inbound = np.array([lay.kind[r[0][0]] == INBOUND and lay.K > 2 for r in rows])
    room = np.maximum(L - 7.0 - s_init - 3.0, 0.0)
    v_init = np.where(inbound, np.minimum(v_init, np.sqrt(2 * 2.5 * room)), v_init)
    peds, ped_valid, ped_cross, ped_arm = _pedestrians(rng, lay, cfg)
    statics, static_types = _statics(rng, lay, cfg)
    return Actors(
        path=np.array([r[0] for r in rows], np.int64),
        s=np.array([r[1] for r in rows]),
        v=v_init,
        t_enter=np.array([r[3] for r in rows], np.int64),
        v0=v0,
        headway=rng.uniform(1.0, 1.8, N),
        a_max=np.where(is_bike, 1.0, rng.uniform(1.2, 2.2, N)),
        b_comf=rng.uniform(2.0, 3.0, N),
        length=np.where(is_bike, 1.8, rng.uniform(4.2, 5.2, N)),
        width=np.where(is_bike, 0.6, rng.uniform(1.8, 2.1, N)),
        types=np.array([r[4] for r in rows], np.int8),
        out_arm=np.array([r[5] for r in rows], np.int64),
        dice=rng.random((N, T // 5 + 1)),
        pedestrians=peds,
        ped_valid=ped_valid,
        ped_cross=ped_cross,
        ped_arm=ped_arm,
        statics=statics,
        static_types=static_types,
    )


def _pedestrians(rng, lay: Layout, cfg: SyntheticConfig):
    T, w = cfg.num_steps, cfg.lane_width
    P = int(rng.integers(cfg.pedestrians[0], cfg.pedestrians[1] + 1))
    xyz = np.zeros((P, T, 3))
    valid = np.ones((P, T), bool)
    cross = np.zeros((P, T, 2), bool)
    arm_of = np.full(P, -1, np.int64)
    t = np.arange(T) * DT
    for p in range(P):
        a = int(rng.integers(lay.K))
        w_in, w_out = lay.n_in[a] * w, lay.n_out[a] * w
        speed = rng.uniform(1.0, 1.6)
        if lay.has_crosswalks and rng.random() < 0.7:  # cross arm a on its crosswalk
            ends = np.array([-w_out - 1.5, w_in + 1.5])
            if rng.random() < 0.5:
                ends = ends[::-1]
            want = rng.uniform(0.0, cfg.duration_s - 4.0)
            start = int(want / DT)
            if lay.signalised:  # wait for the crossed arm's red
                red = np.flatnonzero(lay.light[start:, a] == TrafficLight.RED)
                start = start + int(red[0]) if red.size else T
            walked = np.clip((t - start * DT) * speed, 0.0, abs(ends[1] - ends[0]))
            lateral = ends[0] + np.sign(ends[1] - ends[0]) * walked
            radial = np.full(T, lay.r_junction + 3.0)
            heading_lat = np.sign(ends[1] - ends[0])
            xy = arm_frame(lay, a, radial, lateral)
            n = left_normal(lay.arms_u[a]) * heading_lat
            xyz[p, :, :2], xyz[p, :, 2] = xy, np.arctan2(n[1], n[0])
            cross[p, :, 0] = (lateral > -0.5) & (lateral < w_in + 0.5)
            cross[p, :, 1] = (lateral < 0.5) & (lateral > -w_out - 0.5)
            arm_of[p] = a
        else:  # walk along a walkway
            side = w_in + 2.75 if rng.random() < 0.5 else -w_out - 2.75
            r0 = rng.uniform(lay.r_junction + 8.0, lay.r_junction + cfg.arm_length - 10.0)
            direction = rng.choice([-1.0, 1.0])
            radial = np.clip(
                r0 + direction * speed * t, lay.r_junction + 6.0, lay.r_junction + cfg.arm_length
            )
            xy = arm_frame(lay, a, radial, np.full(T, side))
            u = lay.arms_u[a] * direction
            xyz[p, :, :2], xyz[p, :, 2] = xy, np.arctan2(u[1], u[0])
    return xyz, valid, cross, arm_of


def _statics(rng, lay: Layout, cfg: SyntheticConfig):
    w, L = cfg.lane_width, cfg.arm_length
    rows = []
    for _ in range(rng.integers(cfg.parked_cars[0], cfg.parked_cars[1] + 1)):
        a = int(rng.integers(lay.K))
        lateral = lay.n_in[a] * w + 1.1
        r = rng.uniform(lay.r_junction + 15.0, lay.r_junction + L - 10)
        p = arm_frame(lay, a, np.array(r), np.array(lateral))
        yaw = np.arctan2(-lay.arms_u[a][1], -lay.arms_u[a][0])
        rows.append((*p, yaw, rng.uniform(4.2, 5.0), 1.9, AgentType.VEHICLE))
    n_cones = int(rng.integers(cfg.cones[0], cfg.cones[1] + 1))
    if n_cones:
        a = int(rng.integers(lay.K))
        r0 = rng.uniform(lay.r_junction + 10.0, lay.r_junction + L - 30)
        for k in range(n_cones):
            p = arm_frame(lay, a, np.array(r0 + 2.5 * k), np.array(-lay.n_out[a] * w - 0.6))
            rows.append((*p, 0.0, 0.4, 0.4, AgentType.CONE))
    if rng.random() < cfg.construction_probability:
        a = int(rng.integers(lay.K))
        r0 = rng.uniform(lay.r_junction + 20.0, lay.r_junction + L - 30)
        yaw = float(np.arctan2(lay.arms_u[a][1], lay.arms_u[a][0]))
        p = arm_frame(lay, a, np.array(r0), np.array(lay.n_in[a] * w + 2.5))
        rows.append((*p, yaw, 8.0, 2.5, AgentType.CONSTRUCTION_ZONE))
        for k in range(4):
            q = arm_frame(lay, a, np.array(r0 - 4.0 + 2.7 * k), np.array(lay.n_in[a] * w + 1.0))
            rows.append((*q, yaw, 2.0, 0.5, AgentType.BARRIER))
    if rng.random() < cfg.carpark_probability:
        a = int(rng.integers(lay.K))
        side = lay.n_in[a] * w + 4.5
        r0 = rng.uniform(lay.r_junction + 30.0, lay.r_junction + L - 50)
        corners = arm_frame(
            lay,
            a,
            np.array([r0, r0 + 30, r0 + 30, r0]),
            np.array([side, side, side + 16, side + 16]),
        )
        lay.carpark = corners
        yaw = float(np.arctan2(lay.arms_u[a][1], lay.arms_u[a][0])) + np.pi / 2
        for k in range(int(rng.integers(1, 8))):
            q = arm_frame(
                lay, a, np.array(r0 + 2.0 + 3.0 * (k % 9)), np.array(side + 3.0 + 10.0 * (k // 9))
            )
            rows.append((*q, yaw, 4.5, 1.9, AgentType.VEHICLE))
        rows.append(
            (
                *arm_frame(lay, a, np.array(r0 + 26.0), np.array(side + 12.0)),
                0.0,
                1.0,
                1.0,
                AgentType.GENERIC_STATIC,
            )
        )
    if not rows:
        return np.zeros((0, 5)), np.zeros(0, np.int8)
    arr = np.array([r[:5] for r in rows], np.float64)
    return arr, np.array([r[5] for r in rows], np.int8)
