"""Ego-centred boolean rasters, drawn with OpenCV, bit-packed for the host-to-device copy.

Two square canvases of `size` px (224), centred on the ego at the current step t0, **heading up**:
the ego's +x (forward) points to decreasing rows, its +y (left) to decreasing columns; the ego sits at
pixel (row, col) = (112, 112). The original STR2 arrays were the same view turned 180 degrees (the ego
drove down the image). High-res: 4 px/m (56 m square); low-res: 224 / 291 px/m (~0.77 px/m, 291 m).

The 34 channels of one frame image (the original STR2 layout):

| ch    | content |
| ----- | ------- |
| 0     | route: the route's roadblocks (polygons), filled |
| 1     | route lanes: the route's lane centerlines, 2 px lines |
| 2-21  | road element type t = MapType in channel 2 + t: the area types of `FILLED_TYPES` (drivable area, roadblocks, roadblock connectors, precedence areas) filled; every other polygon (intersections, stop lines, crosswalks, walkways, car parks, ...) as its 2 px closed outline; lines (lanes, connectors, baselines, boundaries) 2 px |
| 22-25 | traffic-light state at t0 on the controlled lanes, 2 px lines: green, red, yellow, unknown (TrafficLight order) |
| 26-32 | road users of that frame by AgentType: vehicle, pedestrian, bicycle, cone, barrier, construction zone, generic static; filled oriented boxes |
| 33    | the ego's box |

Channels 0-25 are the same in the 4 frame images (t = -2, -1, -0.5, 0 s), so a sample stores each
canvas as 26 map channels + 4 x 8 agent channels = 58 distinct channels (`DISTINCT`), packed with
`np.packbits` along the width. The model unpacks them on the device and patch-embeds the shared map
channels once per canvas (str2._context); `frame_images` rebuilds the 4 x 34 channel frame images,
for inspection and as the reference the model's factored embedding is checked against.

The widths and the filled set are the original's (its `draw_rasters` fills road types 5, 17, 18 and
19 and draws every other element with 2 px `cv2.line`s); `RasterConfig(polygons="filled")` fills every
polygon type instead (this project's first rasterizer, kept as a documented option).

Geometry is drawn at sub-pixel precision (OpenCV's `shift`, 1/16 px), never snapped to whole metres.
OpenCV fills a polygon's boundary pixels too, which widens any box by about half a pixel on every
side; agent boxes are shrunk by that half pixel so their filled area matches their true area.
Polylines are simplified at `simplify_m` (Douglas-Peucker, `cv2.approxPolyDP`) and elements outside
a canvas are culled before drawing; OpenCV clips the rest. Every element of a channel is drawn by
one OpenCV call.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from str2_jax.data.scenario import POLYGON_TYPES, AgentType, MapType, Scenario, TrafficLight

ROUTE, ROUTE_LANES = 0, 1
ROAD_TYPES = 2  # channel of MapType 0; MapType t is channel 2 + t
LIGHTS = 22  # channel of TrafficLight 0
MAP_CHANNELS = 26  # route + road types + lights, shared by the frames
AGENTS = 26  # channel of AgentType 0 in a frame image
EGO = 33
AGENT_CHANNELS = 8  # 7 agent types + the ego
FRAME_CHANNELS = MAP_CHANNELS + AGENT_CHANNELS  # 34
PAST_STEPS = (20, 10, 5, 0)  # frames at t0 - 2 s, -1 s, -0.5 s, 0 s
FRAMES = len(PAST_STEPS)
DISTINCT = MAP_CHANNELS + FRAMES * AGENT_CHANNELS  # 58
#: road types the original fills (its `road_type in [5, 17, 18, 19]`); the rest are lines / outlines
FILLED_TYPES = frozenset(
    {MapType.DRIVABLE_AREA, MapType.ROADBLOCK, MapType.ROADBLOCK_CONNECTOR, MapType.PRECEDENCE_AREA}
)

CHANNEL_NAMES = (
    ["route", "route lanes"]
    + [f"road: {t.name.lower()}" for t in MapType]
    + [f"light: {s.name.lower()}" for s in TrafficLight]
    + [f"agent: {t.name.lower()}" for t in AgentType]
    + ["ego"]
)


@dataclasses.dataclass(frozen=True)
class RasterConfig:
    size: int = 224  # px, both canvases
    high_res_ppm: float = 4.0  # px per m
    low_res_ppm: float = 224 / 291  # px per m (~0.77)
    simplify_m: float = 1.0  # Douglas-Peucker tolerance, m
    route_lane_px: int = 2
    line_px: int = 2  # road-type lines, polygon outlines and traffic lights (the original's 2 px)
    polygons: str = "outline"  # "outline": only FILLED_TYPES filled (the original); "filled": all
    shift: int = 4  # fractional bits of OpenCV coordinates (1/16 px)

    def __post_init__(self):
        if self.polygons not in ("outline", "filled"):
            raise ValueError(f"polygons must be 'outline' or 'filled', not {self.polygons!r}")

    def fills(self, t: MapType) -> bool:
        """Whether road type t is drawn filled (else as lines / closed outlines)."""
        return t in FILLED_TYPES or (self.polygons == "filled" and t in POLYGON_TYPES)

    @property
    def plan_style(self) -> tuple[float, int, int, int]:
        """What a draw plan depends on: simplification, line widths, the polygon style."""
        return (self.simplify_m, self.line_px, self.route_lane_px, int(self.polygons == "filled"))

    @property
    def ppm(self) -> tuple[float, float]:
        return (self.high_res_ppm, self.low_res_ppm)


def frame_channel_index() -> np.ndarray:
    """[FRAMES, 34] index into the 58 distinct channels: frame f, channel c."""
    idx = np.zeros((FRAMES, FRAME_CHANNELS), np.int32)
    for f in range(FRAMES):
        idx[f, :MAP_CHANNELS] = np.arange(MAP_CHANNELS)
        idx[f, MAP_CHANNELS:] = MAP_CHANNELS + f * AGENT_CHANNELS + np.arange(AGENT_CHANNELS)
    return idx


def pack(channels: np.ndarray) -> np.ndarray:
    """uint8 0/1 [..., H, W] -> bit-packed uint8 [..., H, W / 8]."""
    return np.packbits(channels, axis=-1)


def unpack(packed, width: int = 224):
    """Inverse of `pack` for numpy or jax arrays: [..., H, W / 8] uint8 -> [..., H, W] bool."""
    if isinstance(packed, np.ndarray):
        return np.unpackbits(packed, axis=-1, count=width).astype(bool)
    import jax.numpy as jnp

    return jnp.unpackbits(packed, axis=-1, count=width).astype(bool)


def frame_images(packed):
    """Bit-packed distinct channels [B, 58, H, W/8] (numpy or jax) -> frame images
    [B, FRAMES, H, W, 34] bool, channels last as the ViT's patch embedding wants them."""
    planes = unpack(packed, packed.shape[-1] * 8)  # [B, 58, H, W]
    idx = frame_channel_index()  # [F, 34]
    frames = planes[:, idx]  # [B, F, 34, H, W]
    return frames.transpose(0, 1, 3, 4, 2)


