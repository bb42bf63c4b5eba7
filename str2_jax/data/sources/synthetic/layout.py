"""The geometry of one scenario: K arms of straight multi-lane road around a junction, the
connector lanes through it, which connectors conflict, and the signal schedule."""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial import cKDTree

from str2_jax.data.geometry import polyline_length, resample_polyline
from str2_jax.data.scenario import DT, TrafficLight
from str2_jax.data.sources.synthetic.config import (
    CONNECTOR,
    INBOUND,
    LEFT,
    NO_LIGHT,
    OUTBOUND,
    RIGHT,
    STRAIGHT,
    SyntheticConfig,
)


@dataclasses.dataclass
class Layout:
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


def hermite(p0, d0, p1, d1, num):
    """`num` points of the cubic Hermite curve from p0 (unit direction d0) to p1 (d1). Its tangents'
    length is the chord / cos^2(theta / 4), theta the turn between d0 and d1: that of a circular
    arc, so a symmetric turn is close to one (the chord alone makes the bend's middle sharper)."""
    t = np.linspace(0.0, 1.0, num)[:, None]
    theta = np.arccos(np.clip(np.dot(d0, d1), -1.0, 1.0))
    scale = np.linalg.norm(p1 - p0) / np.cos(theta / 4) ** 2
    h00, h10 = 2 * t**3 - 3 * t**2 + 1, t**3 - 2 * t**2 + t
    h01, h11 = -2 * t**3 + 3 * t**2, t**3 - t**2
    return h00 * p0 + h10 * scale * d0 + h01 * p1 + h11 * scale * d1


def straight(p0: np.ndarray, p1: np.ndarray, spacing: float) -> np.ndarray:
    """Points [n, 2] evenly spaced (at most `spacing` m apart) from p0 to p1."""
    d = p1 - p0
    n = max(2, int(np.ceil(np.sqrt(d @ d) / spacing)) + 1)
    return p0 + np.linspace(0.0, 1.0, n)[:, None] * d


def left_normal(u):
    return np.array([-u[1], u[0]])


def build_layout(rng: np.random.Generator, cfg: SyntheticConfig) -> Layout:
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
        r_j = float(max(n_in.max(), n_out.max()) * w + 9.0)

    lanes, kind, arm, lane_of = [], [], [], {}
    for a in range(K):
        n = left_normal(u[a])
        for i in range(n_in[a]):  # toward the junction, on the +n side
            off = (i + 0.5) * w
            lane_of[(INBOUND, a, i)] = len(lanes)
            lanes.append(straight(u[a] * (r_j + L) + n * off, u[a] * r_j + n * off, 2.0))
            kind.append(INBOUND), arm.append(a)
        for i in range(n_out[a]):  # away from it, on the -n side
            off = (i + 0.5) * w
            lane_of[(OUTBOUND, a, i)] = len(lanes)
            lanes.append(straight(u[a] * r_j - n * off, u[a] * (r_j + L) - n * off, 2.0))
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
                lanes.append(resample_polyline(hermite(p0, d0, p1, d1, num), spacing=1.0))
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
                lanes.append(resample_polyline(hermite(p0, -u[a], p1, u[b], 12), spacing=1.0))
                kind.append(CONNECTOR), arm.append(a)
                conn_table[(lin, b)] = c
                conn_from[c], conn_to[c], conn_turn[c] = lin, lout, STRAIGHT

    conflicts = conflicts_of(lanes, conn_from, arm) if K > 2 else np.zeros((0, 2), np.int64)
    signalised = K > 2 and rng.random() < cfg.signalised_probability
    light = np.full((T, K), NO_LIGHT, np.int8)
    if signalised:
        light = light_schedule(rng, cfg, K)
    return Layout(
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


def conflicts_of(lanes, conn_from, arm) -> np.ndarray:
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


def light_schedule(rng, cfg: SyntheticConfig, K: int) -> np.ndarray:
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


def arm_frame(lay: Layout, a: int, radial: np.ndarray, lateral: np.ndarray) -> np.ndarray:
    """Points [..., 2] at `radial` m out along arm a and `lateral` m to its left normal."""
    u, n = lay.arms_u[a], left_normal(lay.arms_u[a])
    return radial[..., None] * u + lateral[..., None] * n
