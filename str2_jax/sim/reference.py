"""A slow, per-step numpy float64 + shapely reference of the closed loop and its score.

The batched JAX simulator (`world`, `dynamics`, `idm`, `planners`, `metrics`) is checked against
this module (`tests/test_sim_reference.py`). It is written from nuplan-devkit's definitions, as
modified by the documented deviations (`simulate.DEVIATIONS` and the sim modules' docstrings), with
plain Python loops over steps, agents and samples, and with its own geometry: shapely polygons,
`contains`, `intersects`, `distance` and `line_locate_point` where the JAX code uses edge lists,
crossing counts and separating axes. It imports no JAX and no JAX module of the simulator; the host
preprocessing (`scene.scene_arrays`: nuPlan's filter of the vehicles
whose snapped box overlaps another at START, their start lanes, the lanes' baseline states and
curvature, the planners' paths (`idm_route`, `pdm_route`), the per-lane speed limits,
successors and lights; `scene.lane_polygon`) is shared on purpose.

Where the JAX code knowingly departs from the devkit, or departs from it without saying so, this
reference follows the JAX code and says so in a comment marked "JAX:", so that the two agree; the
devkit transcription is kept where they agree (the tracker is the devkit's float64 code with its
`np.linalg.pinv`, the step exactly DT).

    history = rollout(scenario, "idm", reactive=True)
    scores = score(scenario, history)          # or simulate(scenario, "idm", True)
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import shapely
from scipy.signal import savgol_filter

from str2_jax.data.scenario import DT, AgentType, MapType, Scenario, TrafficLight
from str2_jax.sim.scene import NO_LIGHT, START, lane_polygon, scene_arrays

# ---------------------------------------------------------------------- constants (the devkit's)
# Pacifica (get_pacifica_parameters)
EGO_WIDTH = 2.297
FRONT_LENGTH, REAR_LENGTH = 4.049, 1.127
EGO_LENGTH = FRONT_LENGTH + REAR_LENGTH
WHEEL_BASE = 3.089
REAR_AXLE_TO_CENTRE = EGO_LENGTH / 2 - REAR_LENGTH
# kinematic_bicycle_model defaults
MAX_STEERING_ANGLE = np.pi / 3
ACCEL_TIME_CONSTANT, STEERING_TIME_CONSTANT = 0.2, 0.05
# lqr_tracker.yaml
Q_LONGITUDINAL, R_LONGITUDINAL = [10.0], [1.0]
Q_LATERAL, R_LATERAL = [1.0, 10.0, 0.0], [1.0]
DISCRETIZATION_TIME = 0.1
TRACKING_HORIZON = 10
JERK_PENALTY, CURVATURE_RATE_PENALTY, INITIAL_CURVATURE_PENALTY = 1e-4, 1e-2, 1e-10
STOPPING_GAIN, STOPPING_VELOCITY = 0.5, 0.2
# IDM (idm_agents_observation.yaml; idm_planner.yaml)
AGENT_IDM = dict(target_velocity=10.0, min_gap=1.0, headway=1.5, accel_max=1.0, decel_max=2.0)
PLANNER_IDM = dict(target_velocity=10.0, min_gap=1.0, headway=1.5, accel_max=1.0, decel_max=3.0)
IDM_EXPONENT = 4.0
AGENT_RADIUS = 100.0
PLANNER_RADIUS = 40.0
PLANNER_SAMPLES, PLANNER_INTERVAL = 16, 0.5
PLAN_POSES = 81  # the plan: now and 80 poses every DT
OPEN_LOOP = {
    AgentType.PEDESTRIAN,
    AgentType.CONE,
    AgentType.BARRIER,
    AgentType.CONSTRUCTION_ZONE,
    AgentType.GENERIC_STATIC,
}
STATIC = {AgentType.CONE, AgentType.BARRIER, AgentType.CONSTRUCTION_ZONE, AgentType.GENERIC_STATIC}
# metrics
VRU = {AgentType.PEDESTRIAN, AgentType.BICYCLE}
OBJECTS = STATIC
COMFORT_BOUNDS = {
    "lon_acceleration": (-4.05, 2.40),
    "lat_acceleration": (-4.89, 4.89),
    "lon_jerk": (-4.13, 4.13),
    "jerk": (-8.37, 8.37),
    "yaw_rate": (-0.95, 0.95),
    "yaw_acceleration": (-1.93, 1.93),
}
PLANNER_NAMES = ("log_replay", "constant_velocity", "idm", "pdm_closed")
EGO_FIELDS = (
    "x",
    "y",
    "heading",
    "velocity",
    "acceleration",
    "steering_angle",
    "steering_rate",
    "yaw_rate",
    "yaw_acceleration",
)


def principal_value(a):
    """The devkit's angle wrap to [-pi, pi): ((a + pi) % 2 pi) - pi."""
    return (a + np.pi) % (2 * np.pi) - np.pi


def box_corners(cx: float, cy: float, yaw: float, length: float, width: float) -> np.ndarray:
    """[4, 2] corners FL, RL, RR, FR (OrientedBox.all_corners)."""
    c, s = math.cos(yaw), math.sin(yaw)
    hl, hw = length / 2, width / 2
    u, n = np.array([c, s]) * hl, np.array([-s, c]) * hw
    p = np.array([cx, cy])
    return np.stack([p + u + n, p - u + n, p - u - n, p + u - n])


def box(cx, cy, yaw, length, width) -> shapely.Polygon:
    return shapely.Polygon(box_corners(cx, cy, yaw, length, width))


def in_collision(a: tuple, b: tuple) -> bool:
    """`in_collision` of two boxes (cx, cy, yaw, length, width): the centres nearer than the sum
    of the half-diagonals, then shapely's `intersects` (touching counts)."""
    radius = (math.hypot(a[3], a[4]) + math.hypot(b[3], b[4])) / 2
    if not math.hypot(a[0] - b[0], a[1] - b[1]) < radius:
        return False
    return bool(box(*a).intersects(box(*b)))


# ---------------------------------------------------------------------- paths
class Path:
    """A polyline of points [n, 2] with an arc length per point `s` [n] (nominal: the route
    centreline's points are 1 m apart along the lanes they were sampled from, their chords slightly
    less). Positions between points are linear in s; a pose's heading is its segment's."""

    def __init__(self, xy: np.ndarray, s: np.ndarray):
        self.xy = np.asarray(xy, np.float64)
        self.s = np.asarray(s, np.float64)
        self.line = shapely.LineString(self.xy)
        d = np.diff(self.xy, axis=0)
        self.heading = np.arctan2(d[:, 1], d[:, 0])  # [n - 1]
        self.chord = np.r_[0.0, np.cumsum(np.hypot(d[:, 0], d[:, 1]))]  # shapely's arc length

    @property
    def end(self) -> float:
        return float(self.s[-1])

    def segment(self, s: float) -> int:
        """The segment holding arc length s (a point on a vertex takes the segment after it)."""
        return min(max(int(np.searchsorted(self.s, s, side="right")) - 1, 0), len(self.s) - 2)

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(arc length, distance) [K] of points [K, 2] at their nearest point on the path."""
        pts = shapely.points(np.asarray(points, np.float64).reshape(-1, 2))
        along = shapely.line_locate_point(self.line, pts)  # chord arc length
        dist = shapely.distance(self.line, pts)
        k = np.clip(np.searchsorted(self.chord, along, side="right") - 1, 0, len(self.s) - 2)
        return self.s[k] + (along - self.chord[k]), dist

    def pose(self, s: float) -> tuple[float, float, float]:
        """(x, y, heading) at arc length s, clamped to the path."""
        s = min(max(s, 0.0), self.end)
        k = self.segment(s)
        s0, s1 = self.s[k], self.s[k + 1]
        w = (s - s0) / (s1 - s0) if s1 > s0 else 0.0
        p = self.xy[k] + w * (self.xy[k + 1] - self.xy[k])
        return float(p[0]), float(p[1]), float(self.heading[k])


# ---------------------------------------------------------------------- the world
def _ring(points: np.ndarray) -> np.ndarray | None:
    """A closed ring's points [n, 2] in float64 without the repeated first point (as
    scene._ring_edges keeps it), None for fewer than 3."""
    r = np.asarray(points, np.float64)
    if len(r) >= 2 and np.allclose(r[0], r[-1]):
        r = r[:-1]
    return r if len(r) >= 3 else None


def _polygons(m, kind: MapType) -> list:
    """The map's polygons of one type (shapely)."""
    rings = (_ring(m.element(int(e))) for e in m.of_type(kind))
    return [shapely.Polygon(r) for r in rings if r is not None]


def _holding(polygons: list, points: np.ndarray) -> np.ndarray:
    """[K, n] which of the polygons hold each point [K, 2] strictly (shapely `contains`)."""
    out = np.zeros((len(points), len(polygons)), bool)
    for k, poly in enumerate(polygons):
        out[:, k] = shapely.contains_xy(poly, points[:, 0], points[:, 1])
    return out


