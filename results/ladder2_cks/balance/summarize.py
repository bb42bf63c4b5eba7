"""The balance comparison of results/ladder2_cks/README.md from the three runs' metrics.jsonl:

    python results/ladder2_cks/balance/summarize.py > results/ladder2_cks/balance/summary.txt

Per run: the max load / uniform and the load entropy of each layer (mean of the last 200 steps),
the training trajectory L2 (m^2, same steps), and the periodic evaluations (the first 256
validation windows: teacher-forced losses, generate's ADE / OLS, constant velocity's)."""

import json
from pathlib import Path

import numpy as np

HERE = Path(__file__).parent
RUNS = {
    "coef 0.001 (the original's)": HERE / "coef0.001",
    "coef 0.01": HERE / "coef0.01",
    "loss-free bias (rate 0.01) + coef 0.001": HERE.parent,
}
KEYS = ("val/loss/trajectory_xy", "val/loss/key_points", "val/ade_8s", "val/ade_3s", "val/ols")
for name, d in RUNS.items():
    recs = [json.loads(line) for line in (d / "metrics.jsonl").read_text().splitlines()]
    train = [r for r in recs if r["kind"] == "train"]
    last = [r for r in train if r["step"] > train[-1]["step"] - 200]
    layers = sorted({int(k.split("/")[1]) for k in train[-1] if k.startswith("load_entropy/")})
    mu = [np.mean([r[f"load_max_over_uniform/{layer}"] for r in last]) for layer in layers]
    ent = [np.mean([r[f"load_entropy/{layer}"] for r in last]) for layer in layers]
    print(
        f"{name}: step {train[-1]['step']}, max load / uniform {np.round(mu, 2).tolist()}, "
        f"load entropy {np.round(ent, 2).tolist()} (uniform {np.log(8):.2f}), "
        f"train trajectory_xy {np.mean([r['trajectory_xy'] for r in last]):.2f}"
    )
    for e in (r for r in recs if r["kind"] == "eval"):
        vals = ", ".join(f"{k.removeprefix('val/')} {e[k]:.3f}" for k in KEYS)
        print(
            f"   step {e['step']}: {vals}; CV ADE8 {e['val/cv_ade_8s']:.3f}, OLS {e['val/cv_ols']:.3f}"
        )
