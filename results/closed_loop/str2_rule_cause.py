"""Why STR2's closed-loop scores fell on two fixture scenes with pdm.VERSION 3, the corridor leader
rule of PDM-Closed that STR2's candidates share (f8e62c1; README, the closed-loop table): AV2
0a1e6f0a with log-replay agents (0.972 to 0.534: comfort and TTC fail) and nuScenes scene-0757 with
IDM agents (0.425 to 0.0). Each scene's closed loop alone (batch 1: these scenes ran one per bucket,
so the batch does not enter), on ladder-2's checkpoint, with the older code and with today's; then:
- both runs' scores, and the first step at which the ego states part;
- the first planning step whose branch (the model's trajectory, a candidate, the emergency brake) or
  best candidate differs, and both runs' best and runner-up there, with the ego states still equal;
- today's run: which comfort signals leave their bounds and where; the shortest history whose TTC
  fails, and the road users whose removal makes that history pass; every first contact.
Output: str2_rule_cause.txt.

    git worktree add /tmp/str2_v2 fc4ba3a   # the code before the corridor rule (pdm.VERSION 2)
    PYTHONPATH=/tmp/str2_v2 .venv/bin/python results/closed_loop/str2_rule_cause.py dump /tmp/v2.npz
    .venv/bin/python results/closed_loop/str2_rule_cause.py compare /tmp/v2.npz
    # each step about 5 minutes on 2 cores
"""

import sys

import jax
import jax.numpy as jnp
import numpy as np

from str2_jax import cli
from str2_jax.sim import dynamics, metrics, pdm, str2_loop, str2_planner, world
from str2_jax.sim.scene import START, stack
from str2_jax.sim.str2_planner import Str2Choice, describe_choice
from str2_jax.simulate import _scenes

CASES = (  # (cache, scene, reactive agents)
    ("cache/av2-fixtures", "0a1e6f0a-1817-4a98-b02e-db8c9327d151", False),
    ("cache/nuscenes-fixtures", "scene-0757", True),
)
PROBES = (4, None)  # per case: the sample at which the centreline candidate 0 is probed
PART = 1e-4  # m: ego positions further apart than this have parted
CHOICE = ("best", "braking", "model_output", "scores")

config = cli.run_config("configs/ladder.py:ladder-2", [])
cli.quiet_logs()
predict, _ = str2_loop.checkpoint_predictor(config, "results/ladder2_cks")


def closed_loop(cache: str, scene_id: str, reactive: bool):
    """(scene arrays, samples, choices, scores) of one scene run alone."""
    ids, scenes, _, scenarios, plans = _scenes(cache, "all", None)
    me = ids.index(scene_id)
    arrays = jax.tree.map(jnp.asarray, stack([scenes[me]]))
    samples, choice, _ = str2_loop.rollout(arrays, [scenarios[me]], [plans[me]], predict, reactive)
    first = lambda tree: jax.tree.map(lambda x: np.asarray(x[0]), tree)  # noqa: E731
    scene = jax.tree.map(lambda x: x[0], arrays)
    samples, choice = first(samples), first(choice)
    return scene, samples, choice, metrics.score(scene, jax.tree.map(jnp.asarray, samples))


def flat(score: metrics.Scores) -> dict[str, float]:
    return {m: round(float(getattr(score, m)), 4) for m in metrics.Scores._fields}


def centre_probe(scene, samples, t: int) -> tuple[int, float]:
    """At sample t (its ego and road users, the memories empty), the centreline candidate at 20 %
    of the limit (candidate 0: it does not depend on the model's prediction): its first at-fault
    collision step in the scorer's 4 s (0.1 s steps; above 40 if none) and its 4 s advance (m)."""
    at = lambda tree: jax.tree.map(lambda a: jnp.asarray(a[t]), tree)  # noqa: E731
    ego, boxes = at(samples.ego), at(samples.agents)
    none = jnp.zeros(boxes.valid.shape, bool)
    view = world.View(
        jnp.asarray(START + t), ego, boxes, none, jnp.zeros(scene.lane_valid.shape, bool)
    )
    fc = pdm.observation(scene, view)
    poses = str2_planner.model_poses(ego, jnp.zeros((80, 3)))
    every, centreline, limit = str2_planner.candidates(scene, view, poses, fc)
    states = pdm.simulate_proposals(ego, every[:, : pdm.PROPOSAL_STEPS + 1])
    scores = pdm.score_proposals(scene, states, fc, centreline, str2_planner.STR2_RULES, limit)
    advance = jnp.linalg.norm(every[0, pdm.PROPOSAL_STEPS, :2] - every[0, 0, :2])
    return int(scores.collision_step[0]), float(advance)


