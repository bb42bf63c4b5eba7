"""The batched traffic simulation: every scenario of a batch in one set of flat arrays (lane ids
made unique across the batch, so scenarios never interact), stepped at 0.1 s.

Each step runs the phases in order, each a function over the static `World` and the agents'
`Traffic` state (which the phases update in place):

    appear        agents enter at their time once their lane's start is clear
    leaders       the agent ahead on the same lane, else the first on the lanes after it
    stop_points   red / yellow lights, conflicts inside the junction, all-way stops in arrival
                  order, permissive lefts, crosswalks, the route's end, a wrong lane
    bend_speeds   the desired speed, lowered ahead of and in a bend to the speed that keeps
                  `curve_lateral_accel`
    idm           Intelligent Driver Model acceleration toward that speed, the leader and the
                  stop point
    lane_changes  mandatory (toward a lane allowing the exit) or discretionary (past a slow
                  leader), checked every 0.5 s with a gap check, blended over a distance
    exits         agents leave at the end of their path (the ego is held before it)

Positions are along each agent's path of up to 3 lanes (inbound, connector, outbound); `starts`
[N, 4] are the path coordinates where each lane begins and where the path ends.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from str2_jax.data.geometry import max_curvature
from str2_jax.data.scenario import DT, AgentType, TrafficLight
from str2_jax.data.sources.synthetic.actors import Actors
from str2_jax.data.sources.synthetic.config import INBOUND, LEFT, NO_LIGHT, SyntheticConfig
from str2_jax.data.sources.synthetic.layout import Layout


@dataclasses.dataclass
class World:
    """The static tables of a batch, by global lane (G lanes) and global arm."""

    lane_len: np.ndarray  # [G] m
    bend_speed: np.ndarray  # [G] m/s that keep `curve_lateral_accel` in the lane's sharpest bend
    lane_kind: np.ndarray  # [G] INBOUND / CONNECTOR / OUTBOUND
    lane_arm: np.ndarray  # [G] global arm
    conn_of: np.ndarray  # [G, K_max] connector from an inbound lane to an exit arm (-1: none)
    conn_to: np.ndarray  # [G] outbound lane of a connector
    conn_turn: np.ndarray  # [G] STRAIGHT / LEFT / RIGHT of a connector
    conn_from: np.ndarray  # [G] inbound lane of a connector
    exit_dir: np.ndarray  # [G, K_max] inbound lane, exit arm: 0 ok, -1 go left, +1 go right
    left_nb: np.ndarray  # [G] the lane to the left (-1: none)
    right_nb: np.ndarray  # [G]
    pairs: np.ndarray  # [C, 2] conflicting connectors
    light: np.ndarray  # [T, arms] TrafficLight per inbound arm, or NO_LIGHT
    signalised_arm: np.ndarray  # [arms]
    ped_in: np.ndarray  # [T, arms] a pedestrian on the inbound half of the arm's crosswalk
    ped_out: np.ndarray  # [T, arms] ... on its outbound half
    lane_offset: np.ndarray  # [B + 1] first global lane of each scenario
    agent_offset: np.ndarray  # [B + 1] first agent of each scenario

    @property
    def G(self) -> int:
        return len(self.lane_len)


@dataclasses.dataclass
class Traffic:
    """The lane-following agents of a batch ([N] each unless noted). The first block is fixed,
    the route block changes with lane changes, the last block is the dynamic state."""

    t_enter: np.ndarray  # step at which the agent may appear
    v0: np.ndarray  # desired speed, m/s
    headway: np.ndarray  # s
    a_max: np.ndarray  # m/s^2
    b_comf: np.ndarray  # m/s^2
    half: np.ndarray  # half length, m
    is_bike: np.ndarray
    is_ego: np.ndarray
    out_arm: np.ndarray  # local exit arm (-1: already leaving)
    dice: np.ndarray  # [N, T // 5 + 1] uniforms for discretionary lane changes
    # the route at the start (a lane change keeps the same junction movement)
    has_junction: np.ndarray
    arm_in: np.ndarray  # global inbound arm (-1: none)
    arm_out: np.ndarray  # global outbound arm (-1: none)
    junction_arm: np.ndarray  # the path crosses a junction of 3 or 4 arms
    signal: np.ndarray  # ... a signalised one
    all_way: np.ndarray  # ... an all-way stop
    # the route (changes with lane changes)
    path: np.ndarray  # [N, 3] global lanes (-1 padded)
    starts: np.ndarray  # [N, 4] path coordinates of the lanes' starts and of the path's end
    stop_s: np.ndarray  # stop line (path coordinate; inf: none)
    cw_in: np.ndarray  # inbound crosswalk start
    cw_out: np.ndarray  # outbound crosswalk start
    # dynamic state
    s: np.ndarray  # m along the path
    v: np.ndarray  # m/s
    active: np.ndarray
    done: np.ndarray
    stopped_at: np.ndarray  # when it stopped at an all-way stop (arrival order; inf: not yet)
    lateral: np.ndarray  # m, lane-change offset to the lane's left
    lateral_slope: np.ndarray  # d lateral / d s of the lane change (0: none)
    lc_len: np.ndarray  # m of travel the current lane change takes
    lc_left: np.ndarray  # m of it left (<= 0: none in progress)
    lc_cool: np.ndarray  # steps before the next lane change may start
    lc_from: np.ndarray  # lateral offset at the change's start, m
    lc_prev: np.ndarray  # lane left by the current lane change
    lc_k: np.ndarray  # path position of that change

    @property
    def N(self) -> int:
        return len(self.s)


@dataclasses.dataclass
class Sim:
    """What a batch recorded, per agent and step."""

    lane: np.ndarray  # [N, T] global lane (-1 inactive)
    s_local: np.ndarray  # [N, T] m along that lane
    lateral: np.ndarray  # [N, T] m, lane-change offset to the lane's left
    lateral_slope: np.ndarray  # [N, T] d lateral / d s (the heading of a lane change, as a slope)
    active: np.ndarray  # [N, T]
    agent_slice: list  # per scenario: slice into N
    path: np.ndarray  # [N, 3] global lanes of each agent's final path (after lane changes)
    lane_offset: np.ndarray  # per scenario: first global lane


# ---------------------------------------------------------------------- set-up
def build_world(layouts: list[Layout], actors: list[Actors], cfg: SyntheticConfig) -> World:
    """The global lane, connector, neighbour, conflict, light and crosswalk tables of a batch."""
    T = cfg.num_steps
    lane_offset = np.cumsum([0] + [len(l.lanes) for l in layouts])
    lane_len = np.concatenate([l.lane_len for l in layouts])
    G = len(lane_len)
    arm_offset = np.cumsum([0] + [l.K for l in layouts])
    Kmax = max(l.K for l in layouts)
    conn_of = np.full((G, Kmax), -1, np.int64)
    conn_to = np.full(G, -1, np.int64)
    conn_turn = np.full(G, -1, np.int64)
    conn_from = np.full(G, -1, np.int64)
    exit_dir = np.zeros((G, Kmax), np.int64)
    left_nb = np.full(G, -1, np.int64)
    right_nb = np.full(G, -1, np.int64)
    for b, l in enumerate(layouts):
        o = lane_offset[b]
        for (lin, arm_b), c in l.conn_table.items():
            conn_of[lin + o, arm_b] = c + o
        for c, lout in l.conn_to.items():
            conn_to[c + o], conn_turn[c + o] = lout + o, l.conn_turn[c]
            conn_from[c + o] = l.conn_from[c] + o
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
    light = np.concatenate([l.light for l in layouts], axis=1)  # [T, arms]
    ped_in = np.zeros((T, arm_offset[-1]), bool)
    ped_out = np.zeros((T, arm_offset[-1]), bool)
    for b, a in enumerate(actors):
        for p in np.flatnonzero(a.ped_arm >= 0):
            g = a.ped_arm[p] + arm_offset[b]
            ped_in[:, g] |= a.ped_cross[p, :, 0]
            ped_out[:, g] |= a.ped_cross[p, :, 1]
    bend_speed = np.array(
        [
            np.sqrt(cfg.curve_lateral_accel / max(max_curvature(points), 1e-9))
            for l in layouts
            for points in l.lanes
        ]
    )
    return World(
        lane_len=lane_len,
        bend_speed=bend_speed,
        lane_kind=np.concatenate([l.kind for l in layouts]),
        lane_arm=np.concatenate([np.asarray(l.arm) + arm_offset[b] for b, l in enumerate(layouts)]),
        conn_of=conn_of,
        conn_to=conn_to,
        conn_turn=conn_turn,
        conn_from=conn_from,
        exit_dir=exit_dir,
        left_nb=left_nb,
        right_nb=right_nb,
        pairs=np.concatenate([l.conflicts + lane_offset[b] for b, l in enumerate(layouts)]),
        light=light,
        signalised_arm=light[0] != NO_LIGHT,
        ped_in=ped_in,
        ped_out=ped_out,
        lane_offset=lane_offset,
        agent_offset=np.cumsum([0, *[len(a.s) for a in actors]]),
    )


def starts_of(path: np.ndarray, lane_len: np.ndarray) -> np.ndarray:
    """Path coordinates [n, 4] of the starts of a path's 3 lanes and of its end, for paths [n, 3]."""
    pl = np.where(path >= 0, lane_len[np.maximum(path, 0)], np.inf)
    st = np.zeros((len(path), 4))
    st[:, 1] = pl[:, 0]
    st[:, 2] = pl[:, 0] + pl[:, 1]
    st[:, 3] = pl[:, 0] + pl[:, 1] + pl[:, 2]
    st[:, 3] = np.where(path[:, 1] < 0, pl[:, 0], st[:, 3])
    return st


