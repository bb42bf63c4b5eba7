"""STR2's closed-loop planner (`sim.str2_planner`) and its host loop (`sim.str2_loop`, `sim.history`):
the model's input drawn from the simulated history, the 21 candidates, the selection's branches, and
the whole loop with a stub model against the numpy + shapely reference (`sim.reference.plan_str2`).

The stub model is constant turn rate and velocity from the sample's `ego_past` (speed and yaw rate at
t0), in the model's output format (box-centre x, y, yaw [80, 3] in the frame of the ego now): it reads
the sample the host drew from the simulated history, so the loop's plumbing is exercised too.
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import AV2_FORECASTING
from helpers.sim_world import road, synthetic_cache, to_device, truncate

from str2_jax.data.sample import make_sample
from str2_jax.data.scenario import DT, AgentType, Scenario
from str2_jax.data.sources import av2, synthetic
from str2_jax.sim import dynamics, geometry, metrics, pdm, reference, str2_loop, world
from str2_jax.sim.history import History
from str2_jax.sim.scene import START, scene_arrays, stack
from str2_jax.sim.str2_planner import (
    CANDIDATES,
    MODEL_CANDIDATE,
    STR2_RULES,
    Str2Choice,
    candidates,
    describe_choice,
    model_poses,
    str2_plan,
)
from str2_jax.sim.world import PLAN_STEPS, View

SECONDS = 1.5  # the reference runs: 15 samples (the comfort window), 7 past the first 8 steps
_plan = jax.jit(str2_plan, static_argnames="use_candidates")
MULTIPLIERS = ("no_collisions", "drivable_area", "driving_direction", "making_progress")
_candidates = jax.jit(candidates)


def ctrv(batch: dict[str, np.ndarray]) -> np.ndarray:
    """Stub model: [B, 80, 3] at the current speed and yaw rate (`ego_past` at t0)."""
    e = np.asarray(batch["ego_past"], np.float64)[:, -1]
    v, w = e[:, 4], e[:, 6]
    t = DT * np.arange(1, PLAN_STEPS + 1)
    yaw = w[:, None] * t[None]
    x = np.cumsum(v[:, None] * np.cos(yaw), 1) * DT
    y = np.cumsum(v[:, None] * np.sin(yaw), 1) * DT
    return np.stack([x, y, yaw], -1).astype(np.float32)


def _view(scenario: Scenario, t: int | None = None):
    """(scene on the device, the View at START with the logged ego and road users)."""
    scene = to_device(scene_arrays(scenario)[0])
    state = world.initial_state(scene)
    return scene, world.view(scene, state, False)


def _straight(view: View, y: float = 0.0) -> jax.Array:
    """A prediction [80, 3] straight ahead at the ego's speed, `y` m to its left."""
    t = DT * jnp.arange(1, PLAN_STEPS + 1)
    v = view.ego.velocity
    return jnp.stack([v * t, jnp.full_like(t, y), jnp.zeros_like(t)], -1)


# ---------------------------------------------------------------------- the model's input
def test_the_history_view_of_the_log_is_the_logged_sample():
    scenario = synthetic.generate(7)
    scene = to_device(scene_arrays(scenario)[0])
    a, e = scenario.agents, scenario.agents.ego
    h = History(scenario, scenario.num_steps)
    for t in (START, START + 13):
        want = make_sample(scenario, t)
        # nothing recorded: the log itself
        got = h.sample(t)
        for k in ("ego_past", "raster_high", "raster_low"):
            np.testing.assert_array_equal(got[k], want[k], err_msg=k)
        assert not got["target_valid"].any()  # the view has no future
    # the log recorded back through `record`, as the loop does (the ego at its logged speed along
    # its heading, with its logged box)
    for t in range(START - 5, START + 14):
        boxes = jax.tree.map(np.asarray, world.log_boxes(scene, jnp.asarray(t)))
        speed = float(np.hypot(a.vx[e, t], a.vy[e, t]))
        centre = (a.x[e, t], a.y[e, t], a.yaw[e, t])
        h.record(t, centre, speed, boxes, (a.length[e, t], a.width[e, t]))
    got, want = h.sample(START + 13), make_sample(scenario, START + 13)
    np.testing.assert_allclose(got["ego_past"], want["ego_past"], atol=1e-5)
    for k in ("raster_high", "raster_low"):
        np.testing.assert_array_equal(got[k], want[k], err_msg=k)


