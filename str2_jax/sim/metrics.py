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

#: what a report's scores mean: 1, progress along the route centreline on route lanes, the centre's
#: lanes without get_route's 5 m connector stickiness and clean-up pass, the corners' lanes without
#: their candidate history (to 2026-12-22); 2, nuPlan's route extractor for all three (2026-12-24)
VERSION = 2
STOPPED_SPEED = 0.05  # m/s: a stopped ego or track (collision typing)
TTC_STOPPED_SPEED = 5e-3  # m/s
TTC_BOUND = 0.95  # s
TTC_STEPS = 9  # projections at 0.1 .. 0.9 s decide whether a TTC is below 0.95 s
DRIVABLE_TOLERANCE = 0.3  # m
DIRECTION_COMPLIANT, DIRECTION_VIOLATION = 2.0, 6.0  # m backwards within the horizon
DIRECTION_HORIZON = 10  # steps (1 s at 10 Hz): the window holds this + 1 per-step progresses
PROGRESS_FLOOR = 2.0  # m
MIN_PROGRESS_RATIO = 0.2
CONNECTOR_STICKINESS = 5.0  # m: get_route keeps the previous lane connectors this close to a pose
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


def _lane_distance(scene: Scene, p: jax.Array, holding: jax.Array) -> jax.Array:
    """[..., L] distance (m) from points p [..., 2] to each lane polygon (0 for those holding them:
    shapely's `polygon.distance`)."""
    d = jnp.where(
        scene.edge_lane >= 0, geometry.segment_distance(p, scene.edge_a, scene.edge_b), jnp.inf
    )
    per_lane = jax.ops.segment_min(
        jnp.moveaxis(d, -1, 0),
        jnp.maximum(scene.edge_lane, 0),
        num_segments=scene.lane_valid.shape[0],
    )
    return jnp.where(holding, 0.0, jnp.moveaxis(per_lane, 0, -1))


def lane_projection(scene: Scene, p: jax.Array) -> jax.Array:
    """[..., L] arc length (m) along every lane's baseline of the point nearest to p [..., 2], on
    the first of its nearest segments (shapely's `linestring.project`)."""
    ab = scene.seg_b - scene.seg_a
    ap = p[..., None, :] - scene.seg_a
    len2 = jnp.sum(ab * ab, -1)
    t = jnp.clip(jnp.sum(ap * ab, -1) / jnp.maximum(len2, 1e-12), 0.0, 1.0)
    d = jnp.linalg.norm(ap - t[..., None] * ab, axis=-1)
    owner = jnp.maximum(scene.seg_lane, 0)
    d = jnp.where(scene.seg_lane >= 0, d, jnp.inf)
    L = scene.lane_valid.shape[0]
    to_lanes = lambda x, op: jnp.moveaxis(op(jnp.moveaxis(x, -1, 0), owner, num_segments=L), 0, -1)  # noqa: E731
    best = to_lanes(d, jax.ops.segment_min)  # [..., L]
    index = jnp.where(d <= best[..., owner], jnp.arange(d.shape[-1]), d.shape[-1])
    k = jnp.minimum(to_lanes(index, jax.ops.segment_min), d.shape[-1] - 1)  # [..., L]
    s = scene.seg_s + t * jnp.sqrt(len2)
    return jnp.take_along_axis(s, k, -1)


def _one_lane_or_connectors(scene: Scene, h: jax.Array) -> jax.Array:
    """[L] `get_current_route_objects`: the lane holding a point (the lowest-numbered of several),
    else every lane connector holding it."""
    lanes = h & ~scene.lane_is_connector
    one = jnp.zeros_like(h).at[jnp.argmax(lanes)].set(True) & lanes.any()
    return jnp.where(lanes.any(), one, h & scene.lane_is_connector)


def _with_candidates(cand: jax.Array, h: jax.Array, adj: jax.Array) -> jax.Array:
    """[L] `get_route_obj_with_candidates`: the candidates that hold the point, or, from a single
    candidate, its successors that do."""
    keep = cand & h
    succ = (cand.astype(jnp.int32) @ adj.astype(jnp.int32) > 0) & h
    return jnp.where(keep.any() | (cand.sum() != 1), keep, succ)


