"""The scaling-law fitter: planted laws are recovered with honest intervals; bad results files are
named; the CLI writes the documented keys."""

import json
import subprocess
import sys

import numpy as np
import pytest

from str2_jax.scaling import fit, laws


def planted(name, truth, rng, sigma=0.03):
    if name == "L_N":
        N, D = np.geomspace(1e4, 1e7, 12), np.full(12, 1e5)
        L = (truth["Nc"] / N) ** truth["alpha"]
    elif name == "L_D":
        N, D = np.full(12, 1e6), np.geomspace(1e3, 1e6, 12)
        L = (truth["Dc"] / D) ** truth["alpha"]
    else:
        N, D = (
            a.ravel() for a in np.meshgrid(np.geomspace(1e4, 1e7, 5), np.geomspace(1e3, 1e6, 5))
        )
        L = ((truth["Nc"] / N) ** (truth["alpha_N"] / truth["alpha_D"]) + truth["Dc"] / D) ** truth[
            "alpha_D"
        ]
    return N, D, L * np.exp(rng.normal(0, sigma, L.shape))


@pytest.mark.parametrize(
    "name, truth, trials, boot",
    [
        ("L_N", {"Nc": 1e3, "alpha": 0.3}, 20, 40),
        ("L_D", {"Dc": 50.0, "alpha": 0.2}, 20, 40),
        ("kaplan", {"Nc": 1e3, "Dc": 50.0, "alpha_N": 0.3, "alpha_D": 0.2}, 8, 30),
    ],
)
def test_intervals_cover_planted_laws(name, truth, trials, boot):
    rng = np.random.default_rng(1)
    lw = laws.law(name)
    covered = {k: 0 for k in truth}
    for _ in range(trials):
        N, D, L = planted(name, truth, rng)
        out = fit.fit_with_intervals(
            lw, np.log(N), np.log(D), np.log(L), boot, seed=int(rng.integers(1 << 30))
        )
        assert out["converged"]
        for k, v in truth.items():
            lo, hi = out[f"{k}_ci"]
            covered[k] += lo <= v <= hi
            assert out[k] == pytest.approx(v, rel=0.5)
    for k, c in covered.items():
        assert c / trials >= 0.85, (
            f"{name} {k}: the 95% interval covered the truth in {c}/{trials} trials"
        )


def test_offset_and_chinchilla_recover_exact_laws():
    N = np.geomspace(1e4, 1e8, 10)
    D = np.full(10, 1e6)
    L = 0.5 + (1e3 / N) ** 0.4
    f = laws.fit(laws.law("L_N", offset=True), np.log(N), np.log(D), np.log(L))
    got = laws.law("L_N", offset=True).natural(f.theta)
    assert got["E"] == pytest.approx(0.5, rel=1e-3) and got["alpha"] == pytest.approx(0.4, rel=1e-3)
    N, D = (a.ravel() for a in np.meshgrid(np.geomspace(1e4, 1e8, 5), np.geomspace(1e3, 1e7, 5)))
    L = 0.2 + 30.0 / N**0.35 + 8.0 / D**0.3
    lw = laws.law("chinchilla")
    got = lw.natural(laws.fit(lw, np.log(N), np.log(D), np.log(L)).theta)
    for k, v in {"E": 0.2, "A": 30.0, "B": 8.0, "alpha": 0.35, "beta": 0.3}.items():
        assert got[k] == pytest.approx(v, rel=2e-2), k


def write_results(path, rows):
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))


def row(i, n, d, loss, status="ok"):
    return {
        "run_id": f"r{i}",
        "n_params_total": n * 2,
        "n_params_active": n,
        "n_params_nonembed": n,
        "d_samples": d,
        "d_tokens": d * 873,
        "val_loss": loss,
        "status": status,
    }


