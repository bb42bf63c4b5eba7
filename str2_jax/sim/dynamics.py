"""The ego's motion in closed loop: nuPlan's LQR tracker on its kinematic bicycle model.

A port of nuplan-devkit's `TwoStageController` (`tracker/lqr.py`, `tracker/tracker_utils.py`,
`motion_model/kinematic_bicycle.py`) with the closed-loop challenge's parameters, as pure jittable
functions of one ego (vmap them over scenarios or candidates). The reference point is the middle of
the rear axle; the box centre is `REAR_AXLE_TO_CENTRE` ahead of it.

Where this differs from the devkit, on purpose:
- the step is exactly DT = 0.1 s (the Scenario grid) where nuPlan uses the log's microsecond
  timestamps (0.0999... s and jitter);
- the velocity and curvature profiles are solved with `jnp.linalg.solve`, not `pinv` (they agree to
  ~1e-12 relative, the systems are well conditioned);
- a trajectory shorter than its array (a log ending) is masked, which gives the same fit as the
  devkit's shorter least squares (the masked unknowns meet only the smoothness penalties, which they
  zero).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from str2_jax.data.scenario import DT

# Pacifica (nuPlan's `get_pacifica_parameters`)
EGO_LENGTH = 5.176  # m, front_length 4.049 + rear_length 1.127
EGO_WIDTH = 2.297  # m
WHEEL_BASE = 3.089  # m
REAR_AXLE_TO_CENTRE = 1.461  # m, length / 2 - rear_length

# KinematicBicycleModel defaults
MAX_STEERING_ANGLE = np.pi / 3  # rad
ACCEL_TIME_CONSTANT = 0.2  # s
STEERING_TIME_CONSTANT = 0.05  # s

# lqr_tracker.yaml
Q_LONGITUDINAL = 10.0
R_LONGITUDINAL = 1.0
Q_LATERAL = (1.0, 10.0, 0.0)  # lateral error, heading error, steering angle
R_LATERAL = 1.0
TRACKING_HORIZON = 10  # steps of DT: the controllers look 1 s ahead
JERK_PENALTY = 1e-4
CURVATURE_RATE_PENALTY = 1e-2
INITIAL_CURVATURE_PENALTY = 1e-10
STOPPING_GAIN = 0.5
STOPPING_VELOCITY = 0.2  # m/s
MASKED_RIDGE = 1e-12  # on the profile unknowns past a trajectory's valid poses


class EgoState(NamedTuple):
    """The ego at one step (each field [] or batched). Rear-axle pose; body-frame longitudinal speed."""

    x: jax.Array  # m, rear axle
    y: jax.Array  # m
    heading: jax.Array  # rad
    velocity: jax.Array  # m/s, longitudinal (the lateral one is 0 after the first step)
    acceleration: jax.Array  # m/s^2, longitudinal: the low-pass filter's state
    steering_angle: jax.Array  # rad: the low-pass filter's state
    steering_rate: jax.Array  # rad/s
    yaw_rate: jax.Array  # rad/s
    yaw_acceleration: jax.Array  # rad/s^2

    def centre(self) -> jax.Array:
        """[..., 3] the box centre (x, y, heading)."""
        return jnp.stack(
            [
                self.x + REAR_AXLE_TO_CENTRE * jnp.cos(self.heading),
                self.y + REAR_AXLE_TO_CENTRE * jnp.sin(self.heading),
                self.heading,
            ],
            axis=-1,
        )


def wrap(a: jax.Array) -> jax.Array:
    """The devkit's principal value: angles to [-pi, pi) by the modulo form."""
    return (a + jnp.pi) % (2 * jnp.pi) - jnp.pi


def rear_axle(centre: jax.Array) -> jax.Array:
    """Rear-axle poses [..., 3] of box-centre poses [..., 3] (x, y, heading)."""
    h = centre[..., 2]
    return jnp.stack(
        [
            centre[..., 0] - REAR_AXLE_TO_CENTRE * jnp.cos(h),
            centre[..., 1] - REAR_AXLE_TO_CENTRE * jnp.sin(h),
            h,
        ],
        -1,
    )


def ego_from_centre(xy: jax.Array, yaw: jax.Array, velocity: jax.Array, acceleration: jax.Array):
    """An EgoState from a logged box-centre pose, as nuPlan's initial state: steering angle, yaw rate
    and their derivatives 0, the logged longitudinal speed and acceleration (body frame)."""
    zero = jnp.zeros_like(yaw)
    return EgoState(
        x=xy[..., 0] - REAR_AXLE_TO_CENTRE * jnp.cos(yaw),
        y=xy[..., 1] - REAR_AXLE_TO_CENTRE * jnp.sin(yaw),
        heading=yaw,
        velocity=velocity,
        acceleration=acceleration,
        steering_angle=zero,
        steering_rate=zero,
        yaw_rate=zero,
        yaw_acceleration=zero,
    )