def dump(path: str) -> None:
    out = {"pdm_version": pdm.VERSION}
    for k, (cache, scene_id, reactive) in enumerate(CASES):
        scene, samples, choice, score = closed_loop(cache, scene_id, reactive)
        if PROBES[k] is not None:
            out[f"{k}/probe"] = centre_probe(scene, samples, PROBES[k])
        for f in dynamics.EgoState._fields:
            out[f"{k}/ego/{f}"] = getattr(samples.ego, f)
        for f in CHOICE:
            out[f"{k}/choice/{f}"] = getattr(choice, f)
        out[f"{k}/plan"] = samples.plan
        for m, v in flat(score).items():
            out[f"{k}/score/{m}"] = v
        print(scene_id, flat(score))
    np.savez(path, **out)


def branch_counts(c: Str2Choice) -> dict[str, int]:
    """Steps planned on each branch: the model's trajectory, a candidate, the emergency brake."""
    model, brake = c.model_output, c.braking
    return {
        "model": int(model.sum()),
        "candidate": int((~model & ~brake).sum()),
        "brake": int(brake.sum()),
    }


def comfort_report(ego: dynamics.EgoState, n: int) -> list[str]:
    """Each comfort signal outside its strict bounds over the scored samples: where and how far."""
    signals = metrics.comfort_signals(jax.tree.map(jnp.asarray, ego), jnp.asarray(n))
    lines = []
    for name, (lo, hi) in metrics.COMFORT_BOUNDS.items():
        s = np.asarray(signals[name])[:n]
        bad = np.flatnonzero((s <= lo) | (s >= hi))
        if len(bad):
            worst = bad[np.argmax(np.abs(s[bad]))]
            lines.append(
                f"{name}: outside ({lo}, {hi}) at {len(bad)} steps, {bad[0]}..{bad[-1]};"
                f" worst {s[worst]:.2f} at step {worst}"
            )
    return lines or ["every signal within its bounds"]


def first_failing(scene, samples, metric: str):
    """(the first sample whose metric fails, i.e. the shortest failing history's last, or None;
    the jitted metric of a history of h - 1 samples with the road users' `valid` given)."""
    samples_j = jax.tree.map(jnp.asarray, samples)
    n = int(min(int(scene.horizon) - 1, samples.ego.x.shape[0]))
    upto = jax.jit(
        lambda h, valid: getattr(
            metrics.score(
                scene._replace(horizon=h),
                samples_j._replace(agents=samples_j.agents._replace(valid=valid)),
            ),
            metric,
        )
    )
    valid = samples_j.agents.valid
    fails = [t for t in range(metrics.MIN_SAMPLES, n + 1) if upto(t + 1, valid) == 0]
    return (fails[0] - 1 if fails else None), upto


def ttc_report(scene, samples) -> list[str]:
    """The first sample whose TTC fails, and the road users whose removal makes it pass."""
    last, ttc_upto = first_failing(scene, samples, "ttc")
    if last is None:
        return ["TTC passes"]
    t = last + 1
    valid = jnp.asarray(samples.agents.valid)
    deciders = [
        k
        for k in np.flatnonzero(np.asarray(valid[:t]).any(0))
        if ttc_upto(t + 1, valid.at[:, k].set(False)) == 1
    ]
    ego = samples.ego
    speed = float(np.abs(ego.velocity[t - 1]))
    lines = [f"the first failing sample: step {t - 1} (ego {speed:.2f} m/s)"]
    for k in deciders:
        b = samples.agents
        d = float(np.hypot(b.xy[t - 1, k, 0] - ego.x[t - 1], b.xy[t - 1, k, 1] - ego.y[t - 1]))
        v = float(np.linalg.norm(b.velocity[t - 1, k]))
        kind = metrics.AgentType(int(scene.agent_type[k])).name.lower()
        lines.append(
            f"  without track {k} ({kind}, {v:.2f} m/s, {d:.1f} m from the rear axle) it passes"
        )
    return lines if deciders else [*lines, "  no single road user decides it"]


