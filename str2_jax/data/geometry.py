"""Small vectorized geometry used by the readers: polylines, map matching, areas, derivatives."""

from __future__ import annotations

import numpy as np
from matplotlib.path import Path

from str2_jax.data.scenario import DT, DrivableRule, MapData, MapType, wrap_angle


def polyline_length(points: np.ndarray) -> float:
    """Arc length (m) of a polyline [n, 2]."""
    d = np.diff(points, axis=0)
    return float(np.sqrt((d * d).sum(-1)).sum())


def resample_polyline(
    points: np.ndarray, num: int | None = None, *, spacing: float | None = None
) -> np.ndarray:
    """Points evenly spaced by arc length along a polyline [n >= 2, 2]: `num` of them, or as few as
    keep them at most `spacing` m apart."""
    d = np.diff(points, axis=0)
    s = np.concatenate([[0.0], np.cumsum(np.sqrt((d * d).sum(-1)))])
    if num is None:
        num = max(2, int(np.ceil(s[-1] / spacing)) + 1)
    if s[-1] <= 0:
        return np.repeat(points[:1], num, axis=0)
    t = np.linspace(0.0, s[-1], num)
    return np.stack([np.interp(t, s, points[:, 0]), np.interp(t, s, points[:, 1])], axis=-1)


def unique_consecutive(a: np.ndarray) -> np.ndarray:
    """`a` [n] without consecutive repeats."""
    return a[np.r_[True, a[1:] != a[:-1]]] if a.size else a


def route_roadblocks(map_data: MapData, route_lanes: np.ndarray) -> np.ndarray:
    """The roadblocks [B] int32 holding a route's lanes, in order (lanes without a parent skipped)."""
    parents = map_data.parent[route_lanes]
    return unique_consecutive(parents[parents >= 0]).astype(np.int32)


def centerline_from_boundaries(
    left: np.ndarray, right: np.ndarray, spacing: float = 1.0
) -> np.ndarray:
    """The mid-line [n, 2] of two lane boundaries [*, 2] running the same way, ~`spacing` m apart."""
    length = max(polyline_length(left), polyline_length(right))
    num = max(2, int(np.ceil(length / spacing)) + 1)
    return 0.5 * (resample_polyline(left, num) + resample_polyline(right, num))


def offset_polyline(points: np.ndarray, offset: float) -> np.ndarray:
    """The polyline shifted `offset` m to its left (negative: right), [n, 2]."""
    tangent = np.gradient(points, axis=0)
    tangent /= np.maximum(np.linalg.norm(tangent, axis=-1, keepdims=True), 1e-9)
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=-1)
    return points + offset * normal


def buffer_polyline(points: np.ndarray, half_width: float) -> np.ndarray:
    """A closed ring [2n, 2] around a polyline: its left offset, then its right offset reversed."""
    return np.concatenate(
        [offset_polyline(points, half_width), offset_polyline(points, -half_width)[::-1]]
    )


def heading_of(points: np.ndarray) -> float:
    """Overall direction (rad) of a polyline, from its first to its last point."""
    d = points[-1] - points[0]
    return float(np.arctan2(d[1], d[0]))


def vertex_headings(points: np.ndarray) -> np.ndarray:
    """Headings [n] (rad, unwrapped) at the vertices of a polyline [n >= 2, 2]: the mean of the two
    segments' at an interior vertex, the end segment's at an end. Interpolated along a segment,
    they turn a polyline's heading continuous (a segment's own heading jumps at each vertex)."""
    d = np.diff(points, axis=0)
    seg = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    return np.concatenate([seg[:1], 0.5 * (seg[1:] + seg[:-1]), seg[-1:]])


