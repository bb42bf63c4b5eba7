"""The simulated history as the model's input: a `Scenario` view of what the simulator has observed,
for `make_sample` and the rasterizer (the learned planner's host side).

`History` holds one scenario's road users on the host, [A, T] as in `Agents`: the log at first,
then, step by step, the simulated ego and the road users the planner observed (log replay, or the
IDM agents with the open-loop objects) overwrite the log at the steps the simulation has reached.
`view(t)` is a short Scenario of the 2.2 s up to step t (the 2 s of frames and the 0.2 s the oldest
frame's differences reach back) and an empty 8 s future: `make_sample` on it at `view_t0(t)` gives
the training sample's `ego_past` and rasters, as if the simulated history had been logged. The map, route and traffic lights are the log's.

Frames: world, box centres, as in `Scenario`. The simulated ego keeps the log's box at START (what
the model was trained on; nuPlan's logs hold the Pacifica the simulator drives, other sources other
cars), its velocity along its heading at the rear-axle speed. Numpy only (the JAX loop and the numpy
reference both record into it).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from str2_jax.data.raster import PAST_STEPS, PreparedMap, Rasterizer
from str2_jax.data.sample import SampleConfig, make_sample
from str2_jax.data.scenario import DT, FUTURE_STEPS, Scenario, TrafficLights
from str2_jax.sim.scene import START

PAST = max(PAST_STEPS)  # the frames' history (2 s)
DIFFERENCE = 2  # steps before the oldest frame that its acceleration and yaw rate difference from
FIELDS = ("x", "y", "yaw", "vx", "vy", "length", "width", "valid")


class History:
    """One scenario's road users [A, T'] (T' = max(T, steps)), the log overwritten by the simulation."""

    def __init__(self, scenario: Scenario, steps: int, prepared: PreparedMap | None = None):
        a = scenario.agents
        self.scenario, self.prepared = scenario, prepared
        T = max(scenario.num_steps, steps)
        pad = ((0, 0), (0, T - scenario.num_steps))
        self.arrays = {k: np.pad(getattr(a, k), pad) for k in FIELDS}
        #: the Scene's agent slots -> Agents rows (the ego is not a slot; scene.scene_arrays)
        self.slots = np.array([k for k in range(a.num) if k != a.ego], np.int64)
        states = scenario.traffic_lights.states
        self.lights = np.concatenate(
            [states, np.repeat(states[-1:], T - len(states), 0)]
        )  # a finished log keeps its last light states

    def record(self, t: int, ego_centre, ego_speed: float, agents, ego_size=None) -> None:
        """Overwrites step t with the simulated ego (its box centre x, y, heading; its speed along
        the heading, m/s) and the observed road users (a `Boxes` of numpy arrays [A_bucket] in the
        Scene's slot order: xy, yaw, velocity, length, width, valid). `ego_size`: (length, width) m,
        the log's box at START if not given."""
        a, e = self.arrays, self.scenario.agents.ego
        if ego_size is None:
            log = self.scenario.agents
            ego_size = (log.length[e, START], log.width[e, START])
        x, y, h = (float(v) for v in ego_centre)
        v = float(ego_speed)
        ego_row = (x, y, h, v * np.cos(h), v * np.sin(h), ego_size[0], ego_size[1], True)
        for k, value in zip(FIELDS, ego_row, strict=True):
            a[k][e, t] = value
        n = len(self.slots)
        valid = np.asarray(agents.valid, bool)[:n]
        xy, vel = np.asarray(agents.xy)[:n], np.asarray(agents.velocity)[:n]
        rows = {
            "x": xy[:, 0],
            "y": xy[:, 1],
            "yaw": np.asarray(agents.yaw)[:n],
            "vx": vel[:, 0],
            "vy": vel[:, 1],
            "length": np.asarray(agents.length)[:n],
            "width": np.asarray(agents.width)[:n],
        }
        for k, value in rows.items():
            a[k][self.slots, t] = np.where(valid, value, 0.0)
        a["valid"][self.slots, t] = valid

    def view(self, t: int) -> Scenario:
        """The Scenario of steps t - 2.2 s (or 0) ... t and FUTURE_STEPS empty ones after; its window
        `view_t0(t)` is step t."""
        if t < PAST:
            raise ValueError(f"step {t} has less than {PAST} steps of history")
        lo = max(t - PAST - DIFFERENCE, 0)
        n = t + 1 - lo + FUTURE_STEPS
        window = lambda x: np.pad(x[:, lo : t + 1], ((0, 0), (0, FUTURE_STEPS)))  # noqa: E731
        s = self.scenario
        agents = dataclasses.replace(
            s.agents,
            **{k: window(v).astype(getattr(s.agents, k).dtype) for k, v in self.arrays.items()},
        )
        lights = self.lights[lo : t + 1]
        lights = np.concatenate([lights, np.repeat(lights[-1:], FUTURE_STEPS, 0)])
        return dataclasses.replace(
            s,
            timestamps=(np.arange(n) * DT).astype(s.timestamps.dtype),
            agents=agents,
            traffic_lights=TrafficLights(lanes=s.traffic_lights.lanes, states=lights),
        )

    def sample(
        self, t: int, config: SampleConfig = SampleConfig(), rasterizer: Rasterizer | None = None
    ) -> dict[str, np.ndarray]:
        """The model's sample at step t (no target: the future is empty)."""
        return make_sample(
            self.view(t), view_t0(t), config=config, prepared=self.prepared, rasterizer=rasterizer
        )


def view_t0(t: int) -> int:
    """The window of step t in `History.view(t)`."""
    return t - max(t - PAST - DIFFERENCE, 0)
