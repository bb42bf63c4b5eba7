"""Fit a scaling law to a sweep's results:

    python -m str2_jax.scaling.fit --results results.jsonl --law L_N|L_D|L_ND|isoflop --out fit.json \\
        [--plot fig.png] [--bootstrap 1000] [--with-offset] [--holdout-largest K] \\
        [--n-count nonembed|total|active] [--at-d D] [--at-n N]

Points: one per finished full-budget run (`status == "ok"`; cooldown branches only enter the
doubling test). `L_N` uses the runs at the largest D of each N (or at `--at-d`), `L_D` the runs of
the largest N (or `--at-n`), `L_ND` every run and fits both Kaplan's and Chinchilla's joint laws.
N is the non-embedding parameter count by default (Kaplan); L_N also reports alpha for the total
and the active (MoE) counts.

Convergence (scaling/convergence.py): results written by the sweep carry flags, and only the
points whose flags all pass are fitted (`--all-points` fits every point); the JSON lists every
point with its flags. Intervals (scaling/inference.py): 95 % percentiles of a parametric bootstrap
over the measured noise (each point's scenario-bootstrap SE, the seeds' scatter, and what the
residuals hold beyond them); `--interval resample` resamples runs instead. For L_N and L_D:
- `--offset auto` (the default) fits with and without an irreducible E and keeps the one of lower
  leave-one-out error;
- the curvature test: the 95 % interval of c in ln L = a + b ln X + c (ln X)^2 must hold 0, or
  the report says the law bends;
- `--holdout-largest K` (default 1, pre-registered: the largest N or D) refits without the K
  largest-x points and checks each lands in its 90 % prediction interval.

`isoflop` (Hoffmann et al.'s approaches 2 and 3; scaling/isoflop.py): the runs, cooldown branches
included, grouped by compute budget (within a factor ISOFLOP_TOLERANCE of each other); per
budget with 3 or more sizes the parabola vertex N*(C); the frontier N* = k C^a over the interior
minima, and D*(C) = C / (FLOPs per sample at N*); beside it Chinchilla's joint law
L = E + A N^-alpha + B D^-beta fitted to the same runs and its compute-optimal allocation
N_opt ~ C^(beta / (alpha + beta)), D_opt ~ C^(alpha / (alpha + beta)).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from str2_jax import cli
from str2_jax.scaling import convergence, inference, isoflop, laws

REQUIRED = (
    "run_id",
    "n_params_total",
    "n_params_active",
    "n_params_nonembed",
    "d_samples",
    "val_loss",
    "status",
)


class ResultsError(ValueError):
    """A results file that cannot be fitted: names the file and line."""


def load(path: str | Path) -> list[dict[str, Any]]:
    """The finished runs of a results.jsonl (the last line of each run_id wins)."""
    path = Path(path)
    if not path.exists():
        raise ResultsError(f"{path}: no such results file")
    runs: dict[str, dict] = {}
    for i, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            r = json.loads(line)
        except json.JSONDecodeError as e:
            raise ResultsError(f"{path}:{i}: not a JSON line ({e.msg})") from e
        if not isinstance(r, dict):
            raise ResultsError(f"{path}:{i}: expected a JSON object")
        # a failed point's line (the sweep's own) holds no loss: only a finished one needs it all
        needed = REQUIRED if r.get("status") == "ok" else ("run_id", "status")
        missing = [k for k in needed if k not in r]
        if missing:
            raise ResultsError(f"{path}:{i}: missing field(s) {', '.join(missing)}")
        runs[r["run_id"]] = r | {"_line": i}
    ok = [r for r in runs.values() if r["status"] == "ok"]
    if not ok:
        raise ResultsError(f"{path}: no finished run (status 'ok')")
    for r in ok:
        v = r["val_loss"]
        if not isinstance(v, (int, float)) or not np.isfinite(v) or v <= 0:
            raise ResultsError(
                f"{path}:{r['_line']}: run {r['run_id']}: val_loss {v!r} is not a positive number"
            )
    return ok


def select(runs, law_name: str, n_count: str, at_d=None, at_n=None) -> list[dict]:
    """The runs that are the points of `law_name` (see the module docstring)."""
    key = f"n_params_{n_count}"
    runs = [r for r in runs if not r.get("parent")]  # cooldown branches are other budgets
    if law_name == "L_N":
        out = []
        for n in sorted({r[key] for r in runs}):
            mine = [r for r in runs if r[key] == n]
            d = at_d if at_d is not None else max(r["d_samples"] for r in mine)
            out += [r for r in mine if r["d_samples"] == d]
        return out
    if law_name == "L_D":
        n = at_n if at_n is not None else max(r[key] for r in runs)
        return [r for r in runs if r[key] == n]
    return list(runs)


def early_stopped(run: dict[str, Any], flags: dict[str, Any] | None) -> dict[str, Any]:
    """An L(D) point with Kaplan's early-stopped loss: with cooldown branches, the lowest annealed
    loss over the budgets (`convergence.annealed_early_stop`); otherwise the run's own."""
    if not flags or flags.get("early_stop_method") != "annealed":
        return run
    se = flags.get("early_stopped_loss_se")
    return {**run, "val_loss": flags["early_stopped_loss"], "val_loss_se": se}


