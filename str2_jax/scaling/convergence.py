"""Convergence flags of sweep points: a point enters a scaling-law fit only if every flag that
applies to it passes (issue 14's rules, each written out below).

Per point (`point_flags`, stored in results.jsonl by the sweep):
1. `past_drop`: the budget is at least PAST_DROP_FACTOR x the drop step, the first logged step
   at which the smoothed training loss (trajectory_xy + key_points, a trailing median over
   SMOOTH logs) falls below DROP_FRACTION of its plateau. The plateau is the highest smoothed
   value after the warm-up (and after the first SMOOTH logs, which hold the initialisation's
   transient): the level the loss sits at before the model learns to use its inputs.
4. `sane`: finite losses; the generated 8 s ADE beats constant velocity; no sustained spike (the
   training loss's median over SPIKE_WINDOW logs never climbs above SPIKE_FACTOR x its running
   minimum after the drop; the 8 curves of results/cpu_scaling's lr calibration, batch 8, peak
   at 1.33x with it, and at up to 4.9x with the 5-log median, which batch noise alone drives);
   the routed tokens' dropped fraction at most MAX_DROPPED. Where a run has an adjacent size
   trained on the same batches (same seed, D and budget), `sweep_flags` replaces the spike test
   with its paired form (`paired_spike`), as batch difficulty is shared: in results/cpu_scaling
   every size's absolute median peaked at the same steps (2370-2570, 2-2.9x its minimum).
6. `fresh` (L(N) points, trained at D = infinity): the budget is at most one epoch of the training
   windows (`epochs` <= 1), so no sample was seen twice.
3. `early_stopped` (L(D) points): the validation curve's minimum lies before its last evaluation,
   so the point is data-limited and its minimum is Kaplan's early-stopped loss. Under WSD that
   curve is not one schedule's: its last evaluation ends the cooldown and the earlier ones sit at
   the peak lr, so its minimum falls on the last one whether or not the data is used up. With
   cooldown branches `sweep_flags` therefore takes the annealed losses at the budgets instead
   (S/4, S/2, S): early-stopped when their minimum lies before S, and that minimum is the point's
   loss (`early_stopped_loss`, the budget `early_stop_steps`; `early_stop_method` "annealed",
   else "val_curve").

Across points (`sweep_flags`, computed from the results when fitting):
2. `doubling`: a full-budget run S with a cooldown branch at S/2. If L(S) = L_inf + A S^-gamma,
   the excess loss L(S) - L_inf = (L(S/2) - L(S)) / (2^gamma - 1); it must be at most
   DOUBLING_TOLERANCE x L(S). gamma is measured on the runs with branches at S/4, S/2 and S (the
   median over them of log2((L(S/4) - L(S/2)) / (L(S/2) - L(S)))), or given.
5. `no_crossing`: the training curves of sizes adjacent in N (among the runs past their
   drop) at the same budget and D do not cross after both drops: the mean log difference of
   their losses over the first and the last third of the common steps after the later drop do
   not have opposite signs, each at least CROSSING_T standard errors from 0.
"""

from __future__ import annotations

import itertools
import math
from collections import defaultdict
from typing import Any

import numpy as np

DROP_FRACTION = 0.2
PAST_DROP_FACTOR = 8
DOUBLING_TOLERANCE = 0.05
SPIKE_FACTOR = 2.0
SPIKE_WINDOW = 25
MAX_DROPPED = 0.01
SMOOTH = 5
CROSSING_T = 3.0

# the flags each law's points must pass
LAW_FLAGS = {
    "L_N": ("past_drop", "sane", "fresh", "doubling", "no_crossing"),
    "L_D": ("past_drop", "sane", "early_stopped"),
}


def smooth(values: np.ndarray, k: int = SMOOTH) -> np.ndarray:
    """Trailing median over the last k values (fewer at the start)."""
    return np.array([np.median(values[max(0, i - k + 1) : i + 1]) for i in range(len(values))])


def drop(curve: list[list[float]], warmup: int) -> tuple[float | None, int | None]:
    """(plateau, drop step) of a training curve [[step, loss], ...]; drop step None: not yet."""
    if len(curve) < SMOOTH + 1:
        return None, None
    steps = np.array([c[0] for c in curve], float)
    loss = smooth(np.array([c[1] for c in curve], float))
    after = np.nonzero((steps >= warmup) & (np.arange(len(steps)) >= SMOOTH - 1))[0]
    if not len(after):
        return None, None
    top = after[np.argmax(loss[after])]
    plateau = float(loss[top])
    below = np.nonzero((np.arange(len(steps)) > top) & (loss < DROP_FRACTION * plateau))[0]
    return plateau, (int(steps[below[0]]) if len(below) else None)


