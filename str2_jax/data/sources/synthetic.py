"""A procedural driving world: the embedded default data source and the source for large sweeps.

Each scenario is a junction with K arms of straight multi-lane road (right-hand traffic):
K = 2 gives a straight road or a curve (a long smooth connector region between two arms at an
angle), K = 3 a T junction, K = 4 a four-way junction. Junctions are signalised (cycling
green / yellow / all-red phases per arm group) or all-way-stop. Arms carry lanes with boundaries,
roadblocks, stop lines, crosswalks and walkways; sometimes a car park.

Road users:
- vehicles (the ego among them) and cyclists follow lanes with the Intelligent Driver Model (IDM):
  they follow their leader, stop for red (and for yellow when they can), stop at all-way stops and
  go in arrival order, wait while a conflicting vehicle is inside the junction, turn left only
  through gaps in oncoming traffic, yield to pedestrians on crosswalks, and change lanes: when
  their lane does not allow their turn (mandatory) or to pass a slow leader (discretionary), each
  after a gap check, blended laterally over `lane_change_s`;
- more vehicles enter at the far ends of the inbound lanes during the scenario;
- pedestrians cross at crosswalks (at signals, while the crossed arm has red) or walk along
  walkways; parked cars, cones, barriers and construction zones stand at the kerb.
The ego is driven by the same expert along its route: a random turn at the junction.

Everything depends only on the seed: scenarios are simulated in batches for speed (one set of flat
arrays, lane ids unique across the batch so scenarios never interact), and a scenario comes out
identical whether it is generated alone or in any batch.
"""

from __future__ import annotations

import dataclasses
import hashlib
from collections.abc import Iterator, Sequence

import numpy as np
from scipy.spatial import cKDTree

from str2_jax.data.geometry import (
    buffer_polyline,
    finite_difference,
    polyline_length,
    resample_polyline,
    route_roadblocks,
    unique_consecutive,
)
from str2_jax.data.scenario import (
    DT,
    Agents,
    AgentType,
    DrivableRule,
    MapType,
    Metadata,
    Route,
    Scenario,
    TrafficLight,
    TrafficLights,
    build_map,
    no_traffic_lights,
    wrap_angle,
)

INBOUND, CONNECTOR, OUTBOUND = 0, 1, 2
STRAIGHT, LEFT, RIGHT = 0, 1, 2
NO_LIGHT = -1


@dataclasses.dataclass(frozen=True)
class SyntheticConfig:
    """Knobs of the world. Distances in m, speeds in m/s, times in s."""

    duration_s: float = 20.0
    lane_width: float = 3.5
    arm_length: float = 200.0
    lanes_per_direction: tuple[int, int] = (1, 3)  # inclusive range
    layout_weights: tuple[float, float, float, float] = (
        0.15,
        0.15,
        0.3,
        0.4,
    )  # straight, curve, T, 4-way
    curve_deflection_deg: tuple[float, float] = (25.0, 80.0)
    signalised_probability: float = 0.7
    speed_limits: tuple[float, ...] = (8.33, 11.11, 13.89, 16.67)  # 30, 40, 50, 60 km/h
    vehicle_density: tuple[float, float] = (0.4, 1.6)  # vehicles per 100 m of lane at the start
    arrival_rate: tuple[float, float] = (0.02, 0.12)  # vehicles per s per inbound lane
    cyclists: tuple[int, int] = (0, 3)
    pedestrians: tuple[int, int] = (0, 10)
    parked_cars: tuple[int, int] = (0, 6)
    cones: tuple[int, int] = (0, 8)
    carpark_probability: float = 0.3
    construction_probability: float = 0.2
    green_s: tuple[float, float] = (8.0, 16.0)
    yellow_s: float = 3.0
    all_red_s: float = 1.0
    lane_change_s: float = 3.0
    discretionary_lane_change: float = 0.15  # chance per 0.5 s check when a pass is worthwhile

    @property
    def num_steps(self) -> int:
        return round(self.duration_s / DT) + 1


# ---------------------------------------------------------------------- seeds
def scenario_seed(base_seed: int, index: int) -> int:
    """The seed of scenario `index` of a dataset made with `base_seed` (stable across versions)."""
    h = hashlib.blake2b(f"str2_jax.synthetic:{base_seed}:{index}".encode(), digest_size=8)
    return int.from_bytes(h.digest(), "little")


def generate(seed: int, config: SyntheticConfig = SyntheticConfig()) -> Scenario:
    """One scenario from a seed."""
    return generate_batch([seed], config)[0]


def iterate(
    num: int, base_seed: int, config: SyntheticConfig = SyntheticConfig(), batch: int = 64
) -> Iterator[Scenario]:
    """Scenarios 0..num-1 of the dataset `base_seed`, generated `batch` at a time."""
    for start in range(0, num, batch):
        seeds = [scenario_seed(base_seed, k) for k in range(start, min(num, start + batch))]
        yield from generate_batch(
            seeds,
            config,
            ids=[f"synthetic-{base_seed}-{k}" for k in range(start, start + len(seeds))],
        )


# ---------------------------------------------------------------------- layout
@dataclasses.dataclass
class _Layout:
    """The geometry of one scenario; lane indices are local to it."""

    K: int
    arms_u: np.ndarray  # [K, 2] outward unit vectors
    r_junction: float
    n_in: np.ndarray  # [K] lanes entering the junction per arm
    n_out: np.ndarray  # [K] lanes leaving it
    lanes: list  # polylines [n, 2], resampled evenly
    lane_len: np.ndarray  # [lanes] m
    kind: list  # INBOUND / CONNECTOR / OUTBOUND
    arm: list  # arm of the lane (connectors: their inbound arm)
    conn_table: dict  # (inbound lane, out arm) -> connector lane
    conn_from: dict  # connector -> inbound lane
    conn_to: dict  # connector -> outbound lane
    conn_turn: dict  # connector -> STRAIGHT / LEFT / RIGHT
    lane_of: dict  # (kind, arm, index) -> lane
    conflicts: np.ndarray  # [C, 2] pairs of conflicting connector lanes
    signalised: bool
    light: np.ndarray  # [T, K] TrafficLight per inbound arm, or NO_LIGHT
    speed_limit: float
    carpark: np.ndarray | None  # [4, 2] or None
    has_crosswalks: bool


