"""nuPlan's reactive agents (`IDMAgents`, `IDMAgentManager`, `IDMAgent`), ported to fixed shapes.

Every vehicle present at the start on a lane (`scene.agent_lane`, the builder's snapped start)
becomes an IDM agent that drives its own path, one tick at a time (`agents_step`), as the devkit's
`propagate_agents` does:

1. **route growth** (`IDMAgent.plan_route`): while less than 20 m + the target speed x 1.5 s of its
   path is left, the agent appends the lowest-curvature successor of its route's last lane that it
   may enter (a controlled lane only on green, an uncontrolled one always). A red light therefore
   ends the route, and the free-road gap below stops the agent at its end. The path is the devkit's
   list of states: what is left of it from the agent on, then the new lane's baseline, repeated
   states dropped, its progress counted from 0 again.
2. **the occupancy map**: the ego's box, the open-loop objects' boxes, every other agent's
   *projected footprint* (its box, and its path from L/2 behind it to L/2 + v T ahead buffered by
   W/2 with flat caps: the shape it stored after its last move; a box at the start), and the stop
   lines of the RED lane connectors on its route.
3. **the leader**: of the entries that intersect its path to go buffered by W/2 with flat caps,
   the nearest to its own stored footprint (shapely's polygon distance); its speed along the
   agent's heading (the ego: the rear-axle speed; open-loop objects and stop lines: 0). No such
   entry: the free-road case, a standing obstacle at its path's end (gap: what is left minus L/2).
4. **IDM**: the target speed becomes the route's last lane's limit (kept until a later lane has
   one; 10 m/s before any), one forward-Euler tick, then the agent stores its new footprint.

Agents move one after another in slot order (`sequential=True`, the devkit's dict order), each
seeing the footprints of the agents before it already moved, or all from the previous tick (the
parallel option). An agent farther than 100 m from the ego leaves for good.

Shapes are unions of quads and capsules (`geometry.Shape`), exact for shapely's flat-capped,
round-joined buffers. Three fixed caps bound the work and are counted when they cut a
computation short (`AgentsState.inexact`, reported by the CLI; 0 in the tests): the path buffer
(as many states as a lane may have, `bucket.lane_points`), the footprint's path (FOOTPRINT_POINTS states) and the leader
search, which measures exact distances to the CANDIDATES entries nearest by bounding circle among
those that may reach the corridor, and is exact when the nearest one found is no farther than
the next candidate's lower bound.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from str2_jax.data.scenario import TrafficLight
from str2_jax.sim import geometry
from str2_jax.sim.dynamics import wrap
from str2_jax.sim.geometry import Shape
from str2_jax.sim.idm import AGENT_IDM, IDMParams, idm_step
from str2_jax.sim.scene import NO_LIGHT, START, Scene

MIN_PATH_LENGTH = 20.0  # m: idm_agents' minimum_path_length
ROUTE_LANES = 5  # IDMAgent's max_route_len: the lanes its route remembers (for the stop lines)
AGENT_RADIUS = 100.0  # m: agents farther from the ego leave the simulation for good
FOOTPRINT_POINTS = 48  # states of a footprint's path at most
GROWTH_PER_STEP = 4  # lanes plan_route may append in one tick
CANDIDATES = 8  # entries whose exact distance the leader search measures
NEARBY = 64  # entries the leader search looks at closer (nearest the agent first)
REPEATED = 1e-8  # m: np.isclose(progress step, 0): a repeated path state
# The parallel update as one vmap over every agent slot (True), or as the sequential loop over the
# agents present against the previous tick's map (False); None: the vmap on accelerators only.
# The two are equal (tests/test_sim.py); on CPU the vmap moves the padded slots too, which ran 10x
# slower with 4 of 64 slots active (the sequential-vs-parallel test's road, 80 ticks: 67 against 4 s)
VECTORIZE_PARALLEL: bool | None = None


class AgentsState(NamedTuple):
    """The IDM agents of one scene. [A, ...] each; Q = the bucket's lane_points."""

    path: jax.Array  # [A, Q, 3] the path's states (x, y, heading), padded with the last
    path_s: jax.Array  # [A, Q] m, their progress (padded with the last)
    path_n: jax.Array  # [A] int32 states
    progress: jax.Array  # [A] m along the path (not clamped: the devkit's state)
    velocity: jax.Array  # [A] m/s
    target: jax.Array  # [A] m/s, the IDM policy's target speed
    route: jax.Array  # [A, ROUTE_LANES] int32 lanes, oldest first, -1 padding
    route_n: jax.Array  # [A] int32
    shape: Shape  # [A, ...] the agent's entry in the occupancy map
    active: jax.Array  # [A] bool
    inexact: jax.Array  # [A] int32: ticks where a cap cut its computation short


