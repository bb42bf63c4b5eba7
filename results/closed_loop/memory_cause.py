"""Which of PDM-Closed's two memories changed scene-0757's NR score (README, the closed-loop table): its
rollout with each memory blanked (the planner sees it empty) against both on. Output: memory_cause.txt.

    .venv/bin/python results/closed_loop/memory_cause.py   # about 6 minutes on 2 cores
"""

import jax
import jax.numpy as jnp

from str2_jax.sim import metrics, pdm, world
from str2_jax.sim.scene import SIM_STEPS
from str2_jax.simulate import _scenes

ids, scenes, buckets, _, _ = _scenes("cache/nuscenes-fixtures", "all", None)
k = ids.index("scene-0757")
scene = jax.tree.map(jnp.asarray, scenes[k])


def variant(blank):
    def planner(sc, view):
        return pdm.pdm_closed(
            sc, view._replace(**{f: jnp.zeros_like(getattr(view, f)) for f in blank})
        )

    return jax.jit(
        lambda s: metrics.score(s, world.rollout(s, planner, False, True, SIM_STEPS - 1))
    )


for blank in [(), ("touched",), ("red_within",), ("touched", "red_within")]:
    out = variant(blank)(scene)
    print(
        blank or "both on",
        {m: round(float(getattr(out, m)), 4) for m in ("cls", "progress", "no_collisions", "ttc")},
    )