def test_cli_writes_the_documented_keys(tmp_path):
    rng = np.random.default_rng(0)
    rows = []
    i = 0
    for n in np.geomspace(1e4, 1e6, 5).astype(int):
        for d in (1000, 10000):
            rows.append(
                row(
                    i,
                    int(n),
                    d,
                    float((1e3 / n) ** 0.3 * (1 + (300 / d) ** 0.5) * np.exp(rng.normal(0, 0.01))),
                )
            )
            i += 1
    rows.append(row(99, 12345, 10000, 1.0, status="failed"))  # not a point
    res = tmp_path / "results.jsonl"
    write_results(res, rows)
    out = tmp_path / "fit.json"
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "str2_jax.scaling.fit",
            "--results",
            str(res),
            "--law",
            "L_N",
            "--out",
            str(out),
            "--bootstrap",
            "50",
            "--holdout-largest",
            "1",
            "--plot",
            str(tmp_path / "f.png"),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    f = json.loads(out.read_text())
    for k in ("alpha", "alpha_ci", "Nc", "Nc_ci", "n_points", "law", "x", "y", "residual_rms"):
        assert k in f, k
    assert f["n_points"] == 5 and f["law"] == "L_N"  # the largest D of each N
    assert all(d == 10000 for d in [rows[int(rid[1:])]["d_samples"] for rid in f["runs"]])
    assert f["alpha_ci"][0] <= f["alpha"] <= f["alpha_ci"][1]
    assert f["holdout"]["k"] == 1 and len(f["holdout"]["relative_error"]) == 1
    assert (tmp_path / "f.png").stat().st_size > 0


@pytest.mark.parametrize(
    "content, message",
    [
        ("", "no finished run"),
        ('{"run_id": "a"\n', ":1: not a JSON line"),
        ('{"run_id": "a", "status": "ok"}\n', ":1: missing field(s) n_params_total"),
    ],
)
def test_bad_results_files_are_named(tmp_path, content, message):
    p = tmp_path / "results.jsonl"
    p.write_text(content)
    with pytest.raises(fit.ResultsError, match=message.replace("(", r"\(").replace(")", r"\)")):
        fit.load(p)


def test_non_positive_loss_and_too_few_points(tmp_path, capsys):
    p = tmp_path / "results.jsonl"
    write_results(p, [row(0, 100, 10, 1.0), row(1, 1000, 10, -0.5)])
    with pytest.raises(
        fit.ResultsError, match=r":2: run r1: val_loss -0.5 is not a positive number"
    ):
        fit.load(p)
    with pytest.raises(ValueError, match="1 points cannot fit the 2 parameters"):
        laws.fit(laws.law("L_N"), np.log([10.0]), np.log([1.0]), np.log([1.0]))
    write_results(p, [row(0, 100, 10, 1.0), row(1, 1000, 10, 0.5)])
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "str2_jax.scaling.fit",
            "--results",
            str(p),
            "--law",
            "L_N",
            "--out",
            str(tmp_path / "f.json"),
            "--with-offset",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.strip().splitlines()[-1].startswith("error: ")
    assert "2 points cannot fit the 3 parameters" in r.stderr
    # the same in-process with --verbose: the traceback first, then the same last line
    argv = ["--results", str(p), "--law", "L_N", "--out", str(tmp_path / "f.json")]
    assert fit.main([*argv, "--with-offset", "--verbose"]) == 2
    err = capsys.readouterr().err
    assert "Traceback (most recent call last)" in err
    assert err.strip().splitlines()[-1] == r.stderr.strip().splitlines()[-1]


def test_an_exact_fit_has_no_interval_and_says_so():
    """2 points, 2 parameters: the fit passes through both; a bootstrap of them would give a
    zero-width interval, so none is reported, and the reason is."""
    logN, logL = np.log([1e5, 1e6]), np.log([2.0, 1.0])
    out = fit.fit_with_intervals(laws.law("L_N"), logN, logN, logL, bootstrap=50)
    assert "alpha_ci" not in out and out["bootstrap"] == 0
    assert out["intervals"].startswith("undefined: 2 points for 2 parameters")
    assert out["alpha"] == pytest.approx(np.log(2) / np.log(10), rel=1e-4)
    assert fit._with_ci({"alpha": 0.0479123, "alpha_ci": [0.0121, 0.35678]}, "alpha") == (
        "alpha 0.0479 [0.0121, 0.357]"
    )


