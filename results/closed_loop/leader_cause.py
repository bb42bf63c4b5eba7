"""Why PDM-Closed's R-CLS on nuScenes scene-0757 fell from 0.650 to 0.0 with the corridor leader
rule (pdm.VERSION 3; README, the closed-loop table). Its rollout with IDM agents, and at some steps
PDM-Closed's view of it: whether the ego's own box lies in PDM's drivable map (lanes and car parks
of the 100 m square), how many of the 15 proposals score above 0, which one is planned, and the
first proposal's 4 s advance. Output: leader_cause.txt.

    .venv/bin/python results/closed_loop/leader_cause.py   # about 3 minutes on 2 cores

With every score 0, argmax's tie-break plans the first proposal (the centreline at 20 % of the
limit), so the run follows that proposal's IDM leader alone. The older rule's side (README) was
measured the same way on the code before the corridor rule (a `git worktree` at fc4ba3a), with
`pdm_proposals` written out as that code's `pdm_closed` composes it.
"""

import jax
import jax.numpy as jnp
import numpy as np

from str2_jax.sim import dynamics, geometry, metrics, pdm, world
from str2_jax.sim.scene import SIM_STEPS, START
from str2_jax.simulate import _scenes

STEPS = (10, 12, 15, 30, 45, 60, 90, 120)

ids, scenes, _, _, _ = _scenes("cache/nuscenes-fixtures", "all", None)
scene = jax.tree.map(jnp.asarray, scenes[ids.index("scene-0757")])


@jax.jit
def closed_loop(s):
    samples = world.rollout(s, pdm.pdm_closed, True, True, SIM_STEPS - 1)
    return samples, metrics.score(s, samples)


@jax.jit
def decision(ego, boxes, t):
    """At one recorded step (memories empty): (ego box corners in PDM's map [4], proposals with
    score > 0, best, brake, the first proposal's 4 s advance in m)."""
    none = jnp.zeros(boxes.valid.shape, bool)
    view = world.View(START + t, ego, boxes, none, jnp.zeros(scene.lane_speed.shape, bool))
    poses, centreline, fc = pdm.pdm_proposals(scene, view)
    states = pdm.simulate_proposals(ego, poses[:, : pdm.PROPOSAL_STEPS + 1])
    scores = pdm.score_proposals(scene, states, fc, centreline)
    _, best, brake = pdm.brake_or(ego, scores, poses, pdm.BRAKE_MAX_SPEED)
    c = ego.centre()
    size = jnp.asarray(dynamics.EGO_LENGTH), jnp.asarray(dynamics.EGO_WIDTH)
    corners = geometry.box_corners(c[:2], c[2], *size)
    edge_a, edge_b, owner, n = pdm.drivable_map(scene, c[:2])
    on = geometry.inside_polygons(corners, edge_a, edge_b, owner, n, strict=False).any(-1)
    advance = jnp.linalg.norm(poses[0, pdm.PROPOSAL_STEPS, :2] - poses[0, 0, :2])
    return on, (scores.score > 0).sum(), best, brake, advance


samples, score = closed_loop(scene)
print(
    f"scene-0757, IDM agents, pdm.VERSION {pdm.VERSION}:",
    {m: round(float(getattr(score, m)), 4) for m in ("cls", "progress", "drivable_area", "ttc")},
)
for t in STEPS:
    ego = jax.tree.map(lambda a, t=t: a[t], samples.ego)
    boxes = jax.tree.map(lambda a, t=t: a[t], samples.agents)
    on, positive, best, brake, advance = decision(ego, boxes, jnp.int32(t))
    print(
        f"step {t:3d}: ego speed {float(ego.velocity):5.2f} m/s, box corners in PDM's map "
        f"{np.asarray(on).astype(int)}, proposals scoring > 0: {int(positive):2d}, planned "
        f"{'emergency brake' if brake else f'proposal {int(best)}'}, proposal 0 advances "
        f"{float(advance):5.1f} m in 4 s"
    )