# ---------------------------------------------------------------------- the draw plan
PLAN_VERSION = 2  # 2: closed outlines and the plan's style (line widths, polygon style) stored


@dataclasses.dataclass(frozen=True)
class PreparedMap:
    """A scenario's map turned into OpenCV calls, once per scenario (the cache stores it).

    `points`/`offsets` are the simplified elements (world m). Call c draws elements
    `elements[call_offsets[c]:call_offsets[c + 1]]` into map channel `calls[c, 0]`, filled when
    `calls[c, 1]` is 1, else as lines `calls[c, 2]` px thick, closed (polygon outlines) when
    `calls[c, 3]` is 1. `style` is the RasterConfig.plan_style it was made for. A filled channel's polygons are split
    into classes that do not overlap, one call per class, because OpenCV fills several polygons of one
    call by parity (overlaps would become holes); the nuScenes road outline, which is meant
    even-odd, is one call. Traffic-light channels depend on t0 and are drawn from the scenario.
    """

    points: np.ndarray  # [P, 2] float32, m
    offsets: np.ndarray  # [M + 1] int64
    calls: np.ndarray  # [C, 4] int32: channel, fill, thickness, closed
    call_offsets: np.ndarray  # [C + 1] int64
    elements: np.ndarray  # [E] int32
    style: tuple[float, int, int, int]

    def __post_init__(self):
        # (channel, filled, thickness, closed, elements) per call, sliced once: drawing reuses it
        plan = [
            (
                int(ch),
                bool(f),
                int(th),
                bool(closed),
                self.elements[self.call_offsets[c] : self.call_offsets[c + 1]],
            )
            for c, (ch, f, th, closed) in enumerate(self.calls)
        ]
        object.__setattr__(self, "call_list", plan)

    @property
    def simplify_m(self) -> float:
        return self.style[0]

    def to_arrays(self) -> dict[str, np.ndarray]:
        return {
            "raster_points": self.points,
            "raster_offsets": self.offsets,
            "raster_calls": self.calls,
            "raster_call_offsets": self.call_offsets,
            "raster_elements": self.elements,
            "raster_meta": np.array([PLAN_VERSION, *self.style], np.float64),
        }

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray]) -> PreparedMap | None:
        """The stored plan, or None when there is none of this version (it is then made anew)."""
        meta = arrays.get("raster_meta")
        if meta is None or int(meta[0]) != PLAN_VERSION or len(meta) != 5:
            return None
        return cls(
            points=arrays["raster_points"],
            offsets=arrays["raster_offsets"],
            calls=arrays["raster_calls"],
            call_offsets=arrays["raster_call_offsets"],
            elements=arrays["raster_elements"],
            style=(float(meta[1]), int(meta[2]), int(meta[3]), int(meta[4])),
        )