def test_the_model_trajectory_becomes_rear_axle_world_poses():
    ego = dynamics.ego_from_centre(jnp.array([10.0, 5.0]), jnp.asarray(np.pi / 2), 3.0, 0.0)
    pred = jnp.zeros((PLAN_STEPS, 3)).at[:, 0].set(2.0)  # 2 m ahead of the centre, same heading
    poses = np.asarray(model_poses(ego, pred))
    assert poses.shape == (PLAN_STEPS + 1, 3)
    np.testing.assert_allclose(poses[0], [ego.x, ego.y, ego.heading], atol=1e-6)  # the ego now
    d = dynamics.REAR_AXLE_TO_CENTRE
    np.testing.assert_allclose(
        poses[1:], np.tile([10.0, 5.0 + 2.0 - d, np.pi / 2], (80, 1)), atol=1e-5
    )


# ---------------------------------------------------------------------- the candidates
def _offset_road():
    """The test road with the logged ego 0.5 m left of the lane's centreline, at 6 m/s: 0.6 of the
    10 m/s limit."""
    scenario = road(ego_speed=6.0)
    a = scenario.agents
    y = a.y.copy()
    y[a.ego] += 0.5
    return dataclasses.replace(scenario, agents=dataclasses.replace(a, y=y))


def test_the_21_candidates_have_their_paths_offsets_and_speeds():
    scene, view = _view(_offset_road())
    poses = model_poses(view.ego, _straight(view))  # along y = 0.5, the ego's line
    fc = pdm.forecast(pdm.nearest(view.agents, view.ego.centre()[:2], scene.agent_type), PLAN_STEPS)
    every, _centreline, limit = _candidates(scene, view, poses, fc)
    every = np.asarray(every)
    assert every.shape == (21, PLAN_STEPS + 1, 3)
    assert float(limit) == pytest.approx(10.0)
    np.testing.assert_array_equal(every[MODEL_CANDIDATE], np.asarray(poses))
    # lateral: the centreline (y 0), the model's path (0.5) and its -1 / +1 m offsets (-0.5, 1.5)
    for group, y in enumerate((0.0, 0.5, -0.5, 1.5)):
        rows = every[5 * group : 5 * group + 5, 1:]
        np.testing.assert_allclose(rows[..., 1], y, atol=1e-5, err_msg=f"group {group}")
        np.testing.assert_allclose(rows[..., 2], 0.0, atol=1e-6)
    # speeds: IDM at 0.2 .. 1.0 of the limit from 6 m/s, along each path behind its end (no road
    # users): the progress over 1 s against the IDM written out by hand
    c_path, c_s, c_valid = _centreline
    s_rear, _ = geometry.project_on_path(
        jnp.stack([view.ego.x, view.ego.y]), c_path[:, :2], c_s, c_valid
    )
    ends = [float(c_s[int(c_valid.sum()) - 1] - s_rear)] + [
        6.0 * 8
    ] * 3  # the model path: 8 s at 6 m/s
    progress = every[:20, 10, 0] - every[:20, 0, 0]
    for group in range(4):
        for k, fraction in enumerate(pdm.SPEED_FRACTIONS):
            want = _idm_progress(6.0, 10.0 * fraction, ends[group] - dynamics.EGO_LENGTH / 2, 10)
            got = progress[5 * group + k]
            assert got == pytest.approx(want, abs=1e-4), (group, fraction, got, want)
    # at 0.2 the IDM brakes at its 3 m/s^2 bound throughout: 6 - 0.3 x 45 x 0.1 = 4.65 m
    assert progress[0] == pytest.approx(4.65, abs=1e-5)


