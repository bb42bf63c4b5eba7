"""The closed loop of a learned planner: the host drives the steps, the model runs one batch a step.

Per step, over a batch of B scenes that advance together (all at the same log step):
1. world (jitted, vmapped): the observations of every scene (`world.observe`);
2. raster (host, a thread pool): each scene's `History` records the step, and `make_sample` draws the
   model's sample of it (`sim.history`);
3. model: one `predict` call on the B samples (`generate` on the device, for a checkpoint);
4. candidates (jitted, vmapped): STR2's 21 candidates, scored, one chosen (`sim.str2_planner`);
5. world (jitted, vmapped): the ego tracks the plan, the IDM agents react (`world.step`).

The samples of the history come out as those of `world.rollout` ([B, S, ...]), for `metrics.score`.
`StepTimes` sums each stage's wall seconds (every stage waits for its device work to finish, so
the four add up to the loop's time); each jitted stage's first call, and the model's, count as
compilation instead.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

import jax
import jax.numpy as jnp
import numpy as np

from str2_jax.data.raster import PreparedMap, Rasterizer
from str2_jax.data.sample import SampleConfig
from str2_jax.data.scenario import Scenario
from str2_jax.sim import world
from str2_jax.sim.history import History
from str2_jax.sim.scene import SIM_STEPS, START, Scene
from str2_jax.sim.str2_planner import Str2Choice, str2_plan
from str2_jax.sim.world import PLAN_STEPS

#: host batch of samples (make_sample's dicts stacked) -> predictions [B, 80, 3] (the target's frame)
Predict = Callable[[dict[str, np.ndarray]], np.ndarray]


@dataclasses.dataclass
class StepTimes:
    """Wall seconds per stage, summed over the steps (and the batches) of a run."""

    world: float = 0.0
    raster: float = 0.0
    model: float = 0.0
    candidates: float = 0.0
    compile: float = 0.0  # the warm-up call of each jitted stage (compilation, mostly)
    steps: int = 0  # loop steps (each over a batch of scenes)

    def add(self, other: StepTimes) -> None:
        for f in dataclasses.fields(self):
            setattr(self, f.name, getattr(self, f.name) + getattr(other, f.name))

    def report(self) -> dict[str, float]:
        total = self.world + self.raster + self.model + self.candidates
        out = {f"{k}_s": getattr(self, k) for k in ("world", "raster", "model", "candidates")}
        out["compile_s"] = self.compile
        out["host_s"] = self.raster  # on the host; the rest waits on the device
        out["device_s"] = total - self.raster
        out["steps"] = self.steps
        for k in ("world", "raster", "model", "candidates"):  # per loop step (a batch of scenes)
            out[f"{k}_ms_per_step"] = 1e3 * getattr(self, k) / max(self.steps, 1)
        return out


@functools.partial(jax.jit, static_argnames=("reactive",))
def _observe(scenes: Scene, state: world.SimState, reactive: bool) -> world.View:
    return jax.vmap(lambda sc, st: world.view(sc, st, reactive))(scenes, state)


@functools.partial(jax.jit, static_argnames=("use_candidates",))
def _plan(scenes: Scene, views: world.View, prediction, iteration, use_candidates: bool):
    return jax.vmap(lambda sc, v, p: str2_plan(sc, v, p, iteration, use_candidates))(
        scenes, views, prediction
    )


@functools.partial(jax.jit, static_argnames=("reactive", "sequential"))
def _advance(scenes: Scene, state, plan: world.Trajectory, reactive: bool, sequential: bool):
    return jax.vmap(lambda sc, st, pl: world.step(sc, st, pl, reactive, sequential))(
        scenes, state, plan
    )


_initial = jax.jit(jax.vmap(world.initial_state))


def _timed(times: StepTimes, stage: str, fn, *args):
    t = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    setattr(times, stage, getattr(times, stage) + time.perf_counter() - t)
    return out


def rollout(
    scenes: Scene,
    scenarios: list[Scenario],
    prepared: list[PreparedMap | None],
    predict: Predict,
    reactive: bool,
    use_candidates: bool = True,
    sequential: bool = True,
    steps: int = SIM_STEPS - 1,
    sample_config: SampleConfig = SampleConfig(),
    threads: int = 0,
) -> tuple[world.Sample, Str2Choice, StepTimes]:
    """The closed loop of a batch of stacked scenes [B] (their scenarios and raster plans, in order):
    samples [B, S, ...] as `world.rollout`'s, the planner's choices [B, S] and the stage times.
    `threads`: raster threads (0: one per scene, at most the host's cores)."""
    B = len(scenarios)
    histories = [History(s, START + steps + 1, p) for s, p in zip(scenarios, prepared, strict=True)]
    local = threading.local()

    def sample(b: int, t: int) -> dict[str, np.ndarray]:
        if not hasattr(local, "rasterizer"):
            local.rasterizer = Rasterizer(sample_config.raster)
        return histories[b].sample(t, sample_config, local.rasterizer)

    times = StepTimes()
    state = _timed(times, "compile", _initial, scenes)
    # warm-up: each stage compiled once before the loop, so that the stage times are steady ones
    view = _timed(times, "compile", _observe, scenes, state, reactive)
    plan, _ = _timed(
        times, "compile", _plan, scenes, view, jnp.zeros((B, PLAN_STEPS, 3)), 0, use_candidates
    )
    _timed(times, "compile", _advance, scenes, state, plan, reactive, sequential)
    records, choices = [], []
    workers = threads or min(B, os.cpu_count() or 1)
    with ThreadPoolExecutor(workers) as pool:
        for i in range(steps):
            t = START + i
            view = _timed(times, "world", _observe, scenes, state, reactive)
            start = time.perf_counter()
            centre, speed, agents = jax.device_get(
                (view.ego.centre(), view.ego.velocity, view.agents)
            )
            for b in range(B):
                one = jax.tree.map(lambda x, b=b: x[b], agents)
                histories[b].record(t, centre[b], speed[b], one)
            rows = list(pool.map(lambda b, t=t: sample(b, t), range(B)))
            batch = {k: np.stack([r[k] for r in rows]) for k in rows[0]}
            times.raster += time.perf_counter() - start
            start = time.perf_counter()
            prediction = np.asarray(predict(batch))
            stage = "compile" if i == 0 else "model"  # the first call compiles the model
            setattr(times, stage, getattr(times, stage) + time.perf_counter() - start)
            plan, choice = _timed(
                times, "candidates", _plan, scenes, view, jnp.asarray(prediction), i, use_candidates
            )
            records.append(world.Sample(ego=view.ego, agents=view.agents, plan=plan.poses))
            choices.append(choice)
            state = _timed(times, "world", _advance, scenes, state, plan, reactive, sequential)
            times.steps += 1
    stack = lambda *xs: jnp.stack(xs, axis=1)  # noqa: E731  [B, S, ...]
    return jax.tree.map(stack, *records), jax.tree.map(stack, *choices), times


def one_scene_at_a_time(predict: Predict) -> Predict:
    """`predict` called on each scene's sample alone (batch 1), the predictions in the batch's
    order: a scene's plan then does not depend on the scenes beside it (`simulate --float64`)."""

    def per_scene(batch: dict[str, np.ndarray]) -> np.ndarray:
        rows = range(len(batch["ego_past"]))
        return np.concatenate([predict({k: v[r : r + 1] for k, v in batch.items()}) for r in rows])

    return per_scene


def checkpoint_predictor(config, checkpoint: str) -> tuple[Predict, dict]:
    """`predict` of a run config's model restored from a checkpoint (`evaluate.load_checkpoint`):
    jitted `generate` (dropless, as evaluate runs it) on the config's mesh, a batch padded to a
    multiple of the mesh's data-parallel devices; and what was loaded (for the report). Bad input
    raises SystemExit("error: ...")."""
    from str2_jax import config as cfg
    from str2_jax import evaluate, parallel
    from str2_jax.data import pipeline
    from str2_jax.model import str2
    from str2_jax.proposals import load_proposals

    model, params, mesh, folder, step = evaluate.load_checkpoint(config, checkpoint)
    inference = str2.dropless_for_inference(model)
    try:
        proposals = load_proposals(config, model)
    except (OSError, ValueError) as e:
        raise SystemExit(f"error: {e}") from e
    sharding = parallel.batch_sharding(mesh)
    shards = mesh.size // max(mesh.shape["tensor"], 1)
    generate = parallel.on_mesh(
        jax.jit(lambda p, b, props: str2.generate(inference, p, b, proposals=props)["trajectory"]),
        mesh,
    )

    def predict(batch: dict[str, np.ndarray]) -> np.ndarray:
        rows = len(batch["ego_past"])
        idx = np.minimum(np.arange(-(-rows // shards) * shards), rows - 1)
        x = pipeline.model_inputs({k: v[idx] for k, v in batch.items()}, sharding)
        return np.asarray(generate(params, x, proposals))[:rows]

    info = {
        "checkpoint": str(folder / str(step)),
        "step": step,
        "model_name": config.model_name,
        "sequence": model.sequence,
        "generate_moe_strategy": inference.moe_strategy,
        "data_of_training": cfg.cache_dir(config),
    }
    return predict, info