def union_classes(boxes: np.ndarray) -> list[np.ndarray]:
    """Greedy colouring of axis-aligned boxes [n, 4] (xmin, ymin, xmax, ymax): index arrays of
    classes within which no two boxes overlap."""
    n = len(boxes)
    if n <= 1:
        return [np.arange(n)]
    overlap = (
        (boxes[:, None, 0] <= boxes[None, :, 2])
        & (boxes[None, :, 0] <= boxes[:, None, 2])
        & (boxes[:, None, 1] <= boxes[None, :, 3])
        & (boxes[None, :, 1] <= boxes[:, None, 3])
    )
    colour = np.full(n, -1)
    for i in range(n):
        taken = colour[:i][overlap[i, :i]]
        c = 0
        while c in taken:
            c += 1
        colour[i] = c
    return [np.flatnonzero(colour == c) for c in range(colour.max() + 1)]


def prepare_map(scenario: Scenario, config: RasterConfig = RasterConfig()) -> PreparedMap:
    """Simplifies the map and plans the map-channel draw calls of a scenario (see PreparedMap)."""
    from str2_jax.data.scenario import DrivableRule

    m = scenario.map
    tol = config.simplify_m
    pieces = []
    for k in range(m.num):
        p = m.element(k).astype(np.float32)
        if len(p) > 2 and tol > 0:
            closed = bool(m.types[k] in POLYGON_TYPES)
            q = cv2.approxPolyDP(p.reshape(-1, 1, 2), tol, closed).reshape(-1, 2)
            p = q if len(q) >= (3 if closed else 2) else p
        pieces.append(p)
    offsets = np.zeros(m.num + 1, np.int64)
    np.cumsum([len(p) for p in pieces], out=offsets[1:])
    points = np.concatenate(pieces) if pieces else np.zeros((0, 2), np.float32)
    if len(points):
        boxes = np.concatenate(
            [np.minimum.reduceat(points, offsets[:-1]), np.maximum.reduceat(points, offsets[:-1])],
            axis=1,
        )
    else:
        boxes = np.zeros((0, 4), np.float32)

    calls, groups = [], []

    def fill(channel: int, elems: np.ndarray, union: bool = True):
        for cls in union_classes(boxes[elems]) if union else [np.arange(len(elems))]:
            if len(elems):
                calls.append((channel, 1, 0, 0))
                groups.append(elems[cls])

    def lines(channel: int, elems: np.ndarray, thickness: int, closed: bool = False):
        if len(elems):
            calls.append((channel, 0, thickness, int(closed)))
            groups.append(elems)

    fill(ROUTE, scenario.route.roadblocks.astype(np.int64))
    lines(ROUTE_LANES, scenario.route.lanes.astype(np.int64), config.route_lane_px)
    for t in MapType:
        elems = m.of_type(t)
        if config.fills(t):
            even_odd = t == MapType.DRIVABLE_AREA and m.drivable_rule == DrivableRule.EVEN_ODD
            fill(ROAD_TYPES + t, elems, union=not even_odd)
        else:
            lines(ROAD_TYPES + t, elems, config.line_px, closed=t in POLYGON_TYPES)
    call_offsets = np.zeros(len(groups) + 1, np.int64)
    np.cumsum([len(g) for g in groups], out=call_offsets[1:])
    return PreparedMap(
        points=points.astype(np.float32),
        offsets=offsets,
        calls=np.array(calls, np.int32).reshape(-1, 4),
        call_offsets=call_offsets,
        elements=np.concatenate(groups).astype(np.int32) if groups else np.zeros(0, np.int32),
        style=config.plan_style,
    )


