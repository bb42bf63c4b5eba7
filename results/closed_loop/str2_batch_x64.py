"""Whether a float64 world makes STR2's closed loop independent of the batch: synthetic-0-104 (NR,
ladder-2), the scene whose NR-CLS is 0.6875 alone and 0.0 in its batch of 8 in float32
(str2_batch_cause.py), run alone and in that batch with `jax_enable_x64` on and every float array
of the scenes in float64 (the world, the candidates and the scorer then compute in float64), and the
model called once per scene (batch 1; it stays float32: its parameters are). Prints both runs'
scores and how far their ego states and plans lie apart. Output: str2_batch_x64.txt.

    .venv/bin/python results/closed_loop/str2_batch_x64.py [ROOT]

`simulate --float64` runs the same way (`scene.in_float64`, `str2_loop.one_scene_at_a_time`).
"""

import sys

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from str2_jax import cli  # noqa: E402
from str2_jax.sim import metrics, str2_loop  # noqa: E402
from str2_jax.sim.scene import in_float64, stack  # noqa: E402
from str2_jax.simulate import _scenes  # noqa: E402

ROOT = sys.argv[1] if len(sys.argv) > 1 else "."
SCENE, BATCH = "synthetic-0-104", 8

ids, scenes, buckets, scenarios, plans = _scenes(f"{ROOT}/cache/synthetic-w2-n200-s0", "val", None)
me = ids.index(SCENE)
chunk = [i for i, b in enumerate(buckets) if b.name == buckets[me].name][:BATCH]
assert me in chunk and len(chunk) == BATCH
config = cli.run_config("configs/ladder.py:ladder-2", [])
cli.quiet_logs()
predict, _ = str2_loop.checkpoint_predictor(config, f"{ROOT}/results/ladder2_cks")


def closed_loop(members: list[int]):
    arrays = jax.tree.map(jnp.asarray, stack([in_float64(scenes[i]) for i in members]))
    samples, _, _ = str2_loop.rollout(
        arrays,
        [scenarios[i] for i in members],
        [plans[i] for i in members],
        str2_loop.one_scene_at_a_time(predict),
        False,
    )
    at = members.index(me)
    samples = jax.tree.map(lambda x: np.asarray(x[at]), samples)
    scene = jax.tree.map(lambda x: x[at], arrays)
    return samples, metrics.score(scene, jax.tree.map(jnp.asarray, samples))


alone, s_alone = closed_loop([me])
batched, s_batched = closed_loop(chunk)
print(f"{SCENE}, log-replay agents, STR2 on ladder-2, the world in float64, the model per scene")
for name, s in (("alone", s_alone), ("batch of 8", s_batched)):
    print(
        f"  {name:>10}: { ({m: round(float(getattr(s, m)), 6) for m in metrics.Scores._fields}) }"
    )
print(f"  ego dtype {alone.ego.x.dtype}")
apart = np.hypot(alone.ego.x - batched.ego.x, alone.ego.y - batched.ego.y)
plans_apart = np.abs(alone.plan - batched.plan).max((1, 2))
print(
    f"  ego positions apart: max {apart.max():.2e} m (first nonzero at step"
    f" {int(np.flatnonzero(apart > 0)[0]) if (apart > 0).any() else None}); plans apart: max"
    f" {plans_apart.max():.2e} (m / rad)"
)
