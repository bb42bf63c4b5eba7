"""STR2's closed-loop planner around the model's 8 s prediction: 21 candidates, simulated with the
LQR and bicycle, scored PDM-style, one selected (the original's `STRClosedPlanner`,
tuplan_garage/planning/simulation/planner/pdm_planner/pdm_str_closed_planner.py with
`str_closed_planner.yaml`). Pure and jittable per scene; the model runs outside (`sim.str2_loop`).

The candidates, in order (the selection's tie order):
- 0-4: PDM-Closed's centreline (`pdm_route`) at IDM speeds 0.2 .. 1.0 of the current lane's limit
  (15 m/s unknown);
- 5-19: the model's path (its 81 rear-axle poses, now first), then that path shifted by -1 m and
  +1 m along each pose's left normal, each at the same 5 IDM speeds;
- 20: the model's trajectory itself.

IDM proposals are unrolled 8 s behind constant-velocity forecasts, red lights and the path's end
(`pdm.idm_proposals`); every candidate's first 4 s are tracked and scored. The scorer is PDM's with
the original's changes (`STR2_RULES`): a speed-limit multiplier (0 unless every simulated speed is
at most the current lane's limit; no limit, no check), comfort weight 10 (progress 5, TTC 5),
comfort bounds x 0.7 and progress not clipped at 0.

The plan (the selection order of the original):
1. the emergency brake when the best candidate (argmax, the lowest index of equals) collides at
   fault within 2 s, at any speed (`always_emergency_brake: true`);
2. else, in the first INIT_STABLE_STEPS planning steps, the model's trajectory;
3. else the best candidate: the model's trajectory (20) or the IDM proposal's 8 s of poses.

`use_candidates=False` is the ablation (`--planner str2_raw`): the model's trajectory, always.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from str2_jax.sim import dynamics, geometry, pdm
from str2_jax.sim.scene import Scene
from str2_jax.sim.world import PLAN_STEPS, Trajectory, View

MODEL_OFFSETS = (0.0, -1.0, 1.0)  # m to the left of each model pose (str_lateral_offsets + 0)
CENTRELINE_CANDIDATES = len(pdm.SPEED_FRACTIONS)  # 5
MODEL_CANDIDATE = CENTRELINE_CANDIDATES + len(MODEL_OFFSETS) * len(pdm.SPEED_FRACTIONS)  # 20
CANDIDATES = MODEL_CANDIDATE + 1  # 21
INIT_STABLE_STEPS = 8  # initstable_time: planning steps that return the model's trajectory
STR2_RULES = pdm.ScorerRules(
    comfort_weight=10.0, comfort_factor=0.7, clip_progress=False, speed_limit=True
)
BRAKE_MAX_SPEED = float("inf")  # always_emergency_brake: true


class Str2Choice(NamedTuple):
    """What the planner chose at one step (per scene)."""

    best: jax.Array  # [] int32, the best-scored candidate
    braking: jax.Array  # [] bool, the emergency brake was planned
    model_output: jax.Array  # [] bool, the plan is the model's trajectory
    scores: jax.Array  # [CANDIDATES] the candidates' scores


def candidate_kind(k: int) -> str:
    """ "centre" (candidates 0-4: the centreline), "path" (5-19: the model's paths) or "model"
    (20: the model's trajectory itself)."""
    if k == MODEL_CANDIDATE:
        return "model"
    return "centre" if k < CENTRELINE_CANDIDATES else "path"


def describe_choice(choice: Str2Choice, t: int, decimals: int = 6) -> str:
    """One line for step t of a recorded choice history (each field with a leading step axis, as
    jax or numpy arrays): the branch planned (brake, model or candidate), the best candidate and
    the runner-up (the best of the others, the first on ties), each with its kind and score."""
    branch = "brake" if choice.braking[t] else "model" if choice.model_output[t] else "candidate"
    scores = np.asarray(choice.scores[t])
    best = int(choice.best[t])
    order = np.argsort(-scores, kind="stable")
    second = int(order[1] if order[0] == best else order[0])
    return (
        f"{branch:9s} best {best:2d} ({candidate_kind(best)}) {scores[best]:.{decimals}f},"
        f" next {second:2d} ({candidate_kind(second)}) {scores[second]:.{decimals}f}"
    )


def model_poses(ego: dynamics.EgoState, prediction: jax.Array) -> jax.Array:
    """The model's trajectory as a plan: rear-axle world poses [PLAN_STEPS + 1, 3], the ego now and
    then the prediction [80, 3] (box-centre x, y, yaw at 0.1 .. 8 s in the frame of the ego's box
    centre now: the training target's frame)."""
    c = ego.centre()
    cos, sin = jnp.cos(c[2]), jnp.sin(c[2])
    px, py, pyaw = prediction[:, 0], prediction[:, 1], prediction[:, 2]
    centre = jnp.stack([c[0] + cos * px - sin * py, c[1] + sin * px + cos * py, c[2] + pyaw], -1)
    now = jnp.stack([ego.x, ego.y, ego.heading])[None]
    return jnp.concatenate([now, dynamics.rear_axle(centre)])


def model_paths(poses: jax.Array):
    """The model's path and its lateral offsets: paths [3, N, 3] (each pose moved `MODEL_OFFSETS`
    along heading + pi / 2, the heading kept), arc lengths [3, N], valid [N] (all)."""
    off = jnp.asarray(MODEL_OFFSETS, poses.dtype)[:, None, None]
    normal = jnp.stack([-jnp.sin(poses[:, 2]), jnp.cos(poses[:, 2])], -1)
    xy = poses[None, :, :2] + off * normal[None]
    seg = jnp.linalg.norm(jnp.diff(xy, axis=1), axis=-1)
    s = jnp.concatenate([jnp.zeros((len(MODEL_OFFSETS), 1), poses.dtype), jnp.cumsum(seg, 1)], 1)
    paths = jnp.concatenate([xy, jnp.broadcast_to(poses[None, :, 2:], xy.shape[:2] + (1,))], -1)
    return paths, s, jnp.ones(poses.shape[0], bool)


def candidates(scene: Scene, view: View, poses: jax.Array, fc: pdm.Forecast):
    """The 21 candidates' rear-axle poses [CANDIDATES, PLAN_STEPS + 1, 3] (module docstring) and
    (the centreline path, arc lengths, valid) that progress is measured along, and the current
    lane's limit (m/s, NaN unknown). `poses`: the model's plan (`model_poses`)."""
    ego = view.ego
    c_paths, c_s, c_valid, c_lane = pdm.proposal_paths(scene, ego)
    centre = (c_paths[:1], c_s[:1], c_valid)
    rear = jnp.stack([ego.x, ego.y])
    s_rear, _ = geometry.project_on_path(rear, c_paths[0, :, :2], c_s[0], c_valid)
    limit = pdm.lane_limit_at(scene, c_s[0], c_lane, s_rear)
    known = jnp.isfinite(limit) & (limit > 0)
    targets = jnp.where(known, limit, pdm.FALLBACK_SPEED) * jnp.asarray(
        pdm.SPEED_FRACTIONS, poses.dtype
    )
    red = pdm.observed_red_lanes(scene, view)
    on_centreline = pdm.idm_proposals(*centre, ego, targets, fc, red)  # [5, 81, 3]
    m_paths, m_s, m_valid = model_paths(poses)
    on_model = pdm.idm_proposals(m_paths, m_s, m_valid, ego, targets, fc, red)  # [15, 81, 3]
    every = jnp.concatenate([on_centreline, on_model, poses[None]])
    return every, (c_paths[0], c_s[0], c_valid), jnp.where(known, limit, jnp.inf)


def str2_plan(
    scene: Scene,
    view: View,
    prediction: jax.Array,
    iteration: jax.Array,
    use_candidates: bool = True,
) -> tuple[Trajectory, Str2Choice]:
    """The plan of one step from the model's prediction [80, 3] (`model_poses`' frame) at planning
    step `iteration` (0 at the first), and what was chosen."""
    poses = model_poses(view.ego, prediction)
    n = jnp.asarray(PLAN_STEPS + 1)
    if not use_candidates:
        zero = jnp.zeros((), jnp.int32)
        choice = Str2Choice(
            zero + MODEL_CANDIDATE, jnp.asarray(False), jnp.asarray(True), jnp.zeros(CANDIDATES)
        )
        return Trajectory(poses, n), choice
    ego = view.ego
    fc = pdm.observation(scene, view)
    every, centreline, limit = candidates(scene, view, poses, fc)
    states = pdm.simulate_proposals(ego, every[:, : pdm.PROPOSAL_STEPS + 1])
    scores = pdm.score_proposals(scene, states, fc, centreline, STR2_RULES, limit)
    chosen, best, braking = pdm.brake_or(ego, scores, every, BRAKE_MAX_SPEED)
    model_output = ~braking & ((iteration < INIT_STABLE_STEPS) | (best == MODEL_CANDIDATE))
    plan = jnp.where(model_output, poses, chosen)
    return Trajectory(plan, n), Str2Choice(
        best.astype(jnp.int32), braking, model_output, scores.score
    )
