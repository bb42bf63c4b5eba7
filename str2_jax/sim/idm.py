"""IDM: the intelligent driver model of nuPlan's reactive agents and of the centreline planners.

`idm_acceleration` is nuPlan's `IDMPolicy` (exponent 4; PDM's proposals use 10) and `idm_step` its
forward-Euler solve over one tick; nuPlan's reactive agents built on them are `agents.py`.

`leader_on_path` is the idm planner's leader rule (nuPlan's IDMPlanner; PDM-Closed's is
`pdm_leader`): the nearest thing ahead on a path, another road user whose box centre lies within half
their widths of the path, a controlled lane whose light is not green (a stop at its start), or the
end of the path.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from str2_jax.data.scenario import TrafficLight
from str2_jax.sim import geometry
from str2_jax.sim.scene import NO_LIGHT


class IDMParams(NamedTuple):
    target_velocity: float = 10.0  # m/s, where the lane has no speed limit
    min_gap: float = 1.0  # m, s0
    headway: float = 1.5  # s, T
    accel_max: float = 1.0  # m/s^2, a
    decel_max: float = 2.0  # m/s^2, b
    exponent: float = 4.0  # delta


AGENT_IDM = IDMParams()  # idm_agents_observation.yaml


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
