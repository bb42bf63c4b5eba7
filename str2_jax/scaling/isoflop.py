"""IsoFLOP profiles (Hoffmann et al. 2022, approach 2): plan the points of fixed compute budgets,
and read the compute-optimal model size off each profile.

- `plan(budgets, sizes, flops_per_sample)`: for each budget C (FLOPs) and model size, the samples
  D = C / flops_per_sample(size) that spend it; a sweep runs them as its explicit `points` with
  `budget_samples` unset (each point's steps then come from its own D: epochs = 1).
- `minimum(n, loss)`: the vertex of the parabola loss = a (ln N)^2 + b ln N + c fitted to one
  profile's points: N* and L*, with the flags a user needs before trusting it (not convex; the
  vertex outside the sampled sizes).
- `frontier(c, n, loss)`: `minimum` per budget, then ln N* = ln k + alpha ln C by least squares
  over the budgets whose minimum is interior: N* = k C^alpha.
- `analyse(runs, key)`: the same on a sweep's results lines, grouped by compute (`budgets`), with
  D*(C) beside N*(C) (`python -m str2_jax.scaling.fit --law isoflop`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np


def plan(
    budgets: Sequence[float], sizes: Sequence[str], flops_per_sample: Callable[[str], float]
) -> list[tuple[str, int, float]]:
    """(size, D samples, budget) for every budget and size: D = round(C / flops per sample)."""
    out = []
    for c in budgets:
        for size in sizes:
            d = round(float(c) / float(flops_per_sample(size)))
            if d < 1:
                raise ValueError(f"budget {c:.3g} FLOPs is less than one sample of {size}")
            out.append((size, d, float(c)))
    return out


@dataclasses.dataclass(frozen=True)
class Minimum:
    n: float  # N* (parameters)
    loss: float  # L* (the parabola's value at N*)
    convex: bool  # the parabola opens upwards: it has a minimum at all
    interior: bool  # N* lies within the profile's sampled sizes


def minimum(n: np.ndarray, loss: np.ndarray) -> Minimum:
    """The vertex of loss ~ a (ln N)^2 + b ln N + c over one profile's points (at least 3)."""
    n, loss = np.asarray(n, np.float64), np.asarray(loss, np.float64)
    if n.shape != loss.shape or n.size < 3 or len(np.unique(n)) < 3:
        raise ValueError(f"an IsoFLOP profile needs 3 or more distinct sizes, got {n.tolist()}")
    x = np.log(n)
    a, b, c = np.polyfit(x, loss, 2)
    if not a > 0:
        return Minimum(float("nan"), float("nan"), False, False)
    x_star = -b / (2 * a)
    return Minimum(
        n=float(np.exp(x_star)),
        loss=float(c - b * b / (4 * a)),
        convex=True,
        interior=bool(x.min() <= x_star <= x.max()),
    )


@dataclasses.dataclass(frozen=True)
class Frontier:
    budgets: np.ndarray  # [K] FLOPs
    minima: list[Minimum]  # one per budget
    alpha: float  # N* = k C^alpha, fitted over the interior minima
    k: float
    used: np.ndarray  # [K] bool: the budgets in the fit


def frontier(c: np.ndarray, n: np.ndarray, loss: np.ndarray) -> Frontier:
    """Per budget (the distinct values of c) its `minimum`; then N* = k C^alpha over the budgets
    whose minimum is convex and interior (at least 2 of them)."""
    c, n, loss = (np.asarray(v, np.float64) for v in (c, n, loss))
    budgets = np.unique(c)
    minima = [minimum(n[c == b], loss[c == b]) for b in budgets]
    used = np.array([m.convex and m.interior for m in minima])
    if used.sum() < 2:
        raise ValueError(
            f"{int(used.sum())} of {len(budgets)} budgets have an interior minimum; the frontier "
            "needs 2 (widen the sizes around the optimum of the others)"
        )
    alpha, log_k = np.polyfit(
        np.log(budgets[used]), np.log([m.n for m, u in zip(minima, used, strict=True) if u]), 1
    )
    return Frontier(budgets, minima, float(alpha), float(np.exp(log_k)), used)


ISOFLOP_TOLERANCE = 1.1  # runs within this factor of compute form one budget


def budgets(runs: list[dict[str, Any]]) -> list[list[dict[str, Any]]]:
    """The runs grouped by compute (sorted; a new group where the next run's compute exceeds the
    group's first by more than ISOFLOP_TOLERANCE)."""
    groups: list[list[dict]] = []
    for r in sorted(runs, key=lambda r: r["compute_flops"]):
        if groups and r["compute_flops"] <= ISOFLOP_TOLERANCE * groups[-1][0]["compute_flops"]:
            groups[-1].append(r)
        else:
            groups.append([r])
    return groups


def analyse(runs: list[dict[str, Any]], key: str) -> dict[str, Any]:
    """IsoFLOP profiles of finished runs (results.jsonl lines with `compute_flops`, the parameter
    count under `key`, `val_loss`): per budget (`budgets`) with 3 or more sizes its `minimum`;
    the frontier N* = k C^a over the interior minima, and D*(C) = C / (FLOPs per sample at N*,
    interpolated log-log over the sizes)."""
    profiles = []
    for group in budgets(runs):
        c = float(np.exp(np.mean(np.log([r["compute_flops"] for r in group]))))
        n = np.array([float(r[key]) for r in group])
        loss = np.array([float(r["val_loss"]) for r in group])
        entry: dict[str, Any] = {"compute_flops": c, "runs": [r["run_id"] for r in group]}
        if len(np.unique(n)) >= 3:
            m = minimum(n, loss)
            entry.update(n_star=m.n, loss_star=m.loss, convex=m.convex, interior=m.interior)
        profiles.append(entry)
    out: dict[str, Any] = {"profiles": profiles}
    used = [p for p in profiles if p.get("interior")]
    if len(used) >= 2:
        c = np.log([p["compute_flops"] for p in used])
        slope, log_k = np.polyfit(c, np.log([p["n_star"] for p in used]), 1)
        # FLOPs per sample interpolated (log-log) over the sizes at their N
        per_sample = sorted(
            {
                (float(r[key]), r["compute_flops"] / r["budget_samples"])
                for r in runs
                if r.get("budget_samples")
            }
        )
        d_star = []
        for p in used:
            fps = np.exp(np.interp(np.log(p["n_star"]), *np.log(np.array(per_sample)).T))
            d_star.append(p["compute_flops"] / fps)
        d_slope = float(np.polyfit(c, np.log(d_star), 1)[0])
        out["frontier"] = {
            "n_star_exponent": float(slope),
            "n_star_k": float(np.exp(log_k)),
            "d_star_exponent": d_slope,
            "d_star": [float(d) for d in d_star],
            "budgets_used": len(used),
        }
    else:
        out["frontier"] = {
            "note": f"{len(used)} budget(s) with an interior minimum; the frontier needs 2"
        }
    return out
