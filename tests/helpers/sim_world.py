"""Crafted worlds and histories for the closed-loop tests: a straight road along +x and histories
(`history`) written sample by sample, so that each metric meets a case one can score by hand."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from str2_jax.data.scenario import (
    DT,
    Agents,
    AgentType,
    MapType,
    Metadata,
    Route,
    Scenario,
    TrafficLights,
    build_map,
)
from str2_jax.sim import dynamics
from str2_jax.sim.world import PLAN_STEPS, Boxes, Sample

HALF = 1.75  # m, half a lane


def road(
    ego_speed: float = 10.0,
    others: list[dict] | None = None,
    steps: int = 201,
    speed_limit: float = 10.0,
    lights: np.ndarray | None = None,
    length: float = 500.0,
    stop_line: bool = False,
) -> Scenario:
    """One lane along +x from x = -100 (y in [-1.75, 1.75], limit `speed_limit`), then a lane
    connector (x length-100 .. length, light states `lights` [T] if given), the drivable area exactly
    the lane's; the ego drives it at `ego_speed` from x = 0. `stop_line`: a stop line across the lane
    0.5 .. 1 m before the connector. `others`: dicts of x [T] or float, y, yaw, vx, length, width,
    type, valid [T]."""
    T = steps
    t = np.arange(T) * DT
    x0, x1 = -100.0, length - 200.0
    elements = [
        (MapType.LANE, "lane", np.array([[x0, 0.0], [x1, 0.0]])),
        (MapType.BOUNDARIES, "left", np.array([[x0, HALF], [x1, HALF]])),
        (MapType.BOUNDARIES, "right", np.array([[x0, -HALF], [x1, -HALF]])),
        (MapType.ROADBLOCK, "block", np.array([[x0, -HALF], [x1, -HALF], [x1, HALF], [x0, HALF]])),
        (MapType.LANE_CONNECTOR, "conn", np.array([[x1, 0.0], [x1 + 100.0, 0.0]])),
        (MapType.BOUNDARIES, "cleft", np.array([[x1, HALF], [x1 + 100.0, HALF]])),
        (MapType.BOUNDARIES, "cright", np.array([[x1, -HALF], [x1 + 100.0, -HALF]])),
        (MapType.ROADBLOCK_CONNECTOR, "cblock",
         np.array([[x1, -HALF], [x1 + 100, -HALF], [x1 + 100, HALF], [x1, HALF]])),
        (MapType.DRIVABLE_AREA, "road",
         np.array([[x0, -HALF], [x1 + 100, -HALF], [x1 + 100, HALF], [x0, HALF]])),
    ]  # fmt: skip
    if stop_line:
        quad = np.array([[x1 - 1.0, -HALF], [x1 - 0.5, -HALF], [x1 - 0.5, HALF], [x1 - 1.0, HALF]])
        elements.append((MapType.STOP_LINE, "stop", quad))
    m = build_map(
        elements,
        speed_limit={0: speed_limit, 4: speed_limit},
        left_boundary={0: 1, 4: 5},
        right_boundary={0: 2, 4: 6},
        parent={0: 3, 4: 7},
        successors={0: [4]},
    )
    rows = [dict(x=ego_speed * t, y=0.0, yaw=0.0, vx=ego_speed, length=dynamics.EGO_LENGTH,
                 width=dynamics.EGO_WIDTH, type=AgentType.VEHICLE)]  # fmt: skip
    rows += others or []
    A = len(rows)

    def col(key, default=0.0):
        return np.stack(
            [np.broadcast_to(np.asarray(r.get(key, default), np.float32), (T,)) for r in rows]
        ).astype(np.float32)

    valid = np.stack([np.broadcast_to(np.asarray(r.get("valid", True)), (T,)) for r in rows])
    x, y, vx = col("x"), col("y"), col("vx")
    agents = Agents(
        x=np.where(valid, x, 0).astype(np.float32), y=np.where(valid, y, 0).astype(np.float32),
        yaw=np.where(valid, col("yaw"), 0).astype(np.float32),
        vx=np.where(valid, vx, 0).astype(np.float32), vy=np.zeros((A, T), np.float32),
        length=np.where(valid, col("length", 4.5), 0).astype(np.float32),
        width=np.where(valid, col("width", 2.0), 0).astype(np.float32), valid=valid.copy(),
        types=np.array([r["type"] for r in rows], np.int8), ids=np.array([f"a{i}" for i in range(A)]),
        ego=0,
    )  # fmt: skip
    tl = TrafficLights(lanes=np.zeros(0, np.int32), states=np.zeros((T, 0), np.int8))
    if lights is not None:
        tl = TrafficLights(
            lanes=np.array([4], np.int32), states=np.asarray(lights, np.int8)[:, None]
        )
    return Scenario(
        timestamps=(t).astype(np.float32),
        agents=agents,
        map=m,
        route=Route(lanes=np.array([0, 4], np.int32), roadblocks=np.array([3, 7], np.int32)),
        traffic_lights=tl,
        metadata=Metadata("test", "road", "road", "", "<test road>", (0.0, 0.0)),
    ).validate()


def history(
    x,
    y=0.0,
    yaw=0.0,
    speed=10.0,
    acceleration=0.0,
    yaw_rate=0.0,
    yaw_acceleration=0.0,
    agents: list[dict] | None = None,
    num_agents: int = 64,
) -> Sample:
    """A history of S samples (S = len(x)) of the ego centre (x, y, yaw; speed etc. per sample or
    constant) and boxes (dicts of x, y, yaw, vx, vy, length, width, valid, static per sample or
    constant) padded to `num_agents` slots."""
    x = np.asarray(x, np.float64)
    S = len(x)
    full = lambda v: np.broadcast_to(np.asarray(v, np.float64), (S,)).copy()  # noqa: E731
    y, yaw = full(y), full(yaw)
    d = dynamics.REAR_AXLE_TO_CENTRE
    ego = dynamics.EgoState(
        x=x - d * np.cos(yaw), y=y - d * np.sin(yaw), heading=yaw, velocity=full(speed),
        acceleration=full(acceleration), steering_angle=full(0.0), steering_rate=full(0.0),
        yaw_rate=full(yaw_rate), yaw_acceleration=full(yaw_acceleration),
    )  # fmt: skip
    A = num_agents
    boxes = {k: np.zeros((S, A)) for k in ("x", "y", "yaw", "vx", "vy", "length", "width")}
    valid, static = np.zeros((S, A), bool), np.zeros((S, A), bool)
    for j, r in enumerate(agents or []):
        for k in boxes:
            boxes[k][:, j] = full(r.get(k, {"length": 4.5, "width": 2.0}.get(k, 0.0)))
        valid[:, j] = np.broadcast_to(np.asarray(r.get("valid", True)), (S,))
        static[:, j] = r.get("static", False)
    agents_out = Boxes(
        xy=np.stack([boxes["x"], boxes["y"]], -1), yaw=boxes["yaw"],
        velocity=np.stack([boxes["vx"], boxes["vy"]], -1), length=boxes["length"],
        width=boxes["width"], valid=valid, static=static,
    )  # fmt: skip
    plan = np.zeros((S, PLAN_STEPS + 1, 3))
    return Sample(ego=ego, agents=agents_out, plan=plan)


def truncate(scenario: Scenario, steps: int) -> Scenario:
    """The scenario's first `steps` log steps."""
    import dataclasses

    a, tl = scenario.agents, scenario.traffic_lights
    fields = ("x", "y", "yaw", "vx", "vy", "length", "width", "valid")
    return dataclasses.replace(
        scenario,
        timestamps=scenario.timestamps[:steps],
        agents=dataclasses.replace(a, **{f: getattr(a, f)[:, :steps] for f in fields}),
        traffic_lights=dataclasses.replace(tl, states=tl.states[:steps]),
    )