class World:
    """Everything the loop and the score read of one scenario, unpadded (host-side arrays from
    `scene_arrays`, polygons with shapely)."""

    def __init__(self, scenario: Scenario):
        scene, bucket = scene_arrays(scenario)
        self.scenario, self.scene, self.bucket = scenario, scene, bucket
        m = scenario.map
        self.A = scenario.agents.num - 1
        self.T = int(scene.num_steps)
        self.horizon = int(scene.horizon)
        self.S = self.horizon - 1
        A = self.A
        f = lambda x: np.asarray(x, np.float64)  # noqa: E731
        self.ego_xy, self.ego_yaw, self.ego_vel = (
            f(scene.ego_xy),
            f(scene.ego_yaw),
            f(scene.ego_vel),
        )
        self.xy, self.yaw, self.vel = (
            f(scene.agent_xy[:A]),
            f(scene.agent_yaw[:A]),
            f(scene.agent_vel[:A]),
        )
        self.size, self.valid = f(scene.agent_size[:A]), np.asarray(scene.agent_valid[:A], bool)
        self.types = [AgentType(int(k)) for k in scene.agent_type[:A]]
        self.static = np.array([k in STATIC for k in self.types], bool)
        self.open_loop = np.array([k in OPEN_LOOP for k in self.types], bool)

        # lanes (the scene's order)
        self.lanes = m.of_type(MapType.LANE, MapType.LANE_CONNECTOR)
        L = self.L = len(self.lanes)
        self.polygons, self.rings, self.baselines = [], [], []
        for e in self.lanes:
            ring = lane_polygon(scenario, int(e))
            poly = shapely.Polygon(ring)
            if not poly.is_valid:
                poly = shapely.make_valid(poly)
            shapely.prepare(poly)
            self.polygons.append(poly)
            self.rings.append(shapely.LinearRing(ring))
            self.baselines.append(shapely.LineString(m.element(int(e)).astype(np.float64)))
        # each lane's roadblock: (an id, its polygon); one without a polygon: the lane's own
        self.roadblock = []
        for i, e in enumerate(self.lanes):
            parent = int(m.parent[e])
            ring = _ring(m.element(parent)) if parent >= 0 else None
            if ring is not None:
                poly = shapely.Polygon(ring)
                self.roadblock.append((parent, poly if poly.is_valid else shapely.make_valid(poly)))
            else:
                self.roadblock.append((-1 - i, self.polygons[i]))
        self.successors = [[int(j) for j in scene.lane_successors[i] if j >= 0] for i in range(L)]
        self.predecessors = [[i for i in range(L) if j in self.successors[i]] for j in range(L)]
        self.is_connector = [bool(c) for c in scene.lane_is_connector[:L]]
        self.on_route = [bool(c) for c in scene.lane_on_route[:L]]
        self.lane_speed = f(scene.lane_speed[:L])  # speed compliance's limits
        self.lane_limit = f(scene.lane_limit[:L])  # the lanes' own (the IDM agents' targets)
        self.lane_light = np.asarray(scene.lane_light)  # [T_bucket, L_bucket]

        # the drivable area: its rings (as scene._ring_edges keeps them)
        self.drivable = _polygons(m, MapType.DRIVABLE_AREA)
        self.even_odd = bool(scene.drive_even_odd)
        self.carparks = _polygons(m, MapType.CARPARK_AREA)
        # the intersections (a point strictly inside one of them is in a junction)
        self.intersections = _polygons(m, MapType.INTERSECTION)

        # paths
        C = int(scene.centreline_valid.sum())
        self.centreline = Path(scene.centreline[:C, :2], scene.centreline_s[:C])
        self.centreline_lane = np.asarray(scene.centreline_lane[:C])
        self.centreline_speed = f(scene.centreline_speed[:C])
        C = int(scene.pdm_centreline_valid.sum())  # PDM-Closed's (`pdm_route`, built on the host)
        self.pdm_centreline = Path(scene.pdm_centreline[:C, :2], scene.pdm_centreline_s[:C])
        # the IDM agents' lanes: baseline states, curvature, stop-line polygons
        self.lane_states = [
            np.asarray(scene.lane_points[i, : int(scene.lane_npoints[i])], np.float64)
            for i in range(L)
        ]
        self.lane_curvature = f(scene.lane_curvature[:L])
        stops = [
            shapely.Polygon(m.element(int(e)).astype(np.float64))
            for e in m.of_type(MapType.STOP_LINE)
        ]
        self.stop_lines: list[list] = [[] for _ in range(L)]
        for i in range(L):
            if not self.is_connector[i]:
                continue
            near = [self.polygons[i], *(self.polygons[j] for j in self.predecessors[i])]
            self.stop_lines[i] = [g for g in stops if any(g.intersects(p) for p in near)]
        self.agent_lane = np.asarray(scene.agent_lane[:A])
        self.agent_lane_s = f(scene.agent_lane_s[:A])

    # -- map queries
    def lanes_holding(self, points: np.ndarray) -> np.ndarray:
        """[K, L] which lane polygons hold each point strictly (shapely `contains`)."""
        return _holding(self.polygons, np.asarray(points, np.float64).reshape(-1, 2))

    def in_drivable(self, p) -> bool:
        n = sum(bool(poly.contains(shapely.Point(p))) for poly in self.drivable)
        return n % 2 == 1 if self.even_odd else n > 0

    def in_intersection(self, p) -> bool:
        pt = shapely.Point(p)
        return any(bool(poly.contains(pt)) for poly in self.intersections)

    def drivable_distance(self, p) -> float:
        """Distance to the drivable area's boundary (a point outside it: to the area)."""
        pt = shapely.Point(p)
        return min((poly.exterior.distance(pt) for poly in self.drivable), default=np.inf)


# ---------------------------------------------------------------------- the ego: tracker + bicycle
class Ego(NamedTuple):
    x: float
    y: float
    heading: float
    velocity: float
    acceleration: float
    steering_angle: float
    steering_rate: float
    yaw_rate: float
    yaw_acceleration: float

    def centre(self) -> tuple[float, float, float]:
        d = REAR_AXLE_TO_CENTRE
        return (
            self.x + d * math.cos(self.heading),
            self.y + d * math.sin(self.heading),
            self.heading,
        )


def rear_axle(cx: float, cy: float, h: float) -> tuple[float, float, float]:
    d = REAR_AXLE_TO_CENTRE
    return cx - d * math.cos(h), cy - d * math.sin(h), h


def initial_ego(w: World) -> Ego:
    """The logged ego at START (nuPlan's initial state: the logged speed along the heading, the
    logged acceleration, steering and yaw rates 0). JAX: the record has no acceleration, it is the
    central difference of the logged speed along the heading at START."""
    yaw = float(w.ego_yaw[START])
    u = np.array([math.cos(yaw), math.sin(yaw)])
    speed = lambda k: float(w.ego_vel[k] @ u)  # noqa: E731
    accel = (speed(START + 1) - speed(START - 1)) / (2 * DT)
    x, y, h = rear_axle(float(w.ego_xy[START, 0]), float(w.ego_xy[START, 1]), yaw)
    return Ego(x, y, h, speed(START), accel, 0.0, 0.0, 0.0, 0.0)


def _banded_difference_matrix(number_rows: int) -> np.ndarray:
    banded = -1.0 * np.eye(number_rows + 1, dtype=np.float64)[:-1, :]
    for ind in range(len(banded)):
        banded[ind, ind + 1] = 1.0
    return banded


def _garage_banded_difference_matrix(number_rows: int) -> np.ndarray:
    """tuplan_garage's batch_lqr_utils version, transcribed (its second assignment overwrites the
    first)."""
    banded = np.zeros((number_rows, number_rows + 1), dtype=np.float64)
    eye = np.eye(number_rows, dtype=np.float64)
    banded[:, 1:] = eye
    banded[:, :-1] = -eye
    return banded


def velocity_curvature_profiles(
    poses: np.ndarray, dt: float = DISCRETIZATION_TIME, garage: bool = False
):
    """(velocity [N - 1], curvature [N - 1]) of rear-axle poses [N, 3]
    (`get_velocity_curvature_profiles_with_derivatives_from_poses`, transcribed; `garage`: with
    tuplan_garage's difference matrix)."""
    diff = np.diff(poses, axis=0)
    xy_displacements = diff[:, :2]
    heading_displacements = principal_value(diff[:, 2])
    heading_profile = poses[:-1, 2]
    M = len(xy_displacements)

    y = xy_displacements.flatten()
    A = np.zeros((2 * M, M), dtype=np.float64)
    for k, heading in enumerate(heading_profile):
        r = 2 * k
        A[r : r + 2, 0] = np.array([np.cos(heading) * dt, np.sin(heading) * dt])
        if k > 0:
            A[r : r + 2, 1 : 1 + k] = np.array(
                [[np.cos(heading) * dt**2], [np.sin(heading) * dt**2]]
            )
    banded = (_garage_banded_difference_matrix if garage else _banded_difference_matrix)(M - 2)
    R = np.block([np.zeros((len(banded), 1)), banded])
    z = np.linalg.pinv(A.T @ A + JERK_PENALTY * R.T @ R) @ A.T @ y
    velocity = z[0] + np.insert(np.cumsum(z[1:] * dt), 0, 0.0)

    A = np.tri(M, dtype=np.float64)
    A[:, 0] = velocity * dt
    for k, v in enumerate(velocity):
        if k > 0:
            A[k, 1:] *= v * dt**2
    Q = CURVATURE_RATE_PENALTY * np.eye(M)
    Q[0, 0] = INITIAL_CURVATURE_PENALTY
    q = np.linalg.pinv(A.T @ A + Q) @ A.T @ heading_displacements
    curvature = q[0] + np.insert(np.cumsum(q[1:] * dt), 0, 0.0)
    return velocity, curvature


def _one_step_lqr(x0, ref, Q, R, A, B, g, angle_indices=()) -> np.ndarray:
    error = A @ x0 + g - ref
    for i in angle_indices:
        error[i] = principal_value(error[i])  # angle_diff(e, 0, 2 pi)
    return -np.linalg.inv(B.T @ Q @ B + R) @ B.T @ Q @ error


def track(ego: Ego, poses: np.ndarray) -> tuple[float, float]:
    """The LQR tracker's (acceleration, steering rate) commands for a rear-axle plan [N, 3] that
    starts now, every 0.1 s (`LQRTracker.track_trajectory`; times relative to now)."""
    dt = DISCRETIZATION_TIME
    times_s = np.arange(len(poses)) * 100000 / 1e6
    velocity, curvature = velocity_curvature_profiles(poses)
    t0 = 0.0
    v_ref = float(np.interp(t0 + TRACKING_HORIZON * dt, times_s[:-1], velocity))
    k_ref = np.interp([t0 + x * dt for x in range(TRACKING_HORIZON)], times_s[:-1], curvature)
    return _lqr_commands(ego, poses[0], v_ref, k_ref)


def _lqr_commands(ego: Ego, ref_pose, v_ref: float, k_ref) -> tuple[float, float]:
    """The LQR's (acceleration, steering rate) against a reference pose, the reference speed at the
    horizon and the TRACKING_HORIZON reference curvatures (the devkit's one-shot terminal LQR)."""
    dt = DISCRETIZATION_TIME
    ex, ey, hr = ego.x - ref_pose[0], ego.y - ref_pose[1], ref_pose[2]
    lateral = -ex * math.sin(hr) + ey * math.cos(hr)
    heading_error = principal_value(ego.heading - hr)
    v0 = ego.velocity
    if v_ref <= STOPPING_VELOCITY and v0 <= STOPPING_VELOCITY:
        return -STOPPING_GAIN * (v0 - v_ref), 0.0
    accel = _one_step_lqr(
        np.array([v0]),
        np.array([v_ref]),
        np.diag(Q_LONGITUDINAL),
        np.diag(R_LONGITUDINAL),
        np.array([1.0]),
        np.array([TRACKING_HORIZON * dt]),
        np.zeros(1),
    )
    accel = float(np.asarray(accel).reshape(-1)[0])
    v_lin = v0 + np.r_[0.0, np.cumsum(np.full(TRACKING_HORIZON - 1, accel * dt))]
    A, B, g = np.eye(3), np.zeros((3, 1)), np.zeros(3)
    b = np.zeros((3, 1))
    b[2] = dt
    for v, kappa in zip(v_lin, k_ref, strict=True):
        phi = np.eye(3)
        phi[0, 1] = v * dt
        phi[1, 2] = v * dt / WHEEL_BASE
        affine = np.zeros(3)
        affine[1] = -v * kappa * dt
        A, B, g = phi @ A, phi @ B + b, phi @ g + affine
    x_lat = np.array([lateral, heading_error, ego.steering_angle], dtype=np.float64)
    rate = _one_step_lqr(
        x_lat, np.zeros(3), np.diag(Q_LATERAL), np.diag(R_LATERAL), A, B, g, angle_indices=(1, 2)
    )
    return accel, float(np.asarray(rate).reshape(-1)[0])