def _hermite(p0, d0, p1, d1, num):
    t = np.linspace(0.0, 1.0, num)[:, None]
    scale = np.linalg.norm(p1 - p0)
    h00, h10 = 2 * t**3 - 3 * t**2 + 1, t**3 - 2 * t**2 + t
    h01, h11 = -2 * t**3 + 3 * t**2, t**3 - t**2
    return h00 * p0 + h10 * scale * d0 + h01 * p1 + h11 * scale * d1


def _straight(p0: np.ndarray, p1: np.ndarray, spacing: float) -> np.ndarray:
    """Points [n, 2] evenly spaced (at most `spacing` m apart) from p0 to p1."""
    d = p1 - p0
    n = max(2, int(np.ceil(np.sqrt(d @ d) / spacing)) + 1)
    return p0 + np.linspace(0.0, 1.0, n)[:, None] * d


def _left_normal(u):
    return np.array([-u[1], u[0]])


def _build_layout(rng: np.random.Generator, cfg: SyntheticConfig) -> _Layout:
    T, w, L = cfg.num_steps, cfg.lane_width, cfg.arm_length
    kind_id = rng.choice(4, p=np.asarray(cfg.layout_weights) / np.sum(cfg.layout_weights))
    rot = rng.uniform(-np.pi, np.pi)
    if kind_id == 0:
        angles = np.array([0.0, np.pi])
    elif kind_id == 1:
        angles = np.array([0.0, np.pi - np.deg2rad(rng.uniform(*cfg.curve_deflection_deg))])
    elif kind_id == 2:
        angles = np.array([0.0, np.pi, np.pi / 2]) + np.r_[0, 0, rng.uniform(-0.25, 0.25)]
    else:
        angles = np.arange(4) * np.pi / 2 + rng.uniform(-0.17, 0.17, 4)
    K = len(angles)
    angles = angles + rot
    u = np.stack([np.cos(angles), np.sin(angles)], -1)
    lo, hi = cfg.lanes_per_direction
    n_in = rng.integers(lo, hi + 1, K)
    n_out = n_in.copy() if K <= 2 else rng.integers(lo, hi + 1, K)
    if K == 2:  # one road: the same lanes on both sides
        n_out = n_in[::-1].copy()
    if kind_id == 0:
        r_j = 2.0
    elif kind_id == 1:
        r_j = float(rng.uniform(20.0, 45.0))
    else:
        r_j = float(max(n_in.max(), n_out.max()) * w + 6.0)

    lanes, kind, arm, lane_of = [], [], [], {}
    for a in range(K):
        n = _left_normal(u[a])
        for i in range(n_in[a]):  # toward the junction, on the +n side
            off = (i + 0.5) * w
            lane_of[(INBOUND, a, i)] = len(lanes)
            lanes.append(_straight(u[a] * (r_j + L) + n * off, u[a] * r_j + n * off, 2.0))
            kind.append(INBOUND), arm.append(a)
        for i in range(n_out[a]):  # away from it, on the -n side
            off = (i + 0.5) * w
            lane_of[(OUTBOUND, a, i)] = len(lanes)
            lanes.append(_straight(u[a] * r_j - n * off, u[a] * (r_j + L) - n * off, 2.0))
            kind.append(OUTBOUND), arm.append(a)

    conn_table, conn_from, conn_to, conn_turn = {}, {}, {}, {}
    for a in range(K):
        for b in range(K):
            if a == b:
                continue
            d0, d1 = -u[a], u[b]
            phi = np.arctan2(d0[0] * d1[1] - d0[1] * d1[0], d0 @ d1)
            turn = (
                STRAIGHT if (K == 2 or abs(phi) < np.deg2rad(35)) else (LEFT if phi > 0 else RIGHT)
            )
            for i in range(n_in[a]):
                if turn == LEFT and i != 0 and K > 2:
                    continue
                if turn == RIGHT and i != n_in[a] - 1:
                    continue
                j = {LEFT: 0, RIGHT: n_out[b] - 1}.get(turn, min(i, n_out[b] - 1))
                lin, lout = lane_of[(INBOUND, a, i)], lane_of[(OUTBOUND, b, j)]
                p0, p1 = lanes[lin][-1], lanes[lout][0]
                num = max(3, int(np.linalg.norm(p1 - p0) * 1.6) + 2)
                c = len(lanes)
                lanes.append(resample_polyline(_hermite(p0, d0, p1, d1, num), spacing=1.0))
                kind.append(CONNECTOR), arm.append(a)
                conn_table[(lin, b)] = c
                conn_from[c], conn_to[c], conn_turn[c] = lin, lout, turn
    # A lane with no allowed exit (possible when a multi-lane arm has only a left or a right exit)
    # keeps a straight-ish connector to the nearest lane of the first other arm.
    for a in range(K):
        for i in range(n_in[a]):
            lin = lane_of[(INBOUND, a, i)]
            if not any((lin, b) in conn_table for b in range(K)):
                b = next(b for b in range(K) if b != a)
                lout = lane_of[(OUTBOUND, b, min(i, n_out[b] - 1))]
                p0, p1 = lanes[lin][-1], lanes[lout][0]
                c = len(lanes)
                lanes.append(resample_polyline(_hermite(p0, -u[a], p1, u[b], 12), spacing=1.0))
                kind.append(CONNECTOR), arm.append(a)
                conn_table[(lin, b)] = c
                conn_from[c], conn_to[c], conn_turn[c] = lin, lout, STRAIGHT

    conflicts = _conflicts(lanes, conn_from, arm) if K > 2 else np.zeros((0, 2), np.int64)
    signalised = K > 2 and rng.random() < cfg.signalised_probability
    light = np.full((T, K), NO_LIGHT, np.int8)
    if signalised:
        light = _light_schedule(rng, cfg, K)
    return _Layout(
        K=K,
        arms_u=u,
        r_junction=r_j,
        n_in=n_in,
        n_out=n_out,
        lanes=lanes,
        lane_len=np.array([polyline_length(p) for p in lanes]),
        kind=kind,
        arm=arm,
        conn_table=conn_table,
        conn_from=conn_from,
        conn_to=conn_to,
        conn_turn=conn_turn,
        lane_of=lane_of,
        conflicts=conflicts,
        signalised=signalised,
        light=light,
        speed_limit=float(rng.choice(cfg.speed_limits)),
        carpark=None,
        has_crosswalks=K > 2,
    )


