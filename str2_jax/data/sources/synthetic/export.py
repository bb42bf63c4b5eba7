"""A simulated batch member as a validated `Scenario`: agent tracks from the lane positions
(with the lane-change offset and the heading it implies), pedestrians and statics, and the map
(lanes, boundaries, roadblocks, connectors, crosswalks, stop lines, walkways, the intersection,
a car park, the drivable area), the route the ego drove and the signal states."""

from __future__ import annotations

import numpy as np

from str2_jax.data.geometry import (
    buffer_polyline,
    finite_difference,
    resample_polyline,
    route_roadblocks,
    unique_consecutive,
    vertex_headings,
)
from str2_jax.data.scenario import (
    DT,
    Agents,
    AgentType,
    DrivableRule,
    MapType,
    Metadata,
    Route,
    Scenario,
    TrafficLights,
    build_map,
    no_traffic_lights,
    wrap_angle,
)
from str2_jax.data.sources.synthetic.actors import Actors
from str2_jax.data.sources.synthetic.config import CONNECTOR, INBOUND, OUTBOUND, SyntheticConfig
from str2_jax.data.sources.synthetic.layout import Layout, arm_frame
from str2_jax.data.sources.synthetic.simulate import Sim

LOCATIONS = ("straight", "curve", "t-junction", "four-way")


def to_scenario(
    lay: Layout, act: Actors, sim: Sim, b: int, cfg: SyntheticConfig, sid: str
) -> Scenario:
    T = cfg.num_steps
    sl, o = sim.agent_slice[b], sim.lane_offset[b]
    lane_g, s_loc, act_mask = sim.lane[sl], sim.s_local[sl], sim.active[sl]
    keep = act_mask.any(axis=1)
    keep[0] = True
    lane_g, s_loc, act_mask = lane_g[keep], s_loc[keep], act_mask[keep]
    lat, slope = sim.lateral[sl][keep], sim.lateral_slope[sl][keep]
    lane = np.where(lane_g >= 0, lane_g - o, 0)

    # Lane polylines and their vertex headings padded to one array for a single gather over [N, T].
    n_pts = np.array([len(p) for p in lay.lanes])
    P = np.zeros((len(lay.lanes), n_pts.max(), 2))
    H = np.zeros((len(lay.lanes), n_pts.max()))
    for k, p in enumerate(lay.lanes):
        P[k, : len(p)], H[k, : len(p)] = p, vertex_headings(p)
    for c, lin in lay.conn_from.items():  # a connector ends on its lanes' headings (its tangents)
        lout, n = lay.conn_to[c], n_pts[c]
        H[c, 0] -= wrap_angle(H[c, 0] - H[lin, n_pts[lin] - 1])  # on H[c]'s branch of 2 pi
        H[c, n - 1] -= wrap_angle(H[c, n - 1] - H[lout, 0])
    ds = lay.lane_len / (n_pts - 1)
    u = s_loc / ds[lane]
    i = np.clip(np.floor(u).astype(np.int64), 0, n_pts[lane] - 2)
    frac = np.clip(u - i, 0.0, 1.0)
    p0, p1 = P[lane, i], P[lane, i + 1]
    xy = p0 + frac[..., None] * (p1 - p0)
    # the lane's heading, continuous along it; a lane change turns the car by its lateral slope
    lane_yaw = H[lane, i] + frac * (H[lane, i + 1] - H[lane, i])
    normal = np.stack([-np.sin(lane_yaw), np.cos(lane_yaw)], -1)
    xy = xy + lat[..., None] * normal
    yaw = lane_yaw + np.arctan(slope)

    pw = act.pedestrians
    st = act.statics
    n_ped, n_st = pw.shape[0], st.shape[0]
    x = np.concatenate([xy[..., 0], pw[..., 0], np.repeat(st[:, :1], T, 1)])
    y = np.concatenate([xy[..., 1], pw[..., 1], np.repeat(st[:, 1:2], T, 1)])
    yaw_all = np.concatenate([yaw, pw[..., 2], np.repeat(st[:, 2:3], T, 1)])
    valid = np.concatenate([act_mask, act.ped_valid, np.ones((n_st, T), bool)])
    lengths = np.concatenate([act.length[keep], np.full(n_ped, 0.6), st[:, 3]])
    widths = np.concatenate([act.width[keep], np.full(n_ped, 0.6), st[:, 4]])
    types = np.concatenate(
        [act.types[keep], np.full(n_ped, AgentType.PEDESTRIAN, np.int8), act.static_types]
    ).astype(np.int8)
    vx, vy = finite_difference(x, valid), finite_difference(y, valid)
    f32 = lambda a: np.where(valid, a, 0).astype(np.float32)  # noqa: E731
    A = x.shape[0]
    agents = Agents(
        x=f32(x),
        y=f32(y),
        yaw=f32(wrap_angle(yaw_all)),
        vx=f32(vx),
        vy=f32(vy),
        length=f32(np.broadcast_to(lengths[:, None], (A, T))),
        width=f32(np.broadcast_to(widths[:, None], (A, T))),
        valid=valid,
        types=types,
        ids=np.array([f"agent-{k}" for k in range(A)], str),
        ego=0,
    )
    map_data, element_of_lane = _map_elements(lay, cfg)
    driven = unique_consecutive(lane[0])
    planned = [int(p) - o for p in sim.path[sl][0] if p >= 0]
    final = int(sim.lane[sl][0, -1] - o)
    rest = planned[planned.index(final) + 1 :] if final in planned else []
    route_lanes = np.array([element_of_lane[int(l)] for l in [*driven.tolist(), *rest]], np.int32)
    route_lanes = unique_consecutive(route_lanes)
    if lay.signalised:
        conns = sorted(lay.conn_from)
        tl = TrafficLights(
            lanes=np.array([element_of_lane[c] for c in conns], np.int32),
            states=lay.light[:, [lay.arm[c] for c in conns]].astype(np.int8),
        )
    else:
        tl = no_traffic_lights(T)
    return Scenario(
        timestamps=(np.arange(T) * DT).astype(np.float32),
        agents=agents,
        map=map_data,
        route=Route(lanes=route_lanes, roadblocks=route_roadblocks(map_data, route_lanes)),
        traffic_lights=tl,
        metadata=Metadata(
            source="synthetic",
            scenario_id=sid,
            log_id=sid,
            location=LOCATIONS[layout_kind(lay)],
            source_file=f"<synthetic {sid}>",
            origin_xy=(0.0, 0.0),
        ),
    )


