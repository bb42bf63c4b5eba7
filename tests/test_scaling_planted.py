"""Planted-law tests of the sweep analysis (issue 14): a simulated sweep with a planted
L(N) = (Nc/N)^alpha, the measured noise model and cooldown branches. The convergence flags reject
the points planted as under-trained (or otherwise unsound) and keep the rest; the parametric 90 %
intervals cover the planted exponent at their nominal rate; the fit CLI fits the eligible points
only and its pre-registered holdout lands in its prediction interval."""

import json

import numpy as np
import pytest

from str2_jax.scaling import convergence, fit, laws

ALPHA, NC = 0.3, 1e3
SIZES = np.geomspace(2.5e4, 2.5e6, 6)  # non-embedding N: 2 decades, as the issue asks
STEPS, LOG_EVERY, GAMMA = 4000, 20, 1.0


def curve(final: float, drop_step: int, steps: int, rng, plateau: float = 120.0) -> list:
    """A training curve: the initial transient, a plateau until `drop_step`, then a decay to
    `final`, with the multiplicative noise of batch-8 losses."""
    out = []
    for s in range(LOG_EVERY, steps + 1, LOG_EVERY):
        if s < 60:
            v = 800.0
        elif s < drop_step:
            v = plateau
        else:
            v = final + (0.15 * plateau - final) * np.exp(-(s - drop_step) / 150.0)
        out.append([s, float(v * np.exp(rng.normal(0, 0.15)))])
    return out


