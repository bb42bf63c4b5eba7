"""Closed-loop simulation of a cache's scenarios, scored with nuPlan's closed-loop score (CLS).

    python -m str2_jax.simulate --cache DIR --split val --planner idm --agents idm --out cls.json
    python -m str2_jax.simulate --cache DIR --planner str2 --config configs/ladder.py:ladder-2 \
        --checkpoint results/ladder2_cks --out cls.json [--config.key=value ...]

Every scenario becomes scene arrays (`sim.scene`, built once per scenario and run), grouped by
shape bucket and run `--batch` at a time through one jitted, vmapped rollout + score. The planner's
CLS is printed beside the log-replay and IDM baselines of the same scenarios and agents, with the
scenario-steps per second (compilation apart). `--agents log_replay` gives nuPlan's NR-CLS,
`--agents idm` its R-CLS.

`--planner str2` is STR2's closed-loop planner around a trained model (`sim.str2_planner`: 21
candidates scored, one chosen), `--planner str2_raw` the model's trajectory alone. Their loop runs on
the host, one model batch per step (`sim.str2_loop`), and the report adds the seconds per stage.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

from str2_jax import cli
from str2_jax.machine import compilation_cache

AGENTS = ("log_replay", "idm")
BASELINES = ("log_replay", "idm")
LEARNED = ("str2", "str2_raw")  # planners around a trained model (--config, --checkpoint)


def planner_version(planner: str) -> int | None:
    """The version of a planner's code that its reports carry (`planner_version`, in the report and
    in each baseline): `sim/planners.py`'s IDM_VERSION for `idm`, `sim/pdm.py`'s VERSION for the
    planners built from its pieces (`pdm_closed`, `str2`); None for the others."""
    if planner == "idm":
        from str2_jax.sim.planners import IDM_VERSION

        return IDM_VERSION
    if planner in ("pdm_closed", "str2"):
        from str2_jax.sim.pdm import VERSION

        return VERSION
    return None


def _versioned(planner: str) -> dict:
    version = planner_version(planner)
    return {} if version is None else {"planner_version": version}


def _scenes(cache_dir: str, split: str, limit: int | None):
    """(scenario ids, scenes, buckets, scenarios, raster plans) of a cache split, in record order."""
    from str2_jax.data.cache_source import SPLITS, ScenarioCache
    from str2_jax.sim.scene import scene_arrays

    cache = ScenarioCache(cache_dir)
    want = SPLITS[split]
    records = [r for r in range(len(cache)) if want is None or cache.split[r] == want]
    if limit is not None:
        records = records[:limit]
    if not records:
        raise ValueError(f"{cache_dir}: no scenarios in split {split!r}")
    ids, scenes, buckets, scenarios, plans = [], [], [], [], []
    for r in records:
        scenario, plan = cache.scenario_and_plan(r)
        scene, bucket = scene_arrays(scenario)
        ids.append(str(cache.scenario_ids[r]))
        scenes.append(scene)
        buckets.append(bucket)
        scenarios.append(scenario)
        plans.append(plan)
    return ids, scenes, buckets, scenarios, plans


def _runner(planner: str, reactive: bool, sequential: bool, steps: int | None = None):
    """jit(vmap(scene -> (scores, samples)))."""
    import jax

    from str2_jax.sim import metrics, planners, world
    from str2_jax.sim.scene import SIM_STEPS

    def one(scene):
        samples = world.rollout(
            scene, planners.PLANNERS[planner], reactive, sequential, steps or SIM_STEPS - 1
        )
        return metrics.score(scene, samples), samples

    return jax.jit(jax.vmap(one))


def simulate(
    scenes,
    buckets,
    planner: str,
    reactive: bool,
    batch: int,
    sequential: bool = True,
    keep_samples: set[int] | None = None,
    steps: int | None = None,
    compiler_options: dict | None = None,
):
    """Scores (dict of [N] arrays) of every scene, run `batch` at a time per bucket; the seconds
    spent compiling and running; and the samples of the scenes in `keep_samples` (for videos)."""
    import jax

    from str2_jax.sim.scene import stack

    run = _runner(planner, reactive, sequential, steps)
    by_bucket: dict[str, list[int]] = defaultdict(list)
    for i, b in enumerate(buckets):
        by_bucket[b.name].append(i)
    results: dict[int, dict] = {}
    kept = {}
    compile_s = run_s = 0.0
    for members in by_bucket.values():
        size = min(batch, len(members))  # a bucket's batches share one program
        run_bucket = None
        for lo in range(0, len(members), size):
            chunk = members[lo : lo + size]
            padded = chunk + [chunk[0]] * (size - len(chunk))
            arrays = stack([scenes[i] for i in padded])
            if run_bucket is None:
                t = time.perf_counter()
                run_bucket = run.lower(arrays).compile(compiler_options)
                compile_s += time.perf_counter() - t
            t = time.perf_counter()
            scores, samples = jax.block_until_ready(run_bucket(arrays))
            run_s += time.perf_counter() - t
            scores = jax.tree.map(np.asarray, scores._asdict())
            for k, i in enumerate(chunk):
                results[i] = {m: v[k] for m, v in scores.items()}
                if keep_samples and i in keep_samples:
                    kept[i] = jax.tree.map(lambda x, k=k: np.asarray(x[k]), samples)
    order = sorted(results)
    table = {m: np.array([results[i][m] for i in order]) for m in results[order[0]]}
    return table, compile_s, run_s, kept


def simulate_learned(
    scenes,
    buckets,
    scenarios,
    prepared,
    predict,
    use_candidates: bool,
    reactive: bool,
    batch: int,
    sequential: bool = True,
    steps: int | None = None,
    threads: int = 0,
    keep_samples: set[int] | None = None,
):
    """`simulate` for a planner around a model (`str2_loop.rollout`, host-driven): scores of every
    scene, the stage times (`StepTimes`), how often each branch of the planner was taken, and the
    samples of the scenes in `keep_samples`."""
    import jax

    from str2_jax.sim import metrics, str2_loop
    from str2_jax.sim.scene import SIM_STEPS, stack

    score = jax.jit(jax.vmap(metrics.score))
    by_bucket: dict[str, list[int]] = defaultdict(list)
    for i, b in enumerate(buckets):
        by_bucket[b.name].append(i)
    results: dict[int, dict] = {}
    kept = {}
    times = str2_loop.StepTimes()
    branches = {"model_output": 0, "candidate": 0, "emergency_brake": 0, "steps": 0}
    for members in by_bucket.values():
        size = min(batch, len(members))
        for lo in range(0, len(members), size):
            chunk = members[lo : lo + size]
            padded = chunk + [chunk[0]] * (size - len(chunk))
            arrays = jax.tree.map(jax.numpy.asarray, stack([scenes[i] for i in padded]))
            samples, choice, t = str2_loop.rollout(
                arrays,
                [scenarios[i] for i in padded],
                [prepared[i] for i in padded],
                predict,
                reactive,
                use_candidates,
                sequential,
                steps or SIM_STEPS - 1,
                threads=threads,
            )
            times.add(t)
            scores = jax.tree.map(np.asarray, score(arrays, samples)._asdict())
            choice = jax.tree.map(np.asarray, choice)
            for k, i in enumerate(chunk):
                results[i] = {m: v[k] for m, v in scores.items()}
                if keep_samples and i in keep_samples:
                    kept[i] = jax.tree.map(lambda x, k=k: np.asarray(x[k]), samples)
                n = min(int(scenes[i].horizon) - 1, choice.best.shape[1])  # the scored steps
                brake = choice.braking[k, :n]
                model = choice.model_output[k, :n]
                branches["emergency_brake"] += int(brake.sum())
                branches["model_output"] += int(model.sum())
                branches["candidate"] += int((~brake & ~model).sum())
                branches["steps"] += n
    order = sorted(results)
    table = {m: np.array([results[i][m] for i in order]) for m in results[order[0]]}
    return table, times, branches, kept


def _summary(table: dict) -> dict:
    return {m: float(np.mean(v)) for m, v in table.items() if m != "num_samples"}


def main(argv: list[str] | None = None) -> int:
    from str2_jax.sim.planners import PLANNERS

    p = argparse.ArgumentParser(
        prog="python -m str2_jax.simulate", description=__doc__.split("\n\n")[0]
    )
    p.add_argument("--cache", required=True, help="cache folder (python -m str2_jax.data.cache)")
    p.add_argument("--split", default="val", choices=("val", "train", "all"))
    p.add_argument("--planner", default="idm", choices=sorted(PLANNERS) + list(LEARNED))
    p.add_argument(
        "--config",
        help="str2 / str2_raw: the model's run config (configs/X.py[:arg], then --config.key=value)",
    )
    p.add_argument(
        "--checkpoint",
        help="str2 / str2_raw: a workdir, its checkpoints/ folder or checkpoints/STEP",
    )
    p.add_argument(
        "--agents",
        default="log_replay",
        choices=AGENTS,
        help="log_replay: non-reactive (NR-CLS); idm: nuPlan's IDM agents (R-CLS)",
    )
    p.add_argument(
        "--parallel-agents",
        action="store_true",
        help="move each IDM agent against the previous tick's occupancy map (nuPlan moves them "
        "one after another, each seeing those moved before it)",
    )
    p.add_argument(
        "--batch",
        type=int,
        default=64,
        help="scenarios run together (in float32 a scene's score can depend on the scenes beside "
        "it: --float64, or --batch 1)",
    )
    p.add_argument(
        "--float64",
        action="store_true",
        help="simulate and score in float64 (jax_enable_x64), a learned planner's model called "
        "once per scene: a scene's scores then do not depend on --batch",
    )
    p.add_argument("--limit", type=int, help="only the first N scenarios of the split")
    p.add_argument(
        "--steps", type=int, help="simulate only the first N steps (scored over them: a smoke run)"
    )
    p.add_argument(
        "--raster-threads", type=int, default=0, help="str2: host raster threads (0: one per core)"
    )
    p.add_argument(
        "--no-baselines", action="store_true", help="skip the log-replay and IDM baselines"
    )
    p.add_argument("--out", required=True, help="JSON report")
    p.add_argument("--per-scenario", help="also write every scenario's scores to this parquet file")
    p.add_argument("--video", help="folder for a GIF per scenario (the first --video-limit)")
    p.add_argument("--video-limit", type=int, default=4)
    p.add_argument("--verbose", action="store_true", help=cli.VERBOSE_HELP)
    a, rest = p.parse_known_args(argv)
    overrides = [x for x in rest if x.startswith("--config.")]
    if len(overrides) != len(rest):
        p.error(f"unrecognized arguments: {' '.join(x for x in rest if x not in overrides)}")
    if a.batch < 1:
        return cli.bad_input("--batch must be at least 1", a.verbose)
    if a.steps is not None and a.steps < 15:
        return cli.bad_input("--steps must be at least 15 (the comfort filters' window)", a.verbose)
    learned = a.planner in LEARNED
    if learned != (a.config is not None and a.checkpoint is not None) or (
        not learned and (a.config or a.checkpoint or overrides)
    ):
        return cli.bad_input(
            f"--config and --checkpoint go with --planner {' or '.join(LEARNED)}, and only with them",
            a.verbose,
        )
    compilation_cache()  # a rerun reads its programs back: "compile" is then that read
    if a.float64:
        import jax

        with jax.enable_x64(True):
            return _run(a, overrides, learned)
    return _run(a, overrides, learned)


def _run(a: argparse.Namespace, overrides: list[str], learned: bool) -> int:
    """The simulation, the report and its printout of `main`'s checked arguments."""
    try:
        ids, scenes, buckets, scenarios, plans = _scenes(a.cache, a.split, a.limit)
        config = cli.run_config(a.config, overrides) if learned else None
    except (ValueError, OSError) as e:  # CacheError, ScenarioError, SceneError, config errors
        return cli.bad_input(e, a.verbose)
    if a.float64:
        from str2_jax.sim.scene import in_float64

        scenes = [in_float64(s) for s in scenes]

    reactive = a.agents == "idm"
    mode = "R-CLS" if reactive else "NR-CLS"
    videos = set(range(min(a.video_limit, len(scenes)))) if a.video else None
    sequential = not a.parallel_agents
    extra: dict = {}
    if learned:
        from str2_jax.sim import str2_loop

        cli.quiet_logs()
        try:
            predict, extra["model"] = str2_loop.checkpoint_predictor(config, a.checkpoint)
        except SystemExit as e:
            return cli.bad_input(e, a.verbose)
        if a.float64:  # the model's rounding depends on its batch too
            predict = str2_loop.one_scene_at_a_time(predict)
            extra["model"]["calls"] = "per_scene"
        table, times, branches, kept = simulate_learned(
            scenes, buckets, scenarios, plans, predict, a.planner == "str2", reactive, a.batch,
            sequential, a.steps, a.raster_threads, videos,
        )  # fmt: skip
        stages = times.report()
        compile_s = stages["compile_s"]
        run_s = sum(stages[k] for k in ("world_s", "raster_s", "model_s", "candidates_s"))
        extra["stage_seconds"] = stages
        extra["branches"] = branches
    else:
        table, compile_s, run_s, kept = simulate(
            scenes, buckets, a.planner, reactive, a.batch, sequential, videos, a.steps
        )
    from str2_jax.sim.metrics import VERSION as METRICS_VERSION

    steps = int(table["num_samples"].sum())
    report = {
        "planner": a.planner,
        "agents": a.agents,
        "agent_update": "parallel" if a.parallel_agents else "sequential",
        "score": mode,
        "cls": float(table["cls"].mean()),
        "metrics": _summary(table),
        "scenarios": len(ids),
        "batch": a.batch,
        "float64": a.float64,
        "compile_s": compile_s,
        "run_s": run_s,
        "scenario_steps_per_s": steps / max(run_s, 1e-9),
        "baselines": {},
        "per_scenario": [
            {
                "scenario_id": sid,
                "bucket": b.name,
                "horizon": int(s.horizon),
                **{m: float(v[i]) for m, v in table.items()},
            }
            for i, (sid, b, s) in enumerate(zip(ids, buckets, scenes, strict=True))
        ],
        **extra,
        "deviations": DEVIATIONS,
        "metrics_version": METRICS_VERSION,
        **_versioned(a.planner),
    }
    lines = [f"{a.planner:>18s}  {mode} {report['cls']:.4f}"]
    if not a.no_baselines:
        for base in BASELINES:
            if base == a.planner:
                continue
            t, _, _, _ = simulate(
                scenes, buckets, base, reactive, a.batch, sequential, None, a.steps
            )
            report["baselines"][base] = {
                "cls": float(t["cls"].mean()),
                "metrics": _summary(t),
                **_versioned(base),
            }
            lines.append(f"{base:>18s}  {mode} {report['baselines'][base]['cls']:.4f}")
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(report, indent=1) + "\n")
    if a.per_scenario:
        import pyarrow as pa
        import pyarrow.parquet as pq

        pq.write_table(pa.Table.from_pylist(report["per_scenario"]), a.per_scenario)
    if a.video:
        from str2_jax.sim.video import write_video

        Path(a.video).mkdir(parents=True, exist_ok=True)
        for i, samples in kept.items():
            write_video(scenarios[i], scenes[i], samples, Path(a.video) / f"{ids[i]}.gif")
    print(f"{len(ids)} scenarios ({a.split}), {a.agents} agents, batch {a.batch}:")
    print("\n".join(lines))
    print(
        f"{report['scenario_steps_per_s']:.1f} scenario-steps/s (compile {compile_s:.1f} s apart); {a.out}"
    )
    if learned:
        st = extra["stage_seconds"]
        print(
            "seconds per stage: "
            + ", ".join(
                f"{k} {st[k + '_s']:.1f}" for k in ("raster", "model", "candidates", "world")
            )
            + f" (host {st['host_s']:.1f}, device {st['device_s']:.1f}); plans: "
            + ", ".join(f"{k} {v}" for k, v in branches.items() if k != "steps")
        )
    return 0


