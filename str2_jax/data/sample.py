"""One training sample from a window (scenario, t0): ego-centred history, target and rasters.

Frame: the ego pose at t0 (x forward, y left, metres; yaw counter-clockwise, radians).
- `ego_past` [4, 7] float32: at t = -2, -1, -0.5, 0 s: [x, y, 0, yaw, speed, acceleration, yaw rate].
  Speed (m/s) is the recorded velocity's magnitude; acceleration (m/s^2) and yaw rate (rad/s, signed)
  are backward differences over 0.2 s (never looking past the frame, so nothing leaks from the
  future).
- `target` [80, 3] float32: x, y, yaw at t = 0.1 ... 8.0 s; `target_valid` [80] bool.
- `raster_high`, `raster_low` [58, 224, 28] uint8: the bit-packed distinct channels (see raster.py).
- `record`, `t0` int32: which window, to group open-loop scores per scenario.

Augmentation (training only, `SampleConfig.augment`): with probability `aug_probability` the ego's
pose at t0 is perturbed by (longitudinal, lateral, heading) offsets drawn uniformly from
+-(`aug_longitudinal_m`, `aug_lateral_m`, `aug_heading_rad`), in the ego frame. The offset is blended
into the recorded track with a weight that is 1 at t0 and falls linearly to 0 at t0 - `blend_past_s`
and at t0 + `blend_future_s`: the history drifts smoothly into the perturbed pose and the target
future recovers to the logged path, as the original STR does. The rasters are drawn around the
perturbed pose with the ego's boxes on the perturbed track.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from str2_jax.data.raster import PAST_STEPS, PreparedMap, RasterConfig, Rasterizer
from str2_jax.data.scenario import DT, FUTURE_STEPS, Scenario, wrap_angle


@dataclasses.dataclass(frozen=True)
class SampleConfig:
    raster: RasterConfig = RasterConfig()
    augment: bool = False
    aug_probability: float = 0.5
    aug_longitudinal_m: float = 0.5
    aug_lateral_m: float = 1.0
    aug_heading_rad: float = 0.1
    blend_past_s: float = 2.0
    blend_future_s: float = 3.0


def to_ego_frame(x, y, yaw, pose) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World (x, y, yaw) arrays to the frame of `pose` (x0, y0, yaw0): metres and radians."""
    x0, y0, yaw0 = pose
    c, s = np.cos(yaw0), np.sin(yaw0)
    dx, dy = x - x0, y - y0
    return c * dx + s * dy, -s * dx + c * dy, wrap_angle(yaw - yaw0)


def logged_future(scenario: Scenario, t0: int) -> tuple[np.ndarray, np.ndarray]:
    """The logged ego future [80, 3] (x, y, yaw at t0 + 0.1 ... 8.0 s, in the t0 ego frame) and its
    validity [80]: the `target` of an unaugmented sample, without drawing rasters."""
    a = scenario.agents
    e = a.ego
    fut = np.arange(t0 + 1, t0 + FUTURE_STEPS + 1)
    pose = (float(a.x[e, t0]), float(a.y[e, t0]), float(a.yaw[e, t0]))
    x, y, yaw = to_ego_frame(
        a.x[e, fut].astype(np.float64),
        a.y[e, fut].astype(np.float64),
        a.yaw[e, fut].astype(np.float64),
        pose,
    )
    return np.stack([x, y, yaw], -1).astype(np.float32), a.valid[e, fut].copy()


def perturbed_ego_track(
    scenario: Scenario, t0: int, offset: np.ndarray, config: SampleConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The ego track (x, y, yaw [T], world) with `offset` (longitudinal m, lateral m, heading rad at t0,
    in the t0 ego frame) blended in (see the module docstring)."""
    a = scenario.agents
    e = a.ego
    x, y, yaw = (a.x[e].astype(np.float64), a.y[e].astype(np.float64), a.yaw[e].astype(np.float64))
    steps = np.arange(scenario.num_steps) - t0
    past = np.clip(1.0 + steps * DT / config.blend_past_s, 0.0, 1.0)
    future = np.clip(1.0 - steps * DT / config.blend_future_s, 0.0, 1.0)
    w = np.where(steps <= 0, past, future)
    c, s = np.cos(yaw[t0]), np.sin(yaw[t0])
    dx = c * offset[0] - s * offset[1]
    dy = s * offset[0] + c * offset[1]
    return x + w * dx, y + w * dy, yaw + w * offset[2]


def make_sample(
    scenario: Scenario,
    t0: int,
    record: int = -1,
    config: SampleConfig = SampleConfig(),
    *,
    rng: np.random.Generator | None = None,
    prepared: PreparedMap | None = None,
    rasterizer: Rasterizer | None = None,
) -> dict[str, np.ndarray]:
    """The sample of window t0 (see the module docstring); `rng` drives augmentation."""
    a = scenario.agents
    e = a.ego
    if not (max(PAST_STEPS) <= t0 < scenario.num_steps - FUTURE_STEPS):
        raise ValueError(f"t0={t0} leaves no full window in {scenario.num_steps} steps")
    offset = np.zeros(3)
    if config.augment and rng is not None and rng.random() < config.aug_probability:
        limits = np.array([config.aug_longitudinal_m, config.aug_lateral_m, config.aug_heading_rad])
        offset = rng.uniform(-1.0, 1.0, 3) * limits
    if offset.any():
        ex, ey, eyaw = perturbed_ego_track(scenario, t0, offset, config)
    else:
        ex, ey, eyaw = (
            a.x[e].astype(np.float64),
            a.y[e].astype(np.float64),
            a.yaw[e].astype(np.float64),
        )
    pose = np.array([ex[t0], ey[t0], eyaw[t0]])
    px, py, pyaw = to_ego_frame(ex, ey, eyaw, pose)

    frames = t0 - np.asarray(PAST_STEPS)
    speed = np.hypot(a.vx[e], a.vy[e]).astype(np.float64)
    prev = np.maximum(frames - 2, 0)
    span = np.maximum(frames - prev, 1) * DT
    accel = (speed[frames] - speed[prev]) / span
    yaw_rate = wrap_angle(eyaw[frames] - eyaw[prev]) / span
    ego_past = np.stack(
        [
            px[frames],
            py[frames],
            np.zeros(len(frames)),
            pyaw[frames],
            speed[frames],
            accel,
            yaw_rate,
        ],
        -1,
    )
    fut = np.arange(t0 + 1, t0 + FUTURE_STEPS + 1)
    target = np.stack([px[fut], py[fut], pyaw[fut]], -1)
    rasterizer = rasterizer or Rasterizer(config.raster)
    packed = rasterizer(scenario, t0, prepared=prepared, ego_track=(ex, ey, eyaw))
    return {
        "raster_high": packed[0],
        "raster_low": packed[1],
        "ego_past": ego_past.astype(np.float32),
        "target": target.astype(np.float32),
        "target_valid": a.valid[e, fut].copy(),
        "record": np.int32(record),
        "t0": np.int32(t0),
    }
