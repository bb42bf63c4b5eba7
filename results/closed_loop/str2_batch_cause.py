"""Why STR2's NR-CLS on synthetic-0-104 (the synthetic split, ladder-2's checkpoint) went from 0.688
to 0.0 at pdm.VERSION 3 (README, the closed-loop table). The scene's closed loop (log-replay agents)
three times: alone (batch 1); in the batch of 8 the CLI ran it in (`--batch 8`: the small bucket's
first 8 scenes), the model called once over the 8 as the CLI calls it; and in the same batch with the
model called once per scene, on that scene's sample alone (so that only the jitted, vmapped world
and candidates see the batch). Then:
- the runs' scores, and the first planning step at which a batch run's ego states part from alone's;
- at every step of the batched run, how far the model's prediction for the scene, predicted inside
  that batch, lies from the same inputs predicted alone (the batch's own effect on the model);
- around the parting step, each run's branch (the model's trajectory, a candidate, the emergency
  brake), best candidate, its score and the runner-up's; the first step whose branch or best
  candidate differs;
- in each run, every road user's first contact with the ego and the at-fault rule's terms there.
Output: str2_batch_cause.txt.

    .venv/bin/python results/closed_loop/str2_batch_cause.py [ROOT]   # about 30 minutes on 2 cores

ROOT holds the cache and the checkpoint (default: here).
"""

import sys

import jax
import jax.numpy as jnp
import numpy as np

from str2_jax import cli
from str2_jax.sim import corridor, geometry, metrics, pdm, str2_loop
from str2_jax.sim.scene import stack
from str2_jax.sim.str2_planner import describe_choice
from str2_jax.simulate import _scenes

ROOT = sys.argv[1] if len(sys.argv) > 1 else "."
SCENE = "synthetic-0-104"
BATCH = 8
PART = 1e-4  # m: ego positions further apart than this have parted
AROUND = 3  # planning steps shown either side of the parting step

ids, scenes, buckets, scenarios, plans = _scenes(f"{ROOT}/cache/synthetic-w2-n200-s0", "val", None)
me = ids.index(SCENE)
# the batch simulate_learned ran the scene in: the first BATCH scenes of its bucket
chunk = [i for i, b in enumerate(buckets) if b.name == buckets[me].name][:BATCH]
assert me in chunk and len(chunk) == BATCH
row = chunk.index(me)
config = cli.run_config("configs/ladder.py:ladder-2", [])
cli.quiet_logs()
predict, _ = str2_loop.checkpoint_predictor(config, f"{ROOT}/results/ladder2_cks")
# per step: max |batched - alone| of the scene's prediction (m / rad)
batch_effect: list[float] = []


def sample_of(batch: dict[str, np.ndarray], r: int) -> dict[str, np.ndarray]:
    """Row r of a batch of samples, as a batch of one."""
    return {k: v[r : r + 1] for k, v in batch.items()}


def predict_and_compare(batch: dict[str, np.ndarray]) -> np.ndarray:
    out = predict(batch)
    alone = predict(sample_of(batch, row))
    batch_effect.append(float(np.abs(out[row] - alone[0]).max()))
    return out


def closed_loop(members: list[int], predictor, at: int):
    arrays = jax.tree.map(jnp.asarray, stack([scenes[i] for i in members]))
    samples, choice, _ = str2_loop.rollout(
        arrays, [scenarios[i] for i in members], [plans[i] for i in members], predictor, False
    )
    pick = lambda tree: jax.tree.map(lambda x: np.asarray(x[at]), tree)  # noqa: E731
    scene = jax.tree.map(lambda x: x[at], arrays)
    samples, choice = pick(samples), pick(choice)
    return samples, choice, metrics.score(scene, jax.tree.map(jnp.asarray, samples))


runs = {
    "alone": closed_loop([me], predict, 0),
    "batched": closed_loop(chunk, predict_and_compare, row),
    "model per scene": closed_loop(chunk, str2_loop.one_scene_at_a_time(predict), row),
}
print(f"{SCENE}, log-replay agents, STR2 on ladder-2, pdm.VERSION {pdm.VERSION}")
for name, (_, _, score) in runs.items():
    scores = {m: round(float(getattr(score, m)), 4) for m in metrics.Scores._fields}
    print(f"  {name:>15}: {scores}")
