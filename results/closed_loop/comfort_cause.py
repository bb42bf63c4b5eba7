"""Where STR2's closed-loop plans fail comfort: for every scenario of a run whose comfort is 0, the
signals out of bounds, their first step and the planner's branch around it. Writes comfort_cause.txt.

    .venv/bin/python results/closed_loop/comfort_cause.py

Runs str2 (the retrained ladder-2 CKS model, 21 candidates) with IDM agents on the first 4 synthetic
validation scenarios, as synthetic4-idm-str2.json does, and reads the comfort signals of its history
(`metrics.comfort_signals`, nuPlan's bounds).
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from str2_jax.sim import metrics, str2_loop
from str2_jax.sim.scene import stack
from str2_jax.simulate import _scenes, run_config

CACHE = "cache/synthetic-n200-s0"
HERE = Path(__file__).parent


def main() -> None:
    predict, _ = str2_loop.checkpoint_predictor(
        run_config("configs/ladder.py:ladder-2", []), "results/ladder2_cks"
    )
    ids, scenes, buckets, scenarios, plans = _scenes(CACHE, "val", 4)
    assert len({b.name for b in buckets}) == 1, "one batch: the scenes must share a bucket"
    arrays = jax.tree.map(jnp.asarray, stack(scenes))
    samples, choice, _ = str2_loop.rollout(arrays, scenarios, plans, predict, True, True)
    scores = jax.jit(jax.vmap(metrics.score))(arrays, samples)
    lines = ["str2, IDM agents, first 4 synthetic validation scenarios:"]
    for i, sid in enumerate(ids):
        n = int(scenes[i].horizon) - 1
        ego = jax.tree.map(lambda x, i=i: x[i], samples.ego)
        signals = jax.tree.map(np.asarray, metrics.comfort_signals(ego, jnp.asarray(n)))
        model = np.asarray(choice.model_output[i, :n])
        best = np.asarray(choice.best[i, :n])
        lines.append(
            f"  {sid}: comfort {float(scores.comfort[i]):.0f}, CLS {float(scores.cls[i]):.3f}"
        )
        for name, (lo, hi) in metrics.COMFORT_BOUNDS.items():
            x = signals[name][:n]
            bad = np.flatnonzero((x <= lo) | (x >= hi))
            if len(bad) == 0:
                continue
            k = int(bad[0])
            around = slice(max(k - 3, 0), k + 4)
            plans_here = [
                "model" if m else f"cand {b}"
                for m, b in zip(model[around], best[around], strict=True)
            ]
            lines.append(
                f"    {name}: {len(bad)} samples out of ({lo}, {hi}), first at {k / 10:.1f} s "
                f"({x[k]:+.2f}); plans at steps {around.start}-{around.stop - 1}: {', '.join(plans_here)}"
            )
        switches = np.flatnonzero(np.diff(best) != 0)
        lines.append(f"    the best candidate changed {len(switches)} times in {n} steps")
    text = "\n".join(lines) + "\n"
    print(text, end="")
    (HERE / "comfort_cause.txt").write_text(text)


if __name__ == "__main__":
    main()