def lane_route(
    scene: Scene, holding: jax.Array, near: jax.Array, junction: jax.Array, n: jax.Array,
    adj: jax.Array,
) -> jax.Array:  # fmt: skip
    """[S, L] the lanes nuPlan's `get_route` assigns S poses (the first n of them real): per pose
    the previous lanes that still hold it (or, from one lane, its successors that do); else a
    fresh search, except that after lane connectors (from the third pose on) the previous
    connectors within CONNECTOR_STICKINESS stay while the pose is in another connector or in no lane
    inside an intersection (`near` [S, L], `junction` [S]); then `remove_extra_lane_connectors`,
    a backward pass that culls an entry of several connectors to the next entry (if it is a subset
    of it) or to those entering the next entry's lane. The first of an entry is its
    lowest-numbered lane."""
    is_conn = scene.lane_is_connector
    first_is_connector = lambda m: m.any() & is_conn[jnp.argmax(m)]  # noqa: E731
    S = holding.shape[0]

    def forward(prev, x):
        i, h, nr, junc = x
        cur = _with_candidates(prev, h, adj)
        fresh = _one_lane_or_connectors(scene, h)
        sticky = (i > 1) & first_is_connector(prev)
        sticky &= first_is_connector(fresh) | (~fresh.any() & junc)
        kept = prev & nr
        fresh = jnp.where(sticky & kept.any(), kept, fresh)
        new = jnp.where(cur.any(), cur, fresh)
        return new, new

    xs = (jnp.arange(S), holding, near, junction)
    _, route = jax.lax.scan(forward, jnp.zeros_like(holding[0]), xs)

    def backward(after, x):
        i, cur = x  # `after`: the entry after this one, as this pass left it
        count = cur.sum()
        active = (i + 1 < n) & (count > 1)
        subset = ~(after & ~cur).any()
        out = jnp.where(active & (count > after.sum()) & subset, after, cur)
        entering = cur & adj[:, jnp.argmax(after)]
        lane_after = after.any() & ~is_conn[jnp.argmax(after)]
        out = jnp.where(active & lane_after & entering.any(), entering, out)
        return out, out

    _, route = jax.lax.scan(
        backward, jnp.zeros_like(holding[0]), (jnp.arange(S), route), reverse=True
    )
    return route


def corner_route(scene: Scene, corner_holding: jax.Array, adj: jax.Array) -> jax.Array:
    """[S, 4, L] the lanes `extract_corners_route` assigns the four corners of S boxes
    (corner_holding [S, 4, L]): each corner takes the candidates (the lanes of every corner in the
    sample before) that hold it, or from a single candidate its successors that do, else a fresh
    search; on the second sample a fresh search's lanes join the candidates of the corners after it."""

    def body(cand, x):
        i, hs = x
        after, corners = jnp.zeros_like(cand), []
        for k in range(4):
            r = _with_candidates(cand, hs[k], adj)
            searched = ~r.any()
            r = jnp.where(searched, _one_lane_or_connectors(scene, hs[k]), r)
            cand = jnp.where((i == 1) & searched, cand | r, cand)
            after |= r
            corners.append(r)
        return after, jnp.stack(corners)

    S = corner_holding.shape[0]
    _, out = jax.lax.scan(
        body, jnp.zeros_like(corner_holding[0, 0]), (jnp.arange(S), corner_holding)
    )
    return out


