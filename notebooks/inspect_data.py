# ---
# jupyter:
#   jupytext:
#     formats: ipynb,py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Inspecting samples
#
# One sample each from the synthetic world, an Argoverse 2 forecasting scenario and a nuScenes
# scene (ScenarioNet), as the pipeline makes them: both canvases with the channels in colour, the
# ego history (-2, -1, -0.5, 0 s) and the 8 s target future. The real logs are the test fixtures
# (non-commercial licences, see `tests/fixtures/real/`).

# %%
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
from IPython.display import Image, display

from str2_jax.data.cache import windows_of
from str2_jax.data.inspect import render
from str2_jax.data.sample import logged_future, make_sample
from str2_jax.data.sources import av2, scenarionet, synthetic

ROOT = Path.cwd().parent if Path.cwd().name == "notebooks" else Path.cwd()
REAL = ROOT / "tests" / "fixtures" / "real"
OUT = ROOT / "notebooks" / "out"
OUT.mkdir(exist_ok=True)

scenarios = {
    "synthetic": synthetic.generate(7),
    "argoverse2": av2.read(REAL / "argoverse2/forecasting/0a1e6f0a-1817-4a98-b02e-db8c9327d151"),
    "nuscenes": scenarionet.read(REAL / "nuscenes-mini-scenarionet/nuscenes_2/0.pkl"),
}

# %%
for name, sc in scenarios.items():
    t0 = min(40, sc.num_steps - 81)  # 4 s of history when the log has it
    sample = make_sample(sc, t0)
    moved = np.linalg.norm(sample["target"][-1, :2])
    path = OUT / f"{name}.png"
    render(
        sample,
        f"{name}: {sc.metadata.scenario_id}, t0 = {t0 * 0.1:.1f} s, 8 s ahead: {moved:.1f} m",
        str(path),
    )
    display(Image(filename=str(path)))

# %% [markdown]
# ## Ego futures
# The 8 s targets of every window of the synthetic scenario, in the t0 ego frame (x forward).

# %%
sc = scenarios["synthetic"]
t0s, _ = windows_of(sc)
fig, ax = plt.subplots(figsize=(4, 5))
for t0 in t0s:
    fut, valid = logged_future(sc, int(t0))
    ax.plot(-fut[valid, 1], fut[valid, 0], lw=1)
ax.set_xlabel("lateral (m, right positive)")
ax.set_ylabel("longitudinal (m)")
ax.set_aspect("equal")
ax.set_title(f"{len(t0s)} windows of {sc.metadata.scenario_id}")
plt.show()