print(
    f"the model's prediction inside the batch against alone, same inputs: max |diff| "
    f"{max(batch_effect):.2e} over the {len(batch_effect)} steps (median {np.median(batch_effect):.2e};"
    f" exactly 0 at {sum(d == 0 for d in batch_effect)} steps)"
)


a, ca, _ = runs["alone"]
for name in ("batched", "model per scene"):
    b, cb, _ = runs[name]
    apart = np.hypot(a.ego.x - b.ego.x, a.ego.y - b.ego.y)
    same = all(
        np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True)
    )
    print(f"\n{name} against alone: samples bit for bit equal {same}; ", end="")
    differ = np.flatnonzero(apart > 0)
    if len(differ):
        print(
            f"the ego positions first differ at step {differ[0]} ({apart[differ[0]]:.1e} m); ",
            end="",
        )
    parted = np.flatnonzero(apart > PART)
    if len(parted) == 0:
        print(f"the ego states never part (max {apart.max():.1e} m)")
        continue
    t0 = int(parted[0])
    print(
        f"the ego states part at step {t0} ({t0 / 10:.1f} s): {apart[t0]:.2e} m; at the end {apart[-1]:.1f} m"
    )
    flips = np.flatnonzero(
        (ca.best != cb.best) | (ca.braking != cb.braking) | (ca.model_output != cb.model_output)
    )
    if len(flips):
        t1 = int(flips[0])
        print(
            f"first step whose branch or best candidate differs: {t1}, the ego {apart[t1]:.1e} m apart then"
        )
        print(f"  alone {describe_choice(ca, t1)}\n  {name} {describe_choice(cb, t1)}")
    for t in range(max(0, t0 - AROUND), min(len(apart), t0 + AROUND + 1)):
        model = f"the batched model's diff {batch_effect[t]:.1e}, " if name == "batched" else ""
        print(
            f"step {t:3d}: {model}ego {apart[t]:.1e} m apart | alone: "
            f"{describe_choice(ca, t)} | {name}: {describe_choice(cb, t)}"
        )


def contacts(samples, n_steps: int) -> list[str]:
    """Every road user's first contact with the ego box, with the terms of the at-fault rule."""
    ego, boxes = samples.ego, samples.agents
    corners = np.asarray(corridor.ego_box_at_centre(jnp.asarray(ego.centre())))
    boxes_c = np.asarray(geometry.box_corners(boxes.xy, boxes.yaw, boxes.length, boxes.width))
    overlap = np.asarray(geometry.boxes_overlap(corners[:, None], boxes_c)) & boxes.valid
    overlap[n_steps:] = False
    angle = np.asarray(metrics.angle_to(jax.tree.map(jnp.asarray, ego), jnp.asarray(boxes.xy)))
    front = np.asarray(geometry.boxes_overlap(corners[:, [0, 0, 3, 3]][:, None], boxes_c))
    speed, track_speed = np.abs(ego.velocity), np.linalg.norm(boxes.velocity, axis=-1)
    lines = []
    for k in np.flatnonzero(overlap.any(0)):
        t = int(np.argmax(overlap[:, k]))
        lines.append(
            f"track {k} ({metrics.AgentType(int(scenes[me].agent_type[k])).name.lower()}) at step {t}:"
            f" ego {speed[t]:.2f} m/s, track {track_speed[t, k]:.2f} m/s (static"
            f" {bool(boxes.static[t, k])}), angle {np.degrees(angle[t, k]):.0f} deg (behind:"
            f" {angle[t, k] > metrics.BEHIND}), ego's front edge on it {bool(front[t, k])}"
        )
    return lines or ["none"]


n = int(scenes[me].horizon) - 1
for name, (samples, _, _) in runs.items():
    print(f"\ncontacts {name}:\n  " + "\n  ".join(contacts(samples, n)))
