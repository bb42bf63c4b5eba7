"""The synthetic world's knobs, its lane and turn vocabulary, and the seed of each scenario."""

from __future__ import annotations

import dataclasses
import hashlib

from str2_jax.data.scenario import DT

INBOUND, CONNECTOR, OUTBOUND = 0, 1, 2  # lane kinds
STRAIGHT, LEFT, RIGHT = 0, 1, 2  # connector turns
NO_LIGHT = -1  # light state of an arm without a signal

# The version of the world's behaviour, part of a synthetic cache's identity: a change that alters
# the scenarios a seed gives bumps it.
#   1: lane changes blended over `lane_change_s` of time; headings from each polyline segment, plus
#      a lane change's lateral rate over the speed (so they jumped at vertices, at a change's start
#      and in a change at low speed); turns taken at the free speed.
#   2: lane changes blended over a distance (`lane_change_s` x the speed at the start, at least
#      `lane_change_min_m`), heading = the lane's heading (continuous along the polyline) + the
#      change's lateral slope; every driver slows for a bend to the speed that keeps
#      `curve_lateral_accel` (braking toward it at `curve_decel`).
WORLD_VERSION = 2


@dataclasses.dataclass(frozen=True)
class SyntheticConfig:
    """Knobs of the world. Distances in m, speeds in m/s, times in s."""

    duration_s: float = 20.0
    lane_width: float = 3.5
    arm_length: float = 200.0
    lanes_per_direction: tuple[int, int] = (1, 3)  # inclusive range
    # straight, curve, T, 4-way
    layout_weights: tuple[float, float, float, float] = (
        0.15,
        0.15,
        0.3,
        0.4,
    )
    curve_deflection_deg: tuple[float, float] = (25.0, 80.0)
    signalised_probability: float = 0.7
    speed_limits: tuple[float, ...] = (8.33, 11.11, 13.89, 16.67)  # 30, 40, 50, 60 km/h
    vehicle_density: tuple[float, float] = (0.4, 1.6)  # vehicles per 100 m of lane at the start
    arrival_rate: tuple[float, float] = (0.02, 0.12)  # vehicles per s per inbound lane
    cyclists: tuple[int, int] = (0, 3)
    pedestrians: tuple[int, int] = (0, 10)
    parked_cars: tuple[int, int] = (0, 6)
    cones: tuple[int, int] = (0, 8)
    carpark_probability: float = 0.3
    construction_probability: float = 0.2
    green_s: tuple[float, float] = (8.0, 16.0)
    yellow_s: float = 3.0
    all_red_s: float = 1.0
    lane_change_s: float = 3.0  # s at the speed the change starts with ...
    lane_change_min_m: float = 20.0  # ... but at least this many m of travel
    curve_lateral_accel: float = 3.0  # m/s^2 drivers keep in a bend
    curve_decel: float = 1.0  # m/s^2 at which they slow toward a bend's speed
    discretionary_lane_change: float = 0.15  # chance per 0.5 s check when a pass is worthwhile

    @property
    def num_steps(self) -> int:
        return round(self.duration_s / DT) + 1


def scenario_seed(base_seed: int, index: int) -> int:
    """The seed of scenario `index` of a dataset made with `base_seed` (stable across versions)."""
    h = hashlib.blake2b(f"str2_jax.synthetic:{base_seed}:{index}".encode(), digest_size=8)
    return int.from_bytes(h.digest(), "little")