def propagate(ego: Ego, accel_cmd: float, steering_rate_cmd: float, dt: float = DT) -> Ego:
    """`KinematicBicycleModel.propagate_state` (the step exactly DT: a deviation)."""
    a, delta = ego.acceleration, ego.steering_angle
    ideal_steering = dt * steering_rate_cmd + delta
    a_f = dt / (dt + ACCEL_TIME_CONSTANT) * (accel_cmd - a) + a
    delta_f = dt / (dt + STEERING_TIME_CONSTANT) * (ideal_steering - delta) + delta
    rate_f = (delta_f - delta) / dt
    v, h = ego.velocity, ego.heading
    x_dot, y_dot, h_dot = v * math.cos(h), v * math.sin(h), v * math.tan(delta) / WHEEL_BASE
    new_v = v + a_f * dt
    new_delta = float(np.clip(delta + rate_f * dt, -MAX_STEERING_ANGLE, MAX_STEERING_ANGLE))
    new_yaw_rate = new_v * math.tan(new_delta) / WHEEL_BASE
    return Ego(
        x=ego.x + x_dot * dt,
        y=ego.y + y_dot * dt,
        heading=float(principal_value(h + h_dot * dt)),
        velocity=new_v,
        acceleration=a_f,
        steering_angle=new_delta,
        steering_rate=rate_f,
        yaw_rate=new_yaw_rate,
        yaw_acceleration=(new_yaw_rate - ego.yaw_rate) / dt,
    )


# ---------------------------------------------------------------------- IDM
def idm_step(progress, v, v_target, gap, v_lead, p: dict, dt: float) -> tuple[float, float]:
    """`IDMPolicy` + `solve_forward_euler_idm_policy`: one Euler step, speed never below 0."""
    s_star = (
        p["min_gap"]
        + v * p["headway"]
        + v * (v - v_lead) / (2.0 * math.sqrt(p["accel_max"] * p["decel_max"]))
    )
    s_alpha = max(gap, p["min_gap"])
    acc = p["accel_max"] * (1.0 - (v / v_target) ** IDM_EXPONENT - (s_star / s_alpha) ** 2)
    acc = min(max(acc, -p["decel_max"]), p["accel_max"])
    return progress + dt * v, max(v + dt * acc, 0.0)


MIN_PATH_LENGTH = 20.0  # idm_agents: minimum_path_length
END_ZONE, END_SEGMENTS = 1.5, 3  # JAX: `geometry.END_ZONE`, `geometry.END_SEGMENTS`
#: set to a list to record each IDM turn: (step, slot, leader key or "free", gap, route lanes)
TRACE: list | None = None


def _progress(states: np.ndarray) -> np.ndarray:
    """`calculate_progress`: cumulative distances of states [n, 3]."""
    return np.r_[0.0, np.cumsum(np.hypot(*np.diff(states[:, :2], axis=0).T))]


def _state(states: np.ndarray, progress: np.ndarray, s: float) -> np.ndarray:
    """`InterpolatedPath.get_state_at_progress`: x, y by interp1d, the heading by the
    AngularInterpolator (unwrapped, linear, wrapped back)."""
    x = np.interp(s, progress, states[:, 0])
    y = np.interp(s, progress, states[:, 1])
    h = np.interp(s, progress, np.unwrap(states[:, 2]))
    return np.array([x, y, principal_value(h)])