def build_traffic(world: World, layouts: list[Layout], actors: list[Actors]) -> Traffic:
    """The batch's agents in one flat set of arrays, at rest before step 0."""
    sizes = [len(a.s) for a in actors]
    lane_offset = world.lane_offset
    cat = lambda name: np.concatenate([getattr(a, name) for a in actors])  # noqa: E731
    path = np.concatenate(
        [np.where(a.path >= 0, a.path + lane_offset[b], -1) for b, a in enumerate(actors)]
    )
    N = len(path)
    scen = np.repeat(np.arange(len(actors)), sizes)
    is_ego = np.zeros(N, bool)
    is_ego[world.agent_offset[:-1]] = True
    starts = starts_of(path, world.lane_len)
    has_junction = (path[:, 1] >= 0) & (world.lane_kind[np.maximum(path[:, 0], 0)] == INBOUND)
    arm_in = np.where(has_junction, world.lane_arm[np.maximum(path[:, 0], 0)], -1)
    arm_out = np.where(has_junction, world.lane_arm[np.maximum(path[:, 2], 0)], -1)
    junction_arm = has_junction & (np.array([l.K for l in layouts])[scen] > 2)
    signal = junction_arm & world.signalised_arm[np.maximum(arm_in, 0)]
    return Traffic(
        t_enter=cat("t_enter"),
        v0=cat("v0"),
        headway=cat("headway"),
        a_max=cat("a_max"),
        b_comf=cat("b_comf"),
        half=cat("length") / 2,
        is_bike=cat("types") == AgentType.BICYCLE,
        is_ego=is_ego,
        out_arm=cat("out_arm"),
        dice=np.concatenate([a.dice for a in actors]),
        has_junction=has_junction,
        arm_in=arm_in,
        arm_out=arm_out,
        junction_arm=junction_arm,
        signal=signal,
        all_way=junction_arm & ~signal,
        path=path,
        starts=starts,
        stop_s=np.where(junction_arm, starts[:, 1] - 7.0, np.inf),
        cw_in=starts[:, 1] - 5.0,
        cw_out=starts[:, 2] + 1.0,
        s=cat("s").astype(np.float64),
        v=cat("v").astype(np.float64),
        active=np.zeros(N, bool),
        **idle_state(N),
    )