# ---------------------------------------------------------------------- the motion model
def propagate(state: EgoState, accel_cmd: jax.Array, steering_rate_cmd: jax.Array, dt: float = DT):
    """One step of the kinematic bicycle (`KinematicBicycleModel.propagate_state`).

    The commands pass a first-order low-pass (backward Euler of tau x' = u - x, tau 0.2 s for the
    acceleration and 0.05 s for the steering angle); the pose integrates by forward Euler with the
    old speed, heading and steering angle, the speed with the filtered acceleration; the steering
    angle is clipped after the integration (nothing else is).
    """
    accel = dt / (dt + ACCEL_TIME_CONSTANT) * (accel_cmd - state.acceleration) + state.acceleration
    ideal_steer = dt * steering_rate_cmd + state.steering_angle
    steer_f = (
        dt / (dt + STEERING_TIME_CONSTANT) * (ideal_steer - state.steering_angle)
        + state.steering_angle
    )
    steer_rate = (steer_f - state.steering_angle) / dt
    v, h = state.velocity, state.heading
    yaw_rate_used = v * jnp.tan(state.steering_angle) / WHEEL_BASE
    new_v = v + accel * dt
    new_steer = jnp.clip(
        state.steering_angle + steer_rate * dt, -MAX_STEERING_ANGLE, MAX_STEERING_ANGLE
    )
    new_yaw_rate = new_v * jnp.tan(new_steer) / WHEEL_BASE
    return EgoState(
        x=state.x + v * jnp.cos(h) * dt,
        y=state.y + v * jnp.sin(h) * dt,
        heading=wrap(h + yaw_rate_used * dt),
        velocity=new_v,
        acceleration=accel,
        steering_angle=new_steer,
        steering_rate=steer_rate,
        yaw_rate=new_yaw_rate,
        yaw_acceleration=(new_yaw_rate - state.yaw_rate) / dt,
    )


# ---------------------------------------------------------------------- the tracker
def jerk_difference(m: int, kind: str = "devkit", dtype=None) -> jax.Array:
    """[m - 2, m] the jerk penalty's difference operator on the unknowns (v_0, a_0 .. a_{m-2}):
    "devkit" a_{i+1} - a_i (tracker_utils' banded matrix); "garage" tuplan_garage's
    batch_lqr_utils, whose second slice assignment overwrites the first, leaving -a_i on every
    row and + a_{m-2} on the last one only: a ridge on the accelerations, not a jerk penalty."""
    i = jnp.arange(m - 2)
    diff = jnp.zeros((m - 2, m), dtype).at[i, i + 1].set(-1.0)
    if kind == "devkit":
        return diff.at[i, i + 2].set(1.0)
    if kind == "garage":
        return diff.at[m - 3, m - 1].set(1.0)
    raise ValueError(f"jerk_difference: 'devkit' or 'garage', not {kind!r}")


def fit_profiles(poses: jax.Array, num_valid: jax.Array, dt: float = DT, kind: str = "devkit"):
    """Velocity and curvature profiles [N - 1] of a rear-axle pose sequence [N, 3] (x, y, heading)
    sampled every `dt` s, of which the first `num_valid` (>= 2) count
    (`get_velocity_curvature_profiles_with_derivatives_from_poses`; `kind`: whose jerk difference,
    `jerk_difference`).

    Velocity: v_k = v_0 + dt sum_{j<k} a_j fitted to the displacements dx_k = dt v_k cos(theta_k),
    dy_k = dt v_k sin(theta_k), with JERK_PENALTY on (a_{i+1} - a_i)^2. Curvature: dpsi_k =
    dt v_k kappa_k, kappa_k = kappa_0 + dt sum_{j<k} kappa'_j, with CURVATURE_RATE_PENALTY on the
    kappa'_j^2 (and 1e-10 on kappa_0^2).
    """
    n = poses.shape[0]
    m = n - 1
    d = poses[1:] - poses[:-1]
    row_ok = (jnp.arange(m) < num_valid - 1).astype(poses.dtype)  # displacement k is measured
    dx, dy, dpsi = d[:, 0] * row_ok, d[:, 1] * row_ok, wrap(d[:, 2]) * row_ok
    theta = poses[:-1, 2]
    k, j = jnp.arange(m)[:, None], jnp.arange(m)[None, :]
    lower = ((j >= 1) & (j <= k)).astype(poses.dtype)
    basis = jnp.where(j == 0, dt, dt * dt * lower) * row_ok[:, None]  # [m, m]: v_k in the unknowns
    ax, ay = jnp.cos(theta)[:, None] * basis, jnp.sin(theta)[:, None] * basis
    diff = jerk_difference(m, kind, poses.dtype)
    # a tiny ridge on the unknowns no valid displacement reaches keeps the system regular when only
    # 2 poses count (the smoothness penalties alone leave a constant free); they are 0 otherwise
    unmeasured = (jnp.arange(m) >= num_valid - 1).astype(poses.dtype) * MASKED_RIDGE
    h = ax.T @ ax + ay.T @ ay + JERK_PENALTY * diff.T @ diff + jnp.diag(unmeasured)
    z = jnp.linalg.solve(h, ax.T @ dx + ay.T @ dy)
    v = z[0] + jnp.concatenate([jnp.zeros(1, poses.dtype), jnp.cumsum(z[1:] * dt)])

    a2 = jnp.where(j == 0, v[:, None] * dt, v[:, None] * dt * dt * (j <= k)) * row_ok[:, None]
    q = jnp.full(m, CURVATURE_RATE_PENALTY, poses.dtype).at[0].set(INITIAL_CURVATURE_PENALTY)
    w = jnp.linalg.solve(a2.T @ a2 + jnp.diag(q), a2.T @ dpsi)
    kappa = w[0] + jnp.concatenate([jnp.zeros(1, poses.dtype), jnp.cumsum(w[1:] * dt)])
    return v, kappa