def _arrays(points, n_count):
    logN = np.log([float(r[f"n_params_{n_count}"]) for r in points])
    logD = np.log([float(r["d_samples"]) for r in points])
    logL = np.log([float(r["val_loss"]) for r in points])
    return logN, logD, logL


def fit_with_intervals(
    lw: laws.Law,
    logN,
    logD,
    logL,
    bootstrap: int,
    seed: int = 0,
    keep_samples: bool = False,
    progress: bool = False,
) -> dict[str, Any]:
    """Best fit, bootstrap percentile intervals, residual RMS (in log L); `keep_samples` adds the
    bootstrap fits' raw parameters (`theta_samples`, for prediction bands).

    With no more points than the law has parameters the fit is exact and a bootstrap of its
    points cannot measure its uncertainty: the intervals are left out (`intervals` says why)."""
    best = laws.fit(lw, logN, logD, logL)
    samples, thetas = [], []
    rng = np.random.default_rng(seed)
    n = len(logL)
    identifiable = n > len(lw.params)
    if not identifiable:
        bootstrap = 0
    from tqdm import tqdm

    bar = tqdm(
        range(bootstrap),
        desc=f"bootstrap {lw.name}",
        disable=not progress or not bootstrap,
        leave=False,
    )
    with laws.one_blas_thread():
        for _ in bar:
            idx = rng.integers(0, n, n)
            if len(np.unique(idx)) < len(lw.params):
                continue  # a resample with too few distinct points cannot identify the law
            f = laws.fit(lw, logN[idx], logD[idx], logL[idx], starts=[best.theta], check=False)
            samples.append(lw.natural(f.theta))
            thetas.append(f.theta.tolist())
    out: dict[str, Any] = {"converged": best.converged, "theta": best.theta.tolist()}
    for k, v in lw.natural(best.theta).items():
        out[k] = v
        if samples:
            vals = np.array([s[k] for s in samples])
            out[f"{k}_ci"] = [float(np.percentile(vals, 2.5)), float(np.percentile(vals, 97.5))]
    resid = lw.log_pred(best.theta, logN, logD) - logL
    out["residual_rms"] = float(np.sqrt(np.mean(resid**2)))
    out["bootstrap"] = len(samples)
    if not identifiable:
        out["intervals"] = (
            f"undefined: {n} points for {len(lw.params)} parameters (an exact fit); "
            "the law needs more points than parameters"
        )
    if keep_samples:
        out["theta_samples"] = thetas
    return out


def holdout(
    lw: laws.Law, logN, logD, logL, x, k: int, rel_se=None, seed_var: float = 0.0, draws: int = 0
) -> dict[str, Any]:
    """Refit without the k largest-x points; relative error of the predictions for them, and (with
    `draws`) whether each lands in its 90 % prediction interval."""
    order = np.argsort(x)
    train, test = order[:-k], order[-k:]
    f = laws.fit(lw, logN[train], logD[train], logL[train])
    pred = np.exp(lw.log_pred(f.theta, logN[test], logD[test]))
    obs = np.exp(logL[test])
    rel = np.abs(pred - obs) / obs
    out: dict[str, Any] = {
        "k": k,
        "predicted": pred.tolist(),
        "observed": obs.tolist(),
        "relative_error": rel.tolist(),
        "mean_relative_error": float(rel.mean()),
    }
    if draws and len(train) > len(lw.params):
        rel_se = np.zeros(len(logL)) if rel_se is None else rel_se
        nm = inference.noise(
            lw, f.theta, logN[train], logD[train], logL[train], rel_se[train], seed_var
        )
        thetas = inference.parametric_bootstrap(
            lw, f.theta, logN[train], logD[train], nm["sigma"], draws
        )
        new_var = nm["seed_var"] + nm["fit_var"] + nm["median_rel_se"] ** 2
        pi = inference.prediction_interval(lw, thetas, logN[test], logD[test], new_var, 0.9)
        out["interval_90"] = pi
        out["inside_90"] = [bool(lo <= o <= hi) for o, (lo, hi) in zip(obs, pi, strict=True)]
    return out