# ---------------------------------------------------------------------- paths (devkit lists)
def state_at(path: jax.Array, path_s: jax.Array, n: jax.Array, s: jax.Array) -> jax.Array:
    """The state (x, y, heading) [3] at progress s (clamped to the path): x and y linearly, the
    heading by the devkit's AngularInterpolator (unwrapped, linear, wrapped)."""
    s = jnp.clip(s, path_s[0], path_s[n - 1])
    k = jnp.clip(jnp.searchsorted(path_s, s, side="right") - 1, 0, jnp.maximum(n - 2, 0))
    k1 = jnp.minimum(k + 1, n - 1)
    s0, s1 = path_s[k], path_s[k1]
    w = jnp.where(s1 > s0, (s - s0) / jnp.where(s1 > s0, s1 - s0, 1.0), 0.0)
    xy = path[k, :2] + w * (path[k1, :2] - path[k, :2])
    h = path[k, 2] + w * wrap(path[k1, 2] - path[k, 2])
    return jnp.concatenate([xy, wrap(h)[None]])


def _progress(points: jax.Array, n: jax.Array) -> jax.Array:
    """`calculate_progress`: cumulative distances [Q] of states [Q, 3], padded with the last."""
    step = jnp.linalg.norm(jnp.diff(points[:, :2], axis=0), axis=-1)
    step = jnp.where(jnp.arange(1, points.shape[0]) < n, step, 0.0)
    return jnp.concatenate([jnp.zeros(1, points.dtype), jnp.cumsum(step)])


def trimmed(path, path_s, n, start, end, cap: int):
    """The devkit's `trim_path` (end given) or `trim_path_up_to_progress` (end None): the state at
    start, the states strictly between, the state at end; the last (first) two states where no
    state lies past start (before end). States [cap, 3] (padded with the last), their count, and
    whether cap cut them short."""
    Q = path.shape[0]
    idx = jnp.arange(Q)
    valid = idx < n
    front = valid & (path_s > start)
    i0 = jnp.argmax(front)
    if end is None:
        tail_any = jnp.asarray(True)
        inner = n - i0
        closing = 0
    else:
        tail = valid & (path_s < end)
        i1 = jnp.max(jnp.where(tail, idx, -1))
        tail_any = tail.any()
        inner = jnp.maximum(i1 - i0 + 1, 0)
        closing = 1
    count = 1 + inner + closing
    j = jnp.arange(cap)
    take = path[jnp.clip(i0 + j - 1, 0, Q - 1)]
    out = jnp.where((j >= 1)[:, None], take, state_at(path, path_s, n, start)[None])
    if end is not None:
        out = jnp.where((j == 1 + inner)[:, None], state_at(path, path_s, n, end)[None], out)
    # the devkit's edge cases: nothing past start -> the last two states; nothing before end ->
    # the first two
    last_two = path[jnp.clip(n - 2 + jnp.minimum(j, 1), 0, Q - 1)]
    first_two = path[jnp.minimum(j, 1)]
    out = jnp.where(front.any(), out, last_two)
    out = jnp.where(tail_any, out, first_two)
    count = jnp.where(front.any() & tail_any, count, 2)
    over = count > cap
    count = jnp.minimum(count, cap)
    out = jnp.where((j < count)[:, None], out, out[count - 1])
    return out, count, over


