"""The README's L(N) and L(D) tables from the sweep's lines, with the flags as the fitter computes
them.

    .venv/bin/python results/cpu_scaling/table.py [results_L_N.jsonl]
    .venv/bin/python results/cpu_scaling/table.py results_L_D.jsonl L_D
    .venv/bin/python results/cpu_scaling/table.py results_bridge.jsonl bridge

L(N): one row per finished run (a cooldown branch under its parent); the flag columns are those of
the full-budget runs (`convergence.sweep_flags`: the per-point flags recomputed, the paired spike
test, the doubling test with gamma from the S/4, S/2, S triplets, the crossing test). L(D): one
row per data size, its annealed losses at the budgets of its branches and its own, and the loss
Kaplan's early stopping takes (`convergence.annealed_early_stop`, the one the fit uses). bridge:
the full input's runs beside the 32 px family's of the same run_id (results_L_N.jsonl) at each
budget, the order of the sizes in each (seed 0), and the slope of ln L over ln N across the bridge's sizes
at each budget with its SE (weighted least squares on the points' own SEs, which treats them as
independent: the points share the validation windows, so the SE is conservative).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from str2_jax.scaling import convergence
from str2_jax.scaling.results import read_results

HERE = Path(__file__).parent


def yes(v) -> str:
    return "" if v is None else ("yes" if v else "no")


def main(path: str = str(HERE / "results_L_N.jsonl"), law: str = "L_N") -> None:
    runs = [r for r in read_results(Path(path)).values() if r["status"] == "ok"]
    flags = convergence.sweep_flags(runs)
    if law == "L_D":
        return data_table(runs, flags)
    if law == "bridge":
        family = [
            r for r in read_results(HERE / "results_L_N.jsonl").values() if r["status"] == "ok"
        ]
        return bridge_table(runs, family)
    gamma = convergence.gamma_from_branches(runs)
    print(f"gamma (median over the S/4, S/2, S triplets): {gamma:.2f}\n" if gamma else "")
    cols = "past drop | sane | excess / L(S) | eligible"
    print(
        "| run | non-emb. N | samples | fitted loss (m²) +- SE | trajectory_xy | ADE 8 s (m) "
        f"| drop step | {cols} |"
    )
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | --- | --- | ---: | --- |")
    order = sorted(runs, key=lambda r: (r["n_params_nonembed"], r["seed"], r["steps"]))
    for r in order:
        f = flags.get(r["run_id"])
        branch = " (branch)" if r.get("parent") else ""
        cells = [""] * 5
        if f:
            cells = [
                str(f["drop_step"] or "-"),
                yes(f["past_drop"]),
                yes(f["sane"]),
                excess(f, r),
                yes(convergence.eligible(f, "L_N")),
            ]
        print(
            f"| {r['run_id']}{branch} | {r['n_params_nonembed']:,.0f} | {budget(r):,} | "
            f"{r['val_loss']:.2f} +- {r['val_loss_se']:.2f} | {r['val_trajectory_xy']:.2f} | "
            f"{r['val_ade']:.2f} | " + " | ".join(cells) + " |"
        )


def data_table(runs: list[dict], flags: dict[str, dict]) -> None:
    print(
        "| point | scenarios (windows) | epochs | annealed loss per budget in samples (m²) "
        "| early-stopped loss +- SE | ADE 8 s (m) | drop step | past drop | sane | early stopped "
        "| eligible | excess / L(S) |"
    )
    print("| --- | ---: | ---: | --- | ---: | ---: | ---: | --- | --- | --- | --- | ---: |")
    fulls = sorted((r for r in runs if not r.get("parent")), key=lambda r: r["d_samples"])
    for full in fulls:
        f = flags[full["run_id"]]
        group = sorted(
            (r for r in runs if full["run_id"] in (r["run_id"], r.get("parent"))),
            key=lambda r: r["steps"],
        )
        losses = ", ".join(f"{budget(r) / 1000:g}k: {r['val_loss']:.1f}" for r in group)
        best = min(group, key=lambda r: (r["val_loss"], r["steps"]))
        print(
            f"| {full['run_id']} | {full['d_scenarios']} ({full['d_windows']}) | "
            f"{full['epochs']:.1f} | {losses} | {best['val_loss']:.2f} +- {best['val_loss_se']:.2f} | "
            f"{best['val_ade']:.2f} | {f['drop_step'] or '-'} | {yes(f['past_drop'])} | "
            f"{yes(f['sane'])} | {yes(f.get('early_stopped'))} | "
            f"{yes(convergence.eligible(f, 'L_D'))} | {excess(f, full)} |"
        )


def budget(r: dict) -> int:
    return r["steps"] * r["config"]["batch_size"]


def bridge_table(full_input: list[dict], family: list[dict]) -> None:
    by_id = {r["run_id"]: r for r in family}
    pairs = sorted(
        ((by_id[r["run_id"]], r) for r in full_input if r["run_id"] in by_id),
        key=lambda p: (budget(p[1]), p[1]["n_params_nonembed"]),
    )
    print(
        "| run | non-emb. N (32 px) | non-emb. N (16 px) | samples | loss 32 px (m²) +- SE "
        "| loss 16 px (m²) +- SE | 16 px / 32 px | ADE 8 s 32 px / 16 px (m) |"
    )
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | --- |")
    for small, full in pairs:
        print(
            f"| {full['run_id']} | {small['n_params_nonembed']:,.0f} | {full['n_params_nonembed']:,.0f} | "
            f"{budget(full):,} | {small['val_loss']:.2f} +- {small['val_loss_se']:.2f} | "
            f"{full['val_loss']:.2f} +- {full['val_loss_se']:.2f} | "
            f"{full['val_loss'] / small['val_loss']:.2f} | {small['val_ade']:.2f} / {full['val_ade']:.2f} |"
        )
    print()
    for b in sorted({budget(f) for _, f in pairs}):  # seed 0: one run per size
        at = [p for p in pairs if budget(p[1]) == b and p[1]["seed"] == 0]
        line = [f"{b:,} samples:"]
        for name, k in (("32 px", 0), ("16 px", 1)):
            runs = sorted((p[k] for p in at), key=lambda r: r["val_loss"])
            order = " < ".join(r["size"] for r in runs)
            slope, se = loglog_slope(runs)
            line.append(f"{name} {order}, slope {slope:+.3f} +- {se:.3f}")
        print(" ".join(line[:1]) + " " + "; ".join(line[1:]))


def loglog_slope(runs: list[dict]) -> tuple[float, float]:
    """d ln L / d ln N (non-embedding N) by weighted least squares, weights 1 / SE(ln L)^2 with
    SE(ln L) = SE(L) / L; returns (slope, its SE)."""
    x = np.log([r["n_params_nonembed"] for r in runs])
    y = np.log([r["val_loss"] for r in runs])
    w = np.array([(r["val_loss"] / r["val_loss_se"]) ** 2 for r in runs])
    design = np.stack([np.ones_like(x), x], axis=1)
    cov = np.linalg.inv(design.T @ (design * w[:, None]))
    coef = cov @ design.T @ (w * y)
    return float(coef[1]), float(np.sqrt(cov[1, 1]))


def excess(f: dict, full: dict) -> str:
    """The doubling test's excess loss over L(S) (not an L(D) flag: how far S is from its limit)."""
    e = f.get("excess_loss")
    return "-" if e is None else f"{e / full['val_loss']:.0%}"


if __name__ == "__main__":
    main(*sys.argv[1:])
