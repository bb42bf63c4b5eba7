"""IDM: the intelligent driver model of nuPlan's reactive agents and of the centreline planners.

`idm_acceleration` is nuPlan's `IDMPolicy` (exponent 4; PDM's proposals use 10) and `idm_step` its
forward-Euler solve over one tick; nuPlan's reactive agents built on them are `agents.py`.

The leaders they follow: nuPlan's agents' in `agents.py`, the IDMPlanner's in
`planners.idm_planner_leader`, PDM-Closed's in `pdm_leader` (the last two along a `corridor`).
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp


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