def synthetic_cache(directory, scenarios: int):
    """A one-shard synthetic cache of `scenarios` scenarios (seed 0) built by the cache CLI."""
    import subprocess
    import sys

    subprocess.run(
        [sys.executable, "-m", "str2_jax.data.cache", "--source", "synthetic",
         "--num-scenarios", str(scenarios), "--seed", "0", "--output", str(directory),
         "--no-progress", "--shards", "1"],
        check=True, capture_output=True,
    )  # fmt: skip
    return directory


def to_device(tree):
    import jax

    return jax.tree.map(jnp.asarray, tree)


def fork(straight_light: int, left_light: int, steps: int = 201) -> Scenario:
    """A lane along +x to x = 100 forking into a straight lane connector (to x = 150) and a left
    turn of 20 m radius (to (120, 20)), their lights fixed; the ego at 2 m/s from x = 0 and one
    vehicle at 6 m/s from x = 62 at START (its route grows into the fork within its first second)."""
    T = steps
    t = np.arange(T) * DT
    theta = np.linspace(0.0, np.pi / 2, 32)
    left = np.stack([100 + 20 * np.sin(theta), 20 - 20 * np.cos(theta)], -1)
    elements = [
        (MapType.LANE, "lane", np.array([[-100.0, 0.0], [100.0, 0.0]])),
        (MapType.LANE_CONNECTOR, "straight", np.array([[100.0, 0.0], [150.0, 0.0]])),
        (MapType.LANE_CONNECTOR, "left", left),
        (MapType.ROADBLOCK, "block", np.array([[-100, -2], [100, -2], [100, 2], [-100, 2.0]])),
        (MapType.ROADBLOCK_CONNECTOR, "cs", np.array([[100, -2], [150, -2], [150, 2], [100, 2.0]])),
        (
            MapType.ROADBLOCK_CONNECTOR,
            "cl",
            np.array([[100, -2], [125, -2], [125, 22], [100, 22.0]]),
        ),
        (MapType.DRIVABLE_AREA, "road", np.array([[-100, -2], [150, -2], [150, 25], [-100, 25.0]])),
    ]
    m = build_map(
        elements,
        speed_limit={0: 10.0, 1: 10.0, 2: 10.0},
        parent={0: 3, 1: 4, 2: 5},
        successors={0: [1, 2]},
    )
    rows = [
        (2.0 * t, dynamics.EGO_LENGTH, dynamics.EGO_WIDTH, 2.0),
        (50.0 + 6.0 * t, 4.5, 2.0, 6.0),
    ]
    A = len(rows)
    f32 = lambda v: np.stack([np.broadcast_to(np.float32(x), (T,)) for x in v])  # noqa: E731
    agents = Agents(
        x=f32([r[0] for r in rows]), y=np.zeros((A, T), np.float32), yaw=np.zeros((A, T), np.float32),
        vx=f32([r[3] for r in rows]), vy=np.zeros((A, T), np.float32),
        length=f32([r[1] for r in rows]), width=f32([r[2] for r in rows]),
        valid=np.ones((A, T), bool), types=np.array([AgentType.VEHICLE] * A, np.int8),
        ids=np.array([f"a{i}" for i in range(A)]), ego=0,
    )  # fmt: skip
    states = np.tile(np.array([straight_light, left_light], np.int8), (T, 1))
    return Scenario(
        timestamps=t.astype(np.float32),
        agents=agents,
        map=m,
        route=Route(lanes=np.array([0, 1], np.int32), roadblocks=np.array([3, 4], np.int32)),
        traffic_lights=TrafficLights(lanes=np.array([1, 2], np.int32), states=states),
        metadata=Metadata("test", "fork", "fork", "", "<test fork>", (0.0, 0.0)),
    ).validate()


