"""Where the error of the generated trajectory comes from, measured on the first 256 validation
windows of the committed checkpoint (the run's periodic-evaluation windows):

    .venv/bin/python results/ladder2_cks/key_points.py

The trajectory head reads the 80 state tokens after the 5 key-point tokens, so the only
difference between `generate` and the teacher-forced pass is which key points are fed. This
feeds (a) the model's own key points (what `generate` does; equal to it, tested), (b) the logged
ones (teacher forcing), and (c) the model's own with one of them replaced by the logged one, and
reports the trajectory's 8 s ADE and the key points' own errors.
"""

import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from str2_jax import checkpoint, parallel  # noqa: E402
from str2_jax import config as cfg  # noqa: E402
from str2_jax.data import pipeline  # noqa: E402
from str2_jax.data.pipeline import MODEL_KEYS  # noqa: E402
from str2_jax.model import str2  # noqa: E402

HERE = Path(__file__).parent
saved = json.loads((HERE / "config.json").read_text())
model = str2.ModelConfig(**saved["model"])
mesh = parallel.make_mesh(parallel.MeshConfig(), jax.devices()[:1])
mngr = checkpoint.manager(HERE / "checkpoints", read_only=True)
params, _ = checkpoint.restore_params(mngr, 2000, str2.abstract_params(model, mesh))
c = cfg.base("ladder-2")
c.data.synthetic_scenarios = 1000
cfg.ensure_data(c)
it = iter(pipeline.make_dataset(cfg.pipeline_config(c, "val", 8), 0, 1))
steps = jnp.array(str2.KEY_POINT_STEPS)
apply = jax.jit(lambda p, b, kp: str2.apply(model, p, b, key_points=kp)["trajectory"])
gen = jax.jit(lambda p, b: str2.generate(model, p, b))


def ade(pred, target, valid):
    d = np.linalg.norm(np.asarray(pred)[..., :2] - target[..., :2], axis=-1)
    return (d * valid).sum(-1) / np.maximum(valid.sum(-1), 1)


rows = {"own": [], "logged": [], **{f"logged {s}": [] for s in str2.KEY_POINT_STEPS}}
kp_err = []
for _ in range(32):
    batch = {k: v for k, v in next(it).items() if k in MODEL_KEYS}
    target, valid = batch["target"], batch["target_valid"]
    out = gen(params, batch)
    own = np.asarray(out["key_points"])
    logged = np.asarray(target)[:, np.asarray(steps), :2]
    kp_err.append(np.linalg.norm(own - logged, axis=-1))
    rows["own"].append(ade(out["trajectory"], target, valid))
    rows["logged"].append(ade(apply(params, batch, logged), target, valid))
    for i, s in enumerate(str2.KEY_POINT_STEPS):
        mixed = own.copy()
        mixed[:, i] = logged[:, i]
        rows[f"logged {s}"].append(ade(apply(params, batch, mixed), target, valid))
it.close()
err = np.concatenate(kp_err)
print("key point (future step): mean L2 error of the generated one, m")
for i, s in enumerate(str2.KEY_POINT_STEPS):
    print(f"  step {s:>2} ({(s + 1) / 10:.1f} s): {err[:, i].mean():.2f}")
print("trajectory 8 s ADE (m) with the key points fed as")
for name, v in rows.items():
    label = name if not name.startswith("logged ") else f"own, step {name.split()[1]} logged"
    print(f"  {label:<24} {np.concatenate(v).mean():.3f}")
