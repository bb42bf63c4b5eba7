"""Open-loop planning metrics on predicted and logged ego futures (numpy, host side).

Inputs: `pred`, `target` [N, 80, 3] (x, y metres, yaw radians in the t0 ego frame, at 0.1 ... 8.0 s),
`valid` [N, 80] bool (logged steps), `scenario` [N] ids grouping windows of one scenario (for OLS).
Every mean is over valid steps only; a sample with no valid step in a horizon is left out of that
horizon's mean.

- `ade_{h}s`, `fde_{h}s` for h = 1, 3, 5, 8: mean L2 over the first 10 h steps, L2 at step 10 h
  (all 10 Hz points: the paper's 8sADE / 8sFDE). `ahe_{h}s`, `fhe_{h}s`: the same on |wrapped yaw error|.
- `miss_rate_{h}s` for h = 3, 5, 8: the fraction of samples whose largest L2 error within h exceeds
  6 / 8 / 16 m; `miss_rate`: any of the three.
- `ols`: nuPlan's open_loop_boxes score. Per window and horizon h in (3, 5, 8) s, ADE, FDE, AHE and
  FHE are computed at the comparison points. Per scenario, each error is averaged over its windows
  and the horizons and scored max(0, 1 - err / thr) with thr 8 m (ADE, FDE) and 0.8 rad (AHE, FHE);
  the scenario scores (ADE + FDE + 2 AHE + 2 FHE) / 6, times the miss gate. `ols` is the mean over
  scenarios; `ols_per_scenario` maps id -> score. Two variants (`rate`):
  - `"1hz"` (the default; nuplan-devkit's): comparison points t = 1, 2, ..., h s; a window misses at
    h when its max L2 error at those points exceeds 6 / 8 / 16 m, and the scenario keeps its score
    while every horizon's miss ratio is <= 0.3 (`np.all(miss_rates <= 0.3)`: exactly 0.3 passes).
  - `"10hz"` (the original STR2 code's `compute_metrics`): every 0.1 s point; a window misses when
    its max L2 error within any horizon exceeds that horizon's threshold, and the scenario is
    zeroed when at least 5 of its windows miss (a count, not a ratio).
Masked steps are left out step by step, whatever they hold (NaN included).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from str2_jax.data.scenario import DT, wrap_angle

HORIZONS_S = (1, 3, 5, 8)
OLS_HORIZONS_S = (3, 5, 8)
MISS_THRESHOLD_M = {3: 6.0, 5: 8.0, 8: 16.0}
OLS_DISTANCE_M = 8.0
OLS_HEADING_RAD = 0.8
OLS_MISS_RATIO = 0.3  # nuPlan: a scenario passes while every horizon's miss ratio is <= this
OLS_MISS_COUNT_10HZ = 5  # the original code: a scenario fails from this many missed windows
STEPS_PER_S = round(1 / DT)


def _errors(pred, target) -> tuple[np.ndarray, np.ndarray]:
    pred, target = np.asarray(pred, np.float64), np.asarray(target, np.float64)
    if pred.shape != target.shape or pred.ndim != 3 or pred.shape[-1] != 3:
        raise ValueError(f"pred {pred.shape} and target {target.shape} must both be [N, T, 3]")
    l2 = np.linalg.norm(pred[..., :2] - target[..., :2], axis=-1)
    return l2, np.abs(wrap_angle(pred[..., 2] - target[..., 2]))


def _masked_mean(x: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Per-row mean of x [N, T] over w; NaN where a row has no weight."""
    n = w.sum(-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, np.where(w, x, 0.0).sum(-1) / n, np.nan)


def _masked_max(x: np.ndarray, w: np.ndarray) -> np.ndarray:
    return np.where(w.any(-1), np.where(w, x, -np.inf).max(-1), np.nan)


def _final(x: np.ndarray, w: np.ndarray, step: int) -> np.ndarray:
    return np.where(w[:, step], x[:, step], np.nan)


def _nanmean(x) -> float:
    x = np.asarray(x, np.float64)
    return float(np.nanmean(x)) if np.isfinite(x).any() else float("nan")


def displacement_metrics(pred, target, valid=None) -> dict[str, float]:
    """ADE / FDE / AHE / FHE at 1, 3, 5, 8 s and the miss rates (see the module docstring)."""
    l2, yaw = _errors(pred, target)
    w = np.ones(l2.shape, bool) if valid is None else np.asarray(valid, bool)
    out: dict[str, float] = {}
    for h in HORIZONS_S:
        n = h * STEPS_PER_S
        out[f"ade_{h}s"] = _nanmean(_masked_mean(l2[:, :n], w[:, :n]))
        out[f"fde_{h}s"] = _nanmean(_final(l2, w, n - 1))
        out[f"ahe_{h}s"] = _nanmean(_masked_mean(yaw[:, :n], w[:, :n]))
        out[f"fhe_{h}s"] = _nanmean(_final(yaw, w, n - 1))
    any_miss = np.zeros(len(l2), bool)
    for h, thr in MISS_THRESHOLD_M.items():
        n = h * STEPS_PER_S
        worst = _masked_max(l2[:, :n], w[:, :n])
        miss = worst > thr
        out[f"miss_rate_{h}s"] = _nanmean(np.where(np.isnan(worst), np.nan, miss))
        any_miss |= miss
    out["miss_rate"] = float(any_miss.mean()) if len(l2) else float("nan")
    return out


