"""What the planner sees and what moves: observations of the other road users, the simulated step
and the rollout over a whole scenario (one `lax.scan`, vmapped over a batch of scenes).

Time: sample i is log step START + i. A scenario of N = `scene.horizon` iterations yields N - 1
history samples (nuPlan's history: its last iteration is never recorded), the first the logged
state; the expert (the log) has N.

The state also carries the two memories of PDM-Closed's observation (the road users the ego has
touched, the red lanes that held it), which its planners read from the `View`: the interface
`planner(scene, view)` is stateless, and both follow from the history alone.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp

from str2_jax.data.scenario import DT, AgentType, TrafficLight
from str2_jax.sim import agents, dynamics, geometry
from str2_jax.sim.scene import NO_LIGHT, OPEN_LOOP, SIM_STEPS, START, Scene

OPEN_LOOP_TYPES = OPEN_LOOP

STATIC_TYPES = (
    AgentType.CONE,
    AgentType.BARRIER,
    AgentType.CONSTRUCTION_ZONE,
    AgentType.GENERIC_STATIC,
)
PLAN_STEPS = 80  # a plan is 8 s of rear-axle poses every DT after the current one


class Boxes(NamedTuple):
    """The other road users at one step, [A] each (one slot per log agent)."""

    xy: jax.Array  # [A, 2] m, box centres
    yaw: jax.Array  # [A] rad
    velocity: jax.Array  # [A, 2] m/s, world frame
    length: jax.Array  # [A] m
    width: jax.Array  # [A] m
    valid: jax.Array  # [A] bool: present at this step
    static: jax.Array  # [A] bool: an object nuPlan gives no velocity (cones, barriers, ...)


class Trajectory(NamedTuple):
    """A plan: rear-axle poses [PLAN_STEPS + 1, 3] (x, y, heading) every DT from now, of which the
    first `num_valid` count (a log ending early)."""

    poses: jax.Array
    num_valid: jax.Array


class View(NamedTuple):
    """What a planner gets at one step (the `planner(scene, view) -> Trajectory` interface)."""

    t: jax.Array  # [] int32, the log step
    ego: dynamics.EgoState
    agents: Boxes
    #: [A] bool, the road users whose box met the ego's footprint at an earlier step: what
    #: PDM-Closed's observation remembers and stops seeing (`PDMObservation.collided_track_ids`)
    touched: jax.Array
    #: [L] bool, the route lanes whose polygon held the ego's footprint while their light was red,
    #: at an earlier step: red lights PDM-Closed's observation ignores from then on (the same list)
    red_within: jax.Array


Planner = Callable[[Scene, View], Trajectory]


class SimState(NamedTuple):
    t: jax.Array  # [] int32, the log step of this sample
    ego: dynamics.EgoState
    agents: agents.AgentsState  # reactive mode only (inactive in log replay)
    # the two memories of PDM-Closed's observation, kept by the world because the planner
    # interface is stateless (they follow from the history alone, not from the planner's insides)
    touched: jax.Array  # [A] bool, View.touched
    red_within: jax.Array  # [L] bool, View.red_within


class Sample(NamedTuple):
    """One history sample (the scan's output: [S, ...] per scene)."""

    ego: dynamics.EgoState
    agents: Boxes
    plan: jax.Array  # [PLAN_STEPS + 1, 3] the plan made at this step (rear axle)


def _is(types: jax.Array, options) -> jax.Array:
    return jnp.isin(types, jnp.asarray([int(o) for o in options]))


def log_boxes(scene: Scene, t: jax.Array) -> Boxes:
    """Every logged road user at log step t."""
    static = _is(scene.agent_type, STATIC_TYPES)
    return Boxes(
        xy=scene.agent_xy[:, t],
        yaw=scene.agent_yaw[:, t],
        velocity=jnp.where(static[:, None], 0.0, scene.agent_vel[:, t]),
        length=scene.agent_size[:, t, 0],
        width=scene.agent_size[:, t, 1],
        valid=scene.agent_valid[:, t] & (t < scene.num_steps),
        static=static,
    )


def observe(scene: Scene, state: SimState, reactive: bool) -> Boxes:
    """The road users at the state's step: the log (non-reactive), or the IDM agents plus the
    open-loop objects of the log (reactive; other vehicles and bicycles are absent)."""
    logged = log_boxes(scene, state.t)
    if not reactive:
        return logged
    pose = agents.agent_poses(state.agents)
    heading = jnp.stack([jnp.cos(pose[:, 2]), jnp.sin(pose[:, 2])], -1)
    t0 = jnp.asarray(START)
    size = scene.agent_size[:, t0]
    open_loop = _is(scene.agent_type, OPEN_LOOP_TYPES) & logged.valid
    on = state.agents.active
    pick = lambda a, b: jnp.where(on.reshape(on.shape + (1,) * (a.ndim - 1)), a, b)  # noqa: E731
    return Boxes(
        xy=pick(pose[:, :2], logged.xy),
        yaw=pick(pose[:, 2], logged.yaw),
        velocity=pick(heading * state.agents.velocity[:, None], logged.velocity),
        length=pick(size[:, 0], logged.length),
        width=pick(size[:, 1], logged.width),
        valid=on | open_loop,
        static=logged.static,
    )


def initial_state(scene: Scene) -> SimState:
    """The logged ego at START as nuPlan's initial state (speed along its heading, acceleration by
    central differences of the logged speed) and the IDM agents there."""
    t = jnp.asarray(START)
    yaw = scene.ego_yaw[t]
    heading = jnp.stack([jnp.cos(yaw), jnp.sin(yaw)])
    speed = lambda k: scene.ego_vel[k] @ heading  # noqa: E731
    accel = (speed(t + 1) - speed(t - 1)) / (2 * DT)
    ego = dynamics.ego_from_centre(scene.ego_xy[t], yaw, speed(t), accel)
    return SimState(
        t=t,
        ego=ego,
        agents=agents.init_agents(scene),
        touched=jnp.zeros(scene.agent_type.shape, bool),
        red_within=jnp.zeros(scene.lane_valid.shape, bool),
    )


def view(scene: Scene, state: SimState, reactive: bool) -> View:
    """What the planner gets at the state's step."""
    agents_now = observe(scene, state, reactive)
    return View(state.t, state.ego, agents_now, state.touched, state.red_within)


def lights_at(scene: Scene, t: jax.Array, ignored: jax.Array | None = None) -> jax.Array:
    """The lanes' light states at step t [L] (the log's last beyond it), NO_LIGHT for the lanes
    `ignored` [L] (`View.red_within`: the red lights PDM-Closed's observation has dropped)."""
    lights = scene.lane_light[jnp.minimum(t, scene.lane_light.shape[0] - 1)]
    return lights if ignored is None else jnp.where(ignored, NO_LIGHT, lights)


def within_red(scene: Scene, t: jax.Array, ego: dynamics.EgoState) -> jax.Array:
    """[L] bool: the route lanes red at step t whose polygon holds the ego's footprint (shapely's
    `within`, as the garage tests it)."""
    L = scene.lane_valid.shape[0]
    inside = geometry.quad_within_polygons(
        _ego_box(ego), scene.edge_a, scene.edge_b, scene.edge_lane, L
    )
    return (
        inside & (lights_at(scene, t) == TrafficLight.RED) & scene.lane_on_route & scene.lane_valid
    )


def touching(ego: dynamics.EgoState, boxes: Boxes) -> jax.Array:
    """[A] bool: the road users whose box meets the ego's footprint (shapely's `intersects`)."""
    return geometry.boxes_overlap(_ego_box(ego), _box_corners(boxes)) & boxes.valid


def _ego_box(ego: dynamics.EgoState) -> jax.Array:
    c = ego.centre()
    size = jnp.asarray([dynamics.EGO_LENGTH, dynamics.EGO_WIDTH], c.dtype)
    return geometry.box_corners(c[:2], c[2], size[0], size[1])


def _box_corners(boxes: Boxes) -> jax.Array:
    return geometry.box_corners(boxes.xy, boxes.yaw, boxes.length, boxes.width)


def step(
    scene: Scene, state: SimState, plan: Trajectory, reactive: bool, sequential: bool = True
) -> SimState:
    """One tick: the ego tracks the plan (LQR + bicycle), the IDM agents react to the ego as it was,
    the step advances."""
    ego = dynamics.track_and_propagate(state.ego, plan.poses, plan.num_valid)
    touched = state.touched | touching(state.ego, observe(scene, state, reactive))
    red_within = state.red_within | within_red(scene, state.t, state.ego)
    moved = state.agents
    if reactive:
        nxt = jnp.minimum(state.t + 1, scene.agent_xy.shape[1] - 1)
        logged = log_boxes(scene, nxt)
        open_loop = _box_corners(logged)
        moved = agents.agents_step(
            scene,
            moved,
            state.t,
            _ego_box(state.ego),
            state.ego.velocity,
            state.ego.heading,
            open_loop,
            logged.valid & _is(scene.agent_type, OPEN_LOOP_TYPES),
            DT,
            sequential,
        )
    return SimState(t=state.t + 1, ego=ego, agents=moved, touched=touched, red_within=red_within)


def rollout(
    scene: Scene,
    planner: Planner,
    reactive: bool,
    sequential: bool = True,
    steps: int = SIM_STEPS - 1,
) -> Sample:
    """The whole closed loop of one scene: `steps` history samples [S, ...] (those at or past
    `scene.horizon - 1` are computed but not scored)."""

    def body(state: SimState, _):
        seen = view(scene, state, reactive)
        plan = planner(scene, seen)
        record = Sample(ego=state.ego, agents=seen.agents, plan=plan.poses)
        return step(scene, state, plan, reactive, sequential), record

    _, samples = jax.lax.scan(body, initial_state(scene), None, length=steps)
    return samples
