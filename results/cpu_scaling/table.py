"""The README's L(N) table from results_L_N.jsonl, with the flags as the fitter computes them.

    .venv/bin/python results/cpu_scaling/table.py [results_L_N.jsonl]

One row per finished run (a cooldown branch under its parent); the flag columns are those of the
full-budget runs (`convergence.sweep_flags`: the per-point flags recomputed, the paired spike test,
the doubling test with gamma from the S/4, S/2, S triplets, the crossing test).
"""

from __future__ import annotations

import sys
from pathlib import Path

from str2_jax.scaling import convergence
from str2_jax.scaling.results import read_results

HERE = Path(__file__).parent


def yes(v) -> str:
    return "" if v is None else ("yes" if v else "no")


def main(path: str = str(HERE / "results_L_N.jsonl")) -> None:
    runs = [r for r in read_results(Path(path)).values() if r["status"] == "ok"]
    flags = convergence.sweep_flags(runs)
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
            excess = f.get("excess_loss")
            cells = [
                str(f["drop_step"] or "-"),
                yes(f["past_drop"]),
                yes(f["sane"]),
                "-" if excess is None else f"{excess / r['val_loss']:.0%}",
                yes(convergence.eligible(f, "L_N")),
            ]
        print(
            f"| {r['run_id']}{branch} | {r['n_params_nonembed']:,.0f} | {r['steps'] * r['config']['batch_size']:,} | "
            f"{r['val_loss']:.2f} +- {r['val_loss_se']:.2f} | {r['val_trajectory_xy']:.2f} | "
            f"{r['val_ade']:.2f} | " + " | ".join(cells) + " |"
        )


if __name__ == "__main__":
    main(*sys.argv[1:])