def analyse(
    lw: laws.Law, logN, logD, logL, rel_se, seed_var: float, draws: int, seed: int = 0
) -> dict[str, Any]:
    """Best fit, noise model and parametric-bootstrap 95 % intervals (scaling/inference.py)."""
    best = laws.fit(lw, logN, logD, logL)
    out: dict[str, Any] = {"converged": best.converged, "theta": best.theta.tolist()}
    natural = lw.natural(best.theta)
    out.update(natural)
    resid = lw.log_pred(best.theta, logN, logD) - logL
    out["residual_rms"] = float(np.sqrt(np.mean(resid**2)))
    n = len(logL)
    if n <= len(lw.params):
        out["bootstrap"] = 0
        out["intervals"] = (
            f"undefined: {n} points for {len(lw.params)} parameters (an exact fit); "
            "the law needs more points than parameters"
        )
        return out
    nm = inference.noise(lw, best.theta, logN, logD, logL, rel_se, seed_var)
    thetas = inference.parametric_bootstrap(lw, best.theta, logN, logD, nm["sigma"], draws, seed)
    samples = [lw.natural(t) for t in thetas]
    for k in natural:
        vals = np.array([smp[k] for smp in samples])
        if np.all(np.isfinite(vals)):
            out[f"{k}_ci"] = inference.percentile_interval(vals, 0.95)
            out[f"{k}_ci90"] = inference.percentile_interval(vals, 0.90)
    out["bootstrap"] = draws
    out["interval_method"] = "parametric"
    out["noise"] = {
        "seed_var": nm["seed_var"],
        "fit_var": nm["fit_var"],
        "median_rel_se": nm["median_rel_se"],
        "sigma": nm["sigma"].tolist(),
    }
    out["_thetas"] = thetas
    return out


def run_isoflop(a: argparse.Namespace) -> dict[str, Any]:
    """The `isoflop` analysis (module docstring)."""
    runs = [r for r in load(a.results) if "compute_flops" in r]
    out: dict[str, Any] = {"law": "isoflop", "n_count": a.n_count}
    out.update(isoflop.analyse(runs, f"n_params_{a.n_count}"))
    pts = [r for r in runs if r.get("d_samples")]
    if len(pts) > 5:
        logN, logD, logL = _arrays(pts, a.n_count)
        lw = laws.law("chinchilla")
        f = laws.fit(lw, logN, logD, logL)
        nat = lw.natural(f.theta)
        total = nat["alpha"] + nat["beta"]
        out["chinchilla"] = nat | {
            "n_opt_exponent": nat["beta"] / total,
            "d_opt_exponent": nat["alpha"] / total,
            "converged": f.converged,
        }
    return out