def max_curvature(points: np.ndarray, window: int = 2) -> float:
    """The largest curvature (1/m) along a polyline [n, 2]: the turn of its segment headings over
    `window` segments, divided by their length (0 for a straight line or fewer points)."""
    d = np.diff(points, axis=0)
    if len(d) <= window:
        window = len(d) - 1
    if window < 1:
        return 0.0
    seg = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    length = np.concatenate([[0.0], np.cumsum(np.hypot(d[:, 0], d[:, 1]))])
    mid = 0.5 * (length[1:] + length[:-1])  # arc length at each segment's middle
    turn = np.abs(seg[window:] - seg[:-window])
    return float(np.max(turn / np.maximum(mid[window:] - mid[:-window], 1e-9)))


def yaw_from_quaternion(qw, qx, qy, qz) -> np.ndarray:
    """Heading (rad) about +z of unit quaternions (arrays broadcast)."""
    return np.arctan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))


def rotation_from_quaternion(qw, qx, qy, qz) -> np.ndarray:
    """Rotation matrices [..., 3, 3] of unit quaternions [...]."""
    qw, qx, qy, qz = (np.asarray(q, np.float64) for q in (qw, qx, qy, qz))
    r = np.empty((*qw.shape, 3, 3))
    r[..., 0, 0] = 1 - 2 * (qy * qy + qz * qz)
    r[..., 0, 1] = 2 * (qx * qy - qz * qw)
    r[..., 0, 2] = 2 * (qx * qz + qy * qw)
    r[..., 1, 0] = 2 * (qx * qy + qz * qw)
    r[..., 1, 1] = 1 - 2 * (qx * qx + qz * qz)
    r[..., 1, 2] = 2 * (qy * qz - qx * qw)
    r[..., 2, 0] = 2 * (qx * qz - qy * qw)
    r[..., 2, 1] = 2 * (qy * qz + qx * qw)
    r[..., 2, 2] = 1 - 2 * (qx * qx + qy * qy)
    return r


def finite_difference(values: np.ndarray, valid: np.ndarray, dt: float = DT) -> np.ndarray:
    """Time derivative [A, T] of `values` [A, T]: central where both neighbours are valid,
    one-sided at the ends of valid runs, 0 where a step has no valid neighbour (or is invalid)."""
    v = np.zeros_like(values)
    fwd = np.zeros_like(values)
    bwd = np.zeros_like(values)
    ok_f = np.zeros_like(valid)
    ok_b = np.zeros_like(valid)
    fwd[:, :-1] = (values[:, 1:] - values[:, :-1]) / dt
    ok_f[:, :-1] = valid[:, 1:] & valid[:, :-1]
    bwd[:, 1:] = fwd[:, :-1]
    ok_b[:, 1:] = ok_f[:, :-1]
    both = ok_f & ok_b
    v[both] = 0.5 * (fwd[both] + bwd[both])
    only_f = ok_f & ~ok_b
    v[only_f] = fwd[only_f]
    only_b = ok_b & ~ok_f
    v[only_b] = bwd[only_b]
    return v


# ---------------------------------------------------------------------- areas
def points_in_drivable_area(map_data: MapData, xy: np.ndarray) -> np.ndarray:
    """Whether each point [N, 2] (m) lies in the drivable area, under the map's DrivableRule. [N] bool."""
    rings = map_data.of_type(MapType.DRIVABLE_AREA)
    count = np.zeros(len(xy), np.int32)
    for m in rings:
        ring = map_data.element(int(m))
        if len(ring) >= 3:
            count += Path(ring).contains_points(xy)
    if map_data.drivable_rule == DrivableRule.EVEN_ODD:
        return count % 2 == 1
    return count > 0


# ---------------------------------------------------------------------- map matching
def _segments(map_data: MapData, elements: np.ndarray):
    """All segments of the given elements: starts [S, 2], ends [S, 2], owner element position [S]."""
    starts, ends, owner = [], [], []
    for k, m in enumerate(elements):
        p = map_data.element(int(m)).astype(np.float64)
        if len(p) < 2:
            continue
        starts.append(p[:-1])
        ends.append(p[1:])
        owner.append(np.full(len(p) - 1, k))
    if not starts:
        return np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0, np.int64)
    return np.concatenate(starts), np.concatenate(ends), np.concatenate(owner)