def _without_repeats(states: jax.Array, n: jax.Array, cap: int):
    """`create_path_from_se2`: a state followed by one at the same place (a progress step within
    REPEATED) dropped; the path's last state kept (see the README). States [cap, 3], their
    progress [cap], count, and whether cap cut them short."""
    N = states.shape[0]
    step = jnp.linalg.norm(jnp.diff(states[:, :2], axis=0), axis=-1)
    idx = jnp.arange(N)
    keep = (idx < n) & jnp.concatenate([step > REPEATED, jnp.ones(1, bool)])
    keep = keep | (idx == n - 1)
    slot = jnp.cumsum(keep) - 1
    count = keep.sum()
    out = jnp.zeros((cap, 3), states.dtype).at[jnp.where(keep, slot, cap)].set(states, mode="drop")
    over = count > cap
    count = jnp.minimum(count, cap)
    out = jnp.where((jnp.arange(cap) < count)[:, None], out, out[count - 1])
    return out, _progress(out, count), count, over


def path_with_lane(path, path_s, n, progress, lane_points, lane_n):
    """The devkit's new path after appending a lane: the path to go from progress, then the lane's
    baseline states (`lane_points` [Pl, 3], lane_n of them). (states, progress, count, cut)."""
    Q = path.shape[0]
    to_go, m, over = trimmed(path, path_s, n, progress, None, Q)
    Pl = lane_points.shape[0]
    j = jnp.arange(Q + Pl)
    joined = jnp.where(
        (j < m)[:, None],
        to_go[jnp.minimum(j, Q - 1)],
        lane_points[jnp.clip(j - m, 0, Pl - 1)],
    )
    out, s, count, cut = _without_repeats(joined, m + lane_n, Q)
    return out, s, count.astype(jnp.int32), over | cut


# ---------------------------------------------------------------------- shapes
def footprint(path, path_s, n, progress, velocity, length, width, p: IDMParams) -> tuple:
    """`IDMAgent.projected_footprint`: its box at the clamped progress, and its path from L/2
    behind to L/2 + v T ahead (clamped) buffered by W/2, flat caps. (Shape, cut short)."""
    lo, hi = path_s[0], path_s[n - 1]
    here = jnp.clip(progress, lo, hi)
    start = jnp.clip(here - length / 2, lo, hi)
    end = jnp.clip(here + length / 2 + velocity * p.headway, lo, hi)
    pts, count, over = trimmed(path, path_s, n, start, end, FOOTPRINT_POINTS)
    pose = state_at(path, path_s, n, here)
    box = geometry.box_corners(pose[:2], pose[2], length, width)
    buffered, cut = geometry.buffered_polyline(pts[:, :2], count, width / 2)
    return geometry.union(geometry.box_shape(box, jnp.asarray(True), 0), buffered), over | cut


def box_entry(corners: jax.Array, valid: jax.Array) -> Shape:
    """Boxes [..., 4, 2] as occupancy entries with a footprint's piece slots."""
    box = geometry.box_shape(corners, valid, FOOTPRINT_POINTS - 1)
    quads = 4 * geometry.END_SEGMENTS
    return geometry.union(box, geometry.empty_shape(corners.shape[:-2], quads, 0, corners.dtype))