def _idm_progress(v: float, target: float, gap: float, steps: int) -> float:
    """PDM's IDM (a 1.5, b 3 m/s^2, exponent 10, s0 1 m, T 1.5 s) behind a still end `gap` m ahead,
    after the generator's zeroed leader on the first step: the distance covered in `steps`
    forward-Euler steps of DT."""
    s = 0.0
    for k in range(steps):
        s_star = 1.0 + 1.5 * v + v * v / (2.0 * np.sqrt(1.5 * 3.0))
        s_alpha = 1.0 if k == 0 else max(gap - s, 1.0)
        acc = 1.5 * (1.0 - (v / target) ** 10 - (s_star / s_alpha) ** 2)
        s, v = s + DT * v, v + DT * min(max(acc, -3.0), 1.5)
    return s


def test_candidates_vmapped_equal_a_loop_over_them():
    vehicle = dict(x=16.0 + 25.0, y=0.0, vx=0.0, type=AgentType.VEHICLE)  # 25 m ahead at START
    scene, view = _view(road(ego_speed=8.0, others=[vehicle]))
    poses = model_poses(view.ego, _straight(view, 0.8))
    fc = pdm.forecast(pdm.nearest(view.agents, view.ego.centre()[:2], scene.agent_type), PLAN_STEPS)
    every, centreline, limit = _candidates(scene, view, poses, fc)
    ref = every[:, : pdm.PROPOSAL_STEPS + 1]
    simulate = jax.jit(pdm.simulate_proposals)
    score = jax.jit(pdm.score_proposals, static_argnums=4)
    states = simulate(view.ego, ref)
    scores = score(scene, states, fc, centreline, STR2_RULES, limit)
    one_states = [simulate(view.ego, ref[i : i + 1]) for i in range(len(ref))]
    one = [score(scene, st, fc, centreline, STR2_RULES, limit) for st in one_states]
    for field in dynamics.EgoState._fields:
        looped = np.concatenate([np.asarray(getattr(s, field)) for s in one_states])
        np.testing.assert_allclose(
            np.asarray(getattr(states, field)), looped, atol=1e-5, err_msg=field
        )
    for field in ("multiplier", "progress", "ttc", "comfort", "collision_step"):
        looped = np.array([float(np.asarray(getattr(s, field))[0]) for s in one])
        np.testing.assert_allclose(
            np.asarray(getattr(scores, field)), looped, atol=1e-4, err_msg=field
        )
    # the score normalises progress by the best of all: (5 progress + 5 TTC + 10 comfort) / 20
    raw = np.asarray(scores.progress)
    norm = (
        raw / raw.max()
        if raw.max() > pdm.PROGRESS_DISTANCE
        else (np.asarray(scores.multiplier) > 0)
    )
    want = (
        np.asarray(scores.multiplier)
        * (5 * norm + 5 * np.asarray(scores.ttc) + 10 * np.asarray(scores.comfort))
        / 20
    )
    np.testing.assert_allclose(np.asarray(scores.score), want, atol=1e-5)
    assert 0 < np.asarray(scores.multiplier).sum() < 21  # the stopped vehicle ends some of them


def test_the_emergency_brake_fires_at_any_speed_before_the_first_steps_rule():
    # stopped 9 m ahead of the ego (at x = 16 m at START, 8 m/s): 4.2 m between the boxes, where
    # braking at 3 m/s^2 needs 10.7 m
    vehicle = dict(x=16.0 + 9.0, y=0.0, vx=0.0, type=AgentType.VEHICLE)
    scene, view = _view(road(ego_speed=8.0, others=[vehicle]))
    plan, choice = _plan(scene, view, _straight(view), jnp.asarray(0))
    assert bool(choice.braking) and not bool(choice.model_output)
    np.testing.assert_allclose(plan.poses, pdm.emergency_brake(view.ego), atol=1e-6)
    # PDM-Closed's rule (at most 5 m/s) would not brake at 8 m/s
    assert float(view.ego.velocity) > pdm.BRAKE_MAX_SPEED


