"""A GIF of one simulated scenario for a person to look at: lanes, road users, the ego's plan and
its executed path."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from str2_jax.data.scenario import MapType, Scenario
from str2_jax.sim import dynamics
from str2_jax.sim.scene import Scene


def _box(xy, yaw, length, width) -> np.ndarray:
    u = np.array([np.cos(yaw), np.sin(yaw)]) * length / 2
    n = np.array([-np.sin(yaw), np.cos(yaw)]) * width / 2
    return np.array([xy + u + n, xy - u + n, xy - u - n, xy + u - n, xy + u + n])


def write_video(scenario: Scenario, scene: Scene, samples, path: Path, every: int = 2) -> None:
    """Every `every`-th history sample as a frame of a GIF at `path`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.animation import FuncAnimation, PillowWriter

    m = scenario.map
    n = min(int(scene.horizon) - 1, samples.ego.x.shape[0])  # a shorter rollout: all its samples
    ego = samples.ego
    centre = np.stack(
        [
            ego.x + dynamics.REAR_AXLE_TO_CENTRE * np.cos(ego.heading),
            ego.y + dynamics.REAR_AXLE_TO_CENTRE * np.sin(ego.heading),
        ],
        -1,
    )[:n]
    fig, ax = plt.subplots(figsize=(6, 6), dpi=80)

    def frame(i):
        ax.clear()
        for e in m.of_type(MapType.LANE, MapType.LANE_CONNECTOR):
            p = m.element(int(e))
            ax.plot(p[:, 0], p[:, 1], color="0.8", lw=0.8)
        b = samples.agents
        for j in np.flatnonzero(b.valid[i]):
            q = _box(b.xy[i, j], b.yaw[i, j], b.length[i, j], b.width[i, j])
            ax.plot(q[:, 0], q[:, 1], color="tab:blue", lw=1)
        q = _box(centre[i], ego.heading[i], dynamics.EGO_LENGTH, dynamics.EGO_WIDTH)
        ax.plot(q[:, 0], q[:, 1], color="tab:red", lw=1.5)
        ax.plot(centre[: i + 1, 0], centre[: i + 1, 1], color="tab:red", lw=1, alpha=0.6)
        plan = samples.plan[i]
        ax.plot(plan[:, 0], plan[:, 1], color="tab:orange", lw=1, ls="--")
        log = scene.ego_xy[20 : 20 + n]
        ax.plot(log[:, 0], log[:, 1], color="k", lw=0.6, ls=":")
        ax.set_xlim(centre[i, 0] - 50, centre[i, 0] + 50)
        ax.set_ylim(centre[i, 1] - 50, centre[i, 1] + 50)
        ax.set_aspect("equal")
        ax.set_title(f"{scenario.metadata.scenario_id}  t = {i / 10:.1f} s", fontsize=8)

    anim = FuncAnimation(fig, frame, frames=range(0, n, every))
    anim.save(path, writer=PillowWriter(fps=10 // every))
    plt.close(fig)