def planted_sweep(rng, under_trained=(), sigma=0.02, unsound=None):
    """Results lines of a sweep: per size a full run at STEPS and branches at STEPS/2, STEPS/4,
    whose annealed losses follow L(N) + A (steps)^-GAMMA. `under_trained`: size indices whose
    drop comes at STEPS/4 (so the budget is 4x, not 8x, the drop step)."""
    runs = []
    for i, n in enumerate(SIZES):
        law = (NC / n) ** ALPHA
        drop_step = STEPS // 4 if i in under_trained else 300
        # the branches of a run share its validation windows: their sampling noise is common to
        # them, and differences between budgets carry only a small independent part
        shared = rng.normal(0, sigma)
        for steps in (STEPS, STEPS // 2, STEPS // 4):
            excess = 0.02 * law * (STEPS / steps) ** GAMMA
            loss = (law + excess) * np.exp(shared + rng.normal(0, sigma / 10))
            rid = f"s{i}_d0_s0" + ("" if steps == STEPS else f"_b{steps}")
            rec = {
                "run_id": rid,
                "size": f"s{i}",
                "status": "ok",
                "n_params_nonembed": float(n),
                "n_params_total": float(1.3 * n + 2e4),
                "n_params_active": float(0.4 * n + 2e4),
                "d_samples": 50_000,
                "epochs": steps * 8 / 50_000,
                "steps": steps,
                "seed": 0,
                "parent": "" if steps == STEPS else f"s{i}_d0_s0",
                "warmup_steps": 100,
                "val_loss": float(loss),
                "val_loss_se": float(sigma * loss),
                "val_curve": [[steps, float(loss)]],
                "train_curve": curve(loss, drop_step, steps, rng),
                "val_ade": 1.0,
                "val_cv_ade": 3.0,
                "dropped_fraction": 0.0,
            }
            if unsound and unsound[0] == i:
                rec.update(unsound[1])
            rec["flags"] = convergence.point_flags(rec)
            runs.append(rec)
    return runs


def test_flags_reject_the_planted_under_trained_points_and_keep_the_rest():
    runs = planted_sweep(np.random.default_rng(0), under_trained=(0, 3))
    flags = convergence.sweep_flags(runs)
    assert set(flags) == {f"s{i}_d0_s0" for i in range(6)}  # the full-budget runs
    assert flags["s1_d0_s0"]["drop_step"] == pytest.approx(300, abs=60)
    assert flags["s0_d0_s0"]["drop_step"] == pytest.approx(STEPS // 4, abs=60)
    eligible = {k for k, f in flags.items() if convergence.eligible(f, "L_N")}
    assert eligible == {"s1_d0_s0", "s2_d0_s0", "s4_d0_s0", "s5_d0_s0"}
    for k in ("s0_d0_s0", "s3_d0_s0"):
        assert not flags[k]["past_drop"] and flags[k]["sane"] and flags[k]["doubling"]
    assert all(f["fresh"] for f in flags.values())  # 4000 steps of 8 on 50k windows
    # the budget exponent, measured on the branches, is the planted one
    assert convergence.gamma_from_branches(runs) == pytest.approx(GAMMA, abs=0.35)


@pytest.mark.parametrize(
    "change, flag",
    [
        ({"val_ade": 3.5}, "sane"),  # worse than constant velocity
        ({"dropped_fraction": 0.05}, "sane"),  # a router that drops tokens
        ({"val_curve": [[2000, float("nan")], [4000, 1.0]]}, "sane"),
        ({"epochs": 2.5}, "fresh"),  # the budget saw each window more than once
    ],
)
def test_flags_reject_unsound_points(change, flag):
    runs = planted_sweep(np.random.default_rng(1), unsound=(2, change))
    flags = convergence.sweep_flags(runs)
    assert not flags["s2_d0_s0"][flag]
    assert all(convergence.eligible(f, "L_N") for k, f in flags.items() if k != "s2_d0_s0")


def test_flags_reject_a_spike_a_crossing_and_an_unconverged_budget():
    rng = np.random.default_rng(2)
    runs = planted_sweep(rng)
    by_id = {r["run_id"]: r for r in runs}
    spiked = by_id["s1_d0_s0"]
    for c in spiked["train_curve"][120:140]:  # steps 2420-2800: 3x the converged loss
        c[1] *= 3.0
    crossing = by_id["s4_d0_s0"]  # ends below its larger neighbour although it started above
    crossing["train_curve"] = [
        [s, v * (1.2 if s < 2000 else 0.8)] for s, v in by_id["s5_d0_s0"]["train_curve"]
    ]
    far = by_id["s3_d0_s0_b2000"]  # a half budget much worse: the excess is over 5 %
    far["val_loss"] *= 1.5
    flags = convergence.sweep_flags(runs)
    assert not flags["s1_d0_s0"]["no_spike"] and not flags["s1_d0_s0"]["sane"]
    assert not flags["s4_d0_s0"]["no_crossing"] and not flags["s5_d0_s0"]["no_crossing"]
    assert flags["s3_d0_s0"]["no_crossing"]
    assert not flags["s3_d0_s0"]["doubling"] and flags["s2_d0_s0"]["doubling"]


def shared_batches(runs, rng, sigma=0.75, stretch=(2400, 2800), factor=2.5):
    """The measured noise model of results/cpu_scaling's curves: the sizes of a sweep train on the
    same batches, so a batch's difficulty multiplies every size's loss at that step (there: log
    std 0.8 per curve, 0.85 correlation between adjacent sizes), and a stretch of hard batches
    lifts them all together. Applied to the full-budget runs' training curves, in place."""
    steps = range(LOG_EVERY, STEPS + 1, LOG_EVERY)
    difficulty = dict(zip(steps, np.exp(rng.normal(0, sigma, len(steps))), strict=True))
    for s in steps:
        if stretch[0] <= s < stretch[1]:
            difficulty[s] *= factor
    for r in runs:
        if r["steps"] == STEPS:
            r["train_curve"] = [[s, v * difficulty[s]] for s, v in r["train_curve"]]


def test_the_paired_spike_test_ignores_shared_hard_batches_and_finds_a_runs_own_spike():
    runs = planted_sweep(np.random.default_rng(5))
    shared_batches(runs, np.random.default_rng(6))
    full = [r for r in runs if r["steps"] == STEPS]
    # the absolute test reads the shared stretch as a spike of (nearly) every size
    assert sum(not convergence.point_flags(r)["no_spike"] for r in full) >= 5
    flags = convergence.sweep_flags(runs)
    assert all(f["no_spike"] and f["spike_test"] == "paired" for f in flags.values())
    assert all(convergence.eligible(f, "L_N") for f in flags.values())
    spiked = next(r for r in full if r["run_id"] == "s3_d0_s0")
    for c in spiked["train_curve"][100:125]:  # steps 2020-2500: its own 3x, for 25 logs
        c[1] *= 3.0
    flags = convergence.sweep_flags(runs)
    assert not flags["s3_d0_s0"]["no_spike"] and not flags["s3_d0_s0"]["sane"]
    assert all(f["no_spike"] for k, f in flags.items() if k != "s3_d0_s0")


def test_an_l_d_point_counts_only_when_early_stopped():
    rec = planted_sweep(np.random.default_rng(3))[0]
    rec["val_curve"] = [[1000, 2.0], [2000, 1.5], [3000, 1.7], [4000, 1.9]]  # overfits
    assert convergence.point_flags(rec)["early_stopped"]
    rec["val_curve"] = [[1000, 2.0], [2000, 1.5], [3000, 1.4], [4000, 1.3]]  # still improving
    assert not convergence.point_flags(rec)["early_stopped"]


def test_an_l_d_point_with_branches_early_stops_on_its_annealed_losses():
    """Under WSD the validation curve ends in the cooldown, so its minimum is the last evaluation
    even where the data is used up; with branches rule 3 reads the annealed losses at S/4, S/2
    and S: a point whose S/2 branch is the lowest is early-stopped at S/2 and fits with that loss."""
    runs = [r for r in planted_sweep(np.random.default_rng(5)) if r["size"] == "s0"]
    by_steps = {r["steps"]: r for r in runs}
    for steps, loss in ((STEPS // 4, 3.0), (STEPS // 2, 2.5), (STEPS, 2.7)):  # overfits late
        by_steps[steps]["val_loss"] = loss
        by_steps[steps]["val_curve"] = [[steps // 2, loss + 1.0], [steps, loss]]
    flags = convergence.sweep_flags(runs)["s0_d0_s0"]
    assert flags["early_stop_method"] == "annealed" and flags["early_stopped"]
    assert flags["early_stopped_loss"] == 2.5 and flags["early_stop_steps"] == STEPS // 2
    # the full run's own curve ends at its lowest value: the old rule read it as not stopped
    assert not convergence.point_flags(by_steps[STEPS])["early_stopped"]
    point = fit.early_stopped(by_steps[STEPS], flags)
    assert point["val_loss"] == 2.5 and by_steps[STEPS]["val_loss"] == 2.7
    by_steps[STEPS]["val_loss"] = 2.2  # still improving at S
    flags = convergence.sweep_flags(runs)["s0_d0_s0"]
    assert not flags["early_stopped"] and flags["early_stopped_loss"] == 2.2


def test_parametric_intervals_cover_the_planted_exponent_at_their_nominal_rate():
    """60 simulated 6-point sweeps with 3 % scenario-bootstrap SEs: the 90 % interval of alpha
    covers the planted 0.3 in 80-98 % of them (90 % +- 2.5 binomial SDs)."""
    rng = np.random.default_rng(4)
    lw = laws.law("L_N")
    logN = np.log(SIZES)
    covered, trials = 0, 60
    for t in range(trials):
        sigma = 0.03
        logL = ALPHA * (np.log(NC) - logN) + rng.normal(0, sigma, len(logN))
        out = fit.analyse(lw, logN, np.zeros_like(logN), logL, np.full(6, sigma), 0.0, 60, seed=t)
        lo, hi = out["alpha_ci90"]
        covered += lo <= ALPHA <= hi
    assert 0.80 <= covered / trials <= 0.98, f"covered {covered}/{trials}"


def test_the_fit_cli_fits_eligible_points_and_checks_its_holdout(tmp_path):
    runs = planted_sweep(np.random.default_rng(5), under_trained=(2,))
    res = tmp_path / "results.jsonl"
    res.write_text("".join(json.dumps(r) + "\n" for r in runs))
    out = tmp_path / "fit.json"
    argv = ["--results", str(res), "--law", "L_N", "--out", str(out), "--bootstrap", "60"]
    assert fit.main([*argv, "--quiet"]) == 0
    f = json.loads(out.read_text())
    assert f["fitted_only_eligible"] and f["n_points"] == 5
    assert "s2_d0_s0" not in f["runs"] and all("_b" not in r for r in f["runs"])
    listed = {p["run_id"]: p for p in f["points"]}
    assert not listed["s2_d0_s0"]["eligible"] and not listed["s2_d0_s0"]["flags"]["past_drop"]
    lo, hi = f["alpha_ci"]
    assert lo <= ALPHA <= hi
    assert f["offset_choice"]["chosen"] in ("with", "without")
    assert f["curvature"]["bends"] is False  # a straight planted law does not bend
    assert f["holdout"]["k"] == 1 and f["holdout"]["inside_90"] == [True]
    assert set(f["alpha_by_count"]) == {"nonembed", "total", "active"}
    assert fit.main([*argv, "--quiet", "--all-points"]) == 0
    assert json.loads(out.read_text())["n_points"] == 6


def test_the_curvature_test_finds_a_bending_law():
    from str2_jax.scaling import inference

    rng = np.random.default_rng(6)
    x = np.log(SIZES)
    logL = 0.3 * (np.log(NC) - x) + 0.08 * (x - x.mean()) ** 2 + rng.normal(0, 0.005, 6)
    got = inference.curvature(x, logL, np.full(6, 0.005), 200)
    assert got["bends"] and got["c"] == pytest.approx(0.08, abs=0.02)


def test_the_lr_rule_recovers_a_planted_width_exponent():
    """ln L a parabola in ln lr around lr*(d) = 0.5 d^-0.7 at 2 widths: the rule's a and b."""
    from str2_jax.scaling import lr_rule

    runs = []
    for d in (32, 64):
        star = 0.5 * d**-0.7
        for lr in (star / 3, star, star * 2.5):
            loss = np.exp(0.2 * np.log(lr / star) ** 2) * (64 / d) ** 0.2
            runs.append({"run_id": f"{d}-{lr}", "lr": lr, "d_model": d, "val_loss": loss})
    rule = lr_rule.fit_rule(runs)
    assert rule["b"] == pytest.approx(-0.7, abs=1e-6) and np.exp(rule["a"]) == pytest.approx(0.5)
    assert all(w["interior"] for w in rule["widths"].values())
    edge = [r for r in runs if r["d_model"] == 32 and r["lr"] < 0.5 * 32**-0.7 * 2]  # no upper lr
    assert (
        lr_rule.optimum(np.array([r["lr"] for r in edge]), np.array([r["val_loss"] for r in edge]))[
            "method"
        ]
        == "best tried"
    )


def test_sweep_lrs_and_the_lr_rule_set_each_points_lr():
    from str2_jax.scaling import sweep

    c = sweep.base()
    c.sizes, c.data_sizes, c.lrs = ("ladder-0", "ladder-2"), (0,), (1e-3, 3e-3)
    pts = sweep.points(c)
    assert [p.run_id for p in pts] == [
        "ladder-0_d0_s0_lr0.001",
        "ladder-0_d0_s0_lr0.003",
        "ladder-2_d0_s0_lr0.001",
        "ladder-2_d0_s0_lr0.003",
    ]
    assert "--config.optimizer.lr=0.003" in sweep.train_command(c, pts[1])
    c.lrs, c.lr_rule = (), (np.log(0.5), -0.7)
    cmd = sweep.train_command(c, sweep.points(c)[1])  # ladder-2: d_model 64
    assert f"--config.optimizer.lr={float(f'{0.5 * 64**-0.7:.4g}')}" in cmd


def test_the_isoflop_mode_recovers_a_planted_compute_optimal_allocation(tmp_path):
    """Runs on 3 IsoFLOP budgets of a planted L = E + A N^-a + B D^-b with C = 6 N D: the
    profiles' frontier and the joint law both give N_opt ~ C^(b / (a + b))."""
    E, A, B, a, b = 1.0, 400.0, 2000.0, 0.34, 0.28
    rows = []
    for c in (1e13, 1e14, 1e15):
        for n in np.geomspace(1e4, 1e7, 9):
            d = c / (6 * n)
            rows.append(
                {
                    "run_id": f"c{c:.0e}_n{n:.0f}",
                    "status": "ok",
                    "n_params_nonembed": n,
                    "n_params_total": n,
                    "n_params_active": n,
                    "d_samples": d,
                    "budget_samples": d,
                    "compute_flops": c,
                    "val_loss": E + A * n**-a + B * d**-b,
                }
            )
    res = tmp_path / "results.jsonl"
    res.write_text("".join(json.dumps(r) + "\n" for r in rows))
    out = tmp_path / "iso.json"
    assert fit.main(["--results", str(res), "--law", "isoflop", "--out", str(out)]) == 0
    f = json.loads(out.read_text())
    assert [len(p["runs"]) for p in f["profiles"]] == [9, 9, 9]
    assert all(p["interior"] for p in f["profiles"])
    want = b / (a + b)
    assert f["frontier"]["n_star_exponent"] == pytest.approx(want, abs=0.03)
    assert f["frontier"]["d_star_exponent"] == pytest.approx(1 - want, abs=0.03)
    assert f["chinchilla"]["n_opt_exponent"] == pytest.approx(want, abs=1e-3)
