"""nuPlan's closed-loop score over a simulated history, in JAX (one scene; vmap over a batch).

CLS = no_at_fault_collisions x drivable_area x driving_direction x making_progress
      x (5 progress + 5 ttc + 4 speed_limit + 2 comfort) / 16,
each metric as nuplan-devkit defines it (`planning/metrics/evaluation_metrics/common/`), over the
history samples (the first is the logged state; the scenario's last iteration is not a sample) and
the expert's N states. The map side (which lane the ego is in) works on the scene's lane polygons;
where that differs from the devkit's map queries the README says so ("Closed loop: what differs").
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from scipy.signal import savgol_coeffs

from str2_jax.data.scenario import DT, AgentType
from str2_jax.sim import dynamics, geometry
from str2_jax.sim.scene import START, Scene
from str2_jax.sim.world import Sample

STOPPED_SPEED = 0.05  # m/s: a stopped ego or track (collision typing)
TTC_STOPPED_SPEED = 5e-3  # m/s
TTC_BOUND = 0.95  # s
TTC_STEPS = 9  # projections at 0.1 .. 0.9 s decide whether a TTC is below 0.95 s
DRIVABLE_TOLERANCE = 0.3  # m
DIRECTION_COMPLIANT, DIRECTION_VIOLATION = 2.0, 6.0  # m backwards within the horizon
DIRECTION_HORIZON = 10  # steps (1 s at 10 Hz): the window holds this + 1 per-step progresses
PROGRESS_FLOOR = 2.0  # m
MIN_PROGRESS_RATIO = 0.2
OVERSPEED_THRESHOLD = 2.23  # m/s
AHEAD, BEHIND = np.deg2rad(30.0), np.deg2rad(150.0)
#: (lower, upper) strict bounds of ego_is_comfortable's six sub-metrics
COMFORT_BOUNDS = {
    "lon_acceleration": (-4.05, 2.40),
    "lat_acceleration": (-4.89, 4.89),
    "lon_jerk": (-4.13, 4.13),
    "jerk": (-8.37, 8.37),
    "yaw_rate": (-0.95, 0.95),
    "yaw_acceleration": (-1.93, 1.93),
}
MIN_SAMPLES = 15  # the jerk filter's window: a scored history is at least this long
WEIGHTS = {"progress": 5.0, "ttc": 5.0, "speed_limit": 4.0, "comfort": 2.0}
MULTIPLIERS = ("no_collisions", "drivable_area", "driving_direction", "making_progress")
VRU = (AgentType.PEDESTRIAN, AgentType.BICYCLE)
OBJECTS = (AgentType.CONE, AgentType.BARRIER, AgentType.CONSTRUCTION_ZONE, AgentType.GENERIC_STATIC)


# ---------------------------------------------------------------------- Savitzky-Golay
def savgol(x: jax.Array, n: jax.Array, window: int, order: int, deriv: int = 0, delta: float = DT):
    """scipy's `savgol_filter(x[:n], window, order, deriv, delta)` (mode 'interp', even windows
    included) of a padded signal x [S] with n (>= window) valid samples; entries past n are 0."""
    S = x.shape[0]
    h = window // 2
    start = (window - 1) // 2
    centre = jnp.asarray(savgol_coeffs(window, order, deriv, delta, use="dot"), x.dtype)
    edge = jnp.asarray(
        np.stack(
            [savgol_coeffs(window, order, deriv, delta, pos=p, use="dot") for p in range(window)]
        ),
        x.dtype,
    )  # [window (position), window (sample)]
    i = jnp.arange(S)
    idx = jnp.clip(i[:, None] - start + jnp.arange(window)[None], 0, S - 1)
    y = x[idx] @ centre
    left = edge[:h] @ x[:window]  # [h]
    tail = jax.lax.dynamic_slice(x, (n - window,), (window,))
    right = edge[window - h :] @ tail  # [h]: positions window-h .. window-1 of the last window
    y = jnp.where(i < h, jnp.pad(left, (0, S - h))[i], y)
    r = i - (n - h)
    y = jnp.where((r >= 0) & (r < h), right[jnp.clip(r, 0, h - 1)], y)
    return jnp.where(i < n, y, 0.0)


def _round8(x):
    return jnp.round(x, 8)


def comfort_signals(ego: dynamics.EgoState, n: jax.Array) -> dict[str, jax.Array]:
    """The six comfort signals [S] (nuPlan's state extractors): stored accelerations smoothed
    (window 8), their jerks (window 15), yaw rate and acceleration of the unwrapped heading (window
    5), each rounded to 8 decimals. The centre's longitudinal acceleration is nuPlan's
    a + d (omega^2 + alpha); the lateral one is 0 (the bicycle stores none)."""
    d = dynamics.REAR_AXLE_TO_CENTRE
    lon = ego.acceleration + d * (ego.yaw_rate**2 + ego.yaw_acceleration)
    lat = jnp.zeros_like(lon)
    mag = jnp.abs(ego.acceleration)
    w = lambda a: _round8(savgol(a, n, 8, 2))  # noqa: E731
    lon_s, lat_s, mag_s = w(lon), w(lat), w(mag)
    heading = ego.heading
    jumps = jnp.round(jnp.diff(heading) / (2 * jnp.pi))
    unwrapped = heading - 2 * jnp.pi * jnp.concatenate(
        [jnp.zeros(1, heading.dtype), jnp.cumsum(jumps)]
    )
    return {
        "lon_acceleration": lon_s,
        "lat_acceleration": lat_s,
        "lon_jerk": _round8(savgol(lon_s, n, 15, 2, 1)),
        "jerk": _round8(savgol(mag_s, n, 15, 2, 1)),
        "yaw_rate": _round8(savgol(unwrapped, n, 5, 2, 1)),
        "yaw_acceleration": _round8(savgol(unwrapped, n, 5, 3, 2)),
    }


# ---------------------------------------------------------------------- lanes under the ego
def _lanes_holding(scene: Scene, p: jax.Array) -> jax.Array:
    """[..., L] which lane polygons hold points p [..., 2] strictly."""
    return geometry.inside_polygons(
        p, scene.edge_a, scene.edge_b, scene.edge_lane, scene.lane_valid.shape[0]
    )


def _adjacency(scene: Scene) -> jax.Array:
    """[L, L] bool: lane j follows lane i."""
    L = scene.lane_valid.shape[0]
    rows = jnp.repeat(jnp.arange(L), scene.lane_successors.shape[1])
    cols = scene.lane_successors.reshape(-1)
    return jnp.zeros((L, L), bool).at[rows, jnp.maximum(cols, 0)].max(cols >= 0)


def centre_route(scene: Scene, holding: jax.Array, adj: jax.Array) -> jax.Array:
    """[S, L] the lanes nuPlan's route extractor assigns the ego centre (`get_route`): the previous
    step's lanes that still hold it (or, from one lane, its successors that do), else a lane holding
    it (the lowest-numbered), else every lane connector holding it."""
    is_conn = scene.lane_is_connector

    def fresh(h):
        lanes = h & ~is_conn
        first = jnp.argmax(lanes)
        one = jnp.zeros_like(h).at[first].set(True) & lanes.any()
        return jnp.where(lanes.any(), one, h & is_conn)

    def body(cur, h):
        keep = cur & h
        single = cur.sum() == 1
        succ = (cur.astype(jnp.int32) @ adj.astype(jnp.int32) > 0) & h
        keep = jnp.where(keep.any(), keep, jnp.where(single, succ, keep))
        new = jnp.where(keep.any(), keep, fresh(h))
        return new, new

    _, route = jax.lax.scan(body, jnp.zeros_like(holding[0]), holding)
    return route


def common_or_connected(corner_lanes: jax.Array, adj: jax.Array) -> jax.Array:
    """[S] whether the four corners (FL, RL, RR, FR; masks [S, 4, L]) lie in one common lane or in
    lanes that connect rear to front (`extract_common_or_connecting_route_objs`)."""
    fl, rl, rr, fr = (corner_lanes[:, k] for k in range(4))
    a = adj.astype(jnp.int32)
    out = lambda m: m.astype(jnp.int32) @ a > 0  # noqa: E731
    inc = lambda m: m.astype(jnp.int32) @ a.T > 0  # noqa: E731
    any_empty = ~(fl.any(-1) & rl.any(-1) & rr.any(-1) & fr.any(-1))
    common = (fl & rl & rr & fr).any(-1)
    rr_or_out, rl_or_out = rr | out(rr), rl | out(rl)
    rear = ((rl & rr_or_out) | (rr & rl_or_out)).any(-1)
    res = (((fl | inc(fl)) & rr_or_out) & ((fr | inc(fr)) & rl_or_out)).any(-1)
    return ~any_empty & (common | (rear & res))


# ---------------------------------------------------------------------- the metrics
class Scores(NamedTuple):
    no_collisions: jax.Array
    drivable_area: jax.Array
    driving_direction: jax.Array
    making_progress: jax.Array
    progress: jax.Array
    ttc: jax.Array
    speed_limit: jax.Array
    comfort: jax.Array
    cls: jax.Array
    num_samples: jax.Array  # [] int32, history samples scored


def _first_true(mask: jax.Array, axis: int = 0):
    """(any, index of the first True) along an axis."""
    return mask.any(axis), jnp.argmax(mask, axis=axis)


def _angle_to(ego: dynamics.EgoState, xy: jax.Array) -> jax.Array:
    """[S, A] angle (rad, [0, pi]) between the ego's heading at its rear axle and each box centre."""
    v = xy - jnp.stack([ego.x, ego.y], -1)[:, None]
    e = jnp.stack([jnp.cos(ego.heading), jnp.sin(ego.heading)], -1)[:, None]
    norm = jnp.linalg.norm(v, axis=-1)
    cos = jnp.sum(v * e, -1) / jnp.where(norm > 0, norm, 1.0)
    return jnp.where(norm > 0, jnp.arccos(jnp.clip(cos, -1.0, 1.0)), jnp.nan)


def score(scene: Scene, samples: Sample) -> Scores:
    """Every CLS metric of one scene's history."""
    ego, boxes = samples.ego, samples.agents
    S = ego.x.shape[0]
    if S < MIN_SAMPLES:
        raise ValueError(
            f"a history of {S} samples is shorter than the comfort filters' {MIN_SAMPLES}"
        )
    n = jnp.minimum(scene.horizon - 1, S)  # history samples (a shorter rollout: all of them)
    live = jnp.arange(S) < n
    c = ego.centre()
    length = jnp.full((S,), dynamics.EGO_LENGTH, c.dtype)
    width = jnp.full((S,), dynamics.EGO_WIDTH, c.dtype)
    corners = geometry.box_corners(c[:, :2], c[:, 2], length, width)  # [S, 4, 2]
    speed = jnp.abs(ego.velocity)
    adj = _adjacency(scene)
    holding = _lanes_holding(scene, c[:, :2]) & scene.lane_valid  # [S, L]
    corner_lanes = _lanes_holding(scene, corners) & scene.lane_valid  # [S, 4, L]
    route = centre_route(scene, holding, adj)
    route_first = jnp.where(route.any(-1), jnp.argmax(route, -1), -1)
    in_lanes = common_or_connected(corner_lanes, adj)

    # -- collisions (each track counted at its first contact)
    a_corners = geometry.box_corners(boxes.xy, boxes.yaw, boxes.length, boxes.width)  # [S, A, 4, 2]
    overlap = geometry.boxes_overlap(corners[:, None], a_corners) & boxes.valid & live[:, None]
    hit, first = _first_true(overlap)  # [A]
    at = lambda x: jnp.take_along_axis(x, first[None], 0)[0]  # noqa: E731  value at first contact
    track_speed = jnp.linalg.norm(boxes.velocity, axis=-1)
    angle = _angle_to(ego, boxes.xy)
    front_edge = corners[:, jnp.array([0, 0, 3, 3])]  # FL-FR as a degenerate quadrilateral
    front = geometry.boxes_overlap(front_edge[:, None], a_corners)
    ego_stopped = speed[first] <= STOPPED_SPEED
    track_stopped = at(boxes.static) | (at(track_speed) <= STOPPED_SPEED)
    behind = at(angle) > BEHIND
    lateral_fault = ~in_lanes[first]
    at_fault = hit & ~ego_stopped & (track_stopped | (~behind & (at(front) | lateral_fault)))
    types = scene.agent_type
    count = lambda group: jnp.sum(at_fault & jnp.isin(types, jnp.asarray([int(g) for g in group])))  # noqa: E731
    n_vru, n_obj = count(VRU), count(OBJECTS)
    n_veh = count((AgentType.VEHICLE,))
    f = lambda k, thr: jnp.maximum(0.0, 1.0 - k / (thr + 1.0))  # noqa: E731
    no_collisions = f(n_vru, 0) * f(n_veh, 0) * f(n_obj, 1)
    fault_at_sample = jnp.zeros(S, bool).at[first].max(at_fault)

    # -- drivable area
    drive_in = geometry.inside_area(
        corners, scene.drive_a, scene.drive_b, scene.drive_ring, scene.drive_even_odd
    )
    d_area = geometry.distance_to_edges(
        corners, scene.drive_a, scene.drive_b, scene.drive_ring >= 0
    )
    on_route_edge = jnp.take_along_axis(
        route, jnp.maximum(scene.edge_lane, 0)[None].repeat(S, 0), 1
    )
    on_route_edge &= scene.edge_lane >= 0
    d_route = jax.vmap(lambda p, ok: geometry.distance_to_edges(p, scene.edge_a, scene.edge_b, ok))(
        corners, on_route_edge
    )
    off = (~corner_lanes.any(-1)) & ~drive_in & (jnp.minimum(d_area, d_route) >= DRIVABLE_TOLERANCE)
    drivable_area = jnp.where((off.any(-1) & live).any(), 0.0, 1.0)

    # -- driving direction: progress along the centre's lane, summed over 1 s windows
    seg_ok = scene.seg_lane[None] == route_first[:, None]  # [S, Sg]
    d_seg = jax.vmap(
        lambda p, ok: jnp.where(ok, geometry.segment_distance(p, scene.seg_a, scene.seg_b), jnp.inf)
    )(c[:, :2], seg_ok)
    k = jnp.argmin(d_seg, -1)
    ab = scene.seg_b[k] - scene.seg_a[k]
    t = jnp.clip(
        jnp.sum((c[:, :2] - scene.seg_a[k]) * ab, -1) / jnp.maximum(jnp.sum(ab * ab, -1), 1e-12),
        0,
        1,
    )
    s_lane = scene.seg_s[k] + t * jnp.linalg.norm(ab, axis=-1)

    def direction(carry, x):
        prev_id, prev_d = carry  # prev_d NaN: none
        lane, d, ok = x
        same = ok & (lane == prev_id)
        prog = jnp.where(same & ~jnp.isnan(prev_d) & (d != 0), d - prev_d, 0.0)
        new_id = jnp.where(ok, lane, prev_id)
        new_d = jnp.where(ok, jnp.where(same, d, jnp.nan), prev_d)
        return (new_id, new_d), prog

    init = (route_first[0], jnp.asarray(jnp.nan, c.dtype))
    _, prog = jax.lax.scan(direction, init, (route_first, s_lane, (route_first >= 0) & live))
    csum = jnp.concatenate([jnp.zeros(1, c.dtype), jnp.cumsum(prog)])
    lo = jnp.maximum(jnp.arange(S) - DIRECTION_HORIZON, 0)
    window = csum[jnp.arange(S) + 1] - csum[lo]
    worst = jnp.abs(jnp.min(jnp.where(live, window, 0.0)))
    driving_direction = jnp.where(
        worst < DIRECTION_COMPLIANT, 1.0, jnp.where(worst < DIRECTION_VIOLATION, 0.5, 0.0)
    )

    # -- progress along the expert route (the route centreline), counted on route lanes
    path, path_s, pv = scene.centreline, scene.centreline_s, scene.centreline_valid
    on_route = (holding & scene.lane_on_route).any(-1)
    s_ego, _ = geometry.project_on_path(c[:, :2], path[:, :2], path_s, pv)
    step_ok = live[1:] & on_route[1:] & on_route[:-1]
    ego_progress = jnp.sum(jnp.where(step_ok, jnp.diff(s_ego), 0.0))
    T = scene.ego_xy.shape[0]
    kx = START + jnp.arange(S + 1)
    ex = scene.ego_xy[jnp.minimum(kx, T - 1)]
    e_on = (_lanes_holding(scene, ex) & scene.lane_valid & scene.lane_on_route).any(-1)
    s_exp, _ = geometry.project_on_path(ex, path[:, :2], path_s, pv)
    e_live = jnp.arange(S + 1) < scene.horizon
    e_ok = e_live[1:] & e_on[1:] & e_on[:-1]
    expert_progress = jnp.sum(jnp.where(e_ok, jnp.diff(s_exp), 0.0))
    ratio = jnp.minimum(
        1.0,
        jnp.maximum(ego_progress, PROGRESS_FLOOR) / jnp.maximum(expert_progress, PROGRESS_FLOOR),
    )
    progress = jnp.where(ego_progress < -PROGRESS_FLOOR, 0.0, ratio)
    making_progress = jnp.where(progress >= MIN_PROGRESS_RATIO, 1.0, 0.0)

    # -- time to collision within bound
    collided_by = (
        jnp.cumsum(
            jnp.zeros((S, boxes.valid.shape[1]), jnp.int32)
            .at[first, jnp.arange(first.shape[0])]
            .max(hit.astype(jnp.int32)),
            0,
        )
        > 0
    )
    rear_axle = jnp.stack([ego.x, ego.y], -1)
    in_junction = geometry.inside_area(
        rear_axle, scene.inter_a, scene.inter_b, scene.inter_ring, jnp.asarray(False)
    )
    lateral_ok = ~in_lanes | in_junction
    candidates = (
        boxes.valid & ~collided_by & ((angle < AHEAD) | (lateral_ok[:, None] & ~(angle > BEHIND)))
    )
    steps_t = DT * jnp.arange(1, TTC_STEPS + 1)  # [K]
    ego_dir = jnp.stack([jnp.cos(c[:, 2]), jnp.sin(c[:, 2])], -1)
    ego_future = (
        c[:, None, :2] + (speed[:, None, None] * steps_t[None, :, None]) * ego_dir[:, None]
    )  # [S, K, 2]
    ego_fc = geometry.box_corners(
        ego_future,
        c[:, None, 2].repeat(TTC_STEPS, 1),
        length[:, None].repeat(TTC_STEPS, 1),
        width[:, None].repeat(TTC_STEPS, 1),
    )
    t_speed = jnp.where(boxes.static, 0.0, track_speed)
    t_dir = jnp.stack([jnp.cos(boxes.yaw), jnp.sin(boxes.yaw)], -1)
    t_future = (
        boxes.xy[:, None]
        + (t_speed[:, None, :, None] * steps_t[None, :, None, None]) * t_dir[:, None]
    )  # [S, K, A, 2]
    t_fc = geometry.box_corners(
        t_future,
        boxes.yaw[:, None].repeat(TTC_STEPS, 1),
        boxes.length[:, None].repeat(TTC_STEPS, 1),
        boxes.width[:, None].repeat(TTC_STEPS, 1),
    )
    soon = geometry.boxes_overlap(ego_fc[:, :, None], t_fc) & candidates[:, None]  # [S, K, A]
    ttc_fail = fault_at_sample | ((speed > TTC_STOPPED_SPEED) & soon.any((1, 2)))
    ttc = jnp.where((ttc_fail & live).any(), 0.0, 1.0)

    # -- speed limit
    limit = jnp.where(route_first >= 0, scene.lane_speed[jnp.maximum(route_first, 0)], jnp.nan)
    over = jnp.where(jnp.isfinite(limit) & live, jnp.maximum(speed - limit, 0.0), 0.0)
    speed_limit = jnp.where(
        over.sum() > 0, jnp.maximum(0.0, 1.0 - over.sum() / (OVERSPEED_THRESHOLD * (n - 1))), 1.0
    )

    # -- comfort
    signals = comfort_signals(ego, n)
    ok = jnp.stack(
        [
            ((signals[k] > lo_) & (signals[k] < hi_) | ~live).all()
            for k, (lo_, hi_) in COMFORT_BOUNDS.items()
        ]
    )
    comfort = jnp.where(ok.all(), 1.0, 0.0)

    parts = (no_collisions, drivable_area, driving_direction, making_progress, progress, ttc,
             speed_limit, comfort)  # fmt: skip
    return Scores(*parts, combine(*parts), n)


def combine(
    no_collisions, drivable_area, driving_direction, making_progress, progress, ttc, speed_limit,
    comfort,
):  # fmt: skip
    """CLS of one scenario: the product of the multipliers times the weighted mean of the rest."""
    multipliers = no_collisions * drivable_area * driving_direction * making_progress
    weighted = (
        WEIGHTS["progress"] * progress
        + WEIGHTS["ttc"] * ttc
        + WEIGHTS["speed_limit"] * speed_limit
        + WEIGHTS["comfort"] * comfort
    ) / sum(WEIGHTS.values())
    return multipliers * weighted