def straight_lanes(
    lanes: list[dict], ego_x, ego_y=0.0, steps: int | None = None, intersections=(), carparks=()
) -> Scenario:
    """Straight lanes along +x, each a dict: name; x (x0, x1) of its baseline at y (default 0);
    y_range (lo, hi) of its polygon (default y -+ HALF); connector (default False); limit (m/s,
    default 20, NaN unknown); successors (names); block (x0, x1) of its own roadblock's rectangle
    over y_range (default x); block_with (the name of a lane whose roadblock it joins); route
    (default True: on the route, in the order given). The drivable
    area covers every polygon; `intersections`, `carparks`: rings [n, 2]; the ego's log is ego_x
    [T] (and ego_y) at 10 m/s along +x."""
    T = len(ego_x) if steps is None else steps
    t = np.arange(T) * DT
    elements, limits, left, right, parent, succ = [], {}, {}, {}, {}, {}
    index = {spec["name"]: 3 * k for k, spec in enumerate(lanes)}  # lane, left, right
    blocks = []
    for spec in lanes:
        (x0, x1), y = spec["x"], spec.get("y", 0.0)
        lo, hi = spec.get("y_range", (y - HALF, y + HALF))
        connector = spec.get("connector", False)
        i = len(elements)
        kind = MapType.LANE_CONNECTOR if connector else MapType.LANE
        elements += [
            (kind, spec["name"], np.array([[x0, y], [x1, y]])),
            (MapType.BOUNDARIES, spec["name"] + "-left", np.array([[x0, hi], [x1, hi]])),
            (MapType.BOUNDARIES, spec["name"] + "-right", np.array([[x0, lo], [x1, lo]])),
        ]
        limits[i], left[i], right[i] = spec.get("limit", 20.0), i + 1, i + 2
        succ[i] = [index[s] for s in spec.get("successors", [])]
        bx0, bx1 = spec.get("block", (x0, x1))
        kind = MapType.ROADBLOCK_CONNECTOR if connector else MapType.ROADBLOCK
        blocks.append((spec.get("block_with", spec["name"]), kind, (bx0, lo, bx1, hi)))
    block_element = {}
    for name, kind, _ in blocks:  # a block's rectangle covers all its lanes'
        if name not in block_element:
            rects = np.array([r for n, _, r in blocks if n == name])
            x0, y0 = rects[:, :2].min(0)
            x1, y1 = rects[:, 2:].max(0)
            block_element[name] = len(elements)
            ring = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
            elements.append((kind, f"block-{name}", ring))
    for k, (name, _, _) in enumerate(blocks):
        parent[3 * k] = block_element[name]
    xs = [x for spec in lanes for x in (*spec["x"], *spec.get("block", spec["x"]))]
    ys = [
        v
        for spec in lanes
        for v in spec.get("y_range", (spec.get("y", 0) - HALF, spec.get("y", 0) + HALF))
    ]
    area = np.array(
        [[min(xs), min(ys)], [max(xs), min(ys)], [max(xs), max(ys)], [min(xs), max(ys)]]
    )
    elements.append((MapType.DRIVABLE_AREA, "road", area))
    for k, ring in enumerate(intersections):
        elements.append((MapType.INTERSECTION, f"junction-{k}", np.asarray(ring, np.float64)))
    for k, ring in enumerate(carparks):
        elements.append((MapType.CARPARK_AREA, f"carpark-{k}", np.asarray(ring, np.float64)))
    m = build_map(elements, speed_limit=limits, left_boundary=left, right_boundary=right,
                  parent=parent, successors=succ)  # fmt: skip
    f32 = lambda v: np.broadcast_to(np.asarray(v, np.float32), (1, T)).copy()  # noqa: E731
    agents = Agents(
        x=f32(ego_x), y=f32(ego_y), yaw=f32(0.0), vx=f32(10.0), vy=f32(0.0),
        length=f32(dynamics.EGO_LENGTH), width=f32(dynamics.EGO_WIDTH), valid=np.ones((1, T), bool),
        types=np.array([AgentType.VEHICLE], np.int8), ids=np.array(["ego"]), ego=0,
    )  # fmt: skip
    on_route = [index[spec["name"]] for spec in lanes if spec.get("route", True)]
    return Scenario(
        timestamps=t.astype(np.float32),
        agents=agents,
        map=m,
        route=Route(
            lanes=np.array(on_route, np.int32),
            roadblocks=np.array(list(dict.fromkeys(parent[e] for e in on_route)), np.int32),
        ),
        traffic_lights=TrafficLights(lanes=np.zeros(0, np.int32), states=np.zeros((T, 0), np.int8)),
        metadata=Metadata("test", "lanes", "lanes", "", "<test lanes>", (0.0, 0.0)),
    ).validate()