def _bounding_circle(s: Shape) -> tuple[jax.Array, jax.Array]:
    """A circle (centre [..., 2], radius [...]) holding a shape: centred on its first quad."""
    c = s.quads[..., 0, :, :].mean(-2)
    corner = jnp.linalg.norm(s.quads - c[..., None, None, :], axis=-1).max(-1)
    q = jnp.where(s.quad_valid, corner, 0.0).max(-1)
    ends = jnp.maximum(
        jnp.linalg.norm(s.cap_a - c[..., None, :], axis=-1),
        jnp.linalg.norm(s.cap_b - c[..., None, :], axis=-1),
    )
    r = jnp.where(s.cap_valid, ends + s.cap_r, 0.0).max(-1, initial=0.0)
    return c, jnp.maximum(q, r)


class Occupancy(NamedTuple):
    """The occupancy map's entries as one agent sees them. [K, ...] each."""

    shape: Shape
    speed: jax.Array  # m/s, the entry's speed along its heading (0: standing)
    heading: jax.Array  # rad
    valid: jax.Array  # bool
    centre: jax.Array  # [K, 2] m, a circle holding the entry
    radius: jax.Array  # [K] m


def entries(shape: Shape, speed, heading, valid) -> Occupancy:
    """Occupancy entries [K] of shapes, with their bounding circles."""
    c, r = _bounding_circle(shape)
    return Occupancy(shape, speed, heading, valid, c, r)


def _concat(*parts: Occupancy) -> Occupancy:
    return jax.tree.map(lambda *x: jnp.concatenate(x), *parts)


def leader(occupancy: Occupancy, own: Shape, corridor: Shape, line: jax.Array, m, half_width, me):
    """(gap m, speed, heading, found, exact) of the nearest valid entry (not slot `me`) that
    intersects the corridor (`line` [Q, 3], its first m states, buffered by half_width), measured
    from the agent's own entry `own`: the speed and heading are the entry's.

    Three narrowing stages, each certified (`exact`): the NEARBY entries nearest the corridor's
    start among those whose bounding circles come within its length of it, those of them whose
    circles meet its polyline's half-width band, and the CANDIDATES nearest to `own` among those,
    whose exact distances are measured."""
    K = occupancy.valid.shape[0]
    c, r = occupancy.centre, occupancy.radius
    seg = jnp.arange(line.shape[0] - 1) < m - 1
    step = jnp.linalg.norm(line[1:, :2] - line[:-1, :2], axis=-1)
    reach = jnp.sum(jnp.where(seg, step, 0.0))
    ahead = jnp.linalg.norm(c - line[0, :2], axis=-1) - r - half_width
    maybe = occupancy.valid & (jnp.arange(K) != me) & (ahead <= reach)
    T = min(NEARBY, K)
    neg, nearby = jax.lax.top_k(-jnp.where(maybe, ahead, jnp.inf), T)
    exact = (T == K) | (jnp.sum(maybe) <= T)
    # an entry whose circle stays farther than the half width from the polyline cannot meet it
    d = geometry.point_segment_distance(c[nearby, None], line[None, :-1, :2], line[None, 1:, :2])
    band = jnp.min(jnp.where(seg, d, jnp.inf), axis=-1)
    possible = jnp.isfinite(neg) & (band - r[nearby] - half_width <= 0)
    own_c, own_r = _bounding_circle(own)
    bound = jnp.where(
        possible, jnp.linalg.norm(c[nearby] - own_c, axis=-1) - r[nearby] - own_r, jnp.inf
    )
    M = min(CANDIDATES, T)
    neg, pick = jax.lax.top_k(-bound, min(M + 1, T))
    lower, cand = -neg, nearby[pick[:M]]
    shapes = jax.tree.map(lambda x: x[cand], occupancy.shape)
    hits = jax.vmap(lambda s: geometry.shape_distance(s, corridor) <= 0.0)(shapes)
    dist = jax.vmap(lambda s: geometry.shape_distance(s, own))(shapes)
    dist = jnp.where(hits & jnp.isfinite(lower[:M]), dist, jnp.inf)
    k = jnp.argmin(dist)
    found = jnp.isfinite(dist[k])
    next_bound = lower[M] if T > M else jnp.inf
    # exact unless an entry left out could be nearer (or could be the only one)
    exact = exact & (~jnp.isfinite(next_bound) | (found & (dist[k] <= next_bound)))
    o = cand[k]
    return dist[k], occupancy.speed[o], occupancy.heading[o], found, exact