def world_to_pixel(pose: np.ndarray, ppm: float, size: int) -> np.ndarray:
    """The affine map [2, 3] from world (x, y) m to OpenCV (col, row) px for an ego pose (x, y, yaw)."""
    x0, y0, yaw = pose
    c, s = np.cos(yaw), np.sin(yaw)
    centre = size / 2
    # ego frame: e = R(-yaw) (p - p0); heading up: col = centre - ppm * e_y, row = centre - ppm * e_x
    a = np.array([[s, -c], [-c, -s]]) * ppm  # rows: (col, row) from (x, y)
    b = np.array([centre, centre]) - a @ np.array([x0, y0])
    return np.concatenate([a, b[:, None]], axis=1)


def box_corners(x, y, yaw, length, width) -> np.ndarray:
    """Corners [n, 4, 2] (m) of oriented boxes, counter-clockwise from front-left."""
    c, s = np.cos(yaw), np.sin(yaw)
    hl, hw = length / 2, width / 2
    dx = np.stack([hl, hl, -hl, -hl], -1)
    dy = np.stack([hw, -hw, -hw, hw], -1)
    return np.stack(
        [
            x[:, None] + c[:, None] * dx - s[:, None] * dy,
            y[:, None] + s[:, None] * dx + c[:, None] * dy,
        ],
        -1,
    )


def rasterize(
    scenario: Scenario,
    t0: int,
    config: RasterConfig = RasterConfig(),
    *,
    prepared: PreparedMap | None = None,
    ego_track: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
) -> np.ndarray:
    """The distinct channels of both canvases for window t0, unpacked: uint8 0/1 [2, 58, size, size]."""
    return unpack(
        Rasterizer(config)(scenario, t0, prepared=prepared, ego_track=ego_track), config.size
    ).astype(np.uint8)