def point_flags(rec: dict[str, Any]) -> dict[str, Any]:
    """The per-point flags (1, 3, 4 of the module docstring) of a results line."""
    curve = rec.get("train_curve") or []
    plateau, drop_step = drop(curve, int(rec.get("warmup_steps") or 0))
    out: dict[str, Any] = {"plateau": plateau, "drop_step": drop_step}
    out["past_drop"] = bool(drop_step is not None and rec["steps"] >= PAST_DROP_FACTOR * drop_step)
    values = [c[1] for c in curve] + [c[1] for c in rec.get("val_curve", [])]
    finite = bool(values) and all(math.isfinite(v) for v in values)
    spike = False
    if finite and drop_step is not None:
        steps = np.array([c[0] for c in curve])
        s = smooth(np.array([c[1] for c in curve], float), SPIKE_WINDOW)[steps >= drop_step]
        spike = bool(np.any(s > SPIKE_FACTOR * np.minimum.accumulate(s)))
    beats_cv = rec.get("val_ade") is not None and rec["val_ade"] < rec["val_cv_ade"]
    dropless = rec.get("dropped_fraction", 0.0) <= MAX_DROPPED
    out.update(finite=finite, beats_cv=bool(beats_cv), no_spike=not spike, dropless=dropless)
    out["sane"] = sane(out)
    epochs = rec.get("epochs")
    out["fresh"] = bool(epochs is not None and epochs <= 1.0)
    val = rec.get("val_curve") or []
    out["early_stopped"] = bool(len(val) > 1 and int(np.argmin([v[1] for v in val])) < len(val) - 1)
    return out


def sane(flags: dict[str, Any]) -> bool:
    """Rule 4 from its parts."""
    return bool(flags["finite"] and flags["beats_cv"] and flags["no_spike"] and flags["dropless"])


