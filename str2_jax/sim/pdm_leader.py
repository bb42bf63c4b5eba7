"""PDM-Closed's leader rule (tuplan_garage's `PDMGenerator._update_leading_agents`): what the IDM
proposals along one path follow.

Once per path and planning step, the driving corridor (`corridor.corridor`): the path's vertices with arc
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

The corridor's geometry and the red route lanes: `corridor`.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from str2_jax.sim import dynamics, geometry
from str2_jax.sim.corridor import Corridor, box_meets, ego_box, red_distances

CORRIDOR_SECONDS = 8.0  # s: the garage's trajectory horizon (80 poses x 0.1 s) at the top speed
MEETING_SLOTS = 16  # forecast boxes per path and step tested against the corridor, nearest first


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
    d_red = red_distances(ego, red)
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