def idle_state(N: int) -> dict[str, np.ndarray]:
    """The Traffic fields of N vehicles that have not yet stopped, finished or changed lanes."""
    return {
        "done": np.zeros(N, bool),
        "stopped_at": np.full(N, np.inf),
        "lateral": np.zeros(N),
        "lateral_slope": np.zeros(N),
        "lc_len": np.zeros(N),
        "lc_left": np.zeros(N),
        "lc_cool": np.zeros(N),
        "lc_from": np.zeros(N),
        "lc_prev": np.full(N, -1),
        "lc_k": np.full(N, -1),
    }


# ---------------------------------------------------------------------- the phases
def lane_position(tr: Traffic) -> np.ndarray:
    """The path position [N] (0 inbound, 1 connector, 2 outbound) each agent's s is in."""
    return (tr.s >= tr.starts[:, 1]).astype(np.int64) + (tr.s >= tr.starts[:, 2])


def current_lane(tr: Traffic, k: np.ndarray) -> np.ndarray:
    """The global lane [N] of each active agent at path position k (-1: inactive)."""
    return np.where(tr.active, tr.path[np.arange(tr.N), np.minimum(k, 2)], -1)


def appear(world: World, tr: Traffic, t: int, cur: np.ndarray, s_loc: np.ndarray) -> None:
    """Agents due at step t enter once the start of their first lane is clear (10 m beyond
    their box), one per lane per step, so that the next sees the one before it."""
    G, half = world.G, tr.half
    lane_min = np.full(G + 1, np.inf)
    np.minimum.at(lane_min, np.where(cur >= 0, cur, G), np.where(cur >= 0, s_loc - half, np.inf))
    appear = (
        ~tr.active & ~tr.done & (tr.t_enter <= t) & (lane_min[tr.path[:, 0]] > tr.s + half + 10.0)
    )
    cand = np.flatnonzero(appear)
    if t > 0 and cand.size > 1:
        _, first_per_lane = np.unique(tr.path[cand, 0], return_index=True)
        appear[:] = False
        appear[cand[first_per_lane]] = True
    tr.active |= appear