def ols(pred, target, valid, scenario, rate: str = "1hz") -> tuple[float, dict[Any, float]]:
    """nuPlan open-loop score, mean over scenarios and per scenario (see the module docstring)."""
    if rate not in ("1hz", "10hz"):
        raise ValueError(f"rate must be '1hz' or '10hz', not {rate!r}")
    l2, yaw = _errors(pred, target)
    w = np.ones(l2.shape, bool) if valid is None else np.asarray(valid, bool)
    scenario = np.asarray(scenario)
    per_h = {}  # h -> (ade, fde, ahe, fhe, miss) [N]
    for h in OLS_HORIZONS_S:
        n = h * STEPS_PER_S
        if rate == "1hz":
            points = np.arange(STEPS_PER_S - 1, n, STEPS_PER_S)  # t = 1, 2, ..., h s
        else:
            points = np.arange(n)
        lp, yp, wp = l2[:, points], yaw[:, points], w[:, points]
        worst = _masked_max(lp, wp)
        per_h[h] = (
            _masked_mean(lp, wp),
            _final(l2, w, n - 1),
            _masked_mean(yp, wp),
            _final(yaw, w, n - 1),
            np.where(np.isnan(worst), np.nan, worst > MISS_THRESHOLD_M[h]),
        )
    scores: dict[Any, float] = {}
    for sid in np.unique(scenario):
        rows = scenario == sid
        err = [_nanmean([_nanmean(per_h[h][k][rows]) for h in OLS_HORIZONS_S]) for k in range(4)]
        thr = (OLS_DISTANCE_M, OLS_DISTANCE_M, OLS_HEADING_RAD, OLS_HEADING_RAD)
        s = [
            max(0.0, 1.0 - e / t) if np.isfinite(e) else 0.0 for e, t in zip(err, thr, strict=True)
        ]
        score = (s[0] + s[1] + 2 * s[2] + 2 * s[3]) / 6
        if rate == "1hz":
            miss_ratios = [_nanmean(per_h[h][4][rows]) for h in OLS_HORIZONS_S]
            if any(r > OLS_MISS_RATIO for r in miss_ratios if np.isfinite(r)):
                score = 0.0
        else:
            missed = np.zeros(int(rows.sum()), bool)
            for h in OLS_HORIZONS_S:
                missed |= per_h[h][4][rows] == 1.0
            if missed.sum() >= OLS_MISS_COUNT_10HZ:
                score = 0.0
        key = sid.item() if hasattr(sid, "item") else sid
        scores[key] = float(score)
    return (float(np.mean(list(scores.values()))) if scores else float("nan")), scores


def report(pred, target, valid, scenario, rate: str = "1hz") -> dict[str, Any]:
    """All metrics of one set of predictions: displacement metrics, miss rates, OLS."""
    out: dict[str, Any] = displacement_metrics(pred, target, valid)
    out["ols"], out["ols_per_scenario"] = ols(pred, target, valid, scenario, rate)
    out["ols_rate"] = rate
    out["samples"] = len(np.asarray(target))
    out["scenarios"] = len(out["ols_per_scenario"])
    return out


def constant_velocity(ego_past) -> np.ndarray:
    """The constant-velocity baseline [N, 80, 3] from `ego_past` [N, F, 7] (last frame = t0): the
    ego keeps its t0 speed (m/s) along its t0 heading."""
    last = np.asarray(ego_past, np.float64)[:, -1]
    x0, y0, yaw0, speed = last[:, 0], last[:, 1], last[:, 3], last[:, 4]
    t = np.arange(1, 81) * DT
    dist = speed[:, None] * t[None]
    return np.stack(
        [
            x0[:, None] + dist * np.cos(yaw0)[:, None],
            y0[:, None] + dist * np.sin(yaw0)[:, None],
            np.broadcast_to(yaw0[:, None], dist.shape),
        ],
        -1,
    )


def with_baselines(pred, target, valid, scenario, ego_past, rate: str = "1hz") -> dict[str, Any]:
    """{"model", "constant_velocity", "log_replay"}: the model's report between its floor and its
    ceiling (log replay is the logged future itself: zero error, OLS 1)."""
    return {
        "model": report(pred, target, valid, scenario, rate),
        "constant_velocity": report(constant_velocity(ego_past), target, valid, scenario, rate),
        "log_replay": report(target, target, valid, scenario, rate),
    }
