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
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence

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