def _path_from(states: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """`create_path_from_se2`: a state followed by a repeated one dropped. JAX: the last state is
    kept (the devkit's zip drops it; see the README)."""
    st = np.asarray(states, np.float64)
    step = np.diff(_progress(st))
    keep = np.r_[~np.isclose(step, 0.0), True]
    st = st[keep]
    return st, _progress(st)


class IDMAgent:
    """`IDMAgent`: a path of states with progress, IDM state, policy target, a 5-lane route."""

    def __init__(self, w: World, j: int):
        self.w, self.j = w, j
        lane = int(w.agent_lane[j])
        self.states, self.s = _path_from(list(w.lane_states[lane]))
        self.progress = float(w.agent_lane_s[j])
        self.velocity = float(np.hypot(*w.vel[j, START]))
        self.target = AGENT_IDM["target_velocity"]
        self.route = [lane]  # a deque of at most 5
        self.length, self.width = (float(v) for v in w.size[j, START])

    def bounded(self) -> float:
        return min(max(self.progress, self.s[0]), self.s[-1])

    def pose(self) -> np.ndarray:
        return _state(self.states, self.s, self.bounded())

    def polygon(self):
        x, y, h = self.pose()
        return box(x, y, h, self.length, self.width)

    def path_to_go(self) -> np.ndarray:
        """`trim_path_up_to_progress` at the clamped progress."""
        p = self.bounded()
        beyond = np.flatnonzero(self.s > p)
        if beyond.size == 0:
            return self.states[-2:]
        return np.r_[_state(self.states, self.s, p)[None], self.states[beyond[0] :]]

    def trim(self, start: float, end: float) -> np.ndarray:
        """`trim_path`."""
        front, tail = np.flatnonzero(self.s > start), np.flatnonzero(self.s < end)
        if front.size == 0:
            return self.states[-2:]
        if tail.size == 0:
            return self.states[:2]
        return np.r_[
            _state(self.states, self.s, start)[None],
            self.states[front[0] : tail[-1] + 1],
            _state(self.states, self.s, end)[None],
        ]

    def plan_route(self, lights: np.ndarray) -> None:
        """`plan_route`: grow while less than 20 m + target x 1.5 s is left."""
        w = self.w
        while self.s[-1] - self.progress < MIN_PATH_LENGTH + self.target * AGENT_IDM["headway"]:
            allowed = [
                e
                for e in w.successors[self.route[-1]]
                if lights[e] == NO_LIGHT or lights[e] == TrafficLight.GREEN
            ]
            if not allowed:
                break
            new = allowed[int(np.argmin([abs(w.lane_curvature[e]) for e in allowed]))]
            self.route = (self.route + [new])[-5:]
            self.states, self.s = _path_from([*self.path_to_go(), *w.lane_states[new]])
            self.progress = 0.0

    def footprint(self) -> Pieces:
        """`projected_footprint`: the box and the path from L/2 behind to L/2 + v T ahead,
        buffered by W/2 (`buffered`)."""
        lo, hi = self.s[0], self.s[-1]
        p = self.bounded()
        start = min(max(p - self.length / 2, lo), hi)
        end = min(max(p + self.length / 2 + self.velocity * AGENT_IDM["headway"], lo), hi)
        polys, caps = buffered(self.trim(start, end)[:, :2], self.width / 2)
        return Pieces([self.polygon(), *polys], caps)


class Pieces(NamedTuple):
    """A union of shapely polygons and capsules (segment, radius)."""

    polygons: list
    capsules: list  # (shapely.LineString, radius)


def buffered(points: np.ndarray, r: float) -> tuple[list, list]:
    """A polyline buffered by r with flat caps, as GEOS builds it within END_ZONE half widths of
    either end: a rectangle per segment and the outer round-join fillet between two of them (its
    arc in GEOS's steps of pi / 32, as a polygon). JAX: between, a capsule per segment (exact discs
    where GEOS polygonizes the fillet arcs: within 1.2e-3 half widths), and at most END_SEGMENTS
    segments at each end piece for piece (`geometry.buffered_polyline`)."""
    pts = np.asarray(points, np.float64)
    segs = [(pts[k], pts[k + 1]) for k in range(len(pts) - 1)]
    length = np.array([math.hypot(*(b - a)) for a, b in segs])
    cum = np.r_[0.0, np.cumsum(length)]
    near = (cum < END_ZONE * r) | (cum[-1] - cum < END_ZONE * r)
    exact = [bool(length[k] > 0 and (near[k] or near[k + 1])) for k in range(len(segs))]
    E = END_SEGMENTS
    in_slot = [k < E or k >= len(segs) - E for k in range(len(segs))]
    polys, caps = [], []
    for k, (a, b) in enumerate(segs):
        if length[k] == 0:
            continue
        if exact[k] and in_slot[k]:
            u = (b - a) / length[k]
            nrm = np.array([-u[1], u[0]]) * r
            polys.append(shapely.Polygon([a + nrm, b + nrm, b - nrm, a - nrm]))
        else:
            caps.append((shapely.LineString([a, b]), r))
    for v in range(1, len(pts) - 1):
        if not (exact[v - 1] and exact[v] and in_slot[v - 1] and in_slot[v]):
            continue
        u1 = (segs[v - 1][1] - segs[v - 1][0]) / length[v - 1]
        u2 = (segs[v][1] - segs[v][0]) / length[v]
        turn = math.atan2(u1[0] * u2[1] - u1[1] * u2[0], u1 @ u2)
        side = -1.0 if turn > 0 else 1.0
        n1, n2 = side * np.array([-u1[1], u1[0]]), side * np.array([-u2[1], u2[0]])
        if np.linalg.norm(n1 - n2) < 1e-3:
            continue  # GEOS: offset ends this near are joined directly
        steps = int(abs(turn) / (math.pi / 32) + 0.5)
        start = math.atan2(n1[1], n1[0])
        arc = [start + turn * i / steps for i in range(1, steps)] if steps >= 2 else []
        ring = [pts[v], pts[v] + r * n1]
        ring += [pts[v] + r * np.array([math.cos(t), math.sin(t)]) for t in arc]
        ring += [pts[v] + r * n2]
        polys.append(shapely.Polygon(ring))
    return polys, caps


def pieces_distance(x: Pieces, y: Pieces) -> float:
    """shapely's distance between two unions of pieces (0 where they meet): over every pair, a
    polygon's or a capsule's segment's distance less the capsules' radii."""
    gx = np.array([*x.polygons, *(c for c, _ in x.capsules)], dtype=object)
    gy = np.array([*y.polygons, *(c for c, _ in y.capsules)], dtype=object)
    if not len(gx) or not len(gy):
        return math.inf
    rx = np.r_[np.zeros(len(x.polygons)), [r for _, r in x.capsules]]
    ry = np.r_[np.zeros(len(y.polygons)), [r for _, r in y.capsules]]
    d = shapely.distance(gx[:, None], gy[None, :]) - rx[:, None] - ry[None, :]
    return max(float(d.min()), 0.0)


class Agents(NamedTuple):
    agents: dict[int, IDMAgent]  # the active IDM agents by slot, in slot order
    occupancy: dict[int, Pieces]  # their entries in the occupancy map


def init_agents(w: World) -> Agents:
    """The snapped vehicles of the host preprocessing (nuPlan's builder: a vehicle whose snapped
    box meets the ego, an open-loop object or an earlier vehicle is dropped there), each with its
    snapped box as its entry."""
    agents = {
        j: IDMAgent(w, j)
        for j in range(w.A)
        if w.agent_lane[j] >= 0 and w.valid[j, START] and w.types[j] == AgentType.VEHICLE
    }
    return Agents(agents, {j: Pieces([a.polygon()], []) for j, a in agents.items()})


def agent_pose(ag: Agents, j: int) -> tuple[float, float, float]:
    return tuple(float(v) for v in ag.agents[j].pose())


def _logged_valid(w: World, j: int, t: int) -> bool:
    return bool(t < w.T and w.valid[j, min(t, w.valid.shape[1] - 1)])


def agents_step(w: World, ag: Agents, t: int, ego: Ego, sequential: bool) -> Agents:
    """`IDMAgentManager.propagate_agents` at iteration t + 1: the ego's box at t, the open-loop
    objects and the lights at t + 1; the agents one after another in slot order (sequential: each
    sees those before it moved) or all from step t (the parallel option)."""
    cx, cy, ch = ego.centre()
    nxt = t + 1
    lights = w.lane_light[min(nxt, w.lane_light.shape[0] - 1)]
    ego_box = Pieces([box(cx, cy, ch, EGO_LENGTH, EGO_WIDTH)], [])
    fixed = {"ego": (ego_box, abs(ego.velocity), ego.heading)}
    for j in range(w.A):
        if w.open_loop[j] and _logged_valid(w, j, nxt):
            geom = box(*w.xy[j, nxt], w.yaw[j, nxt], *w.size[j, nxt])
            fixed[f"open_loop_{j}"] = (Pieces([geom], []), 0.0, 0.0)
    agents = {
        j: a for j, a in ag.agents.items() if math.hypot(*(a.pose()[:2] - (cx, cy))) <= AGENT_RADIUS
    }
    occupancy = {j: g for j, g in ag.occupancy.items() if j in agents}
    motion = lambda: {j: (o.velocity, o.pose()[2]) for j, o in agents.items()}  # noqa: E731
    before = (dict(occupancy), motion())  # what the parallel option reads
    for i, a in agents.items():
        seen, moving = (occupancy, motion()) if sequential else before
        a.plan_route(lights)
        entries = dict(fixed)
        for j, g in seen.items():
            if j != i:
                entries[j] = (g, *moving[j])
        for lane in a.route:
            if lights[lane] == TrafficLight.RED:
                for k, g in enumerate(w.stop_lines[lane]):
                    entries[f"stop_line_{lane}_{k}"] = (Pieces([g], []), 0.0, 0.0)
        corridor = Pieces(*buffered(a.path_to_go()[:, :2], a.width / 2))
        own = seen[i]
        hits = [
            (pieces_distance(own, g), v, h, key)
            for key, (g, v, h) in entries.items()
            if pieces_distance(g, corridor) <= 0.0
        ]
        if hits:
            gap, speed, heading, key = min(hits, key=lambda e: e[0])
            v_lead = speed * math.cos(principal_value(heading - a.pose()[2]))
        else:
            gap, v_lead, key = a.s[-1] - a.progress - a.length / 2, 0.0, "free"
        if TRACE is not None:
            TRACE.append((t, i, key, gap, len(a.route)))
        limit = w.lane_limit[a.route[-1]]
        if np.isfinite(limit) and limit > 0:
            a.target = float(limit)
        a.progress, a.velocity = idm_step(
            a.progress, a.velocity, a.target, gap, v_lead, AGENT_IDM, DT
        )
        occupancy[i] = a.footprint()
    return Agents(agents, occupancy)


# ---------------------------------------------------------------------- observation and planners
class Boxes(NamedTuple):
    xy: np.ndarray  # [A, 2]
    yaw: np.ndarray
    velocity: np.ndarray  # [A, 2]
    length: np.ndarray
    width: np.ndarray
    valid: np.ndarray  # bool
    static: np.ndarray  # bool


def log_boxes(w: World, t: int) -> Boxes:
    vel = np.where(w.static[:, None], 0.0, w.vel[:, t])
    valid = np.array([_logged_valid(w, j, t) for j in range(w.A)], bool)
    return Boxes(
        w.xy[:, t].copy(),
        w.yaw[:, t].copy(),
        vel,
        w.size[:, t, 0].copy(),
        w.size[:, t, 1].copy(),
        valid,
        w.static.copy(),
    )


def observe(w: World, t: int, ag: Agents, reactive: bool) -> Boxes:
    """The log at t; reactive: the IDM agents (the box at START's size) and the logged open-loop
    objects (other vehicles and bicycles are absent)."""
    b = log_boxes(w, t)
    if not reactive:
        return b
    valid = b.valid & w.open_loop
    for j, agent in ag.agents.items():
        x, y, h = agent_pose(ag, j)
        b.xy[j] = (x, y)
        b.yaw[j] = h
        b.velocity[j] = (agent.velocity * math.cos(h), agent.velocity * math.sin(h))
        b.length[j], b.width[j] = w.size[j, START]
        valid[j] = True
    return b._replace(valid=valid)


def plan_log_replay(w: World, t: int) -> np.ndarray:
    """The logged ego's rear axle from t, 8 s or to the log's end."""
    n = min(PLAN_POSES, w.T - t)
    return np.array([rear_axle(*w.ego_xy[k], w.ego_yaw[k]) for k in range(t, t + n)])


def plan_constant_velocity(ego: Ego) -> np.ndarray:
    out = []
    for k in range(PLAN_POSES):
        d = ego.velocity * DT * k
        out.append(
            (ego.x + d * math.cos(ego.heading), ego.y + d * math.sin(ego.heading), ego.heading)
        )
    return np.array(out)


PLANNER_HORIZON = PLANNER_SAMPLES * PLANNER_INTERVAL  # s: the corridor's reach at the target speed


def idm_trim_path(path: Path, s0: float, length: float) -> np.ndarray:
    """nuPlan's `trim_path` from s0 over `length` m, both clipped to the path as
    `_get_expanded_ego_path` clips them: points [n, 2]."""
    lo, hi = min(max(s0, 0.0), path.end), min(max(s0 + length, 0.0), path.end)
    front, tail = np.flatnonzero(path.s > lo), np.flatnonzero(path.s < hi)
    if front.size == 0:
        return path.xy[-2:]
    if tail.size == 0:
        return path.xy[:2]
    inner = path.xy[front[0] : tail[-1] + 1]
    return np.vstack([path.pose(lo)[:2], inner, path.pose(hi)[:2]])


def plan_idm(w: World, t: int, ego: Ego, boxes: Boxes) -> np.ndarray:
    """nuPlan's IDMPlanner along its breadth-first path (`scene.centreline`; target speed fixed:
    the path's first lane's limit or 10 m/s, or the logged start speed if higher); 16 steps of 0.5
    s, linearly interpolated to DT. Each step's leader (`_get_leading_object`): of the boxes within
    40 m of the ego's centre now and the polygons of the route lanes red now, those intersecting the
    union of the ego's box (the real one, then centred on the path at the planned progress) and
    `trim_path` buffered by half its width (square caps), the nearest to the ego's box."""
    path = w.centreline
    cx, cy, ch = ego.centre()
    s0 = float(path.project(np.array([[cx, cy]]))[0][0])
    limit = w.centreline_speed[0]
    v_target = limit if np.isfinite(limit) and limit > 0 else PLANNER_IDM["target_velocity"]
    v_target = max(v_target, float(np.hypot(*w.ego_vel[START])))
    seen = [
        j
        for j in range(w.A)
        if boxes.valid[j] and math.hypot(boxes.xy[j, 0] - cx, boxes.xy[j, 1] - cy) < PLANNER_RADIUS
    ]
    red = pdm_red_lanes(w, t)
    # the occupancy map, boxes first, then the red lanes: polygons, speeds and yaws (0 for a red lane)
    polygons = np.array(
        [box(*boxes.xy[j], boxes.yaw[j], boxes.length[j], boxes.width[j]) for j in seen]
        + [w.polygons[k] for k in red],
        dtype=object,
    )
    speed = [0.0 if boxes.static[j] else float(np.hypot(*boxes.velocity[j])) for j in seen]
    speed += [0.0] * len(red)
    yaw = [float(boxes.yaw[j]) for j in seen] + [0.0] * len(red)
    s, v = s0, ego.velocity  # not clamped: `_propagate` clamps after each step
    pose = (cx, cy, ch)
    coarse = [s0]
    for _ in range(PLANNER_SAMPLES):  # the occupancy map stands still (not forecast)
        foot = box(*pose, EGO_LENGTH, EGO_WIDTH)
        line = shapely.LineString(idm_trim_path(path, s, v_target * PLANNER_HORIZON))
        expanded = shapely.union(line.buffer(EGO_WIDTH / 2, cap_style="square"), foot)
        hits = np.flatnonzero(shapely.intersects(expanded, polygons)) if len(polygons) else []
        if len(hits):  # the nearest to the ego's box; ties to the first (boxes, in slot order)
            d = shapely.distance(foot, polygons[hits])
            k = hits[int(np.argmin(d))]
            gap, v_lead = float(d.min()), speed[k] * math.cos(yaw[k] - pose[2])
        else:
            gap, v_lead = path.end - s - EGO_LENGTH / 2, 0.0
        s, v = idm_step(s, v, v_target, gap, v_lead, PLANNER_IDM, PLANNER_INTERVAL)
        pose = path.pose(s)
        coarse.append(s)
    fine = np.interp(
        np.arange(PLAN_POSES) * DT, np.arange(PLANNER_SAMPLES + 1) * PLANNER_INTERVAL, coarse
    )
    return np.array([rear_axle(*path.pose(float(q))) for q in fine])


# ---------------------------------------------------------------------- PDM-Closed
# tuplan_garage's pdm_closed_planner.yaml, as `sim.pdm` ports it
PDM_OFFSETS = (0.0, -1.0, 1.0)  # m to the left; proposal = offset index * 5 + speed index
PDM_FRACTIONS = (0.2, 0.4, 0.6, 0.8, 1.0)
PDM_FALLBACK_SPEED = 15.0
PDM_PROPOSAL_STEPS = 40
PDM_IDM = dict(target_velocity=10.0, min_gap=1.0, headway=1.5, accel_max=1.5, decel_max=3.0)
PDM_IDM_EXPONENT = 10.0
PDM_WINDOW = 256
PDM_BEHIND_POINTS = 8  # the window starts this many centreline points behind the ego
PDM_WEIGHTS = {"progress": 5.0, "ttc": 5.0, "comfort": 2.0}
PDM_PROGRESS_DISTANCE = 0.1
PDM_TTC_OFFSETS = (0, 3, 6, 9)
PDM_BRAKE_TIME, PDM_BRAKE_MAX_SPEED = 2.0, 5.0
PDM_OBJECT_RADIUS = 50.0
PDM_MAP_RADIUS = 50.0  # the half-side of nuPlan's proximity square the drivable-area map holds
#: the garage's caps: vehicles, pedestrians, bicycles, then every other type (its static objects)
PDM_OBSERVED = (
    ({AgentType.VEHICLE}, 50),
    ({AgentType.PEDESTRIAN}, 25),
    ({AgentType.BICYCLE}, 10),
    (STATIC, 50),
)
STOPPED_SPEED, TTC_STOPPED_SPEED = 0.05, 5e-3
AHEAD, BEHIND = np.deg2rad(30.0), np.deg2rad(150.0)


class HeadedPath(Path):
    """A path whose poses take the heading stored at the segment's first point (the centreline's
    own headings, as `geometry.interpolate_path`), not the chord's."""

    def __init__(self, xy, s, heading):
        super().__init__(xy, s)
        self.heading = np.asarray(heading, np.float64)[:-1]


def _commands(ego: Ego, ref_pose, velocity, curvature, k: int, last: int) -> tuple[float, float]:
    """The LQR's commands at index k of profiles fitted once (valid to index `last`), against the
    reference pose of index k (tuplan_garage's BatchLQRTracker, stepped by index: `track` with the
    interpolation at t = k DT replaced by the indices)."""
    v_ref = float(velocity[min(k + TRACKING_HORIZON, last)])
    k_ref = [float(curvature[min(k + i, last)]) for i in range(TRACKING_HORIZON)]
    return _lqr_commands(ego, ref_pose, v_ref, k_ref)


class PdmForecast(NamedTuple):
    xy: np.ndarray  # [F, K, 2] box centres at 0 .. F - 1 steps
    yaw: np.ndarray  # [K] (the observed yaw, also for a track moving backwards)
    speed: np.ndarray  # [K]
    length: np.ndarray
    width: np.ndarray
    static: np.ndarray  # [K] bool


def pdm_forecast(
    boxes: Boxes, types: list[AgentType], cx: float, cy: float, steps: int
) -> PdmForecast:
    """PDMObservation: of the road users within 50 m of the ego centre, the nearest 50 vehicles,
    25 pedestrians, 10 bicycles and 50 others (`types` per slot), forecast at constant velocity
    (the heading flipped for a track moving backwards; static objects still)."""
    keep = []
    for group, cap in PDM_OBSERVED:
        near = []
        for j in range(len(boxes.valid)):
            d = math.hypot(boxes.xy[j, 0] - cx, boxes.xy[j, 1] - cy)
            if boxes.valid[j] and d <= PDM_OBJECT_RADIUS and types[j] in group:
                near.append((d, j))
        keep += [j for _, j in sorted(near)[:cap]]
    K = len(keep)
    xy = np.zeros((steps + 1, K, 2))
    speed = np.zeros(K)
    for i, j in enumerate(keep):
        vx, vy = boxes.velocity[j]
        v = 0.0 if boxes.static[j] else math.hypot(vx, vy)
        h = float(boxes.yaw[j])
        if v > 0 and abs(principal_value(h - math.atan2(vy, vx))) >= np.pi / 2:
            h = float(principal_value(h + np.pi))
        speed[i] = v
        for f in range(steps + 1):
            xy[f, i] = boxes.xy[j] + DT * f * v * np.array([math.cos(h), math.sin(h)])
    pick = lambda a: np.array([a[j] for j in keep], np.float64).reshape(K)  # noqa: E731
    static = np.array([bool(boxes.static[j]) for j in keep], bool).reshape(K)
    return PdmForecast(xy, pick(boxes.yaw), speed, pick(boxes.length), pick(boxes.width), static)


def pdm_paths(w: World, ego: Ego):
    """The proposal paths: PDM-Closed's centreline's window of PDM_WINDOW points from 8 points
    behind the ego's rear axle, and its +-1 m offsets along the centreline's normals. (paths
    [HeadedPath] over the window's valid points, the window's lanes [n])."""
    sc = w.scene
    cs = np.asarray(sc.pdm_centreline_s, np.float64)
    C = len(cs)
    W = min(PDM_WINDOW, C)
    s_ego = float(w.pdm_centreline.project(np.array([[ego.x, ego.y]]))[0][0])
    start = min(max(int(np.searchsorted(cs, s_ego, side="left")) - PDM_BEHIND_POINTS, 0), C - W)
    centre = np.asarray(sc.pdm_centreline, np.float64)[start : start + W]
    valid = np.asarray(sc.pdm_centreline_valid, bool)[start : start + W]
    lane = np.asarray(sc.pdm_centreline_lane)[start : start + W]
    n = int(valid.sum())  # a prefix of the window
    centre, lane = centre[:n], lane[:n]
    paths = []
    for off in PDM_OFFSETS:
        xy = np.array([[p[0] - off * math.sin(p[2]), p[1] + off * math.cos(p[2])] for p in centre])
        s = np.r_[0.0, np.cumsum([math.hypot(*(xy[i + 1] - xy[i])) for i in range(n - 1)])]
        paths.append(HeadedPath(xy, s, centre[:, 2]))
    return paths, lane


PDM_CORRIDOR_SECONDS = 8.0  # the garage's trajectory horizon at the top target speed


def pdm_red_lanes(w: World, t: int, ignored=frozenset()) -> list[int]:
    """The route lanes whose light is red at t (`_get_traffic_light_geometries`), but `ignored`."""
    row = w.lane_light[min(t, w.lane_light.shape[0] - 1)]
    return [
        k for k in range(w.L) if row[k] == TrafficLight.RED and w.on_route[k] and k not in ignored
    ]


def pdm_corridor(path: HeadedPath, s0: float, length: float):
    """`_get_driving_corridor`: the path's vertices with arc length in [s0, s0 + length] (clipped to
    the path; the interpolated ends where fewer than two), buffered by half the ego's width with
    square caps (None: no segment)."""
    lo, hi = min(max(s0, 0.0), path.end), min(max(s0 + length, 0.0), path.end)
    pts = [p for p, q in zip(path.xy, path.s, strict=True) if lo <= q <= hi]
    pts = [p for i, p in enumerate(pts) if i == 0 or not np.array_equal(p, pts[i - 1])]
    if len(pts) < 2:
        pts = [np.array(path.pose(lo)[:2]), np.array(path.pose(hi)[:2])]
    if all(np.array_equal(p, pts[0]) for p in pts):
        return None
    return shapely.LineString(pts).buffer(EGO_WIDTH / 2, cap_style="square")


def pdm_ego_polygon(x: float, y: float, heading: float):
    """`CarFootprint.build_from_rear_axle`: the ego's box from its rear-axle pose."""
    cx, cy = (
        x + REAR_AXLE_TO_CENTRE * math.cos(heading),
        y + REAR_AXLE_TO_CENTRE * math.sin(heading),
    )
    return box(cx, cy, heading, EGO_LENGTH, EGO_WIDTH)


def pdm_unroll(
    w: World, path: HeadedPath, red: list[int], s0: float, v0: float, targets, fc: PdmForecast
) -> list[list[float]]:
    """The garage's PDMGenerator along one path: IDM progress [81] per target speed, unrolled
    together; at even steps each proposal's leader among the forecast boxes and red route lanes
    `red` meeting the path's corridor, ahead of it (centroid arc length past its own), nearest to
    its box by polygon distance, written into one record per update in proposal order (a field a
    proposal does not set keeps the previous one's) over the first 4 s, and per proposal after
    (`generate_trajectory` continues the best alone). No clamp of the speed at 0."""
    V, F, K = len(targets), fc.xy.shape[0], fc.xy.shape[1]
    corridor = pdm_corridor(path, s0, PDM_CORRIDOR_SECONDS * max(abs(x) for x in targets))
    red_polys = [w.polygons[k] for k in red]
    red_meets = [corridor is not None and g.intersects(corridor) for g in red_polys]
    red_s = (
        path.project(np.array([[g.centroid.x, g.centroid.y] for g in red_polys]))[0] if red else []
    )
    s, v = [s0] * V, [v0] * V
    lead = [(0.0, 0.0, 0.0)] * V  # (place, speed, rear length): the zeroed record of step 1
    out = [[s0] for _ in range(V)]
    p = PDM_IDM
    for k in range(1, PLAN_POSES):
        if k % 2 == 0:
            f = min(k, F - 1)
            boxes = [
                box(fc.xy[f, i, 0], fc.xy[f, i, 1], fc.yaw[i], fc.length[i], fc.width[i])
                for i in range(K)
            ]
            meets = [corridor is not None and b.intersects(corridor) for b in boxes]
            box_s = path.project(fc.xy[f])[0] if K else []
            record = [0.0, 0.0, 0.0]
            new = []
            for i in range(V):
                if k > PDM_PROPOSAL_STEPS:
                    record = [0.0, 0.0, 0.0]  # generate_trajectory: the best proposal alone
                x, y, h = path.pose(s[i])
                ego_poly = pdm_ego_polygon(x, y, h)
                best = None  # (distance, speed or None for a red lane); boxes first, in slot order
                for j in range(K):
                    if meets[j] and box_s[j] > s[i]:
                        d = ego_poly.distance(boxes[j])
                        if best is None or d < best[0]:
                            best = (d, fc.speed[j] * math.cos(fc.yaw[j] - h))
                for j in range(len(red)):
                    if red_meets[j] and red_s[j] > s[i]:
                        d = ego_poly.distance(red_polys[j])
                        if best is None or d < best[0]:
                            best = (d, None)
                if best is not None:
                    record[0] = s[i] + best[0]
                    if best[1] is not None:
                        record[1] = best[1]
                else:
                    record[0] = path.end
                    record[2] = EGO_LENGTH / 2
                new.append(tuple(record))
            lead = new
        for i in range(V):
            place, v_lead, rear = lead[i]
            gap = place - s[i] - rear
            s_star = (
                p["min_gap"]
                + v[i] * p["headway"]
                + v[i] * (v[i] - v_lead) / (2.0 * math.sqrt(p["accel_max"] * p["decel_max"]))
            )
            s_alpha = max(gap, p["min_gap"])
            acc = p["accel_max"] * (
                1.0 - (v[i] / targets[i]) ** PDM_IDM_EXPONENT - (s_star / s_alpha) ** 2
            )
            acc = min(max(acc, -p["decel_max"]), p["accel_max"])
            s[i], v[i] = s[i] + DT * v[i], v[i] + DT * acc  # JAX (and the garage): no clamp at 0
            out[i].append(s[i])
    return out


def pdm_simulate(ego: Ego, ref: np.ndarray) -> list[Ego]:
    """The ego tracking one proposal [N, 3]: one profile fit, then N - 1 index-stepped commands."""
    N = len(ref)
    velocity, curvature = velocity_curvature_profiles(ref, garage=True)
    states = [ego]
    for k in range(N - 1):
        accel, rate = _commands(states[-1], ref[k], velocity, curvature, k, N - 2)
        states.append(propagate(states[-1], accel, rate))
    return states


def _savgol(x, window, order, deriv=0):
    return savgol_filter(x, window, order, deriv=deriv, delta=DT)


def pdm_comfort(states: list[Ego], factor: float = 1.0) -> float:
    """The garage's ego_is_comfortable over a proposal (the stored acceleration, not the centre's;
    lon / lat acceleration smoothed over the whole proposal, the jerks of the 8-window smoothed
    signals over the whole proposal, yaw rate and acceleration over 5)."""
    n = len(states)
    ax = np.array([e.acceleration for e in states])
    heading = np.array([e.heading for e in states])
    adj = np.r_[0.0, np.cumsum(np.round(np.diff(heading) / (2 * np.pi)))]
    unwrapped = heading - 2 * np.pi * adj
    r8 = lambda x: np.round(x, 8)  # noqa: E731
    signals = {
        "lon_acceleration": r8(_savgol(ax, n, 2)),
        "lat_acceleration": r8(_savgol(np.zeros(n), n, 2)),
        "jerk": r8(_savgol(_savgol(np.abs(ax), 8, 2), n, 2, 1)),
        "lon_jerk": r8(_savgol(_savgol(ax, 8, 2), n, 2, 1)),
        "yaw_rate": r8(_savgol(unwrapped, 5, 2, 1)),
        "yaw_acceleration": r8(_savgol(unwrapped, 5, 3, 2)),
    }
    ok = all(((x > factor * COMFORT_BOUNDS[k][0]) & (x < factor * COMFORT_BOUNDS[k][1])).all()
             for k, x in signals.items())  # fmt: skip
    return 1.0 if ok else 0.0


PDM_RULES = {
    "weights": PDM_WEIGHTS,
    "comfort_factor": 1.0,
    "clip_progress": True,
    "speed_limit": None,
}


def pdm_drivable_map(w: World, cx: float, cy: float) -> tuple[list, np.ndarray]:
    """`get_drivable_area_map` at the ego centre: the polygons of the lanes whose roadblock meets
    nuPlan's proximity square (half-side 50 m), then the car parks that meet it, and which of them
    are route lanes."""
    patch = shapely.box(
        cx - PDM_MAP_RADIUS, cy - PDM_MAP_RADIUS, cx + PDM_MAP_RADIUS, cy + PDM_MAP_RADIUS
    )
    lanes = [i for i in range(w.L) if w.roadblock[i][1].intersects(patch)]
    parks = [g for g in w.carparks if g.intersects(patch)]
    polygons = [w.polygons[i] for i in lanes] + parks
    return polygons, np.array([w.on_route[i] for i in lanes] + [False] * len(parks), bool)


def pdm_score(
    w: World, proposals: list[list[Ego]], fc: PdmForecast, centreline: Path, rules: dict = PDM_RULES
) -> dict:
    """The PDM scorer over simulated proposals: multipliers (at-fault collision 0 with an agent,
    0.5 with an object only; a corner off the drivable-area map 0; the run against the route 2 m / 6 m; with
    a `rules["speed_limit"]` (m/s), every speed within it) times (5 progress + 5 TTC + 2 comfort)
    / 12 (`rules["weights"]`; progress clipped at 0 with `rules["clip_progress"]`, the comfort
    bounds scaled by `rules["comfort_factor"]`). The map is the garage's around the ego centre
    (`pdm_drivable_map`); the collisions are not remembered across planning steps (JAX neither); the
    road users at step n are the forecast of the even step n - n % 2."""
    P = len(proposals)
    N = len(proposals[0])
    K = fc.xy.shape[1]
    F = fc.xy.shape[0]
    out = {k: [] for k in ("score", "multiplier", "progress", "ttc", "comfort", "collision_step")}
    raws, mults = [], []
    per = []
    polygons, on_route = pdm_drivable_map(w, *proposals[0][0].centre()[:2])
    for states in proposals:
        centres = np.array([e.centre() for e in states])  # [N, 3]
        corners = np.array([box_corners(c[0], c[1], c[2], EGO_LENGTH, EGO_WIDTH) for c in centres])
        hold = _holding(polygons, corners.reshape(-1, 2)).reshape(N, 4, len(polygons))
        non_drivable = ~hold.any(-1).all(-1)  # [N]
        multiple = (hold.any(-2).sum(-1) > 1) & ~hold.all(-2).any(-1)
        off_lanes = multiple | non_drivable
        centre_hold = _holding(polygons, centres[:, :2])
        against = ~(centre_hold & on_route).any(-1)  # the centre on no route lane
        speed = np.array([abs(e.velocity) for e in states])
        ego_box = [(c[0], c[1], c[2], EGO_LENGTH, EGO_WIDTH) for c in centres]

        def obj(i, n):
            return (fc.xy[n, i, 0], fc.xy[n, i, 1], fc.yaw[i], fc.length[i], fc.width[i])

        def angle(n, i, j=None, states=states):
            """From the rear axle at step n to road user i at forecast step j (default n's)."""
            e = states[n]
            j = min(n - n % 2, F - 1) if j is None else j
            return _angle(e.x, e.y, e.heading, fc.xy[j, i, 0], fc.xy[j, i, 1])

        # road users that no ego box (moved up to 0.9 s ahead) can reach are skipped (a shortcut
        # only: `in_collision` needs the centres nearer than the half-diagonals)
        gap = np.linalg.norm(centres[:, None, None, :2] - fc.xy[None], axis=-1).min((0, 1))
        radius = (math.hypot(EGO_LENGTH, EGO_WIDTH) + np.hypot(fc.length, fc.width)) / 2
        reach = gap < radius + speed.max() * max(PDM_TTC_OFFSETS) * DT + 1e-6
        candidates = [i for i in range(K) if reach[i]]

        # collisions: each road user at its first contact
        collision, collision_step = 1.0, N + 1000
        for i in candidates:
            first = next(
                (n for n in range(N) if in_collision(ego_box[n], obj(i, min(n - n % 2, F - 1)))),
                None,
            )
            if first is None or speed[first] <= STOPPED_SPEED:
                continue
            track_stopped = fc.static[i] or fc.speed[i] <= STOPPED_SPEED
            a = angle(first, i)
            front = shapely.LineString([corners[first, 0], corners[first, 3]])
            hit_front = front.intersects(box(*obj(i, min(first - first % 2, F - 1))))
            # an undefined angle (a centre on the rear axle) is not behind
            behind = bool(a > BEHIND) if not np.isnan(a) else False
            fault = track_stopped or (not behind and (hit_front or bool(off_lanes[first])))
            if fault:
                collision = min(collision, 0.5 if fc.static[i] else 0.0)
                collision_step = min(collision_step, first)
        drivable = 0.0 if non_drivable.any() else 1.0
        run = worst = 0.0
        for n in range(N):
            d = float(np.hypot(*(centres[n, :2] - centres[n - 1, :2]))) if n else 0.0
            run = run + d if against[n] else 0.0
            worst = max(worst, run)
        direction = 1.0 if worst < 2.0 else (0.5 if worst < 6.0 else 0.0)
        mult = collision * drivable * direction
        limit = rules["speed_limit"]
        if limit is not None and not all(v <= limit for v in speed):
            mult = 0.0
        s, _ = centreline.project(centres[[0, -1], :2])
        progress = float(s[1] - s[0])
        raws.append((max(progress, 0.0) if rules["clip_progress"] else progress) * mult)
        mults.append(mult)

        # TTC, the garage's loops: steps, then offsets; a road user's first encounter decides
        fail, ignored = [False] * K, [False] * K
        for n in range(N):
            if speed[n] < TTC_STOPPED_SPEED:
                continue
            e, c = states[n], centres[n]
            lateral = bool(off_lanes[n]) or w.in_intersection((e.x, e.y))
            for off in PDM_TTC_OFFSETS:
                dx = speed[n] * off * DT * math.cos(e.heading)
                dy = speed[n] * off * DT * math.sin(e.heading)
                j = min(n + off, F - 1)
                j -= j % 2
                moved = (c[0] + dx, c[1] + dy, c[2], EGO_LENGTH, EGO_WIDTH)
                for i in candidates:
                    if fail[i] or ignored[i] or not in_collision(moved, obj(i, j)):
                        continue
                    a = angle(n, i, j)
                    behind = bool(a > BEHIND) if not np.isnan(a) else False
                    if bool(a < AHEAD) or (lateral and not behind):
                        fail[i] = True
                    else:
                        ignored[i] = True
        comfort = pdm_comfort(states, rules["comfort_factor"])
        per.append((collision_step, 0.0 if any(fail) else 1.0, comfort))

    best = max(raws)
    for p in range(P):
        if best > PDM_PROGRESS_DISTANCE:
            progress = raws[p] / best
        else:
            progress = 1.0 if mults[p] > 0 else 0.0
        step, ttc, comfort = per[p]
        weights = rules["weights"]
        weighted = (
            weights["progress"] * progress + weights["ttc"] * ttc + weights["comfort"] * comfort
        ) / sum(weights.values())
        out["score"].append(mults[p] * weighted)
        out["multiplier"].append(mults[p])
        out["progress"].append(raws[p])
        out["ttc"].append(ttc)
        out["comfort"].append(comfort)
        out["collision_step"].append(step)
    return {k: np.array(v) for k, v in out.items()}


def pdm_emergency_brake(ego: Ego) -> np.ndarray:
    """The garage's brake: 81 rear-axle poses straight along the heading from the box centre,
    spaced by the commanded speed (negative for 0.2 < v < 4.05 m/s, as the garage's)."""
    lo, hi = COMFORT_BOUNDS["lon_acceleration"]
    v = ego.velocity
    a = ego.acceleration + REAR_AXLE_TO_CENTRE * (ego.yaw_rate**2 + ego.yaw_acceleration)
    u = min(max(-10.0 * v, lo), hi)
    cv = 1.1 * (v + u) if v > 0.2 else min(max(4.0 * (-v) - a, lo), hi)
    cx, cy, ch = ego.centre()
    out = []
    for k in range(PLAN_POSES):
        d = cv * DT * k
        out.append(rear_axle(cx + d * math.cos(ch), cy + d * math.sin(ch), ch))
    return np.array(out)


def plan_pdm_closed(
    w: World, t: int, ego: Ego, boxes: Boxes, detail: dict | None = None, ignored=frozenset()
):
    """PDM-Closed (`sim.pdm.pdm_closed`): 15 IDM proposals (3 paths x 5 target speeds), each
    simulated with the tracker and bicycle for 4 s and scored; the best one's 81 poses (its IDM
    continued to 8 s; ties: the lowest proposal), or the emergency brake when it collides at fault
    within 2 s at an ego speed of at most 5 m/s. `detail`, if given, receives the scores."""
    paths, lane = pdm_paths(w, ego)
    red = pdm_red_lanes(w, t, ignored)
    cx, cy, _ = ego.centre()
    fc = pdm_forecast(boxes, w.types, cx, cy, PLAN_POSES - 1)
    rear = np.array([[ego.x, ego.y]])
    s0 = [float(p.project(rear)[0][0]) for p in paths]
    # the target speeds: the limit of the lane under the centreline point nearest in arc length
    near_point = int(np.argmin(np.abs(paths[0].s - s0[0])))
    limit = w.lane_speed[max(int(lane[near_point]), 0)]
    limit = limit if np.isfinite(limit) and limit > 0 else PDM_FALLBACK_SPEED
    poses = []
    for li, path in enumerate(paths):
        targets = [limit * frac for frac in PDM_FRACTIONS]
        for prog in pdm_unroll(w, path, red, s0[li], ego.velocity, targets, fc):
            poses.append(np.array([path.pose(q) for q in prog]))
    proposals = [pdm_simulate(ego, p[: PDM_PROPOSAL_STEPS + 1]) for p in poses]
    scores = pdm_score(w, proposals, fc, paths[0])
    best = int(np.argmax(scores["score"]))
    if detail is not None:
        detail.update(scores, best=best, poses=poses, proposals=proposals)
    brake = scores["collision_step"][best] * DT <= PDM_BRAKE_TIME and (
        abs(ego.velocity) <= PDM_BRAKE_MAX_SPEED
    )
    return pdm_emergency_brake(ego) if brake else poses[best]


# ---------------------------------------------------------------------- STR2's planner
STR2_OFFSETS = (0.0, -1.0, 1.0)  # m to the left of each model pose
STR2_INIT_STABLE = 8  # planning steps that return the model's trajectory
STR2_RULES = {
    "weights": {"progress": 5.0, "ttc": 5.0, "comfort": 10.0},
    "comfort_factor": 0.7,
    "clip_progress": False,
    "speed_limit": None,  # set per step: the current lane's limit (inf: none known)
}


def str2_model_poses(ego: Ego, prediction: np.ndarray) -> np.ndarray:
    """The model's trajectory as 81 rear-axle world poses: the ego now, then the prediction's
    [80, 3] box-centre poses, given in the frame of the ego's box centre."""
    cx, cy, ch = ego.centre()
    out = [(ego.x, ego.y, ego.heading)]
    for px, py, pyaw in np.asarray(prediction, np.float64):
        x = cx + math.cos(ch) * px - math.sin(ch) * py
        y = cy + math.sin(ch) * px + math.cos(ch) * py
        out.append(rear_axle(x, y, ch + pyaw))
    return np.array(out)


def plan_str2(
    w: World, t: int, ego: Ego, boxes: Boxes, prediction: np.ndarray, iteration: int,
    use_candidates: bool = True, detail: dict | None = None, ignored=frozenset(),
) -> np.ndarray:  # fmt: skip
    """STR2's closed-loop planner (`sim.str2_planner`): the route centreline x 5 IDM speeds, the
    model's path and its -1 / +1 m offsets along each pose's normal x 5 speeds, and the model's
    trajectory; each simulated 4 s and scored (comfort weight 10, bounds x 0.7, progress not clipped,
    a speed-limit multiplier); the emergency brake at any speed when the best (the first of equals)
    collides at fault within 2 s, else the model's trajectory in the first 8 planning steps or when
    it is best, else the best IDM proposal's 81 poses."""
    model = str2_model_poses(ego, prediction)
    if not use_candidates:
        return model
    paths, lane = pdm_paths(w, ego)
    centre = paths[0]
    red = pdm_red_lanes(w, t, ignored)
    cx, cy, _ = ego.centre()
    fc = pdm_forecast(boxes, w.types, cx, cy, PLAN_POSES - 1)
    rear = np.array([[ego.x, ego.y]])
    s_rear = float(centre.project(rear)[0][0])
    limit = w.lane_speed[max(int(lane[int(np.argmin(np.abs(centre.s - s_rear)))]), 0)]
    known = bool(np.isfinite(limit) and limit > 0)
    target = limit if known else PDM_FALLBACK_SPEED
    groups = [centre]
    for off in STR2_OFFSETS:
        xy = np.array([[p[0] - off * math.sin(p[2]), p[1] + off * math.cos(p[2])] for p in model])
        arc = np.r_[0.0, np.cumsum(np.hypot(*np.diff(xy, axis=0).T))]
        groups.append(HeadedPath(xy, arc, model[:, 2]))
    poses = []
    targets = [target * frac for frac in PDM_FRACTIONS]
    for path in groups:
        s0 = float(path.project(rear)[0][0])
        for prog in pdm_unroll(w, path, red, s0, ego.velocity, targets, fc):
            poses.append(np.array([path.pose(q) for q in prog]))
    poses.append(model)
    proposals = [pdm_simulate(ego, p[: PDM_PROPOSAL_STEPS + 1]) for p in poses]
    rules = dict(STR2_RULES, speed_limit=limit if known else np.inf)
    scores = pdm_score(w, proposals, fc, centre, rules)
    best = int(np.argmax(scores["score"]))
    brake = scores["collision_step"][best] * DT <= PDM_BRAKE_TIME
    if detail is not None:
        detail.update(scores, best=best, poses=poses, braking=brake)
    if brake:
        return pdm_emergency_brake(ego)
    if iteration < STR2_INIT_STABLE or best == len(poses) - 1:
        return model
    return poses[best]


def plan(w: World, planner: str, t: int, ego: Ego, boxes: Boxes) -> np.ndarray:
    if planner == "log_replay":
        return plan_log_replay(w, t)
    if planner == "constant_velocity":
        return plan_constant_velocity(ego)
    if planner == "idm":
        return plan_idm(w, t, ego, boxes)
    if planner == "pdm_closed":
        return plan_pdm_closed(w, t, ego, boxes)
    raise ValueError(f"unknown planner {planner!r} (one of {PLANNER_NAMES})")


# ---------------------------------------------------------------------- the loop
def rollout(
    scenario: Scenario, planner: str, reactive: bool, sequential: bool = True, predict=None
) -> dict:
    """The closed loop, step by step: record the sample, plan, the ego tracks the plan, the IDM
    agents (reactive) react to the ego as it was, the time advances. The history [S = horizon - 1]
    (the scored samples: the scenario's last iteration is never one). `str2` and `str2_raw` take
    `predict` (a batch of samples -> predictions [B, 80, 3]), called on one sample a step, drawn
    from the simulated history (`sim.history`, shared with the JAX loop)."""
    from str2_jax.sim.history import History

    w = World(scenario)
    ego, ag, t = initial_ego(w), init_agents(w), START
    history = History(scenario, START + w.S + 1) if planner.startswith("str2") else None
    rows = []
    touched = np.zeros(w.A, bool)  # PDMObservation's collided tracks
    red_within: set[int] = set()  # and its red lights the ego was within
    for i in range(w.S):
        boxes = observe(w, t, ag, reactive)
        rows.append((ego, boxes))
        if i == w.S - 1:
            break
        seen = boxes._replace(valid=boxes.valid & ~touched)  # what PDM's observation keeps
        if history is not None:
            history.record(t, ego.centre(), ego.velocity, boxes)
            sample = history.sample(t)
            prediction = np.asarray(predict({k: v[None] for k, v in sample.items()}))[0]
            poses = plan_str2(
                w, t, ego, seen, prediction, i, planner == "str2", ignored=frozenset(red_within)
            )
        elif planner == "pdm_closed":
            poses = plan_pdm_closed(w, t, ego, seen, ignored=frozenset(red_within))
        else:
            poses = plan(w, planner, t, ego, boxes)
        footprint = box(*ego.centre(), EGO_LENGTH, EGO_WIDTH)
        row = w.lane_light[min(t, w.lane_light.shape[0] - 1)]
        for k in range(w.L):
            red = row[k] == TrafficLight.RED and w.on_route[k] and w.polygons[k] is not None
            if red and footprint.within(w.polygons[k]):
                red_within.add(k)
        for j in np.flatnonzero(boxes.valid):
            b = box(*boxes.xy[j], boxes.yaw[j], boxes.length[j], boxes.width[j])
            touched[j] |= footprint.intersects(b)
        accel, rate = track(ego, poses)
        new_ego = propagate(ego, accel, rate)
        if reactive:
            ag = agents_step(w, ag, t, ego, sequential)
        ego, t = new_ego, t + 1
    history = {k: np.array([getattr(e, k) for e, _ in rows], np.float64) for k in EGO_FIELDS}
    for key, field in (
        ("agent_xy", "xy"),
        ("agent_yaw", "yaw"),
        ("agent_velocity", "velocity"),
        ("agent_length", "length"),
        ("agent_width", "width"),
        ("agent_valid", "valid"),
        ("agent_static", "static"),
    ):
        history[key] = np.array([getattr(b, field) for _, b in rows], np.float64)
    return history


# ---------------------------------------------------------------------- the score
def _route_objects(w: World, h: np.ndarray) -> list[int]:
    """`get_current_route_objects`: the lane holding a point (the lowest-numbered), else every lane
    connector holding it."""
    inside = [int(k) for k in np.flatnonzero(h)]
    lanes = [k for k in inside if not w.is_connector[k]]
    return lanes[:1] if lanes else [k for k in inside if w.is_connector[k]]


def _with_candidates(w: World, h: np.ndarray, candidates: list[int]) -> list[int]:
    """`get_route_obj_with_candidates`."""
    out = [k for k in candidates if h[k]]
    if not out and len(candidates) == 1:
        out = [k for k in sorted(w.successors[candidates[0]]) if h[k]]
    return out


def get_route(w: World, points: np.ndarray, holding: np.ndarray) -> list[list[int]]:
    """nuPlan's `get_route` over centres points [S, 2] (lanes holding them [S, L]), with
    `remove_extra_lane_connectors`; lists sorted, so that the first is the lowest-numbered."""
    route: list[list[int]] = []
    cur: list[int] = []
    for ind, (p, h) in enumerate(zip(points, holding, strict=True)):
        if cur:
            cur = _with_candidates(w, h, cur)
        if not cur:
            cur = _route_objects(w, h)
            if (
                ind > 1
                and route[-1]
                and w.is_connector[route[-1][0]]
                and ((cur and w.is_connector[cur[0]]) or (not cur and w.in_intersection(p)))
            ):
                near = [k for k in route[-1] if w.polygons[k].distance(shapely.Point(p)) < 5.0]
                if near:
                    cur = near
        cur = sorted(cur)
        route.append(cur)
    # remove_extra_lane_connectors
    backwards = route[::-1]
    for ind, last in enumerate(list(backwards)):
        if ind == 0 or len(last) <= 1:
            continue
        after = backwards[ind - 1]
        if len(last) > len(after) and all(k in last for k in after):
            backwards[ind] = after
        if after and not w.is_connector[after[0]]:
            keep = [k for k in last if k in w.predecessors[after[0]]]
            if keep:
                backwards[ind] = keep
    return backwards[::-1]


def corners_route(w: World, corner_holding: np.ndarray) -> list[list[set[int]]]:
    """nuPlan's `extract_corners_route`: per sample, the lanes of FL, RL, RR, FR."""
    out, cand = [], []
    for ind, hs in enumerate(corner_holding):
        corners, after = [], []
        for h in hs:
            r = _with_candidates(w, h, cand) if cand else []
            if not r:
                r = _route_objects(w, h)
                if ind == 1:
                    cand += [k for k in r if k not in cand]
            after += [k for k in r if k not in after]
            corners.append(set(r))
        out.append(corners)
        cand = after
    return out


def progress_along_roadblocks(w: World, blocks: list[int], points: np.ndarray) -> float:
    """`PerFrameProgressAlongRouteComputer` over points [P, 2] along roadblock entries, each given
    by the lane whose baseline stands for it (its roadblock from `w.roadblock`)."""
    base = [w.baselines[k] for k in blocks]
    poly = [w.roadblock[k][1] for k in blocks]
    project = lambda i, p: float(base[i].project(shapely.Point(p)))  # noqa: E731
    first = lambda i: np.asarray(base[i].coords[0])  # noqa: E731
    last = lambda i: np.asarray(base[i].coords[-1])  # noqa: E731
    cur, prev, total = 0, project(0, points[0]), 0.0
    for p in points[1:]:
        pt = shapely.Point(p)
        if poly[cur].contains(pt):
            d = project(cur, p)
            total += d - prev
            prev = d
            continue
        nxt, skipped, skipped_progress = cur + 1, None, 0.0
        while nxt < len(blocks):
            if poly[nxt].contains(pt):
                back = base[cur].length - prev
                end = last(cur)
                cur = nxt
                d = project(cur, p)
                total += back + (d - project(cur, end)) + skipped_progress
                prev = d
                break
            if nxt + 1 >= len(blocks):
                break
            before = last(skipped if skipped is not None else cur)
            skipped = nxt
            skipped_progress += project(skipped, first(nxt + 1)) - project(skipped, before)
            nxt += 1
    return total


def expert_roadblocks(w: World, route: list[list[int]]) -> list[int]:
    """`get_route_simplified` and `get_route_baseline_roadblock_linkedlist`: the first lane of
    each new roadblock along the simplified route."""
    simplified: list[list[int]] = []
    for entry in route:
        if entry and (not simplified or not set(entry) & set(simplified[-1])):
            simplified.append(entry)
    blocks, prev = [], None
    for entry in simplified:
        key = w.roadblock[entry[0]][0]
        if key != prev:
            prev = key
            blocks.append(entry[0])
    return blocks


def common_or_connected(w: World, corners: list[set[int]]) -> bool:
    """`extract_common_or_connecting_route_objs` on the lanes of FL, RL, RR, FR (`corners_route`)."""
    fl, rl, rr, fr = corners
    if not (fl and rl and rr and fr):
        return False
    if fl & rl & rr & fr:
        return True
    out = lambda s: {j for k in s for j in w.successors[k]}  # noqa: E731
    inc = lambda s: {j for k in s for j in w.predecessors[k]}  # noqa: E731
    rr_or_out, rl_or_out = rr | out(rr), rl | out(rl)
    rear = (rl & rr_or_out) | (rr & rl_or_out)
    if rear:
        return bool(((fl | inc(fl)) & rr_or_out) & ((fr | inc(fr)) & rl_or_out))
    return False


def _angle(ego_x, ego_y, ego_h, px, py) -> float:
    """`get_agent_relative_angle` from the rear axle (NaN on top of it; the cosine clipped)."""
    v = np.array([px - ego_x, py - ego_y])
    norm = np.hypot(*v)
    if norm == 0:
        return np.nan
    return float(np.arccos(np.clip(np.dot([math.cos(ego_h), math.sin(ego_h)], v / norm), -1, 1)))


def comfort_signals(h: dict) -> dict[str, np.ndarray]:
    """nuPlan's state extractors on the stored states (delta exactly DT)."""
    d = REAR_AXLE_TO_CENTRE
    n = len(h["x"])
    lon = h["acceleration"] + d * (h["yaw_rate"] ** 2 + h["yaw_acceleration"])
    lat = np.zeros(n)
    mag = np.abs(h["acceleration"])

    def smooth(x):
        return np.round(savgol_filter(x, polyorder=2, window_length=min(8, n)), 8)

    def derive(x, window, order, deriv):
        window = min(window, n)
        return np.round(
            savgol_filter(x, polyorder=order, window_length=window, deriv=deriv, delta=DT), 8
        )

    lon_s, lat_s, mag_s = smooth(lon), smooth(lat), smooth(mag)
    heading = h["heading"]
    adj = np.zeros(n)
    adj[1:] = np.cumsum(np.round(np.diff(heading) / (2 * np.pi)))
    unwrapped = heading - 2 * np.pi * adj
    return {
        "lon_acceleration": lon_s,
        "lat_acceleration": lat_s,
        "lon_jerk": derive(lon_s, 15, 2, 1),
        "jerk": derive(mag_s, 15, 2, 1),
        "yaw_rate": derive(unwrapped, 5, 2, 1),
        "yaw_acceleration": derive(unwrapped, 5, 3, 2),
    }


def score(scenario: Scenario, history: dict) -> dict:
    """nuPlan's closed-loop score of a history from `rollout` (the deviations as the JAX metrics)."""
    w = World(scenario)
    S = len(history["x"])
    if S != w.S:
        raise ValueError(f"a history of {S} samples; the scenario scores {w.S}")
    A = w.A
    ego = [Ego(*(float(history[k][i]) for k in EGO_FIELDS)) for i in range(S)]
    centres = np.array([e.centre() for e in ego])
    corners = np.array([box_corners(c[0], c[1], c[2], EGO_LENGTH, EGO_WIDTH) for c in centres])
    ego_boxes = [(c[0], c[1], c[2], EGO_LENGTH, EGO_WIDTH) for c in centres]
    speed = np.array([abs(e.velocity) for e in ego])
    valid = history["agent_valid"] > 0.5
    static = history["agent_static"] > 0.5
    axy, ayaw = history["agent_xy"], history["agent_yaw"]
    alen, awid, avel = history["agent_length"], history["agent_width"], history["agent_velocity"]

    holding = w.lanes_holding(centres[:, :2])  # [S, L]
    corner_holding = w.lanes_holding(corners.reshape(-1, 2)).reshape(S, 4, w.L)
    route = get_route(w, centres[:, :2], holding)
    route_first = [r[0] if r else -1 for r in route]
    in_lanes = [common_or_connected(w, c) for c in corners_route(w, corner_holding)]

    def agent_box(i, j):
        return (axy[i, j, 0], axy[i, j, 1], ayaw[i, j], alen[i, j], awid[i, j])

    # -- collisions: each track at its first contact, typed there
    first: dict[int, int] = {}
    at_fault_samples: set[int] = set()
    counts = {"vru": 0, "vehicle": 0, "object": 0}
    for i in range(S):
        e = ego[i]
        front = shapely.LineString([corners[i, 0], corners[i, 3]])
        for j in range(A):
            if j in first or not valid[i, j]:
                continue
            if not in_collision(ego_boxes[i], agent_box(i, j)):
                continue
            other = box(*agent_box(i, j))
            first[j] = i
            if speed[i] <= 0.05:
                fault = False  # stopped ego
            elif static[i, j] or np.hypot(*avel[i, j]) <= 0.05:
                fault = True  # stopped track
            elif _angle(e.x, e.y, e.heading, *axy[i, j]) > np.deg2rad(150.0):
                fault = False  # rear
            elif front.intersects(other):
                fault = True  # front
            else:
                fault = not in_lanes[i]  # lateral
            if fault:
                at_fault_samples.add(i)
                kind = w.types[j]
                if kind in VRU:
                    counts["vru"] += 1
                elif kind == AgentType.VEHICLE:
                    counts["vehicle"] += 1
                elif kind in OBJECTS:
                    counts["object"] += 1
    f = lambda k, thr: max(0.0, 1.0 - k / (thr + 1.0))  # noqa: E731
    no_collisions = f(counts["vru"], 0) * f(counts["vehicle"], 0) * f(counts["object"], 1)

    # -- drivable area: a corner in no lane, outside the area and 0.3 m or more from both the
    # area and the centre's lanes
    drivable_area = 1.0
    for i in range(S):
        for k in range(4):
            c = corners[i, k]
            if corner_holding[i, k].any() or w.in_drivable(c):
                continue
            pt = shapely.Point(c)
            d_route = min((w.rings[lane].distance(pt) for lane in route[i]), default=np.inf)
            if min(d_route, w.drivable_distance(c)) >= 0.3:
                drivable_area = 0.0

    # -- driving direction: progress along the centre's first lane, summed over 1 s windows
    progress_steps, prev_id, prev_d = [], route_first[0], None
    for i in range(S):
        lane = route_first[i]
        if lane < 0:
            progress_steps.append(0.0)
            continue
        if lane == prev_id:
            d = w.baselines[lane].project(shapely.Point(centres[i, :2]))
            progress_steps.append(d - prev_d if (prev_d is not None and d) else 0.0)
            prev_d = d
        else:
            prev_d = None
            progress_steps.append(0.0)
            prev_id = lane
    windows = [sum(progress_steps[max(0, i - 10) : i + 1]) for i in range(S)]
    worst = abs(min(windows))
    driving_direction = 1.0 if worst < 2.0 else (0.5 if worst < 6.0 else 0.0)

    # -- progress along the roadblocks of the expert's route
    expert = w.ego_xy[START : START + w.horizon]
    blocks = expert_roadblocks(w, get_route(w, expert, w.lanes_holding(expert)))
    if not blocks:
        progress = 1.0
    else:
        ego_progress = progress_along_roadblocks(w, blocks, centres[:, :2])
        expert_progress = progress_along_roadblocks(w, blocks, expert)
        if ego_progress < -2.0:
            progress = 0.0
        else:
            progress = min(1.0, max(ego_progress, 2.0) / max(expert_progress, 2.0))
    making_progress = 1.0 if progress >= 0.2 else 0.0

    # -- time to collision: at-fault contact, or a projected contact within 0.1 .. 0.9 s
    ttc = 1.0
    for i in range(S):
        if i in at_fault_samples:
            ttc = 0.0
            break
        if speed[i] <= 5e-3:
            continue
        e = ego[i]
        cx, cy, ch = centres[i]
        tracks = []
        # lateral tracks count off the lanes, or with the rear axle in an intersection
        lateral = not in_lanes[i] or w.in_intersection((e.x, e.y))
        for j in range(A):
            if not valid[i, j] or (j in first and first[j] <= i):
                continue
            angle = _angle(e.x, e.y, e.heading, *axy[i, j])
            if angle < np.deg2rad(30.0) or (lateral and not angle > np.deg2rad(150.0)):
                tracks.append(j)
        for k in range(1, 10):
            tk = DT * k
            ego_k = (
                cx + speed[i] * tk * math.cos(ch), cy + speed[i] * tk * math.sin(ch), ch,
                EGO_LENGTH, EGO_WIDTH,
            )  # fmt: skip
            hit = False
            for j in tracks:
                v = 0.0 if static[i, j] else np.hypot(*avel[i, j])
                h = ayaw[i, j]
                other = (
                    axy[i, j, 0] + v * tk * math.cos(h), axy[i, j, 1] + v * tk * math.sin(h), h,
                    alen[i, j], awid[i, j],
                )  # fmt: skip
                if in_collision(ego_k, other):
                    hit = True
                    break
            if hit:
                ttc = 0.0
                break
        if ttc == 0.0:
            break

    # -- speed limit (the centre's first lane; a lane limit of 0 is none; a connector: the largest
    # of its neighbours' limits, none if one is unknown or 0). JAX: of several connectors only the
    # first counts (the devkit takes all their neighbours)
    over = 0.0
    for i in range(S):
        if route_first[i] < 0:
            continue
        limit = w.lane_speed[route_first[i]]
        if np.isfinite(limit):
            over += max(speed[i] - limit, 0.0)
    speed_limit = max(0.0, 1.0 - over / (2.23 * (S - 1))) if over > 0 else 1.0

    # -- comfort
    signals = comfort_signals(history)
    comfort = float(
        all(((x > lo) & (x < hi)).all() for x, (lo, hi) in
            ((signals[k], b) for k, b in COMFORT_BOUNDS.items()))
    )  # fmt: skip

    multipliers = no_collisions * drivable_area * driving_direction * making_progress
    weighted = (5.0 * progress + 5.0 * ttc + 4.0 * speed_limit + 2.0 * comfort) / 16.0
    return {
        "no_collisions": no_collisions,
        "drivable_area": drivable_area,
        "driving_direction": driving_direction,
        "making_progress": making_progress,
        "progress": progress,
        "ttc": ttc,
        "speed_limit": speed_limit,
        "comfort": comfort,
        "cls": multipliers * weighted,
    }


def simulate(scenario: Scenario, planner: str, reactive: bool, sequential: bool = True) -> dict:
    """The closed-loop score of a planner on a scenario."""
    return score(scenario, rollout(scenario, planner, reactive, sequential))