def gamma_from_branches(runs: list[dict[str, Any]]) -> float | None:
    """The budget exponent measured on the runs with S/4, S/2 and S (median over them)."""
    found = []
    for group in _by_base(runs).values():
        by_steps = {r["steps"]: r["val_loss"] for r in group}
        s = max(by_steps)
        if s % 4 == 0 and s // 2 in by_steps and s // 4 in by_steps:
            first, second = by_steps[s // 4] - by_steps[s // 2], by_steps[s // 2] - by_steps[s]
            if first > 0 and second > 0:
                found.append(math.log2(first / second))
    return float(np.median(found)) if found else None


def sweep_flags(runs: list[dict[str, Any]], gamma: float | None = None) -> dict[str, dict]:
    """run_id -> every flag of that run (its per-point flags, recomputed, and 2 and 5), for the
    full-budget runs; `gamma`: None measures it from the branches."""
    gamma = gamma if gamma is not None else gamma_from_branches(runs)
    out: dict[str, dict] = {}
    groups = _by_base(runs)
    for group in groups.values():
        full = max(group, key=lambda r: r["steps"])
        flags = point_flags(full)
        half = [r for r in group if 2 * r["steps"] == full["steps"]]
        flags["gamma"] = gamma
        if half and gamma is not None and gamma > 0:
            excess = (half[0]["val_loss"] - full["val_loss"]) / (2**gamma - 1)
            flags["excess_loss"] = float(excess)
            flags["doubling"] = bool(excess <= DOUBLING_TOLERANCE * full["val_loss"])
        else:
            flags["excess_loss"] = None
            flags["doubling"] = False  # not measured: not eligible
        flags["no_crossing"] = True
        flags.update(annealed_early_stop(group))
        out[full["run_id"]] = flags
    fulls = [max(g, key=lambda r: r["steps"]) for g in groups.values()]
    cohorts = defaultdict(list)
    for r in fulls:
        cohorts[(r["steps"], r["d_samples"], r.get("seed", 0))].append(r)
    for cohort in cohorts.values():
        # neighbours among the runs past their drop: an under-trained run (rule 1) crosses its
        # neighbours' curves for its own reason
        cohort = [r for r in cohort if out[r["run_id"]]["past_drop"]]
        cohort.sort(key=lambda r: r["n_params_nonembed"])
        for small, large in itertools.pairwise(cohort):
            if crossed(small, large, out[small["run_id"]], out[large["run_id"]]):
                out[small["run_id"]]["no_crossing"] = False
                out[large["run_id"]]["no_crossing"] = False
    for cohort in cohorts.values():
        # the spike test paired with the adjacent sizes, which trained on the same batches
        ranked = [r for r in cohort if out[r["run_id"]]["drop_step"] is not None]
        ranked.sort(key=lambda r: r["n_params_nonembed"])
        for k, run in enumerate(ranked):
            neighbours = ranked[max(k - 1, 0) : k] + ranked[k + 1 : k + 2]
            if not neighbours:
                continue
            f = out[run["run_id"]]
            f["spike_test"] = "paired"
            f["no_spike"] = not all(
                paired_spike(run, nb, f, out[nb["run_id"]]) for nb in neighbours
            )
            f["sane"] = sane(f)
    return out


def annealed_early_stop(group: list[dict[str, Any]]) -> dict[str, Any]:
    """Rule 3 over a run and its cooldown branches (a group of `_by_base`): the budget whose
    annealed loss is the lowest, and whether it comes before the full budget. Without branches,
    the full run's validation curve (`point_flags`)."""
    full = max(group, key=lambda r: r["steps"])
    if len(group) < 2:
        val = full.get("val_curve") or []
        best = min(val, key=lambda v: v[1]) if val else None
        return {
            "early_stop_method": "val_curve",
            "early_stopped_loss": float(best[1]) if best else None,
            "early_stop_steps": int(best[0]) if best else None,
        }
    best = min(group, key=lambda r: (r["val_loss"], r["steps"]))
    return {
        "early_stop_method": "annealed",
        "early_stopped": bool(best["steps"] < full["steps"]),
        "early_stopped_loss": float(best["val_loss"]),
        "early_stopped_loss_se": best.get("val_loss_se"),
        "early_stop_steps": int(best["steps"]),
    }


def paired_spike(run: dict, other: dict, f_run: dict, f_other: dict) -> bool:
    """Whether `run` spikes against `other`, a run of the same batches (rule 4's paired form):
    the median over SPIKE_WINDOW logs of log(loss_run / loss_other) rises by more than
    log SPIKE_FACTOR within SPIKE_WINDOW logs, from twice the later drop step on (right after the
    drops the sizes still part at their own speeds: ladder-3 against ladder-2 moves 2.1x there in
    results/cpu_scaling, at most 1.5x for any pair after). A batch's difficulty is common to both
    (batch-8 losses of adjacent sizes correlate at 0.8-0.85 there) and cancels in the ratio, so a
    hard stretch of batches, which the absolute test reads as a spike of every size, is not one;
    a slow drift of the ratio (one size learning faster) is not either."""
    ratio = log_ratio(run, other, 2 * max(f_run["drop_step"], f_other["drop_step"]))
    if len(ratio) <= SPIKE_WINDOW:
        return False
    r = smooth(ratio, SPIKE_WINDOW)
    return bool(np.any(r[SPIKE_WINDOW:] - r[:-SPIKE_WINDOW] > math.log(SPIKE_FACTOR)))


def log_ratio(run: dict, other: dict, start: int) -> np.ndarray:
    """log(loss_run / loss_other) of two training curves at their common logged steps >= start."""
    a, b = dict(map(tuple, run["train_curve"])), dict(map(tuple, other["train_curve"]))
    steps = sorted(s for s in set(a) & set(b) if s >= start)
    return np.log([a[s] for s in steps]) - np.log([b[s] for s in steps])


def crossed(small: dict, large: dict, f_small: dict, f_large: dict) -> bool:
    """Whether two runs' training curves cross after both drops (rule 5): their difference at
    the common logged steps after the later drop has opposite signs over the first and the last
    third, each mean at least CROSSING_T of its standard errors from 0 (batch losses are noisy;
    curves that are merely close do not cross)."""
    if f_small["drop_step"] is None or f_large["drop_step"] is None:
        return False  # rule 1 already rejects them
    diff = log_ratio(small, large, max(f_small["drop_step"], f_large["drop_step"]))
    if len(diff) < 3 * SMOOTH:
        return False
    third = len(diff) // 3

    def t(part: np.ndarray) -> float:
        return float(part.mean() / max(part.std(ddof=1) / np.sqrt(len(part)), 1e-12))

    first, last = t(diff[:third]), t(diff[-third:])
    return bool(abs(first) >= CROSSING_T and abs(last) >= CROSSING_T and first * last < 0)


def eligible(flags: dict[str, Any], law: str) -> bool:
    """Every flag of `law` passes."""
    return all(flags.get(k) is True for k in LAW_FLAGS[law])


def _by_base(runs: list[dict[str, Any]]) -> dict[str, list[dict]]:
    """Runs grouped by their full-budget run (a branch with its parent)."""
    groups: dict[str, list[dict]] = defaultdict(list)
    for r in runs:
        groups[r.get("parent") or r["run_id"]].append(r)
    return groups
