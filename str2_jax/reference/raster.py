"""A straightforward rasterizer, the original STR2 approach: every element is transformed and drawn
with its own OpenCV call into each of the 4 frame images of 34 channels, for both canvases.

It shares the fast rasterizer's conventions (pixel mapping, 1 m Douglas-Peucker simplification,
sub-pixel shift, half-pixel box shrink), so the two must agree pixel for pixel; it exists to check
`raster.Rasterizer` and to measure it against (bench/raster_bench.py). Not for training.
"""

from __future__ import annotations

import cv2
import numpy as np

from str2_jax.data.raster import (
    AGENTS,
    EGO,
    FRAME_CHANNELS,
    LIGHTS,
    PAST_STEPS,
    ROAD_TYPES,
    ROUTE,
    ROUTE_LANES,
    RasterConfig,
    box_corners,
    world_to_pixel,
)
from str2_jax.data.scenario import POLYGON_TYPES, DrivableRule, MapType, Scenario


def rasterize_frames(
    scenario: Scenario, t0: int, config: RasterConfig = RasterConfig()
) -> np.ndarray:
    """uint8 0/1 [2 canvases, 4 frames, 34 channels, size, size]."""
    m, a, tl = scenario.map, scenario.agents, scenario.traffic_lights
    e = a.ego
    pose = np.array([a.x[e, t0], a.y[e, t0], a.yaw[e, t0]], np.float64)
    out = np.zeros((2, len(PAST_STEPS), FRAME_CHANNELS, config.size, config.size), np.uint8)
    scale = 1 << config.shift
    route_blocks = set(scenario.route.roadblocks.tolist())
    route_lanes = set(scenario.route.lanes.tolist())
    lights = {int(lane): int(state) for lane, state in zip(tl.lanes, tl.states[t0], strict=True)}
    even_odd = m.drivable_rule == DrivableRule.EVEN_ODD
    for canvas, ppm in enumerate(config.ppm):
        A = world_to_pixel(pose, ppm, config.size)

        def to_px(points: np.ndarray, A=A) -> np.ndarray:
            pix = points.astype(np.float64) @ A[:, :2].T + A[:, 2]
            return np.round(np.clip(pix, -(1 << 20), 1 << 20) * scale).astype(np.int32)

        for f, back in enumerate(PAST_STEPS):
            img = out[canvas, f]
            outline = []
            for k in range(m.num):
                t = int(m.types[k])
                closed = t in POLYGON_TYPES
                p = m.element(k).astype(np.float32)
                if len(p) > 2 and config.simplify_m > 0:
                    q = cv2.approxPolyDP(p.reshape(-1, 1, 2), config.simplify_m, closed).reshape(
                        -1, 2
                    )
                    p = q if len(q) >= (3 if closed else 2) else p
                px = to_px(p)
                if t == MapType.DRIVABLE_AREA and even_odd:
                    outline.append(px)
                elif config.fills(MapType(t)):
                    cv2.fillPoly(img[ROAD_TYPES + t], [px], 1, cv2.LINE_8, config.shift)
                else:  # lines, and the outlines of the polygons that are not filled
                    cv2.polylines(
                        img[ROAD_TYPES + t],
                        [px],
                        closed,
                        1,
                        config.line_px,
                        cv2.LINE_8,
                        config.shift,
                    )
                if k in route_blocks:
                    cv2.fillPoly(img[ROUTE], [px], 1, cv2.LINE_8, config.shift)
                if k in route_lanes:
                    cv2.polylines(
                        img[ROUTE_LANES],
                        [px],
                        False,
                        1,
                        config.route_lane_px,
                        cv2.LINE_8,
                        config.shift,
                    )
                if k in lights:
                    cv2.polylines(
                        img[LIGHTS + lights[k]],
                        [px],
                        False,
                        1,
                        config.line_px,
                        cv2.LINE_8,
                        config.shift,
                    )
            if outline:
                cv2.fillPoly(
                    img[ROAD_TYPES + MapType.DRIVABLE_AREA], outline, 1, cv2.LINE_8, config.shift
                )
            t = t0 - back
            shrink = 1.0 / ppm
            for i in range(a.num):
                if not a.valid[i, t]:
                    continue
                x, y, yaw = (a.x[i, t], a.y[i, t], a.yaw[i, t])
                corners = box_corners(
                    np.array([x], np.float64), np.array([y], np.float64), np.array([yaw], np.float64),
                    np.array([max(float(a.length[i, t]) - shrink, 0.0)]),
                    np.array([max(float(a.width[i, t]) - shrink, 0.0)]),
                )[0]  # fmt: skip
                channel = EGO if i == e else AGENTS + int(a.types[i])
                cv2.fillPoly(img[channel], [to_px(corners)], 1, cv2.LINE_8, config.shift)
    return out