# ---------------------------------------------------------------------- the agents
def init_agents(scene: Scene) -> AgentsState:
    """The IDM agents at START: each snapped vehicle (`scene.agent_lane` >= 0) on its lane's
    baseline at the arc length it was snapped to, with its logged speed, target 10 m/s, its box
    there as its occupancy entry."""
    A = scene.agent_lane.shape[0]
    lane = jnp.maximum(scene.agent_lane, 0)
    active = scene.agent_lane >= 0
    Q = Pl = scene.lane_points.shape[1]  # an agent's path holds as many states as a lane may
    pts = scene.lane_points[lane]  # [A, Pl, 3]
    n = scene.lane_npoints[lane]
    if Q >= Pl:
        path = jnp.concatenate([pts, jnp.repeat(pts[:, -1:], Q - Pl, axis=1)], axis=1)
    else:
        path = pts[:, :Q]
    n = jnp.minimum(n, Q)
    path = jnp.where(
        (jnp.arange(Q) < n[:, None])[..., None], path, path[jnp.arange(A), n - 1][:, None]
    )
    path_s = jax.vmap(_progress)(path, n)
    size = scene.agent_size[:, START]
    progress = scene.agent_lane_s
    pose = jax.vmap(state_at)(path, path_s, n, progress)
    box = geometry.box_corners(pose[:, :2], pose[:, 2], size[:, 0], size[:, 1])
    velocity = jnp.linalg.norm(scene.agent_vel[:, START], axis=-1)
    return AgentsState(
        path=path,
        path_s=path_s,
        path_n=n.astype(jnp.int32),
        progress=progress,
        velocity=jnp.where(active, velocity, 0.0),
        target=jnp.full(A, AGENT_IDM.target_velocity, progress.dtype),
        route=jnp.full((A, ROUTE_LANES), -1, jnp.int32).at[:, 0].set(scene.agent_lane),
        route_n=active.astype(jnp.int32),
        shape=box_entry(box, active),
        active=active,
        inexact=jnp.zeros(A, jnp.int32),
    )


def agent_poses(state: AgentsState) -> jax.Array:
    """Box poses [A, 3] of the agents (at their clamped progress)."""
    return jax.vmap(state_at)(state.path, state.path_s, state.path_n, state.progress)


class _Agent(NamedTuple):
    """One agent's slice of AgentsState."""

    path: jax.Array
    path_s: jax.Array
    path_n: jax.Array
    progress: jax.Array
    velocity: jax.Array
    target: jax.Array
    route: jax.Array
    route_n: jax.Array
    shape: Shape
    inexact: jax.Array


def _get(state: AgentsState, i) -> _Agent:
    return _Agent(*(jax.tree.map(lambda x: x[i], getattr(state, f)) for f in _Agent._fields))


def _set(state: AgentsState, i, a: _Agent) -> AgentsState:
    return state._replace(
        **{
            f: jax.tree.map(lambda x, y: x.at[i].set(y), getattr(state, f), getattr(a, f))
            for f in _Agent._fields
        }
    )


