"""Planners behind one interface, `planner(scene, view) -> Trajectory` (jittable, per scene):

- `log_replay`: the logged future (the ceiling);
- `constant_velocity`: straight on at the current speed;
- `idm`: nuPlan's IDMPlanner (the floor): IDM speeds along its breadth-first path (`idm_route`).

PDM-Closed (proposals around the centreline, scored) builds on `idm.idm_step` and `metrics`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from str2_jax.data.scenario import DT
from str2_jax.sim import dynamics, geometry, idm
from str2_jax.sim.scene import NO_LIGHT, START, Scene
from str2_jax.sim.world import PLAN_STEPS, Trajectory, View, _obstacles, lights_at

#: the `idm` planner's version, in its reports (`simulate.planner_version`). 1: along the Scenario's
#: route lanes joined end to end; 2: along nuPlan's breadth-first path (`idm_route`)
IDM_VERSION = 2
IDM_PLANNER = idm.IDMParams(decel_max=3.0)  # idm_planner.yaml
IDM_PLANNER_STEP = 0.5  # s: the devkit's IDMPlanner plans 16 samples 0.5 s apart
IDM_PLANNER_RADIUS = 40.0  # m: obstacles it considers


def log_replay(scene: Scene, view: View) -> Trajectory:
    """The ego's logged future from the current step, 8 s (shorter where the log ends)."""
    k = view.t + jnp.arange(PLAN_STEPS + 1)
    kk = jnp.minimum(k, scene.num_steps - 1)
    centre = jnp.concatenate([scene.ego_xy[kk], scene.ego_yaw[kk][:, None]], -1)
    return Trajectory(
        dynamics.rear_axle(centre), jnp.minimum(PLAN_STEPS + 1, scene.num_steps - view.t)
    )


def constant_velocity(scene: Scene, view: View) -> Trajectory:
    """Straight along the current heading at the current speed."""
    e = view.ego
    dist = e.velocity * DT * jnp.arange(PLAN_STEPS + 1)
    poses = jnp.stack(
        [
            e.x + dist * jnp.cos(e.heading),
            e.y + dist * jnp.sin(e.heading),
            jnp.full_like(dist, e.heading),
        ],
        -1,
    )
    return Trajectory(poses, jnp.asarray(PLAN_STEPS + 1))


def idm_planner(scene: Scene, view: View) -> Trajectory:
    """nuPlan's IDMPlanner: along its breadth-first path (`scene.centreline`, `idm_route`), IDM
    speeds behind the nearest obstacle on it (objects within 40 m, not forecast; lights not green;
    the path's end), 16 samples 0.5 s apart interpolated to DT. Target speed: the path's first lane's
    limit (10 m/s unknown) or the ego's logged starting speed if higher, fixed for the scenario."""
    path, path_s, valid = scene.centreline, scene.centreline_s, scene.centreline_valid
    lights = lights_at(scene, view.t)
    owner = scene.centreline_lane
    path_light = jnp.where(owner >= 0, lights[jnp.maximum(owner, 0)], NO_LIGHT)
    centre = view.ego.centre()
    s0, _ = geometry.project_on_path(centre[:2], path[:, :2], path_s, valid)
    limit = scene.centreline_speed[0]
    start_speed = jnp.linalg.norm(scene.ego_vel[START])
    v_target = jnp.maximum(jnp.where(jnp.isfinite(limit) & (limit > 0), limit, 10.0), start_speed)
    obstacles = _obstacles(view.agents)
    near = jnp.linalg.norm(obstacles.xy - centre[:2], axis=-1) < IDM_PLANNER_RADIUS
    obstacles = obstacles._replace(valid=obstacles.valid & near)
    length = jnp.asarray(dynamics.EGO_LENGTH, centre.dtype)
    width = jnp.asarray(dynamics.EGO_WIDTH, centre.dtype)
    skip = jnp.zeros(obstacles.valid.shape, bool)

    def tick(carry, _):
        s, v = carry
        gap, v_lead = idm.leader_on_path(
            path, path_s, valid, path_light, s, length, width, obstacles, skip
        )
        s, v = idm.idm_step(s, v, v_target, gap, v_lead, IDM_PLANNER, IDM_PLANNER_STEP)
        return (s, v), s

    n_coarse = round(PLAN_STEPS * DT / IDM_PLANNER_STEP)
    _, s_coarse = jax.lax.scan(
        tick, (s0, jnp.maximum(view.ego.velocity, 0.0)), None, length=n_coarse
    )
    s_coarse = jnp.concatenate([s0[None], s_coarse])
    t_fine = jnp.arange(PLAN_STEPS + 1) * DT
    s_fine = jnp.interp(t_fine, jnp.arange(n_coarse + 1) * IDM_PLANNER_STEP, s_coarse)
    poses = geometry.interpolate_path(path, path_s, valid, s_fine)
    return Trajectory(dynamics.rear_axle(poses), jnp.asarray(PLAN_STEPS + 1))


def _pdm_closed(scene: Scene, view: View) -> Trajectory:
    from str2_jax.sim.pdm import pdm_closed

    return pdm_closed(scene, view)


PLANNERS = {
    "log_replay": log_replay,
    "constant_velocity": constant_velocity,
    "idm": idm_planner,
    "pdm_closed": _pdm_closed,
}