def test_a_recorded_choice_is_described_with_its_branch_best_and_runner_up():
    scores = np.zeros((3, CANDIDATES), np.float32)
    scores[0, [3, 7]] = 0.5  # a tie: the runner-up is the first of the others
    scores[1, [MODEL_CANDIDATE, 12]] = 0.9, 0.25
    choice = Str2Choice(  # step 2: every score 0, the brake planned, candidate 0 its best
        np.array([7, MODEL_CANDIDATE, 0]), np.array([False, False, True]),
        np.array([False, True, False]), scores,
    )  # fmt: skip
    assert describe_choice(choice, 0, 4) == (
        "candidate best  7 (path) 0.5000, next  3 (centre) 0.5000"
    )
    assert describe_choice(choice, 1) == (
        "model     best 20 (model) 0.900000, next 12 (path) 0.250000"
    )
    assert describe_choice(choice, 2, 1) == "brake     best  0 (centre) 0.0, next  1 (centre) 0.0"


def test_the_model_output_for_the_first_8_steps_then_the_best_candidate():
    scene, view = _view(road(ego_speed=8.0))
    pred = _straight(view, 6.0)  # 6 m to the left: off the road, which no candidate of it survives
    want_model = np.asarray(model_poses(view.ego, pred))
    for iteration in (0, 7):
        plan, choice = _plan(scene, view, pred, jnp.asarray(iteration))
        assert bool(choice.model_output) and not bool(choice.braking)
        np.testing.assert_array_equal(plan.poses, want_model)
    plan, choice = _plan(scene, view, pred, jnp.asarray(8))
    best = int(choice.best)
    assert best < 5, best  # a centreline candidate (the lowest of equals)
    assert not bool(choice.model_output)
    every, _, _ = _candidates(
        scene,
        view,
        jnp.asarray(want_model),
        pdm.forecast(pdm.nearest(view.agents, view.ego.centre()[:2], scene.agent_type), PLAN_STEPS),
    )
    np.testing.assert_allclose(plan.poses, every[best], atol=1e-6)
    # the ablation: the model's trajectory, always
    raw, _raw_choice = _plan(scene, view, pred, jnp.asarray(8), use_candidates=False)
    np.testing.assert_array_equal(raw.poses, want_model)


# ---------------------------------------------------------------------- the loop against the reference
@functools.cache
def _loop_scenarios() -> tuple[Scenario, ...]:
    steps = START + round(SECONDS / DT) + 1
    return tuple(truncate(s, steps) for s in (synthetic.generate(7), av2.read(AV2_FORECASTING)))


@pytest.mark.parametrize(
    "planner,modes",
    [("str2", (True,)), ("str2_raw", (False,))],
    ids=["str2-idm_agents", "str2_raw-log_agents"],
)
def test_the_loop_with_a_stub_model_equals_the_reference(planner, modes, monkeypatch):
    # str2 with IDM agents only: the planner's side is the same with log agents, whose loop
    # str2_raw runs; a second str2 mode cost 60 s of the suite (mostly the reference's 21 candidates)
    # the candidates run long at the suite's XLA setting (LLVM optimisation off, conftest): their
    # program is compiled with it on, which costs less than it saves
    plan = jax.jit(
        str2_loop._plan.__wrapped__,
        static_argnames=("use_candidates",),
        compiler_options={"xla_backend_optimization_level": 1},
    )
    monkeypatch.setattr(str2_loop, "_plan", plan)
    for reactive in modes:
        _loop_equals_reference(planner, reactive)


