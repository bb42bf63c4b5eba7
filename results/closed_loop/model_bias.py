"""Why the model alone (str2_raw) scores low in closed loop: its open-loop bias, and that bias
compounding when the ego follows it. Writes model_bias.txt beside this file.

    .venv/bin/python results/closed_loop/model_bias.py

1. Open loop, the first 256 windows of the synthetic validation split (cache/synthetic-n200-s0): the mean
   signed error of `generate` against the log, along the ego's heading (x, metres; + = ahead of the log)
   and across it (y; + = left), at 1, 2, 4 and 8 s, with standard errors over windows.
2. Closed loop, str2_raw with log-replay agents on the first 4 validation scenarios: the simulated ego's speed
   minus the log's at 0, 2, 4 and 6 s, and its distance from the logged position.
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from str2_jax.data.cache_source import SPLITS, ScenarioCache
from str2_jax.data.sample import make_sample
from str2_jax.data.scenario import FUTURE_STEPS
from str2_jax.sim import str2_loop
from str2_jax.sim.scene import START, stack
from str2_jax.simulate import _scenes, run_config

CACHE = "cache/synthetic-n200-s0"
HERE = Path(__file__).parent


def main() -> None:
    predict, _ = str2_loop.checkpoint_predictor(
        run_config("configs/ladder.py:ladder-2", []), "results/ladder2_cks"
    )
    lines = []
    cache = ScenarioCache(CACHE)
    records = [r for r in range(len(cache)) if cache.split[r] == SPLITS["val"]]
    windows = []  # every 1 s from START, with a whole logged future
    for r in records:
        scenario, plan = cache.scenario_and_plan(r)
        for t0 in range(START, scenario.num_steps - FUTURE_STEPS, 10):
            s = make_sample(scenario, t0, prepared=plan)
            if s["target_valid"].all():
                windows.append(s)
        if len(windows) >= 256:
            break
    windows = windows[:256]
    pred = np.concatenate(
        [
            predict({k: np.stack([x[k] for x in windows[lo : lo + 8]]) for k in windows[0]})
            for lo in range(0, len(windows), 8)
        ]
    )
    target = np.stack([s["target"] for s in windows])
    err = pred[..., :2] - target[..., :2]  # [N, 80, 2], the frame of the ego at t0
    lines.append(f"open loop, {len(err)} windows of {CACHE} val (mean signed error +- SE, m):")
    for sec in (1, 2, 4, 8):
        e = err[:, sec * 10 - 1]
        se = e.std(0) / np.sqrt(len(e))
        lines.append(
            f"  {sec} s: along {e[:, 0].mean():+.3f} +- {se[0]:.3f}, across {e[:, 1].mean():+.3f} +- {se[1]:.3f}"
        )

    ids, scenes, buckets, scenarios, plans = _scenes(CACHE, "val", 4)
    assert len({b.name for b in buckets}) == 1, "one batch: the scenes must share a bucket"
    arrays = jax.tree.map(jnp.asarray, stack(scenes))
    samples, _, _ = str2_loop.rollout(arrays, scenarios, plans, predict, False, False, steps=61)
    v = np.asarray(samples.ego.velocity)
    c = np.asarray(samples.ego.centre())
    lines.append("closed loop, str2_raw, log-replay agents, first 4 val scenarios:")
    for i, scenario in enumerate(scenarios):
        a, e = scenario.agents, scenario.agents.ego
        parts = []
        for sec in (0, 2, 4, 6):
            k, t = sec * 10, START + sec * 10
            dv = v[i, k] - np.hypot(a.vx[e, t], a.vy[e, t])
            dx = np.hypot(c[i, k, 0] - a.x[e, t], c[i, k, 1] - a.y[e, t])
            parts.append(f"{sec} s: speed {dv:+.2f} m/s, {dx:.2f} m off")
        lines.append(f"  {ids[i]}: " + "; ".join(parts))
    text = "\n".join(lines) + "\n"
    print(text, end="")
    (HERE / "model_bias.txt").write_text(text)


if __name__ == "__main__":
    main()