def _conflicts(lanes, conn_from, arm) -> np.ndarray:
    """Pairs [C, 2] (both orders) of connectors from different arms passing within 2 m of each other."""
    conns = sorted(conn_from)
    if len(conns) < 2:
        return np.zeros((0, 2), np.int64)
    pts = np.concatenate([lanes[c] for c in conns])
    owner = np.repeat(np.array(conns), [len(lanes[c]) for c in conns])
    close = cKDTree(pts).query_pairs(2.0, output_type="ndarray")
    ci, cj = owner[close[:, 0]], owner[close[:, 1]]
    arms = np.asarray(arm)
    keep = arms[ci] != arms[cj]
    pairs = np.unique(np.stack([ci[keep], cj[keep]], -1), axis=0)
    return np.unique(np.concatenate([pairs, pairs[:, ::-1]]), axis=0).astype(np.int64)


def _light_schedule(rng, cfg: SyntheticConfig, K: int) -> np.ndarray:
    """[T, K] states: arm groups take turns (green, yellow, all red)."""
    groups = [np.array([0, 2]), np.array([1, 3])] if K == 4 else [np.array([0, 1]), np.array([2])]
    green = rng.uniform(*cfg.green_s, size=2)
    phase = np.array([green[0], cfg.yellow_s, cfg.all_red_s, green[1], cfg.yellow_s, cfg.all_red_s])
    cycle = phase.sum()
    t = (np.arange(cfg.num_steps) * DT + rng.uniform(0, cycle)) % cycle
    k = np.searchsorted(np.cumsum(phase), t, side="right")
    light = np.full((cfg.num_steps, K), TrafficLight.RED, np.int8)
    for g, (gr, ye) in enumerate(((0, 1), (3, 4))):
        state = np.where(
            k == gr, TrafficLight.GREEN, np.where(k == ye, TrafficLight.YELLOW, TrafficLight.RED)
        )
        light[:, groups[g]] = state[:, None].astype(np.int8)
    return light


# ---------------------------------------------------------------------- road users
@dataclasses.dataclass
class _Actors:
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