def plan_route(
    scene: Scene, a: _Agent, lights: jax.Array, p: IDMParams
) -> tuple[_Agent, jax.Array]:
    """`IDMAgent.plan_route` at the lights [L] of the tick: (the agent, whether it was cut short)."""

    def wants(a: _Agent):
        to_go = a.path_s[a.path_n - 1] - a.progress
        end = a.route[jnp.maximum(a.route_n - 1, 0)]
        succ = scene.lane_successors[end]
        light = lights[jnp.maximum(succ, 0)]
        allowed = (succ >= 0) & ((light == NO_LIGHT) | (light == TrafficLight.GREEN))
        need = to_go < MIN_PATH_LENGTH + a.target * p.headway
        curvature = jnp.where(allowed, scene.lane_curvature[jnp.maximum(succ, 0)], jnp.inf)
        return need & allowed.any(), succ[jnp.argmin(curvature)]

    def grow(_, carry):
        a, cut = carry
        go, lane = wants(a)
        here = jnp.clip(a.progress, a.path_s[0], a.path_s[a.path_n - 1])
        path, path_s, n, over = path_with_lane(
            a.path, a.path_s, a.path_n, here, scene.lane_points[lane], scene.lane_npoints[lane]
        )
        full = a.route_n >= ROUTE_LANES
        route = jnp.where(full, jnp.roll(a.route, -1), a.route)
        route = route.at[jnp.minimum(a.route_n, ROUTE_LANES - 1)].set(lane)
        grown = a._replace(
            path=path,
            path_s=path_s,
            path_n=n,
            progress=jnp.zeros_like(a.progress),
            route=route,
            route_n=jnp.minimum(a.route_n + 1, ROUTE_LANES),
        )
        a = jax.tree.map(lambda x, y: jnp.where(go, x, y), grown, a)
        return a, cut | (go & over)

    a, cut = jax.lax.fori_loop(0, GROWTH_PER_STEP, grow, (a, jnp.asarray(False)))
    still, _ = wants(a)
    return a, cut | still


def _stop_lines(scene: Scene, a: _Agent, lights: jax.Array) -> Occupancy:
    """The stop lines of the RED lane connectors on the agent's route, as standing entries."""
    lanes = jnp.maximum(a.route, 0)
    red = (
        (jnp.arange(ROUTE_LANES) < a.route_n)
        & (lights[lanes] == TrafficLight.RED)
        & scene.lane_is_connector[lanes]
    )
    quads = scene.lane_stop[lanes].reshape(-1, 4, 2)  # [R * NS, 4, 2]
    valid = (red[:, None] & scene.lane_stop_valid[lanes]).reshape(-1)
    z = jnp.zeros(valid.shape, quads.dtype)
    return entries(box_entry(quads, valid), z, z, valid)


def turn(
    scene: Scene,
    a: _Agent,
    me: jax.Array,
    occupancy: Occupancy,
    lights: jax.Array,
    length: jax.Array,
    width: jax.Array,
    dt: float,
    p: IDMParams,
) -> _Agent:
    """One agent's turn of `propagate_agents`: route, stop lines, leader, IDM, new footprint."""
    a, cut = plan_route(scene, a, lights, p)
    seen = _concat(occupancy, _stop_lines(scene, a, lights))
    lo, hi = a.path_s[0], a.path_s[a.path_n - 1]
    here = jnp.clip(a.progress, lo, hi)
    to_go, m, over = trimmed(a.path, a.path_s, a.path_n, here, None, a.path.shape[0])
    corridor, cut_corridor = geometry.buffered_polyline(to_go[:, :2], m, width / 2)
    gap, speed, heading, found, exact = leader(seen, a.shape, corridor, to_go, m, width / 2, me)
    own_heading = state_at(a.path, a.path_s, a.path_n, here)[2]
    v_lead = jnp.where(found, speed * jnp.cos(wrap(heading - own_heading)), 0.0)
    gap = jnp.where(found, gap, a.path_s[a.path_n - 1] - a.progress - length / 2)
    end = a.route[jnp.maximum(a.route_n - 1, 0)]
    limit = scene.lane_limit[end]
    target = jnp.where(jnp.isfinite(limit) & (limit > 0), limit, a.target)
    progress, velocity = idm_step(a.progress, a.velocity, target, gap, v_lead, p, dt)
    # the devkit solves from progress 0 and adds: the same sum
    shape, cut_fp = footprint(a.path, a.path_s, a.path_n, progress, velocity, length, width, p)
    flagged = cut | over | cut_corridor | cut_fp | ~exact
    return a._replace(
        progress=progress,
        velocity=velocity,
        target=target,
        shape=shape,
        inexact=a.inexact + flagged.astype(jnp.int32),
    )