def route_roadblocks(
    scene: Scene, route: jax.Array, live: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """The expert route's roadblocks (`get_route_simplified`, then
    `get_route_baseline_roadblock_linkedlist`): of the entries of `route` [S, L] (live [S]), those
    that share no lane with the last one kept, and of those each whose first lane's roadblock
    differs from the one before. Returns (lanes [S] int32: the first lane of each roadblock entry,
    whose baseline stands for it, count []). A lane without a roadblock polygon is its own."""
    first = jnp.argmax(route, -1)
    block = scene.lane_block[first]
    key = jnp.where(block >= 0, block, -1 - first)

    def body(carry, x):
        last, last_key, started = carry
        entry, ok, k = x
        kept = ok & ~(entry & last).any()
        new = kept & (~started | (k != last_key))
        carry = (jnp.where(kept, entry, last), jnp.where(new, k, last_key), started | new)
        return carry, new

    init = (jnp.zeros_like(route[0]), jnp.asarray(0, key.dtype), jnp.asarray(False))
    _, new = jax.lax.scan(body, init, (route, route.any(-1) & live, key))
    S = route.shape[0]
    slot = jnp.where(new, jnp.cumsum(new) - 1, S)
    lanes = jnp.zeros(S, jnp.int32).at[slot].set(first.astype(jnp.int32), mode="drop")
    return lanes, new.sum()


def progress_along_roadblocks(
    scene: Scene, lanes: jax.Array, count: jax.Array, p: jax.Array, holding: jax.Array,
    along: jax.Array, live: jax.Array,
) -> jax.Array:  # fmt: skip
    """[] total progress (m) of poses p [P, 2] (live [P], lanes holding them [P, L], their arc
    lengths on every lane's baseline `along` [P, L]: `lane_projection`) along a roadblock route
    (lanes [K], count: `route_roadblocks`), as `PerFrameProgressAlongRouteComputer`:
    inside the current roadblock, the change of the arc length on its baseline; on leaving it, the
    first later roadblock that holds the pose is entered, with the rest of the old baseline, the
    new baseline from the old one's end and each skipped baseline from the end of the one before
    to the start of the one after; in none of them, nothing (and the current one stays)."""
    K = lanes.shape[0]
    block = scene.lane_block[lanes]  # [K]
    in_blocks = geometry.inside_polygons(
        p, scene.block_a, scene.block_b, scene.block_edge, scene.lane_valid.shape[0]
    )  # [P, L]
    holds = jnp.where(block >= 0, in_blocks[:, jnp.maximum(block, 0)], holding[:, lanes])
    holds &= jnp.arange(K) < count  # [P, K]
    d = along[:, lanes]  # [P, K]
    pts = scene.lane_points[lanes, :, :2]
    start, end = (
        pts[:, 0],
        jnp.take_along_axis(pts, (scene.lane_npoints[lanes] - 1)[:, None, None], 1)[:, 0],
    )
    end_on = lane_projection(scene, end)[:, lanes]  # [K, K]: the end of baseline c on baseline j
    start_on = lane_projection(scene, start)[:, lanes]  # [K, K]: the start of c on j
    r = jnp.arange(1, K - 1)
    skip = jnp.zeros(K).at[r].set(start_on[r + 1, r] - end_on[r - 1, r])  # a skipped baseline r
    skip_before = jnp.concatenate([jnp.zeros(1), jnp.cumsum(skip)])  # [K + 1]: sum of skip[:k]
    length = scene.lane_length[lanes]

    def body(carry, x):
        c, prev = carry
        inside, dk, ok = x
        later = inside & (jnp.arange(K) > c)
        found, j = later.any(), jnp.argmax(later)
        entering = (length[c] - prev) + (dk[j] - end_on[c, j]) + skip_before[j] - skip_before[c + 1]
        step = jnp.where(inside[c], dk[c] - prev, jnp.where(found, entering, 0.0))
        c_new = jnp.where(inside[c] | ~found, c, j)
        prev_new = jnp.where(inside[c], dk[c], jnp.where(found, dk[j], prev))
        return (jnp.where(ok, c_new, c), jnp.where(ok, prev_new, prev)), jnp.where(ok, step, 0.0)

    _, steps = jax.lax.scan(body, (jnp.asarray(0), d[0, 0]), (holds[1:], d[1:], live[1:]))
    return steps.sum()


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


def _route_of(scene: Scene, p: jax.Array, holding: jax.Array, n: jax.Array, adj: jax.Array):
    """[S, L] `get_route` of centres p [S, 2] (lanes holding them [S, L], the first n real)."""
    near = _lane_distance(scene, p, holding) < CONNECTOR_STICKINESS
    junction = geometry.inside_area(
        p, scene.inter_a, scene.inter_b, scene.inter_ring, jnp.asarray(False)
    )
    return lane_route(scene, holding, near, junction, n, adj)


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


def angle_to(ego: dynamics.EgoState, xy: jax.Array) -> jax.Array:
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
    route = _route_of(scene, c[:, :2], holding, n, adj)
    route_first = jnp.where(route.any(-1), jnp.argmax(route, -1), -1)
    in_lanes = common_or_connected(corner_route(scene, corner_lanes, adj), adj)

    # -- collisions (each track counted at its first contact)
    a_corners = geometry.box_corners(boxes.xy, boxes.yaw, boxes.length, boxes.width)  # [S, A, 4, 2]
    overlap = geometry.boxes_overlap(corners[:, None], a_corners) & boxes.valid & live[:, None]
    hit, first = _first_true(overlap)  # [A]
    at = lambda x: jnp.take_along_axis(x, first[None], 0)[0]  # noqa: E731  value at first contact
    track_speed = jnp.linalg.norm(boxes.velocity, axis=-1)
    angle = angle_to(ego, boxes.xy)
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
    along = lane_projection(scene, c[:, :2])  # [S, L]: also the progress's
    s_lane = jnp.take_along_axis(along, jnp.maximum(route_first, 0)[:, None], 1)[:, 0]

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

    # -- progress along the roadblocks of the expert's route, for the ego and the expert
    T = scene.ego_xy.shape[0]
    ex = scene.ego_xy[jnp.minimum(START + jnp.arange(S + 1), T - 1)]
    e_live = jnp.arange(S + 1) < scene.horizon
    e_holding = _lanes_holding(scene, ex) & scene.lane_valid
    e_route = _route_of(scene, ex, e_holding, scene.horizon, adj)
    blocks, num_blocks = route_roadblocks(scene, e_route, e_live)
    ego_progress = progress_along_roadblocks(
        scene, blocks, num_blocks, c[:, :2], holding, along, live
    )
    expert_progress = progress_along_roadblocks(
        scene, blocks, num_blocks, ex, e_holding, lane_projection(scene, ex), e_live
    )
    ratio = jnp.minimum(
        1.0,
        jnp.maximum(ego_progress, PROGRESS_FLOOR) / jnp.maximum(expert_progress, PROGRESS_FLOOR),
    )
    progress = jnp.where(ego_progress < -PROGRESS_FLOOR, 0.0, ratio)
    progress = jnp.where(num_blocks > 0, progress, 1.0)  # an expert in no lane has no route: 1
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
