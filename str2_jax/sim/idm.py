"""IDM: the intelligent driver model of nuPlan's reactive agents and of the centreline planners.

`idm_acceleration` is nuPlan's `IDMPolicy` (exponent 4; PDM's proposals use 10) and `idm_step` its
forward-Euler solve over one tick. `agents_step` moves every IDM agent of a scene one tick along its
precomputed lane path (`scene.path`), either one after another (`sequential=True`: nuPlan's order,
each agent seeing the agents before it already moved) or all at once from the previous tick (the
parallel option).

The leader of an agent is the nearest thing ahead on its path: another agent or the ego whose box
centre lies within half their widths of the path, a controlled lane whose light is not green (a stop
at its start), or the end of the path. This is the textbook IDM on lane paths; nuPlan's own search
(the nearest polygon to the agent's forward-extended footprint among those touching its path
corridor) differs in its geometry, and the README lists the difference.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from str2_jax.data.scenario import AgentType, TrafficLight
from str2_jax.sim import geometry
from str2_jax.sim.scene import NO_LIGHT, START, Scene


class IDMParams(NamedTuple):
    target_velocity: float = 10.0  # m/s, where the lane has no speed limit
    min_gap: float = 1.0  # m, s0
    headway: float = 1.5  # s, T
    accel_max: float = 1.0  # m/s^2, a
    decel_max: float = 2.0  # m/s^2, b
    exponent: float = 4.0  # delta


AGENT_IDM = IDMParams()  # idm_agents_observation.yaml
AGENT_RADIUS = 100.0  # m: agents farther from the ego leave the simulation for good


def idm_acceleration(v, v_target, gap, v_lead, p: IDMParams):
    """dv/dt (m/s^2) of the IDM for speed v, target speed, gap to the leader (m) and its speed."""
    s_star = (
        p.min_gap + v * p.headway + v * (v - v_lead) / (2.0 * jnp.sqrt(p.accel_max * p.decel_max))
    )
    s_alpha = jnp.maximum(gap, p.min_gap)
    return p.accel_max * (1.0 - (v / v_target) ** p.exponent - (s_star / s_alpha) ** 2)


def idm_step(progress, v, v_target, gap, v_lead, p: IDMParams, dt: float):
    """One forward-Euler tick (nuPlan's `solve_forward_euler_idm_policy`): progress by v dt, speed by
    the clipped acceleration, never below 0."""
    acc = jnp.clip(idm_acceleration(v, v_target, gap, v_lead, p), -p.decel_max, p.accel_max)
    return progress + dt * v, jnp.maximum(v + dt * acc, 0.0)


class Obstacles(NamedTuple):
    """Boxes an IDM follower must not run into. [K] each."""

    xy: jax.Array  # [K, 2] m, box centres
    yaw: jax.Array  # [K] rad
    speed: jax.Array  # [K] m/s, along yaw (0 for what nuPlan treats as static)
    length: jax.Array  # [K] m
    width: jax.Array  # [K] m
    valid: jax.Array  # [K] bool


def leader_on_path(
    path: jax.Array,
    path_s: jax.Array,
    path_valid: jax.Array,
    path_light: jax.Array,
    s: jax.Array,
    length: jax.Array,
    width: jax.Array,
    obstacles: Obstacles,
    skip: jax.Array,
    projected: tuple[jax.Array, jax.Array] | None = None,
):
    """(gap m, leader speed m/s along the follower's heading) for a follower at arc length s on a
    path [P, 3] (arc lengths [P], valid [P], per-point lane light [P], NO_LIGHT where uncontrolled).
    Obstacles with `skip` [K] are ignored (the follower itself). `projected`: the obstacles' (arc
    length, distance) on the path [K] each, when the caller has them already."""
    if projected is None:
        projected = geometry.project_on_path(obstacles.xy, path[:, :2], path_s, path_valid)
    o_s, o_d = projected
    n = jnp.maximum(path_valid.sum(), 1)
    end = path_s[n - 1]
    heading_here = geometry.interpolate_path(path, path_s, path_valid, s)[..., 2]
    on_path = (o_d <= 0.5 * (width + obstacles.width)) & (o_s > s) & (o_s < end) & ~skip
    gaps = jnp.where(
        on_path & obstacles.valid, o_s - s - 0.5 * length - 0.5 * obstacles.length, jnp.inf
    )
    k = jnp.argmin(gaps)
    v_lead = obstacles.speed[k] * jnp.cos(obstacles.yaw[k] - heading_here)  # the follower's heading
    # a stop at the start of the first controlled lane ahead whose light is not green
    stop_here = (path_light != NO_LIGHT) & (path_light != TrafficLight.GREEN) & path_valid
    ahead = path_s > s + 0.5 * length
    first_stop = jnp.min(jnp.where(stop_here & ahead, path_s, jnp.inf))
    stop_gap = first_stop - s - 0.5 * length
    end_gap = end - s - 0.5 * length
    gap = jnp.minimum(jnp.minimum(gaps[k], stop_gap), end_gap)
    v = jnp.where(gaps[k] <= jnp.minimum(stop_gap, end_gap), v_lead, 0.0)
    return gap, v


class AgentsState(NamedTuple):
    """The IDM agents of one scene. [A] each."""

    progress: jax.Array  # m along the agent's path
    velocity: jax.Array  # m/s
    active: jax.Array  # bool: an IDM agent still in the simulation


def init_agents(scene: Scene, t: jax.Array) -> AgentsState:
    """IDM agents at log step t (the first simulated step): the vehicles valid then with a lane path,
    at the start of their path (their snapped position) with their logged speed."""
    vel = scene.agent_vel[:, t]
    active = (
        scene.path_valid[:, 0] & scene.agent_valid[:, t] & (scene.agent_type == AgentType.VEHICLE)
    )
    return AgentsState(
        progress=jnp.zeros(active.shape, vel.dtype),
        velocity=jnp.where(active, jnp.linalg.norm(vel, axis=-1), 0.0),
        active=active,
    )


def agent_poses(scene: Scene, state: AgentsState) -> jax.Array:
    """Box poses [A, 3] of the IDM agents on their paths."""
    return jax.vmap(geometry.interpolate_path)(
        scene.path, scene.path_s, scene.path_valid, state.progress
    )


def agents_step(
    scene: Scene,
    state: AgentsState,
    t: jax.Array,
    ego_obstacle: Obstacles,
    open_loop: Obstacles,
    dt: float,
    sequential: bool = True,
    p: IDMParams = AGENT_IDM,
) -> AgentsState:
    """The IDM agents one tick on, from log step t to t + 1: each follows its leader among the other
    agents, the ego (its state at t: agents react to the previous ego), the open-loop objects at
    t + 1, red lights at t + 1 and its path's end. Agents farther than AGENT_RADIUS from the ego
    leave for good (tested before they move, as nuPlan does)."""
    size = scene.agent_size[:, START]  # an IDM agent keeps its size at the start
    length, width = size[:, 0], size[:, 1]
    lights = scene.lane_light[jnp.minimum(t + 1, scene.lane_light.shape[0] - 1)]
    path_light = jnp.where(scene.path_lane >= 0, lights[jnp.maximum(scene.path_lane, 0)], NO_LIGHT)
    seg_limit = jnp.where(
        scene.path_lane >= 0, scene.lane_limit[jnp.maximum(scene.path_lane, 0)], jnp.nan
    )
    A = state.progress.shape[0]
    near = jnp.linalg.norm(agent_poses(scene, state)[:, :2] - ego_obstacle.xy[0], axis=-1)
    state = state._replace(active=state.active & (near <= AGENT_RADIUS))

    def obstacles_of(st: AgentsState) -> Obstacles:
        pose = agent_poses(scene, st)
        agents = Obstacles(pose[:, :2], pose[:, 2], st.velocity, length, width, st.active)
        return jax.tree.map(lambda *x: jnp.concatenate(x), agents, ego_obstacle, open_loop)

    def move(st: AgentsState, i, obstacles: Obstacles):
        skip = jnp.arange(obstacles.valid.shape[0]) == i
        gap, v_lead = leader_on_path(
            scene.path[i],
            scene.path_s[i],
            scene.path_valid[i],
            path_light[i],
            st.progress[i],
            length[i],
            width[i],
            obstacles,
            skip,
        )
        # the limit of the lane under the agent (nuPlan reads its route's last segment)
        last = jnp.maximum(scene.path_valid[i].sum() - 1, 0)
        k = jnp.clip(jnp.searchsorted(scene.path_s[i], st.progress[i], side="right") - 1, 0, last)
        limit = seg_limit[i, k]
        v_target = jnp.where(jnp.isfinite(limit) & (limit > 0), limit, p.target_velocity)
        return idm_step(st.progress[i], st.velocity[i], v_target, gap, v_lead, p, dt)

    if sequential:
        # the active agents in slot order (nuPlan's): the loop runs over them alone, as the others'
        # turns change nothing
        order = jnp.argsort(~state.active, stable=True)

        def body(j, carry):
            st, obstacles = carry
            i = order[j]
            prog, vel = move(st, i, obstacles)
            st = st._replace(
                progress=st.progress.at[i].set(prog), velocity=st.velocity.at[i].set(vel)
            )
            # only agent i moved: its slot of the obstacles is all that changes
            pose = geometry.interpolate_path(
                scene.path[i], scene.path_s[i], scene.path_valid[i], prog
            )
            obstacles = obstacles._replace(
                xy=obstacles.xy.at[i].set(pose[:2]),
                yaw=obstacles.yaw.at[i].set(pose[2]),
                speed=obstacles.speed.at[i].set(vel),
            )
            return st, obstacles

        count = state.active.sum()
        new, _ = jax.lax.fori_loop(0, count, body, (state, obstacles_of(state)))
    else:
        obstacles = obstacles_of(state)
        prog, vel = jax.vmap(lambda i: move(state, i, obstacles))(jnp.arange(A))
        new = state._replace(
            progress=jnp.where(state.active, prog, state.progress),
            velocity=jnp.where(state.active, vel, state.velocity),
        )
    return new