def leaders(
    world: World, tr: Traffic, k: np.ndarray, cur: np.ndarray, s_loc: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(leader [N] (-1: none), bumper-to-bumper gap [N] m (inf: none), leader speed [N] m/s).

    Agents are sorted by (lane, s); the leader is the next in the lane, else the first agent on
    the next lanes of the path. A vehicle in a lane change also stays on its old lane (a ghost)
    until the blend ends, so that followers there keep seeing it."""
    N, G, half, path = tr.N, world.G, tr.half, tr.path
    idx = np.arange(N)
    a_idx = np.flatnonzero(tr.active)
    g_idx = np.flatnonzero(tr.active & (tr.lc_left > 0) & (k == tr.lc_k))
    ent_agent = np.r_[a_idx, g_idx]
    ent_lane = np.r_[cur[a_idx], tr.lc_prev[g_idx]]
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
    ahead = world.lane_len[np.maximum(cur, 0)] - s_loc
    for step in (1, 2):
        kk = np.minimum(k + step, 2)
        lane_next = np.where(k + step <= 2, path[idx, kk], -1)
        cand = np.where(lane_next >= 0, first[np.maximum(lane_next, 0)], -1)
        use = (lead < 0) & (cand >= 0) & tr.active
        cg = ahead + s_loc[np.maximum(cand, 0)] - half - half[np.maximum(cand, 0)]
        gap = np.where(use, cg, gap)
        lead = np.where(use, cand, lead)
        ahead = ahead + np.where(lane_next >= 0, world.lane_len[np.maximum(lane_next, 0)], np.inf)
    return lead, gap, np.where(lead >= 0, tr.v[np.maximum(lead, 0)], 0.0)


def stop_points(world: World, tr: Traffic, t: int, k: np.ndarray) -> np.ndarray:
    """The path coordinate [N] each agent must stop its front at this step (inf: none): the stop
    line for red (and for yellow when it can stop), while a conflicting vehicle is inside the
    junction, at an all-way stop until its turn (arrival order; updates `stopped_at`), for a
    permissive left with oncoming traffic; before a crosswalk in use; 2 m before the ego's route
    end; 15 m before the junction for an agent still in a lane that does not lead to its exit."""
    N, G, pairs = tr.N, world.G, world.pairs
    idx = np.arange(N)
    s, v, path, starts, stop_s = tr.s, tr.v, tr.path, tr.starts, tr.stop_s
    signal, all_way, junction_arm, has_junction = (
        tr.signal, tr.all_way, tr.junction_arm, tr.has_junction
    )  # fmt: skip
    front = s + tr.half
    obstacle = np.full(N, np.inf)
    before_line = front < stop_s + 0.5
    conn = np.where(has_junction, path[:, 1], -1)
    state = np.where(signal, world.light[t, np.maximum(tr.arm_in, 0)], NO_LIGHT)
    dist_line = stop_s - front
    red = (
        signal
        & before_line
        & (
            (state == TrafficLight.RED)
            | ((state == TrafficLight.YELLOW) & (dist_line > v * v / 8.0))
        )
    )
    in_junction = tr.active & has_junction & (front > stop_s) & (s - tr.half < starts[:, 2] + 5.0)
    occupied = np.bincount(np.where(in_junction, conn, G), minlength=G + 1)[:G]
    blocked = np.zeros(G)
    if len(pairs):
        blocked = np.bincount(pairs[:, 0], weights=occupied[pairs[:, 1]], minlength=G)
    near_line = before_line & (dist_line < 40.0) & tr.active
    conflict_inside = near_line & junction_arm & (blocked[np.maximum(conn, 0)] > 0)
    # all-way stop: stop first, then go in arrival order among conflicting connectors
    arrived = all_way & tr.active & (dist_line < 3.0) & (v < 0.3) & before_line
    stopped_at = np.where(arrived & ~np.isfinite(tr.stopped_at), t + idx / (N + 1.0), tr.stopped_at)
    tr.stopped_at = stopped_at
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
        & tr.active
        & (state == TrafficLight.GREEN)
        & (dist_line < 3.0 * v + 8.0)
        & (world.conn_turn[np.maximum(conn, 0)] != LEFT)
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
        & (world.conn_turn[np.maximum(conn, 0)] == LEFT)
        & (oncoming[np.maximum(conn, 0)] > 0)
    )
    obstacle = np.where(
        red | conflict_inside | must_stop | left_wait, np.minimum(obstacle, stop_s), obstacle
    )
    ped_in_now = junction_arm & world.ped_in[t, np.maximum(tr.arm_in, 0)] & (front < tr.cw_in + 0.5)
    obstacle = np.where(ped_in_now, np.minimum(obstacle, tr.cw_in - 1.0), obstacle)
    ped_out_now = (
        junction_arm
        & world.ped_out[t, np.maximum(tr.arm_out, 0)]
        & (front < tr.cw_out + 0.5)
        & (front > tr.cw_in - 12.0)
    )
    obstacle = np.where(ped_out_now, np.minimum(obstacle, tr.cw_out - 1.0), obstacle)
    obstacle = np.where(tr.is_ego, np.minimum(obstacle, starts[:, 3] - 2.0), obstacle)
    # still on the first lane of the path, and it is not where the path's connector starts
    wrong_lane = (
        has_junction & (k == 0) & (world.conn_from[np.maximum(path[:, 1], 0)] != path[:, 0])
    )
    return np.where(wrong_lane, np.minimum(obstacle, starts[:, 1] - 15.0), obstacle)


def idm_interaction(v, headway, a_max, b_comf, gap, dv):
    """IDM's braking term (s*/gap)^2, with a 2 m jam distance; gap in m, dv = v - v_leader in m/s."""
    s_star = 2.0 + np.maximum(0.0, v * headway + v * dv / (2.0 * np.sqrt(a_max * b_comf)))
    return (s_star / np.maximum(gap, 0.1)) ** 2


def bend_speeds(world: World, tr: Traffic, k: np.ndarray, cfg: SyntheticConfig) -> np.ndarray:
    """The desired speed [N] m/s: v0, or less in a bend and before one. On the connector it is the
    connector's bend speed; on the inbound lane the speed from which `curve_decel` brakes to it by
    the connector's start (the arms are straight)."""
    path, starts = tr.path, tr.starts
    conn = np.maximum(path[:, 1], 0)
    v_conn = np.where(path[:, 1] >= 0, world.bend_speed[conn], np.inf)
    to_go = np.maximum(starts[:, 1] - (tr.s + tr.half), 0.0)
    ahead = np.sqrt(v_conn**2 + 2.0 * cfg.curve_decel * to_go)
    return np.minimum(tr.v0, np.select([k == 0, k == 1], [ahead, v_conn], np.inf))


def idm(
    tr: Traffic,
    gap: np.ndarray,
    v_lead: np.ndarray,
    obstacle: np.ndarray,
    v_target: np.ndarray | None = None,
) -> None:
    """One IDM step of every active agent: free-road term toward v_target (default v0), braking
    for the leader and for the stop point (a standing obstacle), acceleration clipped to
    [-9, a_max] m/s^2."""
    v, front = tr.v, tr.s + tr.half
    free = 1.0 - (v / (tr.v0 if v_target is None else v_target)) ** 4
    push = np.maximum(
        idm_interaction(v, tr.headway, tr.a_max, tr.b_comf, gap, v - v_lead),
        idm_interaction(v, tr.headway, tr.a_max, tr.b_comf, obstacle - front, v),
    )
    acc = np.clip(tr.a_max * (free - push), -9.0, tr.a_max)
    v_new = np.maximum(0.0, v + acc * DT)
    tr.s = np.where(tr.active, tr.s + 0.5 * (v + v_new) * DT, tr.s)
    tr.v = np.where(tr.active, v_new, v)


def lane_changes(
    world: World,
    tr: Traffic,
    t: int,
    cfg: SyntheticConfig,
    gap: np.ndarray,
    v_lead: np.ndarray,
    cur: np.ndarray,
    s_loc: np.ndarray,
    moved: np.ndarray,
) -> None:
    """Every 0.5 s: a mandatory change (one lane toward those allowing the route's exit) or a
    discretionary one (past a slow leader, to a neighbour keeping the exit), each when the target
    lane has a gap; the path is rerouted and the change blended over a distance of travel,
    `lane_change_s` x the speed (at least `lane_change_min_m`), so that a car in a queue does not
    slide sideways. `cur` and `s_loc` are this step's positions before the move (the gap check's
    view of the others), `moved` [N] the m each agent travelled in it."""
    idx = np.arange(tr.N)
    lc_steps = cfg.lane_change_s / DT
    path, starts, v = tr.path, tr.starts, tr.v
    tr.lc_cool -= 1
    tr.lc_left -= moved
    k = lane_position(tr)
    if t % 5 == 0:
        on_arm = (k == 0) | (k == 2)
        lane_here = path[idx, np.minimum(k, 2)]
        s_here = tr.s - starts[idx, np.minimum(k, 2)]
        lc_len = np.maximum(cfg.lane_change_s * v, cfg.lane_change_min_m)
        room = world.lane_len[lane_here] - s_here > np.where(k == 0, 20.0 + lc_len, 40.0)
        can = (
            tr.active
            & ~tr.is_bike
            & on_arm
            & (tr.lc_cool <= 0)
            & (tr.lc_left <= 0)
            & (s_here > 10.0)
        )
        need = np.where(
            (k == 0) & tr.has_junction, world.exit_dir[lane_here, np.maximum(tr.out_arm, 0)], 0
        )
        wrong = need != 0
        slow = (
            room
            & (gap < 35.0)
            & (v_lead < 0.8 * tr.v0)
            & (tr.dice[:, t // 5] < cfg.discretionary_lane_change)
        )
        for i in np.flatnonzero(can & (wrong | slow)):
            li = lane_here[i]
            if wrong[i]:  # mandatory: one lane toward those allowing the route's exit
                options = (
                    [(world.left_nb[li], 1.0)] if need[i] < 0 else [(world.right_nb[li], -1.0)]
                )
            else:  # discretionary: a neighbour that keeps the route's exit
                options = [
                    (nb, sign)
                    for nb, sign in ((world.left_nb[li], 1.0), (world.right_nb[li], -1.0))
                    if nb >= 0
                    and not (
                        k[i] == 0 and tr.has_junction[i] and world.conn_of[nb, tr.out_arm[i]] < 0
                    )
                ]
            for nb, sign in options:
                others = np.flatnonzero(tr.active & (cur == nb))
                if others.size:
                    d = s_loc[others] - s_here[i]
                    if np.any((d > -(8.0 + v[i] * 0.8)) & (d < 10.0 + v[i] * 1.0)):
                        continue
                tr.lc_prev[i], tr.lc_k[i] = path[i, k[i]], k[i]
                path[i, k[i]] = nb
                if k[i] == 0 and tr.has_junction[i] and world.conn_of[nb, tr.out_arm[i]] >= 0:
                    c = world.conn_of[nb, tr.out_arm[i]]
                    path[i, 1], path[i, 2] = c, world.conn_to[c]
                starts[i] = starts_of(path[i : i + 1], world.lane_len)[0]
                tr.stop_s[i] = starts[i, 1] - 7.0 if tr.junction_arm[i] else np.inf
                tr.cw_in[i], tr.cw_out[i] = starts[i, 1] - 5.0, starts[i, 2] + 1.0
                tr.lc_from[i] = -sign * cfg.lane_width
                tr.lc_len[i] = tr.lc_left[i] = lc_len[i]
                tr.lc_cool[i] = lc_steps + 30
                break
    # smoothstep in the fraction of the distance left: lateral = lc_from * b^2 (3 - 2 b)
    b = np.clip(tr.lc_left / np.maximum(tr.lc_len, 1e-9), 0.0, 1.0)
    tr.lateral = tr.lc_from * (b * b * (3 - 2 * b))
    tr.lateral_slope = -tr.lc_from * 6.0 * b * (1.0 - b) / np.maximum(tr.lc_len, 1e-9)


def exits(tr: Traffic) -> None:
    """Agents past the end of their path leave the map for good; the ego is held before it."""
    leaving = tr.active & ~tr.is_ego & (tr.s > tr.starts[:, 3] - 0.5)
    tr.active &= ~leaving
    tr.done |= leaving


# ---------------------------------------------------------------------- the loop
def simulate(layouts: list[Layout], actors: list[Actors], cfg: SyntheticConfig) -> Sim:
    """Steps a batch through `cfg.num_steps` steps and records every agent's lane and position."""
    T = cfg.num_steps
    world = build_world(layouts, actors, cfg)
    tr = build_traffic(world, layouts, actors)
    # nobody starts faster than the bend ahead allows (a start inside a bend would brake at -9)
    tr.v = np.minimum(tr.v, bend_speeds(world, tr, lane_position(tr), cfg))
    N = tr.N
    idx = np.arange(N)
    rec_lane = np.full((N, T), -1, np.int64)
    rec_s = np.zeros((N, T))
    rec_lat = np.zeros((N, T))
    rec_slope = np.zeros((N, T))
    rec_active = np.zeros((N, T), bool)
    for t in range(T):
        k = lane_position(tr)
        s_loc = tr.s - tr.starts[idx, np.minimum(k, 2)]
        appear(world, tr, t, current_lane(tr, k), s_loc)
        cur = current_lane(tr, k)
        if not tr.active.any():
            continue
        _, gap, v_lead = leaders(world, tr, k, cur, s_loc)
        obstacle = stop_points(world, tr, t, k)
        s_before = tr.s.copy()
        idm(tr, gap, v_lead, obstacle, bend_speeds(world, tr, k, cfg))
        lane_changes(world, tr, t, cfg, gap, v_lead, cur, s_loc, tr.s - s_before)
        exits(tr)
        k = np.minimum(lane_position(tr), 2)
        rec_lane[:, t] = np.where(tr.active, tr.path[idx, k], -1)
        rec_s[:, t] = tr.s - tr.starts[idx, k]
        rec_lat[:, t] = tr.lateral
        rec_slope[:, t] = tr.lateral_slope
        rec_active[:, t] = tr.active
    offsets = world.agent_offset
    slices = [slice(offsets[b], offsets[b + 1]) for b in range(len(actors))]
    return Sim(rec_lane, rec_s, rec_lat, rec_slope, rec_active, slices, tr.path, world.lane_offset)