def agents_step(
    scene: Scene,
    state: AgentsState,
    t: jax.Array,
    ego_box: jax.Array,
    ego_speed: jax.Array,
    ego_heading: jax.Array,
    open_loop_boxes: jax.Array,
    open_loop_valid: jax.Array,
    dt: float,
    sequential: bool = True,
    p: IDMParams = AGENT_IDM,
) -> AgentsState:
    """The IDM agents from log step t to t + 1 (`IDMAgentManager.propagate_agents` at iteration
    t + 1): the ego's box at t (`ego_box` [4, 2]) with its rear-axle speed and heading, the
    open-loop objects' boxes [A, 4, 2] at t + 1, the lights at t + 1. Agents farther than
    AGENT_RADIUS from the ego's centre leave first."""
    size = scene.agent_size[:, START]  # an IDM agent keeps its size at the start
    length, width = size[:, 0], size[:, 1]
    lights = scene.lane_light[jnp.minimum(t + 1, scene.lane_light.shape[0] - 1)]
    centre = ego_box.mean(0)
    near = jnp.linalg.norm(agent_poses(state)[:, :2] - centre, axis=-1) <= AGENT_RADIUS
    state = state._replace(active=state.active & near)
    A = state.active.shape[0]
    zero = jnp.zeros(A, ego_box.dtype)
    fixed = _concat(
        entries(
            box_entry(ego_box[None], jnp.ones(1, bool)),
            jnp.abs(ego_speed)[None],
            ego_heading[None],
            jnp.ones(1, bool),
        ),
        entries(box_entry(open_loop_boxes, open_loop_valid), zero, zero, open_loop_valid),
    )

    def occupancy_of(st: AgentsState) -> Occupancy:
        pose = agent_poses(st)
        return _concat(entries(st.shape, st.velocity, pose[:, 2], st.active), fixed)

    def move(st: AgentsState, i, occupancy: Occupancy) -> _Agent:
        return turn(scene, _get(st, i), i, occupancy, lights, length[i], width[i], dt, p)

    if not sequential and _vectorized():
        occupancy = occupancy_of(state)
        moved = jax.vmap(lambda i: move(state, i, occupancy))(jnp.arange(A))
        keep = state.active
        merged = jax.tree.map(
            lambda x, y: jnp.where(keep.reshape(keep.shape + (1,) * (x.ndim - 1)), x, y),
            moved,
            _get(state, slice(None)),
        )
        return _set(state, slice(None), merged)

    # the active slots in slot order, each against the map as the agents before it left it
    # (sequential) or as the previous tick left it (parallel, on CPU: see VECTORIZE_PARALLEL)
    order = jnp.argsort(~state.active, stable=True)

    def body(j, carry):
        st, occupancy = carry
        i = order[j]
        a = move(st, i, occupancy)
        st = _set(st, i, a)
        if sequential:
            pose = state_at(a.path, a.path_s, a.path_n, a.progress)
            c, r = _bounding_circle(a.shape)
            occupancy = occupancy._replace(
                shape=jax.tree.map(lambda x, y: x.at[i].set(y), occupancy.shape, a.shape),
                speed=occupancy.speed.at[i].set(a.velocity),
                heading=occupancy.heading.at[i].set(pose[2]),
                centre=occupancy.centre.at[i].set(c),
                radius=occupancy.radius.at[i].set(r),
            )
        return st, occupancy

    new, _ = jax.lax.fori_loop(0, state.active.sum(), body, (state, occupancy_of(state)))
    return new


def _vectorized() -> bool:
    return jax.default_backend() != "cpu" if VECTORIZE_PARALLEL is None else VECTORIZE_PARALLEL