def run(a: argparse.Namespace) -> dict[str, Any]:
    if a.law == "isoflop":
        return run_isoflop(a)
    runs = load(a.results)
    flags = (
        convergence.sweep_flags(runs, getattr(a, "gamma", None))
        if any("flags" in r for r in runs)
        else None
    )
    points = select(runs, a.law, a.n_count, a.at_d, a.at_n)
    law_for_flags = "L_D" if a.law == "L_D" else "L_N"
    listed = []
    for r in points:
        f = flags.get(r["run_id"]) if flags else None
        ok = f is None or convergence.eligible(f, law_for_flags)
        listed.append({"run_id": r["run_id"], "eligible": ok, "flags": f})
    if flags and not getattr(a, "all_points", False):
        points = [r for r, item in zip(points, listed, strict=True) if item["eligible"]]
    if not points:
        raise ResultsError(f"{a.results}: no {a.law} point passes its convergence flags")
    if a.law == "L_D" and flags:
        points = [early_stopped(r, flags.get(r["run_id"])) for r in points]
    logN, logD, logL = _arrays(points, a.n_count)
    # an unmeasured SE (none, or NaN from a single validation scenario) counts as 0: the residual
    # term of the noise model then carries the scatter
    rel_se = np.nan_to_num(
        np.array([float(r.get("val_loss_se") or 0.0) / r["val_loss"] for r in points])
    )
    seed_var, seed_dof = inference.seed_variance(points)
    names = ["kaplan", "chinchilla"] if a.law == "L_ND" else [a.law]
    out: dict[str, Any] = {
        "law": a.law,
        "n_count": a.n_count,
        "n_points": len(points),
        "runs": [r["run_id"] for r in points],
        "y": np.exp(logL).tolist(),
        "y_se": (rel_se * np.exp(logL)).tolist(),
        "points": listed,
        "fitted_only_eligible": bool(flags) and not getattr(a, "all_points", False),
        "seed_noise": {"var": seed_var, "dof": seed_dof, "measured": seed_dof > 0},
    }
    if a.law == "L_ND":
        out["x"] = {"N": np.exp(logN).tolist(), "D": np.exp(logD).tolist()}
    else:
        out["x"] = np.exp(logN if a.law == "L_N" else logD).tolist()
        if len(set(out["x"])) < 2:
            raise ResultsError(
                f"{a.results}: the {a.law} points have a single x value; nothing to fit"
            )
    offset = getattr(a, "offset", "without")
    if a.law != "L_ND":
        loo = {
            "without_E": inference.loo_rms(laws.law(a.law, False), logN, logD, logL),
            "with_E": inference.loo_rms(laws.law(a.law, True), logN, logD, logL),
        }
        if offset == "auto":
            with_e = loo["with_E"] is not None and loo["with_E"] < (loo["without_E"] or np.inf)
            offset = "with" if with_e else "without"
        out["offset_choice"] = {"loo_rms_log": loo, "chosen": offset}
    for name in names:
        lw = laws.law(name, offset == "with")
        if getattr(a, "interval", "parametric") == "resample":
            result = fit_with_intervals(
                lw, logN, logD, logL, a.bootstrap, a.seed, progress=not getattr(a, "quiet", False)
            )
        else:
            result = analyse(lw, logN, logD, logL, rel_se, seed_var, a.bootstrap, a.seed)
            result.pop("_thetas", None)
        if a.law != "L_ND":
            x = logN if a.law == "L_N" else logD
            sigma = np.array(result.get("noise", {}).get("sigma", np.full(len(x), 0.01)))
            result["curvature"] = inference.curvature(x, logL, sigma, max(a.bootstrap, 1))
        if a.holdout_largest and len(points) - a.holdout_largest >= len(lw.params):
            x = logN if a.law != "L_D" else logD
            if a.law == "L_ND":
                x = logN + logD
            result["holdout"] = holdout(
                lw, logN, logD, logL, x, a.holdout_largest, rel_se, seed_var, a.bootstrap
            )
        if a.law == "L_ND":
            out[name] = result
        else:
            out.update(result)
    if a.law == "L_N":
        out["alpha_by_count"] = {}
        for count in ("nonembed", "total", "active"):
            lN, lD, lL = _arrays(points, count)
            f = laws.fit(laws.law("L_N", offset == "with"), lN, lD, lL)
            out["alpha_by_count"][count] = float(f.theta[1])
    return out


def _finite(x):
    """JSON-safe: non-finite floats (an Nc beyond float range when alpha -> 0) become null; the
    log10_ fields keep their value."""
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_finite(v) for v in x]
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x