def layout_kind(lay: Layout) -> int:
    if lay.K == 2:
        return 0 if lay.r_junction < 5.0 else 1
    return lay.K - 1


def _map_elements(lay: Layout, cfg: SyntheticConfig):
    w, L, r_j = cfg.lane_width, cfg.arm_length, lay.r_junction
    elements, left_b, right_b, parent, succ, speed = [], {}, {}, {}, {}, {}
    element_of_lane = {}
    for lane, pts in enumerate(lay.lanes):
        t = MapType.LANE_CONNECTOR if lay.kind[lane] == CONNECTOR else MapType.LANE
        element_of_lane[lane] = len(elements)
        speed[len(elements)] = lay.speed_limit
        # Arm lanes are straight: their two end points describe them exactly.
        elements.append((t, f"lane-{lane}", pts if t == MapType.LANE_CONNECTOR else pts[[0, -1]]))
    for lane, pts in enumerate(lay.lanes):
        if lay.kind[lane] == CONNECTOR:
            continue
        m = element_of_lane[lane]
        ends = pts[[0, -1]]
        d = (ends[1] - ends[0]) / lay.lane_len[lane]
        normal = np.array([-d[1], d[0]]) * (w / 2)
        left_b[m] = len(elements)
        elements.append((MapType.BOUNDARIES, f"lane-{lane}:left", ends + normal))
        right_b[m] = len(elements)
        elements.append((MapType.BOUNDARIES, f"lane-{lane}:right", ends - normal))
    for (lin, _), c in lay.conn_table.items():
        succ.setdefault(element_of_lane[lin], []).append(element_of_lane[c])
        succ[element_of_lane[c]] = [element_of_lane[lay.conn_to[c]]]

    drivable = []
    for a in range(lay.K):
        w_in, w_out = lay.n_in[a] * w, lay.n_out[a] * w
        for kind, lat0, lat1 in ((INBOUND, 0.0, w_in), (OUTBOUND, -w_out, 0.0)):
            ring = arm_frame(
                lay, a, np.array([r_j, r_j + L, r_j + L, r_j]), np.array([lat0, lat0, lat1, lat1])
            )
            rb = len(elements)
            elements.append((MapType.ROADBLOCK, f"roadblock-{a}-{kind}", ring))
            drivable.append(ring)
            n_side = lay.n_in[a] if kind == INBOUND else lay.n_out[a]
            for i in range(n_side):
                parent[element_of_lane[lay.lane_of[(kind, a, i)]]] = rb
        if lay.has_crosswalks:
            cw = arm_frame(
                lay,
                a,
                np.array([r_j + 1, r_j + 5, r_j + 5, r_j + 1]),
                np.array([-w_out - 1, -w_out - 1, w_in + 1, w_in + 1]),
            )
            elements.append((MapType.CROSSWALK, f"crosswalk-{a}", cw))
            stop = arm_frame(
                lay,
                a,
                np.array([r_j + 6.5, r_j + 7.0, r_j + 7.0, r_j + 6.5]),
                np.array([0.0, 0.0, w_in, w_in]),
            )
            elements.append((MapType.STOP_LINE, f"stop-{a}", stop))
        for side, (l0, l1) in (
            ("left", (w_in + 1.5, w_in + 4.0)),
            ("right", (-w_out - 4.0, -w_out - 1.5)),
        ):
            r0 = r_j + (5.0 if lay.has_crosswalks else 0.0)
            ww = arm_frame(lay, a, np.array([r0, r_j + L, r_j + L, r0]), np.array([l0, l0, l1, l1]))
            elements.append((MapType.WALKWAYS, f"walkway-{a}-{side}", ww))
    groups: dict[tuple[int, int], list[int]] = {}
    for c, lin in lay.conn_from.items():
        groups.setdefault((lay.arm[lin], lay.arm[lay.conn_to[c]]), []).append(c)
    for (a, bb), conns in sorted(groups.items()):
        n = max(len(lay.lanes[c]) for c in conns)
        mid = np.mean([resample_polyline(lay.lanes[c], n) for c in conns], axis=0)
        ring = buffer_polyline(mid, len(conns) * w / 2)
        rb = len(elements)
        elements.append((MapType.ROADBLOCK_CONNECTOR, f"roadblock-connector-{a}-{bb}", ring))
        drivable.append(ring)
        for c in conns:
            parent[element_of_lane[c]] = rb
    if lay.K > 2:
        corners = []
        for a in range(lay.K):
            corners.append(
                arm_frame(
                    lay, a, np.array([r_j, r_j]), np.array([-lay.n_out[a] * w, lay.n_in[a] * w])
                )
            )
        corners = np.concatenate(corners)
        order = np.argsort(np.arctan2(corners[:, 1], corners[:, 0]))
        elements.append((MapType.INTERSECTION, "intersection", corners[order]))
        drivable.append(corners[order])
    if lay.carpark is not None:
        elements.append((MapType.CARPARK_AREA, "carpark", lay.carpark))
    for k, ring in enumerate(drivable):
        elements.append((MapType.DRIVABLE_AREA, f"drivable-{k}", ring))
    return (
        build_map(
            elements,
            speed_limit=speed,
            left_boundary=left_b,
            right_boundary=right_b,
            parent=parent,
            successors=succ,
            drivable_rule=DrivableRule.UNION,
        ),
        element_of_lane,
    )