def _spawn(rng, lay: _Layout, cfg: SyntheticConfig) -> _Actors:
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
    return _Actors(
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


def _arm_frame(lay: _Layout, a: int, radial: np.ndarray, lateral: np.ndarray) -> np.ndarray:
    """Points [..., 2] at `radial` m out along arm a and `lateral` m to its left normal."""
    u, n = lay.arms_u[a], _left_normal(lay.arms_u[a])
    return radial[..., None] * u + lateral[..., None] * n


def _pedestrians(rng, lay: _Layout, cfg: SyntheticConfig):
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
            xy = _arm_frame(lay, a, radial, lateral)
            n = _left_normal(lay.arms_u[a]) * heading_lat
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
            xy = _arm_frame(lay, a, radial, np.full(T, side))
            u = lay.arms_u[a] * direction
            xyz[p, :, :2], xyz[p, :, 2] = xy, np.arctan2(u[1], u[0])
    return xyz, valid, cross, arm_of


def _statics(rng, lay: _Layout, cfg: SyntheticConfig):
    w, L = cfg.lane_width, cfg.arm_length
    rows = []
    for _ in range(rng.integers(cfg.parked_cars[0], cfg.parked_cars[1] + 1)):
        a = int(rng.integers(lay.K))
        lateral = lay.n_in[a] * w + 1.1
        r = rng.uniform(lay.r_junction + 15.0, lay.r_junction + L - 10)
        p = _arm_frame(lay, a, np.array(r), np.array(lateral))
        yaw = np.arctan2(-lay.arms_u[a][1], -lay.arms_u[a][0])
        rows.append((*p, yaw, rng.uniform(4.2, 5.0), 1.9, AgentType.VEHICLE))
    n_cones = int(rng.integers(cfg.cones[0], cfg.cones[1] + 1))
    if n_cones:
        a = int(rng.integers(lay.K))
        r0 = rng.uniform(lay.r_junction + 10.0, lay.r_junction + L - 30)
        for k in range(n_cones):
            p = _arm_frame(lay, a, np.array(r0 + 2.5 * k), np.array(-lay.n_out[a] * w - 0.6))
            rows.append((*p, 0.0, 0.4, 0.4, AgentType.CONE))
    if rng.random() < cfg.construction_probability:
        a = int(rng.integers(lay.K))
        r0 = rng.uniform(lay.r_junction + 20.0, lay.r_junction + L - 30)
        yaw = float(np.arctan2(lay.arms_u[a][1], lay.arms_u[a][0]))
        p = _arm_frame(lay, a, np.array(r0), np.array(lay.n_in[a] * w + 2.5))
        rows.append((*p, yaw, 8.0, 2.5, AgentType.CONSTRUCTION_ZONE))
        for k in range(4):
            q = _arm_frame(lay, a, np.array(r0 - 4.0 + 2.7 * k), np.array(lay.n_in[a] * w + 1.0))
            rows.append((*q, yaw, 2.0, 0.5, AgentType.BARRIER))
    if rng.random() < cfg.carpark_probability:
        a = int(rng.integers(lay.K))
        side = lay.n_in[a] * w + 4.5
        r0 = rng.uniform(lay.r_junction + 30.0, lay.r_junction + L - 50)
        corners = _arm_frame(
            lay,
            a,
            np.array([r0, r0 + 30, r0 + 30, r0]),
            np.array([side, side, side + 16, side + 16]),
        )
        lay.carpark = corners
        yaw = float(np.arctan2(lay.arms_u[a][1], lay.arms_u[a][0])) + np.pi / 2
        for k in range(int(rng.integers(1, 8))):
            q = _arm_frame(
                lay, a, np.array(r0 + 2.0 + 3.0 * (k % 9)), np.array(side + 3.0 + 10.0 * (k // 9))
            )
            rows.append((*q, yaw, 4.5, 1.9, AgentType.VEHICLE))
        rows.append(
            (
                *_arm_frame(lay, a, np.array(r0 + 26.0), np.array(side + 12.0)),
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


# ---------------------------------------------------------------------- batch simulation
def generate_batch(
    seeds: Sequence[int],
    config: SyntheticConfig = SyntheticConfig(),
    ids: Sequence[str] | None = None,
) -> list[Scenario]:
    """Scenarios for `seeds`, simulated together; each depends only on its own seed."""
    return _generate(seeds, config, ids)[0]


def _generate(seeds, cfg, ids=None):
    layouts, actors = [], []
    for seed in seeds:
        rng = np.random.default_rng(np.random.SeedSequence(int(seed) % 2**63))
        lay = _build_layout(rng, cfg)
        actors.append(_spawn(rng, lay, cfg))
        layouts.append(lay)
    sim = _simulate(layouts, actors, cfg)
    ids = list(ids) if ids is not None else [f"synthetic-seed-{s}" for s in seeds]
    scenarios = [
        _to_scenario(layouts[b], actors[b], sim, b, cfg, ids[b]).validate()
        for b in range(len(seeds))
    ]
    # The ego's lane kind per step, for the behaviour report: [B, T] (INBOUND / CONNECTOR / OUTBOUND).
    ego_lanes = [sim.lane[sim.agent_slice[b].start] - sim.lane_offset[b] for b in range(len(seeds))]
    return scenarios, ego_lanes, layouts


def behaviour_report(
    num: int = 200, base_seed: int = 1_000_000, config: SyntheticConfig = SyntheticConfig()
) -> dict:
    """What the world asks of a planner, over the 10 s windows (1 s stride) of `num` scenarios.

    Returns the ego's 8 s ADE (m) of constant-velocity extrapolation and of the recorded future
    (log replay, 0 by definition), and the share of windows whose 8 s future brakes (speed drops by
    more than 2 m/s), turns (heading changes by more than 30 degrees) or changes lane.
    """
    cv, brake, turn, change, still = [], [], [], [], []
    for start in range(0, num, 32):
        seeds = [scenario_seed(base_seed, k) for k in range(start, min(num, start + 32))]
        scenarios, ego_lanes, layouts = _generate(seeds, config)
        for sc, lanes, lay in zip(scenarios, ego_lanes, layouts, strict=True):
            a, e = sc.agents, sc.agents.ego
            xy = np.stack([a.x[e], a.y[e]], -1).astype(np.float64)
            v = np.stack([a.vx[e], a.vy[e]], -1).astype(np.float64)
            speed = np.hypot(v[:, 0], v[:, 1])
            kinds = np.asarray(lay.kind)[lanes]
            for t0 in range(20, sc.num_steps - 80, 10):
                fut = xy[t0 + 1 : t0 + 81]
                if np.abs(xy[t0 - 20 : t0 + 81] - xy[t0 - 20]).max() < 0.5:
                    still.append(1.0)
                    continue
                still.append(0.0)
                pred = xy[t0] + v[t0] * (np.arange(1, 81) * DT)[:, None]
                cv.append(np.linalg.norm(pred - fut, axis=-1).mean())
                brake.append(speed[t0 : t0 + 81].min() < speed[t0] - 2.0)
                turn.append(abs(wrap_angle(a.yaw[e, t0 + 80] - a.yaw[e, t0])) > np.deg2rad(30))
                seg, kind = lanes[t0 : t0 + 81], kinds[t0 : t0 + 81]
                switched = (seg[1:] != seg[:-1]) & (kind[1:] == kind[:-1]) & (kind[1:] != CONNECTOR)
                change.append(bool(switched.any()))
    return {
        "scenarios": num,
        "windows": len(cv),
        "static_windows_dropped": int(np.sum(still)),
        "ade8_constant_velocity_m": float(np.mean(cv)),
        "ade8_constant_velocity_median_m": float(np.median(cv)),
        "ade8_log_replay_m": 0.0,
        "share_brake": float(np.mean(brake)),
        "share_turn": float(np.mean(turn)),
        "share_lane_change": float(np.mean(change)),
    }


def main(argv: Sequence[str] | None = None) -> None:
    import argparse
    import json

    parser = argparse.ArgumentParser(
        description="Report what the synthetic world asks of a planner."
    )
    parser.add_argument("--num-scenarios", type=int, default=200)
    parser.add_argument("--seed", type=int, default=1_000_000)
    args = parser.parse_args(argv)
    print(json.dumps(behaviour_report(args.num_scenarios, args.seed), indent=2))


def _idm_interaction(v, headway, a_max, b_comf, gap, dv):
    """IDM's braking term (s*/gap)^2, with a 2 m jam distance; gap in m, dv = v - v_leader in m/s."""
    s_star = 2.0 + np.maximum(0.0, v * headway + v * dv / (2.0 * np.sqrt(a_max * b_comf)))
    return (s_star / np.maximum(gap, 0.1)) ** 2


@dataclasses.dataclass
class _Sim:
    lane: np.ndarray  # [N, T] global lane (-1 inactive)
    s_local: np.ndarray  # [N, T] m along that lane
    lateral: np.ndarray  # [N, T] m, lane-change offset to the lane's left
    active: np.ndarray  # [N, T]
    agent_slice: list  # per scenario: slice into N
    path: np.ndarray  # [N, 3] global lanes of each agent's final path (after lane changes)
    lane_offset: np.ndarray  # per scenario: first global lane


def _simulate(layouts: list[_Layout], actors: list[_Actors], cfg: SyntheticConfig) -> _Sim:
    T = cfg.num_steps
    # ---- global lane tables
    lane_offset = np.cumsum([0] + [len(l.lanes) for l in layouts])
    lane_len = np.concatenate([l.lane_len for l in layouts])
    lane_kind = np.concatenate([l.kind for l in layouts])
    G = len(lane_len)
    arm_offset = np.cumsum([0] + [l.K for l in layouts])
    lane_arm_g = np.concatenate([np.asarray(l.arm) + arm_offset[b] for b, l in enumerate(layouts)])
    # connector of (inbound lane, out arm), global: dense [G, K_max]
    Kmax = max(l.K for l in layouts)
    conn_of = np.full((G, Kmax), -1, np.int64)
    conn_to = np.full(G, -1, np.int64)
    conn_turn = np.full(G, -1, np.int64)
    conn_from_g = np.full(G, -1, np.int64)
    exit_dir = np.zeros(
        (G, Kmax), np.int64
    )  # inbound lane, exit arm: 0 ok, -1 go left, +1 go right
    left_nb = np.full(G, -1, np.int64)
    right_nb = np.full(G, -1, np.int64)
    for b, l in enumerate(layouts):
        o = lane_offset[b]
        for (lin, arm_b), c in l.conn_table.items():
            conn_of[lin + o, arm_b] = c + o
        for c, lout in l.conn_to.items():
            conn_to[c + o], conn_turn[c + o] = lout + o, l.conn_turn[c]
            conn_from_g[c + o] = l.conn_from[c] + o
        for a in range(l.K):
            lanes_a = [l.lane_of[(INBOUND, a, i)] for i in range(l.n_in[a])]
            for arm_b in range(l.K):
                ok = [i for i, lin in enumerate(lanes_a) if (lin, arm_b) in l.conn_table]
                for i, lin in enumerate(lanes_a):
                    if ok and i not in ok:
                        nearest = min(ok, key=lambda j: abs(j - i))
                        exit_dir[lin + o, arm_b] = -1 if nearest < i else 1
        for (kind, a, i), lane in l.lane_of.items():
            left = l.lane_of.get((kind, a, i - 1))
            right = l.lane_of.get((kind, a, i + 1))
            left_nb[lane + o] = -1 if left is None else left + o
            right_nb[lane + o] = -1 if right is None else right + o
    pairs = np.concatenate([l.conflicts + lane_offset[b] for b, l in enumerate(layouts)])
    light = np.concatenate([l.light for l in layouts], axis=1)  # [T, arms]
    signalised_arm = light[0] != NO_LIGHT

    # ---- agents
    sizes = [len(a.s) for a in actors]
    agent_offset = np.cumsum([0, *sizes])
    cat = lambda name: np.concatenate([getattr(a, name) for a in actors])  # noqa: E731
    path = np.concatenate(
        [np.where(a.path >= 0, a.path + lane_offset[b], -1) for b, a in enumerate(actors)]
    )
    N = len(path)
    s, v = cat("s").astype(np.float64), cat("v").astype(np.float64)
    t_enter, v0, hw = cat("t_enter"), cat("v0"), cat("headway")
    a_max, b_comf, length = cat("a_max"), cat("b_comf"), cat("length")
    is_bike = cat("types") == AgentType.BICYCLE
    out_arm = cat("out_arm")
    dice = np.concatenate([a.dice for a in actors])
    scen = np.repeat(np.arange(len(actors)), sizes)
    is_ego = np.zeros(N, bool)
    is_ego[agent_offset[:-1]] = True
    ped_in = np.zeros((T, arm_offset[-1]), bool)
    ped_out = np.zeros((T, arm_offset[-1]), bool)
    for b, a in enumerate(actors):
        for p in np.flatnonzero(a.ped_arm >= 0):
            g = a.ped_arm[p] + arm_offset[b]
            ped_in[:, g] |= a.ped_cross[p, :, 0]
            ped_out[:, g] |= a.ped_cross[p, :, 1]

    def starts_of(path):
        pl = np.where(path >= 0, lane_len[np.maximum(path, 0)], np.inf)
        st = np.zeros((len(path), 4))
        st[:, 1] = pl[:, 0]
        st[:, 2] = pl[:, 0] + pl[:, 1]
        st[:, 3] = pl[:, 0] + pl[:, 1] + pl[:, 2]
        st[:, 3] = np.where(path[:, 1] < 0, pl[:, 0], st[:, 3])
        return st

    starts = starts_of(path)
    has_junction = (path[:, 1] >= 0) & (lane_kind[np.maximum(path[:, 0], 0)] == INBOUND)
    arm_in = np.where(has_junction, lane_arm_g[np.maximum(path[:, 0], 0)], -1)
    arm_out_g = np.where(has_junction, lane_arm_g[np.maximum(path[:, 2], 0)], -1)
    junction_arm = has_junction & (np.array([l.K for l in layouts])[scen] > 2)
    stop_s = np.where(junction_arm, starts[:, 1] - 7.0, np.inf)
    cw_in = starts[:, 1] - 5.0  # inbound crosswalk start (path coords)
    cw_out = starts[:, 2] + 1.0  # outbound crosswalk start
    signal = junction_arm & signalised_arm[np.maximum(arm_in, 0)]
    all_way = junction_arm & ~signal
    active = np.zeros(N, bool)
    done = np.zeros(N, bool)
    stopped_at = np.full(N, np.inf)
    lateral = np.zeros(N)
    lc_left = np.zeros(N)  # s left in the current lane change
    lc_cool = np.zeros(N)
    lc_from = np.zeros(N)
    lc_prev = np.full(N, -1)  # lane left by the current lane change
    lc_k = np.full(N, -1)  # path position of that change
    rec_lane = np.full((N, T), -1, np.int64)
    rec_s = np.zeros((N, T))
    rec_lat = np.zeros((N, T))
    rec_active = np.zeros((N, T), bool)
    idx = np.arange(N)
    half = length / 2
    lc_steps = cfg.lane_change_s / DT

    for t in range(T):
        # Appearance: at t_enter, once the lane start is clear.
        k = (s >= starts[:, 1]).astype(np.int64) + (s >= starts[:, 2])
        cur = np.where(active, path[idx, np.minimum(k, 2)], -1)
        s_loc = s - starts[idx, np.minimum(k, 2)]
        lane_min = np.full(G + 1, np.inf)
        np.minimum.at(
            lane_min, np.where(cur >= 0, cur, G), np.where(cur >= 0, s_loc - half, np.inf)
        )
        appear = ~active & ~done & (t_enter <= t) & (lane_min[path[:, 0]] > s + half + 10.0)
        cand = np.flatnonzero(appear)
        if t > 0 and cand.size > 1:  # one arrival per lane per step: the next must see this one
            _, first_per_lane = np.unique(path[cand, 0], return_index=True)
            appear[:] = False
            appear[cand[first_per_lane]] = True
        active |= appear
        cur = np.where(active, path[idx, np.minimum(k, 2)], -1)
        a_idx = np.flatnonzero(active)
        if a_idx.size == 0:
            continue

        # ---- leaders: sort by (lane, s); the next in the group, else the first on the next lanes.
        # A vehicle in a lane change also stays on its old lane (a ghost) until the blend ends.
        g_idx = np.flatnonzero(active & (lc_left > 0) & (k == lc_k))
        ent_agent = np.r_[a_idx, g_idx]
        ent_lane = np.r_[cur[a_idx], lc_prev[g_idx]]
        ent_s = s_loc[ent_agent]
        order = np.lexsort((ent_s, ent_lane))
        same = ent_lane[order[1:]] == ent_lane[order[:-1]]
        nxt_entry = np.full(len(ent_agent), -1)
        nxt_entry[order[:-1][same]] = order[1:][same]
        lead = np.full(N, -1)
        real = nxt_entry[: len(a_idx)]
        lead[a_idx] = np.where(real >= 0, ent_agent[np.maximum(real, 0)], -1)
        first = np.full(G + 1, -1)
        group_start = np.r_[True, ~same]
        first[ent_lane[order[group_start]]] = ent_agent[order[group_start]]
        gap = np.where(
            lead >= 0, s_loc[np.maximum(lead, 0)] - s_loc - half - half[np.maximum(lead, 0)], np.inf
        )
        ahead = lane_len[np.maximum(cur, 0)] - s_loc
        for step in (1, 2):
            kk = np.minimum(k + step, 2)
            lane_next = np.where(k + step <= 2, path[idx, kk], -1)
            cand = np.where(lane_next >= 0, first[np.maximum(lane_next, 0)], -1)
            use = (lead < 0) & (cand >= 0) & active
            cg = ahead + s_loc[np.maximum(cand, 0)] - half - half[np.maximum(cand, 0)]
            gap = np.where(use, cg, gap)
            lead = np.where(use, cand, lead)
            ahead = ahead + np.where(lane_next >= 0, lane_len[np.maximum(lane_next, 0)], np.inf)
        v_lead = np.where(lead >= 0, v[np.maximum(lead, 0)], 0.0)

        # ---- stop points: lights, junction conflicts, all-way stops, crosswalks, end of route
        front = s + half
        obstacle = np.full(N, np.inf)
        before_line = front < stop_s + 0.5
        conn = np.where(has_junction, path[:, 1], -1)
        state = np.where(signal, light[t, np.maximum(arm_in, 0)], NO_LIGHT)
        dist_line = stop_s - front
        red = (
            signal
            & before_line
            & (
                (state == TrafficLight.RED)
                | ((state == TrafficLight.YELLOW) & (dist_line > v * v / 8.0))
            )
        )
        in_junction = active & has_junction & (front > stop_s) & (s - half < starts[:, 2] + 5.0)
        occupied = np.bincount(np.where(in_junction, conn, G), minlength=G + 1)[:G]
        blocked = np.zeros(G)
        if len(pairs):
            blocked = np.bincount(pairs[:, 0], weights=occupied[pairs[:, 1]], minlength=G)
        near_line = before_line & (dist_line < 40.0) & active
        conflict_inside = near_line & junction_arm & (blocked[np.maximum(conn, 0)] > 0)
        # all-way stop: stop first, then go in arrival order among conflicting connectors
        arrived = all_way & active & (dist_line < 3.0) & (v < 0.3) & before_line
        stopped_at = np.where(arrived & ~np.isfinite(stopped_at), t + idx / (N + 1.0), stopped_at)
        waiting = all_way & np.isfinite(stopped_at) & before_line
        wait_min = np.full(G + 1, np.inf)
        np.minimum.at(wait_min, np.where(waiting, conn, G), np.where(waiting, stopped_at, np.inf))
        earliest = np.full(G, np.inf)
        if len(pairs):
            np.minimum.at(earliest, pairs[:, 0], wait_min[pairs[:, 1]])
        must_stop = (
            all_way
            & before_line
            & (~np.isfinite(stopped_at) | (earliest[np.maximum(conn, 0)] < stopped_at))
        )
        # permissive left turns on green: yield to oncoming traffic about to enter
        soon = (
            signal
            & before_line
            & active
            & (state == TrafficLight.GREEN)
            & (dist_line < 3.0 * v + 8.0)
            & (conn_turn[np.maximum(conn, 0)] != LEFT)
        )
        coming = np.bincount(np.where(soon, conn, G), minlength=G + 1)[:G]
        oncoming = (
            np.bincount(pairs[:, 0], weights=coming[pairs[:, 1]], minlength=G)
            if len(pairs)
            else np.zeros(G)
        )
        left_wait = (
            signal
            & before_line
            & (conn_turn[np.maximum(conn, 0)] == LEFT)
            & (oncoming[np.maximum(conn, 0)] > 0)
        )
        obstacle = np.where(
            red | conflict_inside | must_stop | left_wait, np.minimum(obstacle, stop_s), obstacle
        )
        ped_in_now = junction_arm & ped_in[t, np.maximum(arm_in, 0)] & (front < cw_in + 0.5)
        obstacle = np.where(ped_in_now, np.minimum(obstacle, cw_in - 1.0), obstacle)
        ped_out_now = (
            junction_arm
            & ped_out[t, np.maximum(arm_out_g, 0)]
            & (front < cw_out + 0.5)
            & (front > cw_in - 12.0)
        )
        obstacle = np.where(ped_out_now, np.minimum(obstacle, cw_out - 1.0), obstacle)
        obstacle = np.where(is_ego, np.minimum(obstacle, starts[:, 3] - 2.0), obstacle)
        wrong_lane = (
            has_junction & (k == 0) & (conn_from_g[np.maximum(path[:, 1], 0)] != path[:, 0])
        )
        obstacle = np.where(wrong_lane, np.minimum(obstacle, starts[:, 1] - 15.0), obstacle)

        # ---- IDM
        free = 1.0 - (v / v0) ** 4
        push = np.maximum(
            _idm_interaction(v, hw, a_max, b_comf, gap, v - v_lead),
            _idm_interaction(v, hw, a_max, b_comf, obstacle - front, v),
        )
        acc = a_max * (free - push)
        acc = np.clip(acc, -9.0, a_max)
        v_new = np.maximum(0.0, v + acc * DT)
        s = np.where(active, s + 0.5 * (v + v_new) * DT, s)
        v = np.where(active, v_new, v)

        # ---- lane changes, checked every 0.5 s
        lc_cool -= 1
        lc_left -= 1
        k = (s >= starts[:, 1]).astype(np.int64) + (s >= starts[:, 2])
        if t % 5 == 0:
            on_arm = (k == 0) | (k == 2)
            lane_here = path[idx, np.minimum(k, 2)]
            s_here = s - starts[idx, np.minimum(k, 2)]
            room = lane_len[lane_here] - s_here > np.where(
                k == 0, 20.0 + cfg.lane_change_s * v, 40.0
            )
            can = active & ~is_bike & on_arm & (lc_cool <= 0) & (s_here > 10.0)
            need = np.where((k == 0) & has_junction, exit_dir[lane_here, np.maximum(out_arm, 0)], 0)
            wrong = need != 0
            slow = (
                room
                & (gap < 35.0)
                & (v_lead < 0.8 * v0)
                & (dice[:, t // 5] < cfg.discretionary_lane_change)
            )
            for i in np.flatnonzero(can & (wrong | slow)):
                li = lane_here[i]
                if wrong[i]:  # mandatory: one lane toward those allowing the route's exit
                    options = [(left_nb[li], 1.0)] if need[i] < 0 else [(right_nb[li], -1.0)]
                else:  # discretionary: a neighbour that keeps the route's exit
                    options = [
                        (nb, sign)
                        for nb, sign in ((left_nb[li], 1.0), (right_nb[li], -1.0))
                        if nb >= 0
                        and not (k[i] == 0 and has_junction[i] and conn_of[nb, out_arm[i]] < 0)
                    ]
                for nb, sign in options:
                    others = np.flatnonzero(active & (cur == nb))
                    if others.size:
                        d = s_loc[others] - s_here[i]
                        if np.any((d > -(8.0 + v[i] * 0.8)) & (d < 10.0 + v[i] * 1.0)):
                            continue
                    lc_prev[i], lc_k[i] = path[i, k[i]], k[i]
                    path[i, k[i]] = nb
                    if k[i] == 0 and has_junction[i] and conn_of[nb, out_arm[i]] >= 0:
                        c = conn_of[nb, out_arm[i]]
                        path[i, 1], path[i, 2] = c, conn_to[c]
                    starts[i] = starts_of(path[i : i + 1])[0]
                    stop_s[i] = starts[i, 1] - 7.0 if junction_arm[i] else np.inf
                    cw_in[i], cw_out[i] = starts[i, 1] - 5.0, starts[i, 2] + 1.0
                    lc_from[i] = -sign * cfg.lane_width
                    lc_left[i], lc_cool[i] = lc_steps, lc_steps + 30
                    break
        blend = np.clip(lc_left / lc_steps, 0.0, 1.0)
        lateral = lc_from * (blend * blend * (3 - 2 * blend))

        # ---- leave the map at the end of the path (the ego is held before it)
        k = (s >= starts[:, 1]).astype(np.int64) + (s >= starts[:, 2])
        leaving = active & ~is_ego & (s > starts[:, 3] - 0.5)
        active &= ~leaving
        done |= leaving
        k = np.minimum(k, 2)
        rec_lane[:, t] = np.where(active, path[idx, k], -1)
        rec_s[:, t] = s - starts[idx, k]
        rec_lat[:, t] = lateral
        rec_active[:, t] = active
    slices = [slice(agent_offset[b], agent_offset[b + 1]) for b in range(len(actors))]
    return _Sim(rec_lane, rec_s, rec_lat, rec_active, slices, path, lane_offset)


# ---------------------------------------------------------------------- output
def _to_scenario(
    lay: _Layout, act: _Actors, sim: _Sim, b: int, cfg: SyntheticConfig, sid: str
) -> Scenario:
    T = cfg.num_steps
    sl, o = sim.agent_slice[b], sim.lane_offset[b]
    lane_g, s_loc, lat, act_mask = sim.lane[sl], sim.s_local[sl], sim.lateral[sl], sim.active[sl]
    keep = act_mask.any(axis=1)
    keep[0] = True
    lane_g, s_loc, lat, act_mask = lane_g[keep], s_loc[keep], lat[keep], act_mask[keep]
    lane = np.where(lane_g >= 0, lane_g - o, 0)

    # Lane polylines padded to one array for a single gather over [N, T].
    n_pts = np.array([len(p) for p in lay.lanes])
    P = np.zeros((len(lay.lanes), n_pts.max(), 2))
    for k, p in enumerate(lay.lanes):
        P[k, : len(p)] = p
    ds = lay.lane_len / (n_pts - 1)
    u = s_loc / ds[lane]
    i = np.clip(np.floor(u).astype(np.int64), 0, n_pts[lane] - 2)
    frac = np.clip(u - i, 0.0, 1.0)[..., None]
    p0, p1 = P[lane, i], P[lane, i + 1]
    xy = p0 + frac * (p1 - p0)
    tangent = p1 - p0
    yaw = np.arctan2(tangent[..., 1], tangent[..., 0])
    normal = np.stack([-np.sin(yaw), np.cos(yaw)], -1)
    xy = xy + lat[..., None] * normal
    dlat = np.gradient(lat, DT, axis=1)
    speed = np.gradient(s_loc, DT, axis=1)
    yaw = yaw + np.arctan2(dlat, np.maximum(np.abs(speed), 1.0))

    pw = act.pedestrians
    st = act.statics
    n_ped, n_st = pw.shape[0], st.shape[0]
    x = np.concatenate([xy[..., 0], pw[..., 0], np.repeat(st[:, :1], T, 1)])
    y = np.concatenate([xy[..., 1], pw[..., 1], np.repeat(st[:, 1:2], T, 1)])
    yaw_all = np.concatenate([yaw, pw[..., 2], np.repeat(st[:, 2:3], T, 1)])
    valid = np.concatenate([act_mask, act.ped_valid, np.ones((n_st, T), bool)])
    lengths = np.concatenate([act.length[keep], np.full(n_ped, 0.6), st[:, 3]])
    widths = np.concatenate([act.width[keep], np.full(n_ped, 0.6), st[:, 4]])
    types = np.concatenate(
        [act.types[keep], np.full(n_ped, AgentType.PEDESTRIAN, np.int8), act.static_types]
    ).astype(np.int8)
    vx, vy = finite_difference(x, valid), finite_difference(y, valid)
    f32 = lambda a: np.where(valid, a, 0).astype(np.float32)  # noqa: E731
    A = x.shape[0]
    agents = Agents(
        x=f32(x),
        y=f32(y),
        yaw=f32(wrap_angle(yaw_all)),
        vx=f32(vx),
        vy=f32(vy),
        length=f32(np.broadcast_to(lengths[:, None], (A, T))),
        width=f32(np.broadcast_to(widths[:, None], (A, T))),
        valid=valid,
        types=types,
        ids=np.array([f"agent-{k}" for k in range(A)], str),
        ego=0,
    )
    map_data, element_of_lane = _map_elements(lay, cfg)
    driven = unique_consecutive(lane[0])
    planned = [int(p) - o for p in sim.path[sl][0] if p >= 0]
    final = int(sim.lane[sl][0, -1] - o)
    rest = planned[planned.index(final) + 1 :] if final in planned else []
    route_lanes = np.array([element_of_lane[int(l)] for l in [*driven.tolist(), *rest]], np.int32)
    route_lanes = unique_consecutive(route_lanes)
    if lay.signalised:
        conns = sorted(lay.conn_from)
        tl = TrafficLights(
            lanes=np.array([element_of_lane[c] for c in conns], np.int32),
            states=lay.light[:, [lay.arm[c] for c in conns]].astype(np.int8),
        )
    else:
        tl = no_traffic_lights(T)
    return Scenario(
        timestamps=(np.arange(T) * DT).astype(np.float32),
        agents=agents,
        map=map_data,
        route=Route(lanes=route_lanes, roadblocks=route_roadblocks(map_data, route_lanes)),
        traffic_lights=tl,
        metadata=Metadata(
            source="synthetic",
            scenario_id=sid,
            log_id=sid,
            location=["straight", "curve", "t-junction", "four-way"][_layout_kind(lay)],
            source_file=f"<synthetic {sid}>",
            origin_xy=(0.0, 0.0),
        ),
    )


def _layout_kind(lay: _Layout) -> int:
    if lay.K == 2:
        return 0 if lay.r_junction < 5.0 else 1
    return lay.K - 1


def _map_elements(lay: _Layout, cfg: SyntheticConfig):
    w, L, r_j = cfg.lane_width, cfg.arm_length, lay.r_junction
    elements, left_b, right_b, parent, succ, speed = [], {}, {}, {}, {}, {}
    element_of_lane = {}
    for lane, pts in enumerate(lay.lanes):
        t = MapType.LANE_CONNECTOR if lay.kind[lane] == CONNECTOR else MapType.LANE
        element_of_lane[lane] = len(elements)
        speed[len(elements)] = lay.speed_limit
        # Arm lanes are straight: their two end points describe them exactly.
        elements.append((t, f"lane-{lane}", pts if t == MapType.LANE_CONNECTOR else pts[[0, -1]]))
    for lane, pts in enumerate(lay.lanes):
        if lay.kind[lane] == CONNECTOR:
            continue
        m = element_of_lane[lane]
        ends = pts[[0, -1]]
        d = (ends[1] - ends[0]) / lay.lane_len[lane]
        normal = np.array([-d[1], d[0]]) * (w / 2)
        left_b[m] = len(elements)
        elements.append((MapType.BOUNDARIES, f"lane-{lane}:left", ends + normal))
        right_b[m] = len(elements)
        elements.append((MapType.BOUNDARIES, f"lane-{lane}:right", ends - normal))
    for (lin, _), c in lay.conn_table.items():
        succ.setdefault(element_of_lane[lin], []).append(element_of_lane[c])
        succ[element_of_lane[c]] = [element_of_lane[lay.conn_to[c]]]

    drivable = []
    for a in range(lay.K):
        w_in, w_out = lay.n_in[a] * w, lay.n_out[a] * w
        for kind, lat0, lat1 in ((INBOUND, 0.0, w_in), (OUTBOUND, -w_out, 0.0)):
            ring = _arm_frame(
                lay, a, np.array([r_j, r_j + L, r_j + L, r_j]), np.array([lat0, lat0, lat1, lat1])
            )
            rb = len(elements)
            elements.append((MapType.ROADBLOCK, f"roadblock-{a}-{kind}", ring))
            drivable.append(ring)
            n_side = lay.n_in[a] if kind == INBOUND else lay.n_out[a]
            for i in range(n_side):
                parent[element_of_lane[lay.lane_of[(kind, a, i)]]] = rb
        if lay.has_crosswalks:
            cw = _arm_frame(
                lay,
                a,
                np.array([r_j + 1, r_j + 5, r_j + 5, r_j + 1]),
                np.array([-w_out - 1, -w_out - 1, w_in + 1, w_in + 1]),
            )
            elements.append((MapType.CROSSWALK, f"crosswalk-{a}", cw))
            stop = _arm_frame(
                lay,
                a,
                np.array([r_j + 6.5, r_j + 7.0, r_j + 7.0, r_j + 6.5]),
                np.array([0.0, 0.0, w_in, w_in]),
            )
            elements.append((MapType.STOP_LINE, f"stop-{a}", stop))
        for side, (l0, l1) in (
            ("left", (w_in + 1.5, w_in + 4.0)),
            ("right", (-w_out - 4.0, -w_out - 1.5)),
        ):
            r0 = r_j + (5.0 if lay.has_crosswalks else 0.0)
            ww = _arm_frame(
                lay, a, np.array([r0, r_j + L, r_j + L, r0]), np.array([l0, l0, l1, l1])
            )
            elements.append((MapType.WALKWAYS, f"walkway-{a}-{side}", ww))
    groups: dict[tuple[int, int], list[int]] = {}
    for c, lin in lay.conn_from.items():
        groups.setdefault((lay.arm[lin], lay.arm[lay.conn_to[c]]), []).append(c)
    for (a, bb), conns in sorted(groups.items()):
        n = max(len(lay.lanes[c]) for c in conns)
        mid = np.mean([resample_polyline(lay.lanes[c], n) for c in conns], axis=0)
        ring = buffer_polyline(mid, len(conns) * w / 2)
        rb = len(elements)
        elements.append((MapType.ROADBLOCK_CONNECTOR, f"roadblock-connector-{a}-{bb}", ring))
        drivable.append(ring)
        for c in conns:
            parent[element_of_lane[c]] = rb
    if lay.K > 2:
        corners = []
        for a in range(lay.K):
            corners.append(
                _arm_frame(
                    lay, a, np.array([r_j, r_j]), np.array([-lay.n_out[a] * w, lay.n_in[a] * w])
                )
            )
        corners = np.concatenate(corners)
        order = np.argsort(np.arctan2(corners[:, 1], corners[:, 0]))
        elements.append((MapType.INTERSECTION, "intersection", corners[order]))
        drivable.append(corners[order])
    if lay.carpark is not None:
        elements.append((MapType.CARPARK_AREA, "carpark", lay.carpark))
    for k, ring in enumerate(drivable):
        elements.append((MapType.DRIVABLE_AREA, f"drivable-{k}", ring))
    return (
        build_map(
            elements,
            speed_limit=speed,
            left_boundary=left_b,
            right_boundary=right_b,
            parent=parent,
            successors=succ,
            drivable_rule=DrivableRule.UNION,
        ),
        element_of_lane,
    )


if __name__ == "__main__":
    main()