def _loop_equals_reference(planner: str, reactive: bool) -> None:
    scenarios = _loop_scenarios()
    scenes, buckets = zip(*(scene_arrays(s) for s in scenarios), strict=True)
    assert len({b.name for b in buckets}) == 1 and len({int(s.horizon) for s in scenes}) == 1
    S = int(scenes[0].horizon) - 1
    with jax.enable_x64(True):  # one batch of both scenes, as the CLI runs them
        arrays = jax.tree.map(jnp.asarray, stack(list(scenes)))
        samples, choice, _ = str2_loop.rollout(
            arrays,
            list(scenarios),
            [None] * len(scenes),
            ctrv,
            reactive,
            planner == "str2",
            steps=S,
        )
        scores = jax.tree.map(np.asarray, jax.jit(jax.vmap(metrics.score))(arrays, samples))
    for b, scenario in enumerate(scenarios):
        history = reference.rollout(scenario, planner, reactive, predict=ctrv)
        want = reference.score(scenario, history)
        where = f"{planner}, reactive={reactive}, {scenario.metadata.scenario_id}"
        for key in reference.EGO_FIELDS:
            diff = np.asarray(getattr(samples.ego, key))[b, :S] - history[key]
            if key == "heading":
                diff = reference.principal_value(diff)
            np.testing.assert_allclose(diff, 0.0, atol=1e-5, err_msg=f"{where}: ego {key}")
        got = {k: float(v[b]) for k, v in scores._asdict().items()}
        for key in MULTIPLIERS + ("ttc", "comfort"):
            assert got[key] == want[key], f"{where}: {key} {got[key]} != reference {want[key]}"
        for key in ("progress", "speed_limit"):
            assert got[key] == pytest.approx(want[key], abs=1e-4), f"{where}: {key}"
        assert got["cls"] == pytest.approx(want["cls"], abs=1e-6), f"{where}: cls"
        if planner == "str2":
            # both branches ran: the model's trajectory (first 8 steps) and a candidate's
            model = np.asarray(choice.model_output)[b, :S]
            assert model[:8].all() and not model[8:].all(), model


def test_one_scene_at_a_time_predicts_each_row_alone_in_order():
    calls = []

    def predict(batch):
        calls.append(len(batch["ego_past"]))
        return np.asarray(batch["ego_past"])[:, :1, :3] * 2.0

    batch = {
        "ego_past": np.arange(3 * 4 * 7, dtype=np.float32).reshape(3, 4, 7),
        "other": np.ones((3, 2)),
    }
    got = str2_loop.one_scene_at_a_time(predict)(batch)
    np.testing.assert_array_equal(got, batch["ego_past"][:, :1, :3] * 2.0)
    assert calls == [1, 1, 1]


# ---------------------------------------------------------------------- the CLI
ROOT = Path(__file__).resolve().parents[1]
MODEL = ["--config", str(ROOT / "configs/ladder.py") + ":ladder-2",
         "--checkpoint", str(ROOT / "results/ladder2_cks")]  # fmt: skip


def test_simulate_cli_refuses_a_bad_model_in_one_line(tmp_path, capsys):
    """Bad model arguments: one line, exit 2, nothing written (a run around the checkpoint, its
    stage times, branches and video: the README's str2 command in `tests/test_readme.py`)."""
    from str2_jax import simulate

    cache = synthetic_cache(tmp_path / "cache", 2)
    out = tmp_path / "cls.json"
    args = [
        "--cache",
        str(cache),
        "--split",
        "all",
        "--limit",
        "1",
        "--steps",
        "15",
        "--out",
        str(out),
    ]
    bad = {
        "no checkpoint": [*args, "--planner", "str2", "--config", MODEL[1]],
        "a model for idm": [*args, "--planner", "idm", *MODEL],
        "an unknown key": [*args, "--planner", "str2_raw", *MODEL, "--config.model.nope=1"],
    }
    for what, argv in bad.items():
        assert simulate.main(argv) == 2, what
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error:"), (what, err)
        assert not out.exists(), what
