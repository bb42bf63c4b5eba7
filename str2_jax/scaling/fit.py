"""Fit a scaling law to a sweep's results:

    python -m str2_jax.scaling.fit --results results.jsonl --law L_N|L_D|L_ND --out fit.json \\
        [--plot fig.png] [--bootstrap 1000] [--with-offset] [--holdout-largest K] \\
        [--n-count nonembed|total|active] [--at-d D] [--at-n N]

Points: one per finished run (`status == "ok"`). `L_N` uses the runs at the largest D of each N
(or at `--at-d`), `L_D` the runs of the largest N (or `--at-n`), `L_ND` every run and fits both
Kaplan's and Chinchilla's joint laws. N is the non-embedding parameter count by default (Kaplan).
95% intervals: percentiles of a bootstrap over runs (resampled with replacement, each refitted
from the full-data optimum). `--holdout-largest K` refits without the K largest-x points
and reports the relative error of its predictions for them.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from str2_jax import cli
from str2_jax.scaling import laws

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
        missing = [k for k in REQUIRED if k not in r]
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


def holdout(lw: laws.Law, logN, logD, logL, x, k: int) -> dict[str, Any]:
    """Refit without the k largest-x points; relative error of the predictions for them."""
    order = np.argsort(x)
    train, test = order[:-k], order[-k:]
    f = laws.fit(lw, logN[train], logD[train], logL[train])
    pred = np.exp(lw.log_pred(f.theta, logN[test], logD[test]))
    obs = np.exp(logL[test])
    rel = np.abs(pred - obs) / obs
    return {
        "k": k,
        "predicted": pred.tolist(),
        "observed": obs.tolist(),
        "relative_error": rel.tolist(),
        "mean_relative_error": float(rel.mean()),
    }


def run(a: argparse.Namespace) -> dict[str, Any]:
    runs = load(a.results)
    points = select(runs, a.law, a.n_count, a.at_d, a.at_n)
    logN, logD, logL = _arrays(points, a.n_count)
    names = ["kaplan", "chinchilla"] if a.law == "L_ND" else [a.law]
    out: dict[str, Any] = {
        "law": a.law,
        "n_count": a.n_count,
        "n_points": len(points),
        "runs": [r["run_id"] for r in points],
        "y": np.exp(logL).tolist(),
    }
    if a.law == "L_ND":
        out["x"] = {"N": np.exp(logN).tolist(), "D": np.exp(logD).tolist()}
    else:
        out["x"] = np.exp(logN if a.law == "L_N" else logD).tolist()
        if len(set(out["x"])) < 2:
            raise ResultsError(
                f"{a.results}: the {a.law} points have a single x value; nothing to fit"
            )
    for name in names:
        lw = laws.law(name, a.with_offset)
        result = fit_with_intervals(
            lw, logN, logD, logL, a.bootstrap, a.seed, progress=not getattr(a, "quiet", False)
        )
        if a.holdout_largest:
            x = logN if a.law != "L_D" else logD
            if a.law == "L_ND":
                x = logN + logD
            result["holdout"] = holdout(lw, logN, logD, logL, x, a.holdout_largest)
        if a.law == "L_ND":
            out[name] = result
        else:
            out.update(result)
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
    p.add_argument("--law", required=True, choices=["L_N", "L_D", "L_ND"])
    p.add_argument("--out", required=True)
    p.add_argument("--plot")
    p.add_argument("--bootstrap", type=int, default=1000)
    p.add_argument("--with-offset", action="store_true", help="fit an irreducible loss E too")
    p.add_argument("--holdout-largest", type=int, default=0)
    p.add_argument("--n-count", choices=["nonembed", "total", "active"], default="nonembed")
    p.add_argument("--at-d", type=float, help="L_N: the runs of this D (default: each N's largest)")
    p.add_argument("--at-n", type=float, help="L_D: the runs of this N (default: the largest)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--verbose", action="store_true", help=cli.VERBOSE_HELP)
    a = p.parse_args(argv)
    try:
        out = run(a)
    except (ResultsError, ValueError) as e:
        return cli.bad_input(e, a.verbose)
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(_finite(out), indent=1, allow_nan=False))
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
