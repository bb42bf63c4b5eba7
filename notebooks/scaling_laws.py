# ---
# jupyter:
#   jupytext:
#     formats: ipynb,py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#       format_version: '1.3'
#       jupytext_version: 1.19.8
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Scaling laws of a sweep
#
# Loads a sweep's `results.jsonl` (`python -m str2_jax.scaling.sweep`), fits L(N) = (Nc/N)^alpha_N at the
# largest D of each N, L(D) = (Dc/D)^alpha_D at the largest N, and Kaplan's joint
# L(N, D) = [(Nc/N)^(alpha_N/alpha_D) + Dc/D]^alpha_D, with 95% bootstrap intervals over runs
# (str2_jax/scaling), and plots them like the paper's scaling figure. Set `STR2_RESULTS` to read
# another sweep.

# %%
import os
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from str2_jax.scaling import fit, laws

ROOT = Path.cwd().parent if Path.cwd().name == "notebooks" else Path.cwd()
RESULTS = Path(os.environ.get("STR2_RESULTS", ROOT / "results" / "cpu_small" / "results.jsonl"))
BOOTSTRAP = int(os.environ.get("STR2_BOOTSTRAP", "200"))
N_COUNT = "nonembed"  # Kaplan counts non-embedding parameters
runs = fit.load(RESULTS)
print(f"{RESULTS}: {len(runs)} finished runs")


# %%
def fitted(law_name, points):
    logN = np.log([r[f"n_params_{N_COUNT}"] for r in points])
    logD = np.log([r["d_samples"] for r in points])
    logL = np.log([r["val_loss"] for r in points])
    name = {"L_N": "L_N", "L_D": "L_D", "L_ND": "kaplan"}[law_name]
    lw = laws.law(name)
    return lw, fit.fit_with_intervals(lw, logN, logD, logL, BOOTSTRAP, keep_samples=True)


lwN, fN = fitted("L_N", fit.select(runs, "L_N", N_COUNT))
lwD, fD = fitted("L_D", fit.select(runs, "L_D", N_COUNT))
lwJ, fJ = fitted("L_ND", runs)

# %%
N = np.array([r[f"n_params_{N_COUNT}"] for r in runs], float)
D = np.array([r["d_samples"] for r in runs], float)
L = np.array([r["val_loss"] for r in runs], float)


def band(lw, f, logN, logD):
    preds = np.array([lw.log_pred(np.array(t), logN, logD) for t in f["theta_samples"]])
    return np.exp(np.percentile(preds, [2.5, 97.5], axis=0))


fig, (axD, axN) = plt.subplots(1, 2, figsize=(11, 4.2))
cmap = plt.get_cmap("viridis")
Ns, Ds = np.unique(N), np.unique(D)
gridD = np.geomspace(Ds.min() / 1.3, Ds.max() * 1.3, 100)
gridN = np.geomspace(Ns.min() / 1.3, Ns.max() * 1.3, 100)
theta = np.array(fJ["theta"])
for i, n in enumerate(Ns):
    c = cmap(i / max(len(Ns) - 1, 1))
    sel = N == n
    axD.loglog(D[sel], L[sel], "o", color=c, label=f"N={n:.2g}")
    axD.loglog(gridD, np.exp(lwJ.log_pred(theta, np.log(n), np.log(gridD))), "-", color=c, lw=1)
for i, d in enumerate(Ds):
    c = cmap(i / max(len(Ds) - 1, 1))
    sel = D == d
    axN.loglog(N[sel], L[sel], "o", color=c, label=f"D={d:.0f}")
    axN.loglog(gridN, np.exp(lwJ.log_pred(theta, np.log(gridN), np.log(d))), "-", color=c, lw=1)
