"""What the synthetic world asks of a planner: `python -m str2_jax.data.sources.synthetic`."""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Sequence

import numpy as np

from str2_jax.data.scenario import DT, AgentType, Scenario, wrap_angle
from str2_jax.data.sources.synthetic.config import CONNECTOR, SyntheticConfig, scenario_seed


def kinematics(scenario: Scenario, min_speed: float = 1.0) -> dict[str, np.ndarray]:
    """How each vehicle and cyclist of a scenario moves, as a car can: per track [V], over its
    valid steps, the largest |yaw rate| (rad/s), lateral acceleration |yaw rate| x speed (m/s^2)
    and slip, the angle between the heading and the direction of motion while faster than
    `min_speed` m/s (rad; 0 for a car that rolls along its heading)."""
    a = scenario.agents
    tracks = np.flatnonzero(np.isin(a.types, [AgentType.VEHICLE, AgentType.BICYCLE]))
    out = {"yaw_rate": [], "lateral_accel": [], "slip": []}
    for n in tracks:
        both = a.valid[n, 1:] & a.valid[n, :-1]
        x, y, yaw = (np.asarray(f[n], np.float64) for f in (a.x, a.y, a.yaw))
        dx, dy = np.diff(x), np.diff(y)
        speed = np.hypot(dx, dy) / DT
        yaw_rate = np.abs(wrap_angle(np.diff(yaw))) / DT
        slip = np.abs(wrap_angle(np.arctan2(dy, dx) - yaw[:-1]))
        moving = both & (speed > min_speed)
        out["yaw_rate"].append(yaw_rate[both].max(initial=0.0))
        out["lateral_accel"].append((yaw_rate * speed)[both].max(initial=0.0))
        out["slip"].append(slip[moving].max(initial=0.0))
    return {k: np.asarray(v) for k, v in out.items()}


def behaviour_report(
    num: int = 200, base_seed: int = 1_000_000, config: SyntheticConfig = SyntheticConfig()
) -> dict:
    """What the world asks of a planner, over the 10 s windows (1 s stride) of `num` scenarios.

    Returns the ego's 8 s ADE (m) of constant-velocity extrapolation and of the recorded future
    (log replay, 0 by definition), the share of windows whose 8 s future brakes (speed drops by
    more than 2 m/s), turns (heading changes by more than 30 degrees) or changes lane, and the
    99th percentile and maximum over every vehicle and cyclist track of `kinematics`.
    """
    cv, brake, turn, change, still = [], [], [], [], []
    kin = defaultdict(list)  # kinematics' keys -> per-scenario arrays
    for start in range(0, num, 32):
        seeds = [scenario_seed(base_seed, k) for k in range(start, min(num, start + 32))]
        from str2_jax.data.sources.synthetic import simulate_batch

        scenarios, ego_lanes, layouts = simulate_batch(seeds, config)
        for sc, lanes, lay in zip(scenarios, ego_lanes, layouts, strict=True):
            for k, v in kinematics(sc).items():
                kin[k].append(v)
            a, e = sc.agents, sc.agents.ego
            xy = np.stack([a.x[e], a.y[e]], -1).astype(np.float64)
            v = np.stack([a.vx[e], a.vy[e]], -1).astype(np.float64)
            speed = np.hypot(v[:, 0], v[:, 1])
            kinds = np.asarray(lay.kind)[lanes]
            for t0 in range(20, sc.num_steps - 80, 10):
                fut = xy[t0 + 1 : t0 + 81]
                if np.abs(xy[t0 - 20 : t0 + 81] - xy[t0 - 20]).max() < 0.5:
                    still.append(1.0)
                    continue
                still.append(0.0)
                pred = xy[t0] + v[t0] * (np.arange(1, 81) * DT)[:, None]
                cv.append(np.linalg.norm(pred - fut, axis=-1).mean())
                brake.append(speed[t0 : t0 + 81].min() < speed[t0] - 2.0)
                turn.append(abs(wrap_angle(a.yaw[e, t0 + 80] - a.yaw[e, t0])) > np.deg2rad(30))
                seg, kind = lanes[t0 : t0 + 81], kinds[t0 : t0 + 81]
                switched = (seg[1:] != seg[:-1]) & (kind[1:] == kind[:-1]) & (kind[1:] != CONNECTOR)
                change.append(bool(switched.any()))
    return {
        "scenarios": num,
        "windows": len(cv),
        "static_windows_dropped": int(np.sum(still)),
        "ade8_constant_velocity_m": float(np.mean(cv)),
        "ade8_constant_velocity_median_m": float(np.median(cv)),
        "ade8_log_replay_m": 0.0,
        "share_brake": float(np.mean(brake)),
        "share_turn": float(np.mean(turn)),
        "share_lane_change": float(np.mean(change)),
        **{
            f"{k}_{stat}": float(f(np.concatenate(v)))
            for k, v in kin.items()
            for stat, f in (("p99", lambda x: np.quantile(x, 0.99)), ("max", np.max))
        },
    }


def main(argv: Sequence[str] | None = None) -> None:
    import argparse
    import json

    parser = argparse.ArgumentParser(
        description="Report what the synthetic world asks of a planner."
    )
    parser.add_argument("--num-scenarios", type=int, default=200)
    parser.add_argument("--seed", type=int, default=1_000_000)
    args = parser.parse_args(argv)
    print(json.dumps(behaviour_report(args.num_scenarios, args.seed), indent=2))
