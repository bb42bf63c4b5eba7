"""The README's L(N) and L(D) tables from the sweep's lines, with the flags as the fitter computes
them.

    .venv/bin/python results/cpu_scaling/table.py [results_L_N.jsonl]
    .venv/bin/python results/cpu_scaling/table.py results_L_D.jsonl L_D

L(N): one row per finished run (a cooldown branch under its parent); the flag columns are those of
the full-budget runs (`convergence.sweep_flags`: the per-point flags recomputed, the paired spike
test, the doubling test with gamma from the S/4, S/2, S triplets, the crossing test). L(D): one
row per data size, its annealed losses at the budgets of its branches and its own, and the loss
Kaplan's early stopping takes (`convergence.annealed_early_stop`, the one the fit uses).
"""

from __future__ import annotations

import sys
from pathlib import Path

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
            f"| {r['run_id']}{branch} | {r['n_params_nonembed']:,.0f} | {r['steps'] * r['config']['batch_size']:,} | "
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
        budget = lambda r: r["steps"] * r["config"]["batch_size"]  # noqa: E731
        losses = ", ".join(f"{budget(r) / 1000:g}k: {r['val_loss']:.1f}" for r in group)
        best = min(group, key=lambda r: (r["val_loss"], r["steps"]))
        print(
            f"| {full['run_id']} | {full['d_scenarios']} ({full['d_windows']}) | "
            f"{full['epochs']:.1f} | {losses} | {best['val_loss']:.2f} +- {best['val_loss_se']:.2f} | "
            f"{best['val_ade']:.2f} | {f['drop_step'] or '-'} | {yes(f['past_drop'])} | "
            f"{yes(f['sane'])} | {yes(f.get('early_stopped'))} | "
            f"{yes(convergence.eligible(f, 'L_D'))} | {excess(f, full)} |"
        )


def excess(f: dict, full: dict) -> str:
    """The doubling test's excess loss over L(S) (not an L(D) flag: how far S is from its limit)."""
    e = f.get("excess_loss")
    return "-" if e is None else f"{e / full['val_loss']:.0%}"


if __name__ == "__main__":
    main(*sys.argv[1:])