#: where the scores differ from nuplan-devkit's by construction (README "Closed loop: what differs")
DEVIATIONS = [
    "time step exactly 0.1 s (nuPlan: the log's microsecond timestamps)",
    "lane polygons from the Scenario's boundaries, or baselines buffered by 1.75 m",
    "a lane whose roadblock has no polygon stands for its own roadblock (progress along the expert's)",
    "IDM agents: a path's last baseline state kept (the devkit's create_path_from_se2 drops it)",
    "IDM agents: buffered paths as GEOS's pieces near their ends, capsules between (within 2 mm of shapely)",
    "IDM agents: a connector's stop lines are the STOP_LINE polygons meeting it or a lane entering it",
    "PDM-Closed: its leader among the 16 road users nearest along each corridor and the 16 red "
    "route lanes nearest the ego (512 polygon edges), ties in slot order; the corridor from a "
    "centreline window of 256 points; its route correction on the roadblock graph the lanes imply",
    "idm planner: its path keeps the last baseline state; its leader among 16 road users nearest "
    "along a path window of 256 points and the 16 red route lanes nearest the ego (512 polygon "
    "edges), ties in slot order (the devkit: its STRtree's order)",
    "initial ego: logged speed along the heading, central-difference acceleration, steering angle 0",
]


if __name__ == "__main__":
    sys.exit(main())