class Rasterizer:
    """Draws bit-packed samples, reusing one scratch image between calls (one per worker thread)."""

    def __init__(self, config: RasterConfig = RasterConfig()):
        self.config = config
        self._scratch = np.zeros((2, DISTINCT, config.size, config.size), np.uint8)
        # Rows [lo, hi) each channel drew into (hi <= lo: untouched): only these are cleared and
        # packed, which matters for agent channels holding a few small boxes.
        self._rows = np.zeros((2, DISTINCT, 2), np.int64)

    def __call__(
        self,
        scenario: Scenario,
        t0: int,
        *,
        prepared: PreparedMap | None = None,
        ego_track: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    ) -> np.ndarray:
        """Packed distinct channels [2, 58, size, size / 8] uint8 of window t0.

        `ego_track` (x, y, yaw [T], world) replaces the recorded ego track: the canvases centre on
        its pose at t0 and the ego boxes follow it (training augmentation).
        """
        self.draw(scenario, t0, prepared=prepared, ego_track=ego_track)
        img, rows, size = self._scratch, self._rows, self.config.size
        packed = np.zeros((2, DISTINCT, size, size // 8), np.uint8)
        for canvas, channel in np.argwhere(rows[..., 1] > rows[..., 0]):
            lo, hi = rows[canvas, channel]
            packed[canvas, channel, lo:hi] = np.packbits(img[canvas, channel, lo:hi], axis=-1)
        return packed

    def draw(
        self,
        scenario: Scenario,
        t0: int,
        *,
        prepared: PreparedMap | None = None,
        ego_track: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    ) -> np.ndarray:
        """The unpacked distinct channels uint8 0/1 [2, 58, size, size]: a view of the scratch image,
        valid until the next call."""
        config = self.config
        if prepared is None or prepared.style != config.plan_style:
            prepared = prepare_map(scenario, config)
        img, rows, size = self._scratch, self._rows, config.size
        for canvas, channel in np.argwhere(
            rows[..., 1] > rows[..., 0]
        ):  # what the last sample drew
            lo, hi = rows[canvas, channel]
            img[canvas, channel, lo:hi] = 0
        rows[..., 0], rows[..., 1] = size, 0
        a = scenario.agents
        e = a.ego
        ex, ey, eyaw = ego_track if ego_track is not None else (a.x[e], a.y[e], a.yaw[e])
        pose = np.array([ex[t0], ey[t0], eyaw[t0]], np.float64)
        tl = scenario.traffic_lights
        light_calls = [
            (LIGHTS + state, tl.lanes[tl.states[t0] == state].astype(np.int64))
            for state in range(len(TrafficLight))
        ]
        boxes = _frame_boxes(scenario, t0, ex, ey, eyaw)
        for canvas, ppm in enumerate(config.ppm):
            A = world_to_pixel(pose, ppm, config.size)
            _draw_map(img[canvas], rows[canvas], prepared, light_calls, A, config)
            _draw_boxes(img[canvas], rows[canvas], boxes, A, ppm, config)
        return img


_LIMIT = 1 << 20  # px: keeps fixed-point coordinates far from int32 overflow


def _frame_boxes(scenario: Scenario, t0: int, ex, ey, eyaw) -> np.ndarray:
    """Agent boxes of the 4 frames [n, 6]: x, y, yaw, length, width (m), channel; the ego's boxes
    follow (ex, ey, eyaw)."""
    a = scenario.agents
    e = a.ego
    steps = t0 - np.asarray(PAST_STEPS)  # [F]
    valid = a.valid[:, steps]  # [A, F]
    valid[e] = False
    agent, frame = np.nonzero(valid)
    t = steps[frame]
    channel = MAP_CHANNELS + frame * AGENT_CHANNELS + a.types[agent]
    ego = np.stack(
        [ex[steps], ey[steps], eyaw[steps], a.length[e, steps], a.width[e, steps],
         MAP_CHANNELS + np.arange(FRAMES) * AGENT_CHANNELS + AGENT_CHANNELS - 1],
        -1,
    )  # fmt: skip
    others = np.stack(
        [
            a.x[agent, t],
            a.y[agent, t],
            a.yaw[agent, t],
            a.length[agent, t],
            a.width[agent, t],
            channel,
        ],
        -1,
    )
    return np.concatenate([others.astype(np.float64), ego.astype(np.float64)])


def _draw_map(
    img, rows, prepared: PreparedMap, light_calls, A: np.ndarray, config: RasterConfig
) -> None:
    """Map channels of one canvas: every point transformed once, elements culled by bounding box,
    one OpenCV call per plan entry."""
    pix = prepared.points.astype(np.float64) @ A[:, :2].T + A[:, 2]
    o = prepared.offsets
    if len(pix) == 0:
        return
    lo = np.minimum.reduceat(pix, o[:-1], axis=0)
    hi = np.maximum.reduceat(pix, o[:-1], axis=0)
    visible = (hi >= -2).all(1) & (lo <= config.size + 2).all(1)
    fixed = np.round(np.clip(pix, -_LIMIT, _LIMIT) * (1 << config.shift)).astype(np.int32)

    def pieces(elems: np.ndarray) -> list[np.ndarray]:
        return [fixed[o[k] : o[k + 1]] for k in elems[visible[elems]]]

    lights = [(ch, False, config.line_px, False, elems) for ch, elems in light_calls]
    for channel, filled, thickness, closed, elems in prepared.call_list + lights:
        polys = pieces(elems) if elems.size else []
        if not polys:
            continue
        rows[channel] = (0, config.size)  # map drawings span the canvas: whole channels
        if filled:
            cv2.fillPoly(img[channel], polys, 1, cv2.LINE_8, config.shift)
        else:
            cv2.polylines(img[channel], polys, closed, 1, thickness, cv2.LINE_8, config.shift)


def _draw_boxes(
    img, rows, boxes: np.ndarray, A: np.ndarray, ppm: float, config: RasterConfig
) -> None:
    """Agent boxes of one canvas, shrunk by half a pixel per side (see the module docstring), one
    fillPoly call per channel; records the rows each channel touched."""
    shrink = 1.0 / ppm
    corners = box_corners(
        boxes[:, 0], boxes[:, 1], boxes[:, 2],
        np.maximum(boxes[:, 3] - shrink, 0.0), np.maximum(boxes[:, 4] - shrink, 0.0),
    )  # fmt: skip
    pb = corners @ A[:, :2].T + A[:, 2]  # [n, 4, 2] px (col, row)
    lo, hi = pb.min(1), pb.max(1)
    keep = np.flatnonzero((hi >= -2).all(1) & (lo <= config.size + 2).all(1))
    if keep.size == 0:
        return
    channels = boxes[keep, 5].astype(np.int64)
    order = np.argsort(channels, kind="stable")
    keep, channels = keep[order], channels[order]
    fixed = np.round(np.clip(pb[keep], -_LIMIT, _LIMIT) * (1 << config.shift)).astype(np.int32)
    starts = np.flatnonzero(np.r_[True, channels[1:] != channels[:-1]])
    drawn = channels[starts]
    row_lo = np.minimum.reduceat(np.clip(np.floor(lo[keep, 1]) - 1, 0, config.size), starts).astype(
        np.int64
    )
    row_hi = np.maximum.reduceat(np.clip(np.ceil(hi[keep, 1]) + 2, 0, config.size), starts).astype(
        np.int64
    )
    rows[drawn, 0] = np.minimum(rows[drawn, 0], row_lo)
    rows[drawn, 1] = np.maximum(rows[drawn, 1], row_hi)
    polys = list(fixed)
    for channel, a, b in zip(
        drawn.tolist(), starts.tolist(), [*starts[1:].tolist(), len(polys)], strict=True
    ):
        cv2.fillPoly(img[channel], polys[a:b], 1, cv2.LINE_8, config.shift)