def track(state: EgoState, poses: jax.Array, num_valid: jax.Array, dt: float = DT):
    """The LQR tracker's commands (acceleration m/s^2, steering rate rad/s) for a rear-axle reference
    [N, 3] that starts at the current time, every `dt` s (`LQRTracker.track_trajectory`).

    Both controllers are the devkit's one-shot terminal-state least squares over TRACKING_HORIZON
    steps, not Riccati recursions: the longitudinal one holds the acceleration and drives v to the
    reference speed 1 s ahead; the lateral one holds the steering rate and drives the lateral and
    heading errors (linearised about the velocity and curvature profiles) to 0. Below
    STOPPING_VELOCITY (both now and in the reference) a proportional brake takes over.
    """
    v_profile, kappa_profile = fit_profiles(poses, num_valid, dt)
    return commands(state, poses[0], v_profile, kappa_profile, jnp.asarray(0), num_valid - 2, dt)


def commands(
    state: EgoState,
    ref_pose: jax.Array,
    v_profile: jax.Array,
    kappa_profile: jax.Array,
    k: jax.Array,
    last: jax.Array,
    dt: float = DT,
):
    """The LQR's (acceleration, steering rate) at reference index k of fitted profiles [M] (valid to
    index `last`), against the reference pose [3] of that index. `track` calls it at k = 0 on a
    fresh fit; PDM's proposal simulator fits once and steps k (tuplan_garage's BatchLQRTracker)."""
    dtype = v_profile.dtype
    ref_x, ref_y, ref_h = ref_pose[0], ref_pose[1], ref_pose[2]
    ex, ey = state.x - ref_x, state.y - ref_y
    lateral = -ex * jnp.sin(ref_h) + ey * jnp.cos(ref_h)
    heading_error = wrap(state.heading - ref_h)
    v0 = state.velocity
    v_ref = v_profile[jnp.minimum(k + TRACKING_HORIZON, last)]
    kappa_ref = kappa_profile[jnp.minimum(k + jnp.arange(TRACKING_HORIZON), last)]

    horizon_s = TRACKING_HORIZON * dt
    gain = Q_LONGITUDINAL * horizon_s / (Q_LONGITUDINAL * horizon_s**2 + R_LONGITUDINAL)
    accel = -gain * (v0 - v_ref)

    v_lin = v0 + jnp.concatenate(
        [jnp.zeros(1, dtype), jnp.cumsum(jnp.full(TRACKING_HORIZON - 1, accel * dt))]
    )

    def compose(carry, vk_kappa):
        a_mat, b_vec, g_vec = carry
        vk, kk = vk_kappa
        phi = jnp.array(
            [[1.0, vk * dt, 0.0], [0.0, 1.0, vk * dt / WHEEL_BASE], [0.0, 0.0, 1.0]],
            dtype,
        )
        b = jnp.array([0.0, 0.0, dt], dtype)
        g = jnp.array([0.0, -vk * kk * dt, 0.0], dtype)
        return (phi @ a_mat, phi @ b_vec + b, phi @ g_vec + g), None

    eye = jnp.eye(3, dtype=dtype)
    zero3 = jnp.zeros(3, dtype)
    (a_mat, b_vec, g_vec), _ = jax.lax.scan(compose, (eye, zero3, zero3), (v_lin, kappa_ref))
    x0 = jnp.stack([lateral, heading_error, state.steering_angle]).astype(dtype)
    e = a_mat @ x0 + g_vec
    e = e.at[1].set(wrap(e[1])).at[2].set(wrap(e[2]))
    q = jnp.asarray(Q_LATERAL, dtype)
    steering_rate = -(b_vec * q) @ e / ((b_vec * q) @ b_vec + R_LATERAL)

    stop = (v_ref <= STOPPING_VELOCITY) & (v0 <= STOPPING_VELOCITY)
    accel = jnp.where(stop, -STOPPING_GAIN * (v0 - v_ref), accel)
    steering_rate = jnp.where(stop, 0.0, steering_rate)
    return accel, steering_rate


def track_and_propagate(state: EgoState, poses: jax.Array, num_valid: jax.Array, dt: float = DT):
    """One closed-loop ego step: the tracker's commands for the plan, through the bicycle."""
    accel, steering_rate = track(state, poses, num_valid, dt)
    return propagate(state, accel, steering_rate, dt)