# the single-variable fits and their 95% bands
lo, hi = band(lwD, fD, np.log(Ns.max()), np.log(gridD))
axD.fill_between(gridD, lo, hi, color="grey", alpha=0.25, label="L(D) 95% band")
lo, hi = band(lwN, fN, np.log(gridN), np.log(Ds.max()))
axN.fill_between(gridN, lo, hi, color="grey", alpha=0.25, label="L(N) 95% band")
axD.set_xlabel("D (training samples)")
axN.set_xlabel(f"N ({N_COUNT} parameters)")
for ax in (axD, axN):
    ax.set_ylabel("validation L2 loss (m²)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
fig.suptitle("lines: Kaplan's joint L(N, D) fit")
fig.tight_layout()
plt.show()

# %% [markdown]
# ## Fitted parameters beside Kaplan et al. (2020, language models)

# %%
KAPLAN = {"alpha_N": 0.076, "alpha_D": 0.095, "Nc": 8.8e13, "Dc": 5.4e13}


def ci(f, k):
    lo, hi = f.get(f"{k}_ci", [np.nan, np.nan])
    return f"{f[k]:.4g} [{lo:.4g}, {hi:.4g}]"


rows = [
    ("alpha_N", ci(fN, "alpha"), ci(fJ, "alpha_N"), KAPLAN["alpha_N"]),
    ("alpha_D", ci(fD, "alpha"), ci(fJ, "alpha_D"), KAPLAN["alpha_D"]),
    ("Nc", ci(fN, "Nc"), ci(fJ, "Nc"), KAPLAN["Nc"]),
    ("Dc", ci(fD, "Dc"), ci(fJ, "Dc"), KAPLAN["Dc"]),
]
print(f"{'':8} {'single-variable fit':32} {'joint fit':32} Kaplan")
for name, single, joint, k in rows:
    print(f"{name:8} {single:32} {joint:32} {k:.3g}")
print(
    f"residual RMS (log L): L(N) {fN['residual_rms']:.3f}, L(D) {fD['residual_rms']:.3f}, joint {fJ['residual_rms']:.3f}"
)

# %% [markdown]
# ## Convergence flags (`str2_jax/scaling/convergence.py`)
#
# A sweep written by `python -m str2_jax.scaling.sweep` carries per-point flags; the fit takes only
# the points whose flags all pass. `STR2_SWEEP_RESULTS` names a sweep with cooldown branches (default:
# the CPU sweep's L(N) results, when they exist).

# %%
from str2_jax.scaling import convergence  # noqa: E402

SWEEP = Path(
    os.environ.get("STR2_SWEEP_RESULTS", ROOT / "results" / "cpu_scaling" / "results_L_N.jsonl")
)
if SWEEP.exists():
    sweep_runs = fit.load(SWEEP)
    flags = convergence.sweep_flags(sweep_runs)
    names = ("past_drop", "sane", "doubling", "no_crossing")
    print(
        f"{'run':24} {'N':>9} {'drop step':>9} {'excess':>8} " + " ".join(f"{n:>11}" for n in names)
    )
    for r in sorted(
        (r for r in sweep_runs if r["run_id"] in flags), key=lambda r: r["n_params_nonembed"]
    ):
        f = flags[r["run_id"]]
        excess = "-" if f["excess_loss"] is None else f"{f['excess_loss']:.3g}"
        print(
            f"{r['run_id']:24} {r['n_params_nonembed']:9.3g} {f['drop_step']!s:>9} {excess:>8} "
            + " ".join(f"{f[n]!s:>11}" for n in names)
        )
    fig, ax = plt.subplots(figsize=(6, 4))
    for r in sorted(sweep_runs, key=lambda r: r["n_params_nonembed"]):
        if r["run_id"] in flags:
            c = np.array(r["train_curve"])
            style = "-" if convergence.eligible(flags[r["run_id"]], "L_N") else ":"
            ax.semilogy(
                c[:, 0], convergence.smooth(c[:, 1]), style, label=f"N={r['n_params_nonembed']:.2g}"
            )
    ax.set_xlabel("step")
    ax.set_ylabel("training loss, smoothed (m²)")
    ax.set_title("dotted: a point that fails a flag")
    ax.legend(fontsize=7)
    plt.show()
else:
    print(f"{SWEEP}: not written yet (bash results/cpu_scaling/run.sh)")

# %% [markdown]
# ## IsoFLOP profiles and the compute-optimal frontier (`--law isoflop`)
#
# Runs grouped by compute budget; per budget the parabola in ln N and its vertex N*; the frontier
# N* = k C^a. `STR2_ISOFLOP_RESULTS` names the results (default: the one-GPU sweep's, when committed).

# %%
ISO = Path(os.environ.get("STR2_ISOFLOP_RESULTS", ROOT / "results" / "gpu15" / "results.jsonl"))
if ISO.exists():
    import argparse

    iso = fit.run_isoflop(argparse.Namespace(results=str(ISO), n_count=N_COUNT))
    iso_runs = {r["run_id"]: r for r in fit.load(ISO)}
    fig, (axp, axf) = plt.subplots(1, 2, figsize=(11, 4))
    for prof in iso["profiles"]:
        rs = [iso_runs[i] for i in prof["runs"]]
        n = np.array([r[f"n_params_{N_COUNT}"] for r in rs])
        loss = np.array([r["val_loss"] for r in rs])
        line = axp.semilogx(n, loss, "o", label=f"C={prof['compute_flops']:.1e}")[0]
        if prof.get("convex"):
            a, b, c = np.polyfit(np.log(n), loss, 2)
            grid = np.geomspace(n.min(), n.max(), 50)
            axp.semilogx(
                grid, a * np.log(grid) ** 2 + b * np.log(grid) + c, "-", color=line.get_color()
            )
            axp.semilogx([prof["n_star"]], [prof["loss_star"]], "k*")
    axp.set_xlabel(f"N ({N_COUNT})")
    axp.set_ylabel("validation loss")
    axp.legend(fontsize=7)
    used = [p for p in iso["profiles"] if p.get("interior")]
    if "n_star_exponent" in iso["frontier"]:
        cs = np.array([p["compute_flops"] for p in used])
        axf.loglog(cs, [p["n_star"] for p in used], "o", label="N* per budget")
        fr = iso["frontier"]
        axf.loglog(
            cs,
            fr["n_star_k"] * cs ** fr["n_star_exponent"],
            "-",
            label=f"N* ~ C^{fr['n_star_exponent']:.3f}",
        )
        print(f"frontier: N* ~ C^{fr['n_star_exponent']:.3f}, D* ~ C^{fr['d_star_exponent']:.3f}")
    else:
        print(f"frontier: {iso['frontier']['note']}")
    if "chinchilla" in iso:
        ch = iso["chinchilla"]
        print(
            f"Chinchilla's joint law: N_opt ~ C^{ch['n_opt_exponent']:.3f}, D_opt ~ C^{ch['d_opt_exponent']:.3f}"
        )
    axf.set_xlabel("compute C (FLOPs)")
    axf.set_ylabel("N*")
    axf.legend(fontsize=7)
    fig.tight_layout()
    plt.show()
else:
    print(f"{ISO}: not written yet (python -m str2_jax.scaling.gpu_sweep on a GPU)")