def match_to_lanes(
    map_data: MapData,
    xy: np.ndarray,
    yaw: np.ndarray,
    candidates: np.ndarray,
    *,
    max_distance: float = 3.5,
    max_heading: float = np.pi / 3,
) -> np.ndarray:
    """Cost [N, K] of placing each pose (xy [N, 2] m, yaw [N] rad) on each candidate lane [K].

    cost = distance to the lane (m) + 4 * (1 - cos(heading error)); inf beyond `max_distance` or
    `max_heading`.
    """
    a, b, owner = _segments(map_data, candidates)
    cost = np.full((len(xy), len(candidates)), np.inf)
    if len(a) == 0:
        return cost
    ab = b - a  # [S, 2]
    seg_len2 = np.maximum((ab**2).sum(-1), 1e-12)
    ap = xy[:, None, :] - a[None]  # [N, S, 2]
    t = np.clip((ap * ab).sum(-1) / seg_len2, 0.0, 1.0)
    dist = np.linalg.norm(ap - t[..., None] * ab, axis=-1)  # [N, S]
    dh = wrap_angle(yaw[:, None] - np.arctan2(ab[:, 1], ab[:, 0])[None])
    seg_cost = dist + 4.0 * (1.0 - np.cos(dh))
    seg_cost[(dist > max_distance) | (np.abs(dh) > max_heading)] = np.inf
    # Segments are grouped by owner (contiguous): the lane's cost is its best segment's.
    starts = np.flatnonzero(np.r_[True, owner[1:] != owner[:-1]])
    cost[:, owner[starts]] = np.minimum.reduceat(seg_cost, starts, axis=1)
    return cost


def derive_route(
    map_data: MapData,
    ego_xy: np.ndarray,
    ego_yaw: np.ndarray,
    candidates: np.ndarray | None = None,
    *,
    every: int = 5,
    switch_cost: float = 2.0,
    successor_cost: float = 0.2,
) -> tuple[np.ndarray, np.ndarray]:
    """Route (lanes [R], roadblocks [B]) for a source that records none, by matching the ego's path.

    Method: every `every` steps the ego pose is scored against each candidate lane (`match_to_lanes`);
    a Viterbi pass picks the lane sequence minimising the summed cost plus a transition cost (0 to
    stay, `successor_cost` to move to a mapped successor, `switch_cost` to any other lane: a lane
    change or a gap in the source's connectivity). Poses that match no lane are skipped. The route is
    that sequence without repeats; its roadblocks are the lanes' parents, in order.
    """
    if candidates is None:
        candidates = map_data.of_type(MapType.LANE, MapType.LANE_CONNECTOR)
    steps = np.unique(np.r_[np.arange(0, len(ego_xy), every), len(ego_xy) - 1])
    cost = match_to_lanes(map_data, ego_xy[steps].astype(np.float64), ego_yaw[steps], candidates)
    cost = cost[np.isfinite(cost).any(axis=1)]
    used = np.flatnonzero(np.isfinite(cost).any(axis=0))
    if cost.shape[0] == 0 or used.size == 0:
        return np.zeros(0, np.int32), np.zeros(0, np.int32)
    cost = cost[:, used]
    lanes = candidates[used]
    position = {int(m): k for k, m in enumerate(lanes)}
    trans = np.full((len(lanes), len(lanes)), switch_cost)
    np.fill_diagonal(trans, 0.0)
    for k, m in enumerate(lanes):
        for s in map_data.successors_of(int(m)):
            if int(s) in position:
                trans[k, position[int(s)]] = successor_cost
    total = cost[0].copy()
    back = np.zeros(cost.shape, np.int64)
    for n in range(1, len(cost)):
        cand = total[:, None] + trans  # [from, to]
        back[n] = cand.argmin(axis=0)
        total = cand.min(axis=0) + cost[n]
    path = [int(total.argmin())]
    for n in range(len(cost) - 1, 0, -1):
        path.append(int(back[n, path[-1]]))
    route = unique_consecutive(lanes[np.array(path[::-1])]).astype(np.int32)
    return route, route_roadblocks(map_data, route)
