"""Closed-loop simulation throughput: scenario-steps/s and agent-steps/s for each planner x agents
mode x batch size, compilation timed apart, on synthetic scenarios made in the run.

    python bench/sim_bench.py [--planners log_replay idm pdm_closed str2 str2_raw]
                              [--agents log_replay idm] [--batch 1 8] [--steps 149]
                              [--config configs/ladder.py:ladder-2 --checkpoint results/ladder2_cks]
                              [--out sim_bench.json]

`str2` and `str2_raw` (STR2's planner around a model, and the model alone) run the host loop of
`sim.str2_loop` with the checkpoint's `generate`, and add the seconds per stage (raster on the host;
model, candidates and world on the device).

On one GPU (a prepared command that fits in 5 minutes):

    python bench/sim_bench.py --planners pdm_closed idm --agents idm log_replay \\
        --batch 64 512 2048 --steps 149 --out $OUT/sim_bench.json

nuplan-devkit runs STR2 at about 40 scenario-steps/s (4k scenarios in about 5 hours).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from str2_jax.machine import restart_with_malloc_hugepages

restart_with_malloc_hugepages()  # as the CLIs run: README, "Training on CPU: huge pages"

import jax  # noqa: E402
import numpy as np  # noqa: E402
from machine import describe  # noqa: E402

from str2_jax import cli, simulate  # noqa: E402
from str2_jax.data.raster import RasterConfig, prepare_map  # noqa: E402
from str2_jax.data.sources import synthetic  # noqa: E402
from str2_jax.sim import metrics  # noqa: E402
from str2_jax.sim.scene import scene_arrays  # noqa: E402

NUPLAN_DEVKIT_SCENARIO_STEPS_PER_S = 40.0


def scenes_for(batch: int, bucket_name: str = "small"):
    """`batch` synthetic scenarios of one bucket, with their scenes and buckets (seeds from 0,
    cycled if fewer than 16 fit)."""
    out, seed = [], 0
    while len(out) < min(batch, 16):
        scenario = synthetic.generate(seed)
        scene, bucket = scene_arrays(scenario)
        seed += 1
        if bucket.name == bucket_name:
            out.append((scenario, scene, bucket))
    return [out[i % len(out)] for i in range(batch)]


def measure(planner: str, reactive: bool, batch: int, steps: int, predict=None) -> dict:
    """One (planner, agents, batch) row: `simulate.simulate` (or `simulate_learned` for a planner
    around a model) on `batch` scenes, one batch."""
    scenarios, scenes, buckets = zip(*scenes_for(batch), strict=True)
    stages = {}
    if planner in simulate.LEARNED:
        plans = [prepare_map(s, RasterConfig()) for s in scenarios]
        table, times, _, _ = simulate.simulate_learned(
            scenes, buckets, scenarios, plans, predict, planner == "str2", reactive, batch,
            steps=steps,
        )  # fmt: skip
        stages = {k: round(v, 3) for k, v in times.report().items()}
        compile_s = stages["compile_s"]
        run_s = sum(stages[k] for k in ("world_s", "raster_s", "model_s", "candidates_s"))
    else:
        table, compile_s, run_s, _ = simulate.simulate(
            scenes, buckets, planner, reactive, batch, steps=steps
        )
    scenario_steps = batch * steps
    return {
        "planner": planner,
        "agents": "idm" if reactive else "log_replay",
        "batch": batch,
        "steps": steps,
        "compile_s": round(compile_s, 2),
        "run_s": round(run_s, 3),
        "scenario_steps_per_s": round(scenario_steps / run_s, 1),
        "x_nuplan_devkit": round(scenario_steps / run_s / NUPLAN_DEVKIT_SCENARIO_STEPS_PER_S, 2),
        "mean_cls": round(float(np.mean(table["cls"])), 4),
        **({"stage_seconds": stages} if stages else {}),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--planners", nargs="+", default=["log_replay", "idm", "pdm_closed"])
    p.add_argument("--agents", nargs="+", default=["log_replay", "idm"])
    p.add_argument("--batch", nargs="+", type=int, default=[1, 8])
    p.add_argument("--steps", type=int, default=149)
    p.add_argument("--config", default="configs/ladder.py:ladder-2", help="str2: the run config")
    p.add_argument("--checkpoint", default="results/ladder2_cks", help="str2: the checkpoint")
    p.add_argument("--out")
    a = p.parse_args()
    if a.steps < metrics.MIN_SAMPLES:
        p.error(f"--steps must be at least {metrics.MIN_SAMPLES} (the comfort filters' window)")
    dev = jax.devices()[0]
    print(describe(f"jax {jax.__version__} on {dev.platform} ({getattr(dev, 'device_kind', '')})"))
    predict = None
    if set(a.planners) & set(simulate.LEARNED):
        from str2_jax.sim import str2_loop

        predict, _ = str2_loop.checkpoint_predictor(cli.run_config(a.config, []), a.checkpoint)
    rows = []
    print(f"{'planner':>18s} {'agents':>10s} {'batch':>5s} {'compile s':>9s} {'scen-steps/s':>12s}"
          f" {'x devkit':>8s}  stages (s)")  # fmt: skip
    for planner in a.planners:
        for agents in a.agents:
            for batch in a.batch:
                r = measure(planner, agents == "idm", batch, a.steps, predict)
                rows.append(r)
                st = r.get("stage_seconds", {})
                split = " ".join(
                    f"{k[:-2]} {st[k]:.1f}"
                    for k in ("raster_s", "model_s", "candidates_s", "world_s")
                    if k in st
                )
                print(f"{planner:>18s} {agents:>10s} {batch:>5d} {r['compile_s']:>9.1f} "
                      f"{r['scenario_steps_per_s']:>12.1f} {r['x_nuplan_devkit']:>8.2f}  {split}",
                      flush=True)  # fmt: skip
                if a.out:  # after every row: a run stopped at its time limit keeps its rows
                    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
                    report = {"device": str(dev), "rows": rows}
                    Path(a.out).write_text(json.dumps(report, indent=1) + "\n")


if __name__ == "__main__":
    main()