@pytest.mark.parametrize(
    "name, offset, theta",
    [
        ("L_N", False, [7.0, 0.3]),
        ("L_D", True, [4.0, 0.2, -1.0]),
        ("kaplan", False, [7.0, 4.0, 0.3, 0.2]),
        ("chinchilla", False, [-1.0, 3.0, 2.0, 0.35, 0.3]),
    ],
)
def test_law_gradients_equal_finite_differences(name, offset, theta):
    lw = laws.law(name, offset=offset)
    logN, logD = np.log(np.geomspace(1e3, 1e7, 6)), np.log(np.geomspace(1e2, 1e5, 6))
    theta = np.asarray(theta)
    numeric = np.stack(
        [
            (lw.log_pred(theta + h, logN, logD) - lw.log_pred(theta - h, logN, logD)) / 2e-6
            for h in np.eye(len(theta)) * 1e-6
        ]
    )
    np.testing.assert_allclose(lw.jac(theta, logN, logD), numeric, rtol=1e-5, atol=1e-7)


def test_isoflop_profiles_recover_a_planted_frontier():
    """Profiles built from a planted N* = 0.1 C^0.5 and loss = L* + 0.3 (ln N - ln N*)^2: the
    parabola vertices are N* and L*, the frontier's exponent and coefficient the planted ones."""
    from str2_jax.scaling import isoflop

    budgets = np.array([1e12, 1e13, 1e14, 1e15])
    c, n, loss = [], [], []
    for b in budgets:
        n_star = 0.1 * b**0.5
        for f in (0.25, 0.5, 1.0, 2.0, 4.0):
            c.append(b)
            n.append(n_star * f)
            loss.append(2.0 - 0.1 * np.log10(b) + 0.3 * np.log(f) ** 2)
    fr = isoflop.frontier(np.array(c), np.array(n), np.array(loss))
    assert fr.alpha == pytest.approx(0.5, abs=1e-9) and fr.k == pytest.approx(0.1, rel=1e-6)
    for b, m in zip(budgets, fr.minima, strict=True):
        assert m.convex and m.interior
        assert m.n == pytest.approx(0.1 * b**0.5, rel=1e-9)
        assert m.loss == pytest.approx(2.0 - 0.1 * np.log10(b), abs=1e-9)
    # a profile whose sizes all lie on one side of its optimum: flagged, and left out of the fit
    edge = isoflop.minimum(np.array([1.0, 2.0, 4.0]), np.array([3.0, 2.0, 1.5]))
    assert edge.convex and not edge.interior
    assert not isoflop.minimum(np.array([1.0, 2.0, 4.0]), np.array([1.0, 2.0, 1.0])).convex
    with pytest.raises(ValueError, match="3 or more distinct sizes"):
        isoflop.minimum(np.array([1.0, 2.0]), np.array([1.0, 0.5]))


def test_isoflop_plan_spends_each_budget():
    from str2_jax.model import counting, sizes
    from str2_jax.scaling import isoflop

    per_sample = {
        s: counting.flops_per_sample(sizes.get(s))["forward_backward"]
        for s in ("ladder-0", "ladder-2")
    }
    pts = isoflop.plan([1e15, 4e15], ["ladder-0", "ladder-2"], per_sample.__getitem__)
    assert [(s, c) for s, _, c in pts] == [
        ("ladder-0", 1e15),
        ("ladder-2", 1e15),
        ("ladder-0", 4e15),
        ("ladder-2", 4e15),
    ]
    for s, d, c in pts:
        assert abs(d * per_sample[s] - c) <= per_sample[s] / 2  # D rounds C / (FLOPs per sample)
    with pytest.raises(ValueError, match="less than one sample"):
        isoflop.plan([1.0], ["ladder-0"], per_sample.__getitem__)


def test_a_failed_points_line_is_skipped_not_refused(tmp_path):
    """The sweep's line for a failed point has no loss; the file still loads, without it."""
    p = tmp_path / "results.jsonl"
    rows = [row(i, 10**4 * (i + 1), 1000, 1.0 / (i + 1)) for i in range(3)]
    rows.append({"run_id": "broken", "size": "ladder-0", "status": "failed", "error": "exit 2"})
    write_results(p, rows)
    assert [r["run_id"] for r in fit.load(p)] == [r["run_id"] for r in rows[:3]]