def compare(path: str) -> None:
    old = np.load(path)
    print(f"older code pdm.VERSION {int(old['pdm_version'])}, today's {pdm.VERSION}")
    for k, (cache, scene_id, reactive) in enumerate(CASES):
        scene, samples, choice, score = closed_loop(cache, scene_id, reactive)
        agents = "IDM" if reactive else "log-replay"
        print(f"\n{scene_id} ({cache}), {agents} agents, alone")
        o_score = {m: float(old[f"{k}/score/{m}"]) for m in metrics.Scores._fields}
        print(f"  older: {o_score}\n  today: {flat(score)}")
        o_ego = dynamics.EgoState(*(old[f"{k}/ego/{f}"] for f in dynamics.EgoState._fields))
        o_choice = Str2Choice(*(old[f"{k}/choice/{f}"] for f in CHOICE))
        n_choice = Str2Choice(*(np.asarray(getattr(choice, f)) for f in CHOICE))
        apart = np.hypot(o_ego.x - samples.ego.x, o_ego.y - samples.ego.y)
        parted = np.flatnonzero(apart > PART)
        if len(parted):
            print(f"  the ego states part at step {parted[0]} ({apart[parted[0]]:.1e} m)")
        plan_diff = np.abs(old[f"{k}/plan"] - samples.plan).max((1, 2))
        differ = np.flatnonzero(plan_diff > PART)
        if len(differ):
            t = int(differ[0])
            print(
                f"  the first plan that differs: step {t}, by up to {plan_diff[t]:.2f} (m / rad),"
                f" the ego {apart[t]:.1e} m apart\n    older {describe_choice(o_choice, t, 4)}"
                f"\n    today {describe_choice(n_choice, t, 4)}"
            )
        flips = np.flatnonzero(
            np.any([getattr(o_choice, f) != getattr(n_choice, f) for f in CHOICE[:3]], axis=0)
        )
        if len(flips):
            t = int(flips[0])
            print(f"  first step whose branch or best differs: {t} (ego {apart[t]:.1e} m apart)")
            for s in range(t, min(t + 4, len(apart))):
                print(
                    f"    step {s:3d}: older {describe_choice(o_choice, s, 4)} | today"
                    f" {describe_choice(n_choice, s, 4)}"
                )
        plans = {name: branch_counts(c) for name, c in (("older", o_choice), ("today", n_choice))}
        print(f"  plans (steps): {plans}")
        for name, c in (("older", o_choice), ("today", n_choice)):
            print(f"  emergency brake {name} at steps {np.flatnonzero(c.braking).tolist()}")
        at = list(range(0, 31, 5))
        print(
            f"  ego speed (m/s) at steps {at}: older {[round(float(v), 2) for v in o_ego.velocity[at]]},"
            f" today {[round(float(v), 2) for v in samples.ego.velocity[at]]}"
        )
        if PROBES[k] is not None:
            t = PROBES[k]
            (o_hit, o_adv), (n_hit, n_adv) = old[f"{k}/probe"], centre_probe(scene, samples, t)
            print(
                f"  centreline candidate 0 at step {t} (the memories empty): first at-fault"
                f" collision step older {int(o_hit)}, today {n_hit} (brake at <= 20);"
                f" 4 s advance older {o_adv:.1f} m, today {n_adv:.1f} m"
            )
        n = int(min(int(scene.horizon) - 1, samples.ego.x.shape[0]))
        for name, ego in (("older", o_ego), ("today", samples.ego)):
            print(f"  comfort {name}: " + "; ".join(comfort_report(ego, n)))
        print("  TTC today: " + "\n".join(ttc_report(scene, samples)))
        last, _ = first_failing(scene, samples, "drivable_area")
        if last is not None:
            print(
                f"  drivable area today: first failing sample {last}; planned there:"
                f" {describe_choice(n_choice, last, 4)}"
            )


if __name__ == "__main__":
    {"dump": dump, "compare": compare}[sys.argv[1]](sys.argv[2])
