"""The learning rate per width, from a calibration sweep (a sweep config with `lrs`: a few peak
lrs x a few sizes, on WSD):

    python -m str2_jax.scaling.lr_rule --results sweeps/X/results.jsonl --out lr_rule.json

Per width: a parabola of ln L in ln lr through the calibration points; its vertex is lr*,
flagged when the parabola is not convex or its vertex lies outside the lrs tried (then lr* is
the best lr tried, and the rule is extrapolated from it). Across widths: ln lr* = a + b ln d_model
by least squares. The sweep takes (a, b) as `lr_rule` and trains each size at exp(a) d_model^b.
Only full-budget runs count (not cooldown branches).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from str2_jax import cli
from str2_jax.scaling import fit


def optimum(lrs: np.ndarray, losses: np.ndarray) -> dict[str, Any]:
    """lr* of one width: the vertex of ln L = c0 + c1 x + c2 x^2, x = ln lr."""
    x, y = np.log(lrs), np.log(losses)
    best = float(lrs[np.argmin(losses)])
    if len(x) < 3:
        return {"lr_star": best, "convex": None, "interior": False, "method": "best tried"}
    c2, c1, _ = np.polyfit(x, y, 2)
    convex = bool(c2 > 0)
    vertex = -c1 / (2 * c2) if convex else np.nan
    interior = bool(convex and x.min() <= vertex <= x.max())
    return {
        "lr_star": float(np.exp(vertex)) if interior else best,
        "convex": convex,
        "interior": interior,
        "method": "parabola vertex" if interior else "best tried",
    }


def fit_rule(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """{"a", "b", "widths": {d_model: optimum and its points}} of a calibration's results."""
    by_width: dict[int, dict[float, float]] = defaultdict(dict)
    for r in runs:
        if r.get("parent") or not r.get("lr") or not r.get("d_model"):
            continue
        by_width[int(r["d_model"])][float(r["lr"])] = float(r["val_loss"])
    widths = {}
    for d, points in sorted(by_width.items()):
        lrs = np.array(sorted(points))
        losses = np.array([points[lr] for lr in lrs])
        widths[d] = optimum(lrs, losses) | {"lrs": lrs.tolist(), "losses": losses.tolist()}
    if len(widths) < 2:
        raise fit.ResultsError(
            f"an lr rule needs calibration runs at 2 or more widths (found {sorted(widths)})"
        )
    ln_d = np.log(list(widths))
    ln_lr = np.log([w["lr_star"] for w in widths.values()])
    b, a = np.polyfit(ln_d, ln_lr, 1)
    return {"a": float(a), "b": float(b), "widths": widths}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m str2_jax.scaling.lr_rule", description=__doc__.split("\n\n")[0]
    )
    p.add_argument("--results", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--verbose", action="store_true", help=cli.VERBOSE_HELP)
    a = p.parse_args(argv)
    try:
        rule = fit_rule(fit.load(a.results))
    except (fit.ResultsError, ValueError) as e:
        return cli.bad_input(e, a.verbose)
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(rule, indent=1))
    for d, w in rule["widths"].items():
        flag = "" if w["interior"] else f" ({w['method']}: not an interior minimum)"
        print(f"d_model {d}: lr* {w['lr_star']:.3g}{flag}")
    print(
        f"ln lr* = {rule['a']:.3f} + {rule['b']:.3f} ln d_model  -> lr_rule = ({rule['a']:.4f}, {rule['b']:.4f})"
    )
    print(f"-> {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
