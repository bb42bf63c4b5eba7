"""PDM-Closed's leader rule (tuplan_garage's `PDMGenerator._update_leading_agents`): what the IDM
proposals along one path follow.

Once per path and planning step, the driving corridor (`corridor`): the path's vertices with arc
length from the ego's, s0, to s0 + 8 s x the largest target speed (the garage's `substring`, with
shapely's interpolated ends where fewer than two vertices fall inside), buffered by half the
ego's width with square caps. At every LEADER_UPDATE_RATE-th step k the objects of PDM's
observation at k that meet the corridor, the forecast boxes (`meeting_boxes`) and the polygons of
the red route lanes (`red_route_lanes`, `red_meeting`), are candidates; of those ahead of a
proposal (their centroid's arc length past the proposal's at k - 1) the nearest to the ego's box
at k - 1 by polygon distance leads (`nearest_ahead`): its place is the proposal's arc length plus
that distance, its speed the road user's along the ego's heading (0 for a static object; a red
lane sets none). With none ahead, the path's end and a rear length of half the ego's.

The garage writes each proposal's fields into one record per update and path, in turn
(`leading_agent_array`), so a field a proposal does not set keeps the previous proposal's value
(`shared_fields`): a red light or free road keeps the speed of the last proposal that followed a
road user, and once a proposal of the path drove free, every later one keeps its rear length of
half the ego's length (which shortens their gap by that much). The best proposal's continuation
past 4 s runs alone in the garage (`generate_trajectory`), so there its records are its own.

Geometry: the square-capped buffer is the set of points within half a width of the polyline
(each segment swept by a disc: GEOS's round joins, up to its arc polygons) together with the two
end squares. A box meets it where its distance to the polyline is at most the half width or it
overlaps an end square; the distance is taken over the segments of the MEET_CHUNKS chunks of
CHUNK segments whose bounding circles come nearest, which hold every segment within reach unless
the path folds back on itself within a box's size.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from str2_jax.data.scenario import TrafficLight
from str2_jax.sim import dynamics, geometry
from str2_jax.sim.scene import Scene
from str2_jax.sim.world import lights_at

CORRIDOR_SECONDS = 8.0  # s: the garage's trajectory horizon (80 poses x 0.1 s) at the top speed
CHUNK = 16  # corridor segments per bounding circle
MEET_CHUNKS = 3  # chunks a shape's distance to the corridor is taken over
MEETING_SLOTS = 16  # forecast boxes per path and step tested against the corridor, nearest first
RED_LANES = 16  # red route lanes PDM's observation holds (the nearest to the ego)
RED_EDGES = 512  # their polygon edges (a lane whose ring the cap would cut is left out)


class Corridor(NamedTuple):
    """A path's driving corridor: its polyline's segments in chunks [C, CHUNK] with a bounding
    circle each, the two end squares and the half width."""

    a: jax.Array  # [C, CHUNK, 2] m
    b: jax.Array  # [C, CHUNK, 2] m
    valid: jax.Array  # [C, CHUNK] bool
    centre: jax.Array  # [C, 2] m, a chunk's bounding circle
    radius: jax.Array  # [C] m (inf-free; empty chunks are not valid)
    chunk_valid: jax.Array  # [C] bool
    caps: jax.Array  # [2, 4, 2] m, the square caps (quads)
    start: jax.Array  # [2] m, the first vertex (a polygon holding it holds part of the corridor)
    half_width: jax.Array  # [] m
    some: jax.Array  # [] bool, at least one segment


def corridor(path, path_s, valid, s0, length, half_width) -> Corridor:
    """The corridor of a path [W, 3] (arc lengths [W], valid [W]) from arc length s0 over `length`
    m (both clipped to the path), buffered by half_width with square caps."""
    W = path.shape[0]
    end = path_s[jnp.maximum(valid.sum(), 1) - 1]
    lo, hi = jnp.clip(s0, 0.0, end), jnp.clip(s0 + length, 0.0, end)
    inside = valid & (path_s >= lo) & (path_s <= hi)
    # a vertex repeating the one before it (a model path standing still) adds no segment
    repeat = jnp.concatenate([jnp.zeros(1, bool), inside[:-1] & (path_s[1:] <= path_s[:-1])])
    keep = inside & ~repeat
    n = keep.sum()
    order = jnp.argsort(~keep, stable=True)
    xy = path[order, :2]
    ends = geometry.interpolate_path(path, path_s, valid, jnp.stack([lo, hi]))[:, :2]
    few = n < 2  # the garage's fallback: shapely's substring, its ends interpolated
    xy = jnp.where(few, jnp.concatenate([ends, xy[2:]]), xy)
    n = jnp.where(few, 2, n)
    a, b = xy[:-1], xy[1:]
    k = jnp.arange(W - 1)
    seg_len = jnp.linalg.norm(b - a, axis=-1)
    seg_valid = (k < n - 1) & (seg_len > 0)
    r = jnp.asarray(half_width, path.dtype)

    def unit(u):
        return u / jnp.maximum(jnp.linalg.norm(u), 1e-300)

    def square(p, u):  # the cap beyond vertex p along direction u
        nrm = jnp.stack([-u[1], u[0]]) * r
        return jnp.stack([p + nrm, p + r * u + nrm, p + r * u - nrm, p - nrm])

    first, last = xy[0], xy[n - 1]
    caps = jnp.stack([square(first, -unit(xy[1] - first)), square(last, unit(last - xy[n - 2]))])
    pad = (-(W - 1)) % CHUNK

    def chunked(x):  # [W - 1, ...] -> [C, CHUNK, ...]
        return jnp.pad(x, [(0, pad)] + [(0, 0)] * (x.ndim - 1)).reshape(-1, CHUNK, *x.shape[1:])

    ca, cb, cv = chunked(a), chunked(b), chunked(seg_valid)
    centre = ca[:, CHUNK // 2]
    reach = jnp.maximum(
        jnp.linalg.norm(ca - centre[:, None], axis=-1),
        jnp.linalg.norm(cb - centre[:, None], axis=-1),
    )
    radius = jnp.max(jnp.where(cv, reach, 0.0), -1)
    some = seg_valid.any()
    return Corridor(ca, cb, cv, centre, radius, cv.any(-1), caps, first, r, some)


def _near_segments(c: Corridor, centre: jax.Array):
    """The segments (a, b [MEET_CHUNKS, CHUNK, 2], valid) of the chunks nearest a point [2]."""
    lower = jnp.linalg.norm(c.centre - centre, axis=-1) - c.radius
    _, i = jax.lax.top_k(-jnp.where(c.chunk_valid, lower, jnp.inf), MEET_CHUNKS)
    return c.a[i], c.b[i], c.valid[i] & c.chunk_valid[i][:, None]


def box_meets(c: Corridor, corners: jax.Array) -> jax.Array:
    """Whether a box [4, 2] meets the corridor (shapely's `intersects`). [] bool."""
    a, b, v = _near_segments(c, corners.mean(0))
    d = geometry.segment_quad_distance(a, b, corners)
    near = jnp.min(jnp.where(v, d, jnp.inf)) <= c.half_width
    return c.some & (near | geometry.boxes_overlap(c.caps, corners).any())


def segment_meets(c: Corridor, p: jax.Array, q: jax.Array) -> jax.Array:
    """Whether a segment p -> q [2] each meets the corridor. [] bool."""
    a, b, v = _near_segments(c, (p + q) / 2)
    d = geometry.segment_segment_distance(a, b, p, q)
    near = jnp.min(jnp.where(v, d, jnp.inf)) <= c.half_width
    in_cap = (geometry.segment_quad_distance(p, q, c.caps) <= 0).any()
    return c.some & (near | in_cap)


class Candidates(NamedTuple):
    """Per path and forecast step, the forecast boxes that meet its corridor. [..., M] each."""

    index: jax.Array  # int32, the forecast slot
    meets: jax.Array  # bool


def meeting_boxes(c: Corridor, s0, fc, projected) -> Candidates:
    """The forecast boxes (`pdm.Forecast` [F, K]) meeting a path's corridor at each step [F, M]:
    of those whose centre lies near enough the path to meet it (`projected`: their (arc length,
    distance) on it [F, K]), the MEETING_SLOTS nearest along the path ahead of s0 - 1 m, the rest
    after them. Only the even steps the leader search reads are tested (odd ones repeat them)."""
    o_s, o_d = projected
    half_diagonal = 0.5 * jnp.hypot(fc.length, fc.width)
    reach = c.half_width * jnp.sqrt(2.0) + half_diagonal  # an end square's corner
    near = fc.valid & (o_d <= reach)  # [F, K]
    rank = jnp.where(near, jnp.where(o_s > s0 - 1.0, o_s, o_s + 1e6), jnp.inf)
    M = min(MEETING_SLOTS, fc.valid.shape[0])
    _, index = jax.lax.top_k(-rank[::2], M)  # [F/2, M]
    index = jnp.sort(index, axis=-1)  # ties go to the lowest slot, as the reference's loop
    xy = jnp.take_along_axis(fc.xy[::2], index[..., None], axis=1)
    corners = geometry.box_corners(xy, fc.yaw[index], fc.length[index], fc.width[index])
    meets = jax.vmap(jax.vmap(lambda q: box_meets(c, q)))(corners)
    meets &= jnp.take_along_axis(near[::2], index, axis=1)
    rep = lambda x: jnp.repeat(x, 2, axis=0)[: fc.xy.shape[0]]  # noqa: E731
    return Candidates(rep(index), rep(meets))


class RedLanes(NamedTuple):
    """The red route lanes PDM's observation holds: polygon edges [E] owned by a slot [R]."""

    a: jax.Array  # [E, 2] m
    b: jax.Array  # [E, 2] m
    owner: jax.Array  # [E] int32 slot, -1 for none
    centroid: jax.Array  # [R, 2] m, the polygon's centroid
    valid: jax.Array  # [R] bool


def red_route_lanes(scene: Scene, t, ignored, xy) -> RedLanes:
    """The lanes of the route's roadblocks whose light is red at step t but those `ignored` [L]
    (`View.red_within`), the RED_LANES whose baseline passes nearest the ego's centre xy [2]
    (`PDMObservation._get_traffic_light_geometries`)."""
    L = scene.lane_valid.shape[0]
    red = (lights_at(scene, t, ignored) == TrafficLight.RED) & scene.lane_on_route
    red &= scene.lane_valid
    d = geometry.segment_distance(xy, scene.seg_a, scene.seg_b)
    d = jnp.where(scene.seg_lane >= 0, d, jnp.inf)
    d = jax.ops.segment_min(d, jnp.maximum(scene.seg_lane, 0), num_segments=L)
    R = min(RED_LANES, L)
    _, lane = jax.lax.top_k(-jnp.where(red, d, jnp.inf), R)
    valid = red[lane]
    slot_of = (
        jnp.full(L, -1, jnp.int32)
        .at[lane]
        .set(jnp.where(valid, jnp.arange(R, dtype=jnp.int32), -1))
    )
    keep = slot_of >= 0
    order, owner = geometry.whole_rings(
        scene.edge_lane, keep, min(RED_EDGES, scene.edge_a.shape[0])
    )
    slot = jnp.where(owner >= 0, slot_of[jnp.maximum(owner, 0)], -1)
    present = jax.ops.segment_max((slot >= 0).astype(jnp.int32), jnp.maximum(slot, 0), R) > 0
    return RedLanes(
        scene.edge_a[order], scene.edge_b[order], slot, scene.lane_centroid[lane], valid & present
    )


def red_meeting(c: Corridor, red: RedLanes) -> jax.Array:
    """[R] which red lanes' polygons meet the corridor: an edge meets it, or the polygon holds the
    corridor's first vertex."""
    R = red.valid.shape[0]
    by_edge = jax.vmap(lambda p, q: segment_meets(c, p, q))(red.a, red.b) & (red.owner >= 0)
    meet = jax.ops.segment_max(by_edge.astype(jnp.int32), jnp.maximum(red.owner, 0), R) > 0
    holds = geometry.inside_polygons(c.start, red.a, red.b, red.owner, R, strict=False)
    return red.valid & c.some & (meet | holds)


def ego_box(pose: jax.Array) -> jax.Array:
    """The ego's box [..., 4, 2] at rear-axle poses [..., 3] (`CarFootprint.build_from_rear_axle`)."""
    h = pose[..., 2]
    centre = pose[..., :2] + dynamics.REAR_AXLE_TO_CENTRE * jnp.stack([jnp.cos(h), jnp.sin(h)], -1)
    length = jnp.full(h.shape, dynamics.EGO_LENGTH, pose.dtype)
    width = jnp.full(h.shape, dynamics.EGO_WIDTH, pose.dtype)
    return geometry.box_corners(centre, h, length, width)


class Ahead(NamedTuple):
    """The nearest candidate ahead of each proposal. [V] each."""

    found: jax.Array  # bool
    distance: jax.Array  # m, polygon distance from the ego's box
    red: jax.Array  # bool, a red lane (no speed)
    speed: jax.Array  # m/s along the ego's heading (0 for a static object or a red lane)


def nearest_ahead(pose, s, boxes, box_s, box_meets_, box_yaw, box_speed, red, red_s, red_meets_):
    """The nearest object ahead of V proposals at rear-axle poses [V, 3] and arc lengths s [V]:
    forecast boxes [M, 4, 2] (centre arc lengths [M], meeting the corridor [M], yaw and speed [M])
    and red lanes (`RedLanes`, centroid arc lengths [R], meeting [R]). Ties: boxes first, in slot
    order (the garage's order of its occupancy map: objects before red lights)."""
    ego = ego_box(pose)  # [V, 4, 2]
    box_ahead = box_meets_[None] & (box_s[None] > s[:, None])  # [V, M]
    d_box = geometry.quad_quad_distance(ego[:, None], boxes[None])
    d_box = jnp.where(box_ahead, d_box, jnp.inf)
    R = red_s.shape[0]
    edge = jax.vmap(lambda q: geometry.segment_quad_distance(red.a, red.b, q))(ego)  # [V, E]
    edge = jnp.where(red.owner >= 0, edge, jnp.inf)
    d_red = jax.vmap(lambda e: jax.ops.segment_min(e, jnp.maximum(red.owner, 0), num_segments=R))(
        edge
    )
    corner_in = geometry.inside_polygons(ego, red.a, red.b, red.owner, R, strict=False).any(-2)
    d_red = jnp.where(corner_in, 0.0, d_red)
    red_ahead = red_meets_[None] & (red_s[None] > s[:, None])
    d_red = jnp.where(red_ahead, d_red, jnp.inf)
    d = jnp.concatenate([d_box, d_red], -1)
    k = jnp.argmin(d, -1)
    M = box_s.shape[0]
    is_red = k >= M
    kb = jnp.minimum(k, M - 1)
    speed = box_speed[kb] * jnp.cos(box_yaw[kb] - pose[:, 2])
    found = jnp.isfinite(jnp.min(d, -1))
    return Ahead(
        found, jnp.take_along_axis(d, k[:, None], -1)[:, 0], is_red, jnp.where(is_red, 0, speed)
    )


def shared_fields(ahead: Ahead, s, path_end, shared: bool):
    """The leader records (place m, speed m/s, rear length m) [V] of one update for V proposals in
    order: each its own, or, `shared`, as the garage's one record that every proposal of a path
    writes in turn (a field a proposal does not set keeps the one before it)."""
    place = jnp.where(ahead.found, s + ahead.distance, path_end)
    sets_speed = ahead.found & ~ahead.red
    free = ~ahead.found
    rear = 0.5 * dynamics.EGO_LENGTH
    if not shared:
        return place, jnp.where(sets_speed, ahead.speed, 0.0), jnp.where(free, rear, 0.0)
    V = s.shape[0]
    last = jax.lax.cummax(jnp.where(sets_speed, jnp.arange(V), -1))
    speed = jnp.where(last >= 0, ahead.speed[jnp.maximum(last, 0)], 0.0)
    once_free = jax.lax.cummax(free.astype(jnp.int32)) > 0
    return place, speed, jnp.where(once_free, rear, 0.0)
