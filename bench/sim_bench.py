"""Closed-loop simulation throughput: scenario-steps/s and agent-steps/s for each planner x agents
mode x batch size, compilation timed apart, on synthetic scenarios made in the run.

    python bench/sim_bench.py [--planners log_replay idm pdm_closed] [--agents log_replay idm]
                              [--batch 1 8] [--steps 149] [--out sim_bench.json]

On one GPU (a prepared command that fits in 5 minutes):

    python bench/sim_bench.py --planners pdm_closed idm --agents idm log_replay \\
        --batch 64 512 2048 --steps 149 --out $OUT/sim_bench.json

nuplan-devkit runs STR2 at about 40 scenario-steps/s (4k scenarios in about 5 hours).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import jax
import jax.numpy as jnp
import numpy as np
from machine import describe

from str2_jax.data.sources import synthetic
from str2_jax.sim import metrics, planners, world
from str2_jax.sim.scene import scene_arrays, stack

NUPLAN_DEVKIT_SCENARIO_STEPS_PER_S = 40.0


def scenes_for(batch: int, bucket_name: str = "small"):
    """`batch` synthetic scenes of one bucket (seeds from 0, cycled if fewer fit)."""
    out, seed = [], 0
    while len(out) < min(batch, 16):
        scene, bucket = scene_arrays(synthetic.generate(seed))
        seed += 1
        if bucket.name == bucket_name:
            out.append(scene)
    return stack([out[i % len(out)] for i in range(batch)])


def measure(planner: str, reactive: bool, batch: int, steps: int) -> dict:
    arrays = jax.tree.map(jnp.asarray, scenes_for(batch))

    def one(scene):
        samples = world.rollout(scene, planners.PLANNERS[planner], reactive, steps=steps)
        return metrics.score(scene, samples).cls, samples.agents.valid.sum()

    t = time.perf_counter()
    run = jax.jit(jax.vmap(one)).lower(arrays).compile()
    compile_s = time.perf_counter() - t
    t = time.perf_counter()
    cls, agents = jax.block_until_ready(run(arrays))
    run_s = time.perf_counter() - t
    scenario_steps = batch * steps
    return {
        "planner": planner,
        "agents": "idm" if reactive else "log_replay",
        "batch": batch,
        "steps": steps,
        "compile_s": round(compile_s, 2),
        "run_s": round(run_s, 3),
        "scenario_steps_per_s": round(scenario_steps / run_s, 1),
        "agent_steps_per_s": round(float(np.sum(agents)) / run_s, 1),
        "x_nuplan_devkit": round(scenario_steps / run_s / NUPLAN_DEVKIT_SCENARIO_STEPS_PER_S, 2),
        "mean_cls": round(float(np.mean(cls)), 4),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--planners", nargs="+", default=["log_replay", "idm", "pdm_closed"])
    p.add_argument("--agents", nargs="+", default=["log_replay", "idm"])
    p.add_argument("--batch", nargs="+", type=int, default=[1, 8])
    p.add_argument("--steps", type=int, default=149)
    p.add_argument("--out")
    a = p.parse_args()
    if a.steps < metrics.MIN_SAMPLES:
        p.error(f"--steps must be at least {metrics.MIN_SAMPLES} (the comfort filters' window)")
    dev = jax.devices()[0]
    print(describe(f"jax {jax.__version__} on {dev.platform} ({getattr(dev, 'device_kind', '')})"))
    rows = []
    print(f"{'planner':>18s} {'agents':>10s} {'batch':>5s} {'compile s':>9s} {'scen-steps/s':>12s}"
          f" {'agent-steps/s':>13s} {'x devkit':>8s}")  # fmt: skip
    for planner in a.planners:
        for agents in a.agents:
            for batch in a.batch:
                r = measure(planner, agents == "idm", batch, a.steps)
                rows.append(r)
                print(f"{planner:>18s} {agents:>10s} {batch:>5d} {r['compile_s']:>9.1f} "
                      f"{r['scenario_steps_per_s']:>12.1f} {r['agent_steps_per_s']:>13.0f} "
                      f"{r['x_nuplan_devkit']:>8.2f}", flush=True)  # fmt: skip
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(json.dumps({"device": str(dev), "rows": rows}, indent=1) + "\n")


if __name__ == "__main__":
    main()
