"""The batched JAX closed loop (`world.rollout` + `metrics.score`) against the slow numpy + shapely
reference (`sim.reference`), both in float64: every planner with log-replay agents, and
REACTIVE_PLANNERS and PDM-Closed with IDM agents, on two synthetic scenarios and one real (AV2) one.

The JAX side runs under x64 with one jitted, vmapped rollout per (planner, agents) over the three
scenes (one bucket) and one jitted score. The reactive cases run on the first
REACTIVE_SECONDS of each scenario (the sequential IDM update is the costly part of the CPU run).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import AV2_FORECASTING
from helpers.sim_world import truncate

from str2_jax.data.scenario import DT, Scenario
from str2_jax.data.sources import av2, synthetic
from str2_jax.sim import metrics, planners, reference, world
from str2_jax.sim.scene import SIM_STEPS, START, scene_arrays, stack

# Synthetic scenarios in the small bucket whose log replay is clean (no multiplier or TTC failure).
# With log agents: seed 7 (constant velocity collides, leaves the road, backs up) and seed 36 (the
# log overspeeds: speed compliance 0.81); with IDM agents: seed 7 and seed 20 (IDM agents follow
# moving IDM agents, so the sequential update differs from the parallel one).
SEEDS = {False: (7, 36), True: (7, 20)}
PLANNERS = ("log_replay", "constant_velocity", "idm")
# with IDM agents: the log's ego (R-CLS's ceiling); closed-loop egos that IDM agents follow are
# PDM-Closed's (`test_pdm_closed_matches_reference`) and STR2's (`test_str2_closed_loop.py`), and the
# idm planner's side is the same with log agents (constant velocity cost 40 s of the suite, the idm
# planner 33 s, for no agent behaviour of their own)
REACTIVE_PLANNERS = ("log_replay",)
REACTIVE_SECONDS = 3.0
PDM_SEEDS = (7,)  # pdm_closed: with the AV2 scenario, on their first PDM_SECONDS
PDM_SECONDS = 1.5
REACTIVE_COMPILER_OPTIONS = {"xla_backend_optimization_level": 1}
MULTIPLIERS = ("no_collisions", "drivable_area", "driving_direction", "making_progress")
BINARY = ("ttc", "comfort")
CONTINUOUS = ("progress", "speed_limit")
AGENT_FIELDS = {  # history key: (Boxes field, tolerance)
    "agent_xy": ("xy", 1e-6),
    "agent_yaw": ("yaw", 1e-6),
    "agent_velocity": ("velocity", 1e-6),
    "agent_length": ("length", 1e-9),
    "agent_width": ("width", 1e-9),
}


@functools.cache
def _scenarios(reactive: bool) -> tuple[Scenario, ...]:
    full = tuple(synthetic.generate(s) for s in SEEDS[reactive]) + (av2.read(AV2_FORECASTING),)
    if not reactive:
        return full
    steps = START + round(REACTIVE_SECONDS / DT) + 1
    return tuple(truncate(s, steps) for s in full)


@functools.cache
def _score_fn():
    return jax.jit(jax.vmap(metrics.score))


def _jax_run(planner: str, reactive: bool, scenarios=None):
    """(scores dict of [B], samples [B, S, ...]) of the scenarios, in float64. `scenarios`: others
    than the suite's (truncated ones, with the reactive runs' compiler options)."""
    short = scenarios is not None
    scenarios = _scenarios(reactive) if scenarios is None else scenarios
    scenes, buckets = zip(*(scene_arrays(s) for s in scenarios), strict=True)
    assert len({b.name for b in buckets}) == 1, "the scenarios should share one bucket"
    # reactive: the scan stops at the scored samples (the truncated scenarios share one horizon)
    horizons = {int(s.horizon) for s in scenes}
    steps = {"steps": horizons.pop() - 1} if (reactive or short) and len(horizons) == 1 else {}
    with jax.enable_x64(True):
        batch = jax.tree.map(jnp.asarray, stack(list(scenes)))
        assert batch.ego_xy.dtype == jnp.float64
        run = jax.jit(
            jax.vmap(lambda s: world.rollout(s, planners.PLANNERS[planner], reactive, **steps))
        ).lower(batch)
        # the sequential IDM update and the idm planner's corridor search run long at the suite's
        # XLA setting (LLVM optimisation off, conftest): their programs are compiled with it on,
        # which costs less than it saves
        optimised = reactive or short or planner == "idm"
        samples = run.compile(REACTIVE_COMPILER_OPTIONS if optimised else None)(batch)
        # the score compiled once for SIM_STEPS - 1 samples: a short scan's history padded with its
        # last sample (rows at or past horizon - 1 are never scored)
        pad = SIM_STEPS - 1 - samples.ego.x.shape[1]
        samples = jax.tree.map(
            lambda x: jnp.concatenate([x, jnp.repeat(x[:, -1:], pad, axis=1)], axis=1), samples
        )
        scores = _score_fn()(batch, samples)
        scores, samples = jax.tree.map(np.asarray, (scores._asdict(), samples))
    return scores, samples


@pytest.mark.parametrize(
    "planner, reactive",
    [(p, False) for p in PLANNERS] + [(p, True) for p in REACTIVE_PLANNERS],
    ids=[f"{p}-log_agents" for p in PLANNERS] + [f"{p}-idm_agents" for p in REACTIVE_PLANNERS],
)
def test_rollout_and_score_match_reference(planner, reactive):
    _compare(planner, reactive, _scenarios(reactive), *_jax_run(planner, reactive))


@functools.cache
def _pdm_scenarios() -> tuple[Scenario, ...]:
    steps = START + round(PDM_SECONDS / DT) + 1
    full = tuple(synthetic.generate(s) for s in PDM_SEEDS) + (av2.read(AV2_FORECASTING),)
    return tuple(truncate(s, steps) for s in full)


def test_pdm_closed_matches_reference():
    """PDM-Closed (costly on both sides: 15 proposals simulated and scored per step) on the first
    PDM_SECONDS of one synthetic scenario and the AV2 one, with IDM agents (the planner's side is
    the same with log agents; that case cost another 65 s of the suite)."""
    scenarios = _pdm_scenarios()
    _compare("pdm_closed", True, scenarios, *_jax_run("pdm_closed", True, scenarios))


def _compare(planner, reactive, scenarios, scores, samples):
    for b, scenario in enumerate(scenarios):
        where = f"{planner}, reactive={reactive}, {scenario.metadata.scenario_id}"
        history = reference.rollout(scenario, planner, reactive)
        S, A = history["agent_valid"].shape
        # the ego
        for key in reference.EGO_FIELDS:
            got = getattr(samples.ego, key)[b, :S]
            diff = got - history[key]
            if key == "heading":
                diff = reference.principal_value(diff)
            np.testing.assert_allclose(diff, 0.0, atol=1e-6, err_msg=f"{where}: ego {key}")
        # the other road users (those present: absent slots hold whatever the log has there)
        valid = samples.agents.valid[b, :S, :A]
        np.testing.assert_array_equal(valid, history["agent_valid"] > 0.5, err_msg=where)
        np.testing.assert_array_equal(
            samples.agents.static[b, :S, :A], history["agent_static"] > 0.5, err_msg=where
        )
        for key, (field, tol) in AGENT_FIELDS.items():
            got = getattr(samples.agents, field)[b, :S, :A]
            diff = got - history[key]
            if key == "agent_yaw":
                diff = reference.principal_value(diff)
            np.testing.assert_allclose(diff[valid], 0.0, atol=tol, err_msg=f"{where}: {key}")
        # the score
        want = reference.score(scenario, history)
        got = {k: float(v[b]) for k, v in scores.items()}
        assert got["num_samples"] == S, where
        for k in MULTIPLIERS + BINARY:
            assert got[k] == want[k], f"{where}: {k} {got[k]} != reference {want[k]}"
        for k in CONTINUOUS:
            assert got[k] == pytest.approx(want[k], abs=1e-4), f"{where}: {k}"
        assert got["cls"] == pytest.approx(want["cls"], abs=1e-6), f"{where}: cls"
        if planner == "log_replay" and not reactive:
            clean = {k: want[k] for k in (*MULTIPLIERS, "ttc")}
            assert set(clean.values()) == {1.0}, f"{where}: log replay should be clean: {clean}"
