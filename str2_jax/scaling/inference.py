"""What a fitted scaling law can be trusted to say: its noise model, a parametric bootstrap,
prediction intervals, leave-one-out model choice, a curvature test and a holdout check.

The noise model, in log L (what the laws are fitted in): point i has variance
    sigma_i^2 = (se_i / L_i)^2 + s_seed^2 + s_fit^2
- se_i: the point's own standard error, the bootstrap over validation scenarios of its pooled loss
  (`val_loss_se`; 0 when the results have none);
- s_seed^2: the pooled variance of log L between seeds of the same (size, D, steps), where some
  point has several seeds (0 otherwise: unmeasured, and reported as such);
- s_fit^2: what the residuals of the best fit hold beyond those two, when they hold more than the
  measured noise explains (chi^2 = sum r^2 / (se^2 + s_seed^2) above the 95th percentile of
  chi^2 with n - k degrees of freedom; always when nothing is measured):
  max(0, mean(r^2) n / (n - k) - mean(se^2 + s_seed^2)). Lack of fit and unmeasured noise thus
  widen the intervals, and a law that fits within its measured noise keeps their nominal rate.

A parametric bootstrap draws log L*_i = fitted_i + N(0, sigma_i^2) and refits; its percentiles are
the parameter intervals. A prediction at a new x draws fitted*(x) + N(0, s_seed^2 + s_fit^2 +
median(se/L)^2) over the same refits.
"""

from __future__ import annotations

from collections import defaultdict
from typing import Any

import numpy as np
from scipy import stats

from str2_jax.scaling import laws


def seed_variance(runs: list[dict[str, Any]]) -> tuple[float, int]:
    """(pooled variance of log val_loss between seeds of the same point, its degrees of freedom)."""
    groups = defaultdict(list)
    for r in runs:
        key = (r.get("size", r["n_params_total"]), r["d_samples"], r.get("steps"))
        groups[key].append(np.log(r["val_loss"]))
    ss, dof = 0.0, 0
    for values in groups.values():
        if len(values) > 1:
            v = np.asarray(values)
            ss += float(((v - v.mean()) ** 2).sum())
            dof += len(v) - 1
    return (ss / dof if dof else 0.0), dof


def noise(
    lw: laws.Law, theta: np.ndarray, logN, logD, logL, rel_se: np.ndarray, seed_var: float
) -> dict[str, Any]:
    """The noise model of a fit (module docstring): per-point sigma [n] and its parts."""
    n, k = len(logL), len(lw.params)
    resid = lw.log_pred(theta, logN, logD) - logL
    measured = rel_se**2 + seed_var
    fit_var = 0.0
    if n > k:
        chi2 = float(np.sum(resid**2 / measured)) if np.all(measured > 0) else np.inf
        if chi2 > stats.chi2.ppf(0.95, n - k):
            fit_var = max(0.0, float(np.mean(resid**2)) * n / (n - k) - float(np.mean(measured)))
    return {
        "sigma": np.sqrt(measured + fit_var),
        "seed_var": seed_var,
        "fit_var": fit_var,
        "median_rel_se": float(np.median(rel_se)) if len(rel_se) else 0.0,
    }


def parametric_bootstrap(
    lw: laws.Law, theta: np.ndarray, logN, logD, sigma: np.ndarray, draws: int, seed: int = 0
) -> np.ndarray:
    """[draws, k] refits of `lw` to the best fit's predictions plus Gaussian noise of `sigma`."""
    rng = np.random.default_rng(seed)
    centre = lw.log_pred(theta, logN, logD)
    out = []
    with laws.one_blas_thread():
        for _ in range(draws):
            y = centre + rng.normal(0.0, sigma)
            out.append(laws.fit(lw, logN, logD, y, starts=[theta], check=False).theta)
    return np.asarray(out).reshape(draws, len(theta))


def percentile_interval(values: np.ndarray, level: float) -> list[float]:
    lo = (1.0 - level) / 2.0
    return [float(np.quantile(values, lo)), float(np.quantile(values, 1.0 - lo))]


def prediction_interval(
    lw: laws.Law,
    thetas: np.ndarray,
    logN_new,
    logD_new,
    new_var: float,
    level: float = 0.9,
    seed: int = 1,
) -> list[list[float]]:
    """Per new point, the `level` interval of L (not log L) from the refits plus the noise of a new
    measurement (`new_var`, in log L)."""
    rng = np.random.default_rng(seed)
    preds = np.stack([lw.log_pred(t, logN_new, logD_new) for t in thetas])  # [draws, m]
    preds = preds + rng.normal(0.0, np.sqrt(new_var), preds.shape)
    return [percentile_interval(np.exp(preds[:, j]), level) for j in range(preds.shape[1])]


def loo_rms(lw: laws.Law, logN, logD, logL) -> float | None:
    """Root mean square log error of each point predicted by a fit without it (None when a fit
    without one point would be exact or underdetermined)."""
    n = len(logL)
    if n - 1 <= len(lw.params):
        return None
    errs = []
    with laws.one_blas_thread():
        for i in range(n):
            keep = np.arange(n) != i
            f = laws.fit(lw, logN[keep], logD[keep], logL[keep], check=False)
            pred = lw.log_pred(f.theta, logN[i : i + 1], logD[i : i + 1])[0]
            errs.append(float(pred - logL[i]))
    return float(np.sqrt(np.mean(np.square(errs))))


def curvature(
    logX: np.ndarray, logL: np.ndarray, sigma: np.ndarray, draws: int, level: float = 0.95, seed=0
) -> dict[str, Any]:
    """ln L = a + b ln X + c (ln X)^2 by weighted least squares; the `level` interval of c from a
    parametric bootstrap of the quadratic's own fit with noise `sigma`. `bends`: 0 is outside."""
    x = logX - logX.mean()
    design = np.stack([np.ones_like(x), x, x**2], axis=1)
    w = 1.0 / np.maximum(sigma, 1e-12)
    if len(x) <= 3:
        return {"c": None, "c_ci": None, "bends": None, "note": f"{len(x)} points for 3 parameters"}

    def solve(y):
        return np.linalg.lstsq(design * w[:, None], y * w, rcond=None)[0]

    coef = solve(logL)
    rng = np.random.default_rng(seed)
    centre = design @ coef
    cs = np.array([solve(centre + rng.normal(0.0, sigma))[2] for _ in range(draws)])
    ci = percentile_interval(cs, level)
    return {"c": float(coef[2]), "c_ci": ci, "bends": bool(not ci[0] <= 0.0 <= ci[1])}