def plot(out: dict[str, Any], path: str | Path) -> None:
    """Points and the fitted single-variable law on log-log axes (L_ND: loss vs N per D)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 4))
    y = np.array(out["y"])
    if out["law"] == "L_ND":
        N, D = np.array(out["x"]["N"]), np.array(out["x"]["D"])
        lw = laws.law("kaplan")
        theta = np.array(out["kaplan"]["theta"])
        grid = np.geomspace(N.min(), N.max(), 50)
        for d in np.unique(D):
            sel = D == d
            line = ax.loglog(N[sel], y[sel], "o")[0]
            ax.loglog(
                grid,
                np.exp(lw.log_pred(theta, np.log(grid), np.log(d))),
                "-",
                color=line.get_color(),
                label=f"D={d:.0f}",
            )
        ax.set_xlabel("N (parameters)")
        ax.legend(fontsize=7)
    else:
        x = np.array(out["x"])
        var = out["law"][-1]
        ax.loglog(x, y, "o", label="runs")
        grid = np.geomspace(x.min() / 1.5, x.max() * 1.5, 100)
        log_c = out[f"log10_{var}c"] * np.log(10)
        pred = np.exp(out["alpha"] * (log_c - np.log(grid))) + out.get("E", 0.0)
        ci = out.get("alpha_ci")
        label = f"$({var}_c/{var})^\\alpha$, $\\alpha$={out['alpha']:.3f}" + (
            f" [{ci[0]:.3f}, {ci[1]:.3f}]" if ci else ""
        )
        ax.loglog(grid, pred, "-", label=label)
        ax.set_xlabel("N (parameters)" if var == "N" else "D (training samples)")
        ax.legend(fontsize=8)
    ax.set_ylabel("validation loss")
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m str2_jax.scaling.fit", description=__doc__.split("\n\n")[0]
    )
    p.add_argument("--results", required=True)
    p.add_argument("--law", required=True, choices=["L_N", "L_D", "L_ND", "isoflop"])
    p.add_argument("--out", required=True)
    p.add_argument("--plot")
    p.add_argument("--bootstrap", type=int, default=1000)
    p.add_argument(
        "--offset",
        choices=["auto", "with", "without"],
        default="auto",
        help="an irreducible loss E: by leave-one-out error (auto), always or never",
    )
    p.add_argument("--with-offset", action="store_true", help="the same as --offset with")
    p.add_argument("--holdout-largest", type=int, default=1)
    p.add_argument("--all-points", action="store_true", help="fit points that fail their flags too")
    p.add_argument("--interval", choices=["parametric", "resample"], default="parametric")
    p.add_argument("--gamma", type=float, help="the budget exponent of the doubling test")
    p.add_argument("--n-count", choices=["nonembed", "total", "active"], default="nonembed")
    p.add_argument("--at-d", type=float, help="L_N: the runs of this D (default: each N's largest)")
    p.add_argument("--at-n", type=float, help="L_D: the runs of this N (default: the largest)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--verbose", action="store_true", help=cli.VERBOSE_HELP)
    a = p.parse_args(argv)
    if a.with_offset:
        a.offset = "with"
    try:
        out = run(a)
    except (ResultsError, ValueError) as e:
        return cli.bad_input(e, a.verbose)
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(_finite(out), indent=1, allow_nan=False))
    if a.law == "isoflop":
        for prof in out["profiles"]:
            star = (
                f"N* {prof['n_star']:.3g}" + ("" if prof["interior"] else " (not interior)")
                if "n_star" in prof
                else "fewer than 3 sizes"
            )
            print(f"budget {prof['compute_flops']:.3g} FLOPs: {len(prof['runs'])} runs, {star}")
        fr = out["frontier"]
        print(
            f"frontier: N* ~ C^{fr['n_star_exponent']:.3f}, D* ~ C^{fr['d_star_exponent']:.3f}"
            if "n_star_exponent" in fr
            else f"frontier: {fr['note']}"
        )
        if "chinchilla" in out:
            ch = out["chinchilla"]
            print(
                f"chinchilla: alpha {ch['alpha']:.3g}, beta {ch['beta']:.3g}: N_opt ~ "
                f"C^{ch['n_opt_exponent']:.3f}, D_opt ~ C^{ch['d_opt_exponent']:.3f}"
            )
        print(f"-> {a.out}")
        return 0
    if a.plot:
        plot(out, a.plot)
    for name, res in (
        ((a.law, out),) if a.law != "L_ND" else ((n, out[n]) for n in ("kaplan", "chinchilla"))
    ):
        shown = ("alpha", "alpha_N", "alpha_D", "beta", "log10_Nc", "log10_Dc", "E", "A", "B")
        keys = [k for k in shown if k in res]
        print(f"{name}: {out['n_points']} points; " + ", ".join(_with_ci(res, k) for k in keys))
        if "intervals" in res:
            print(f"warning: {name}: 95 % intervals {res['intervals']}", file=sys.stderr)
    print(f"-> {a.out}")
    return 0


def _with_ci(res: dict[str, Any], key: str) -> str:
    """`alpha 0.0481 [0.00812, 0.391]`: 3 significant digits."""
    ci = res.get(f"{key}_ci")
    text = f"{key} {res[key]:.3g}"
    return text + (f" [{ci[0]:.3g}, {ci[1]:.3g}]" if ci else "")


if __name__ == "__main__":
    sys.exit(main())
