"""Pixel-level tests of the rasterizer."""

import dataclasses

import numpy as np
import pytest
from conftest import AV2_FORECASTING, AV2_SENSOR, NUSCENES
from matplotlib.path import Path as MplPath

from str2_jax.data import raster
from str2_jax.data.raster import DISTINCT, LIGHTS, MAP_CHANNELS, ROAD_TYPES, ROUTE, ROUTE_LANES
from str2_jax.data.scenario import (
    DT,
    Agents,
    AgentType,
    MapType,
    Metadata,
    Route,
    Scenario,
    TrafficLight,
    TrafficLights,
    build_map,
)
from str2_jax.data.sources import av2, scenarionet, synthetic
from str2_jax.reference.raster import rasterize_frames

T = 101
T0 = 20
CFG = raster.RasterConfig()


def scene(others=(), elements=None, lights=None, ego_yaw=0.0, route_lanes=(0,), route_blocks=()):
    """A still ego at the origin (heading ego_yaw) and still agents given as dicts
    (x, y, yaw, length, width, type); one lane along +x unless `elements` are given."""
    rows = [dict(x=0.0, y=0.0, yaw=ego_yaw, length=4.0, width=2.0, type=AgentType.VEHICLE), *others]
    A = len(rows)

    def col(key):
        return np.repeat(np.array([[r[key]] for r in rows], np.float32), T, axis=1)

    agents = Agents(
        x=col("x"), y=col("y"), yaw=col("yaw"), vx=np.zeros((A, T), np.float32), vy=np.zeros((A, T), np.float32),
        length=col("length"), width=col("width"), valid=np.ones((A, T), bool),
        types=np.array([r["type"] for r in rows], np.int8), ids=np.array([f"a{i}" for i in range(A)]), ego=0,
    )  # fmt: skip
    elements = elements or [(MapType.LANE, "lane", np.array([[-50.0, 0.0], [50.0, 0.0]]))]
    tl = lights or TrafficLights(lanes=np.zeros(0, np.int32), states=np.zeros((T, 0), np.int8))
    return Scenario(
        timestamps=(np.arange(T) * DT).astype(np.float32),
        agents=agents,
        map=build_map(elements),
        route=Route(
            lanes=np.array(route_lanes, np.int32), roadblocks=np.array(route_blocks, np.int32)
        ),
        traffic_lights=tl,
        metadata=Metadata("test", "crafted", "crafted", "", "<test>", (0.0, 0.0)),
    ).validate()


def draw(s, t0=T0):
    return raster.rasterize(s, t0, CFG)  # [2, 58, 224, 224]


def agent_channel(frame: int, kind: int) -> int:
    return MAP_CHANNELS + frame * raster.AGENT_CHANNELS + kind


def test_agent_ten_metres_ahead_is_forty_pixels_up():
    img = draw(
        scene([dict(x=10.0, y=0.0, yaw=0.0, length=1.0, width=1.0, type=AgentType.PEDESTRIAN)])
    )
    rows, cols = np.nonzero(img[0, agent_channel(3, AgentType.PEDESTRIAN)])
    assert rows.mean() == pytest.approx(112 - 40, abs=0.5) and cols.mean() == pytest.approx(
        112, abs=0.5
    )
    # low-res: 10 m = 7.7 px
    rows, cols = np.nonzero(img[1, agent_channel(3, AgentType.PEDESTRIAN)])
    assert rows.mean() == pytest.approx(112 - 10 * CFG.low_res_ppm, abs=0.6)


def test_heading_up_and_left_is_left():
    """The ego faces up whatever its world heading; its left (+y) is to the left of the image."""
    for ego_yaw in (0.0, 1.0, -2.5):
        c, s = np.cos(ego_yaw), np.sin(ego_yaw)
        left = dict(x=-s * 8.0, y=c * 8.0, yaw=ego_yaw, length=1.0, width=1.0, type=AgentType.CONE)
        img = draw(scene([left], ego_yaw=ego_yaw))
        rows, cols = np.nonzero(img[0, agent_channel(3, AgentType.CONE)])
        assert cols.mean() == pytest.approx(112 - 32, abs=0.6) and rows.mean() == pytest.approx(
            112, abs=0.6
        )
        ego_rows, ego_cols = np.nonzero(img[0, agent_channel(3, raster.AGENT_CHANNELS - 1)])
        assert np.ptp(ego_rows) > np.ptp(ego_cols)  # the 4 m x 2 m ego box stands upright


@pytest.mark.parametrize(
    "offset", [(0.0, 0.0), (0.13, -0.07), (3.31, 2.77), (0.5, 0.5), (-7.06, 1.91)]
)
@pytest.mark.parametrize("yaw", [0.0, np.pi / 2, np.pi])
def test_box_area_aligned(yaw, offset):
    """A 4.5 m x 2 m box aligned with the ego covers its area (144 px) within 5%, wherever it sits."""
    box = dict(
        x=12.0 + offset[0],
        y=-6.0 + offset[1],
        yaw=yaw,
        length=4.5,
        width=2.0,
        type=AgentType.VEHICLE,
    )
    img = draw(scene([box]))
    expected = 4.5 * 2.0 * CFG.high_res_ppm**2
    assert img[0, agent_channel(3, AgentType.VEHICLE)].sum() == pytest.approx(expected, rel=0.05)


def test_box_area_rotated_is_unbiased():
    """Rotated boxes: pixel-centre sampling of an 18 x 8 px box varies by ~4% (1 sd) with its
    sub-pixel placement; over many placements the filled area is unbiased."""
    rng = np.random.default_rng(0)
    others = [
        dict(x=float(x), y=float(y), yaw=float(yaw), length=4.5, width=2.0, type=AgentType.VEHICLE)
        for x, y, yaw in zip(
            rng.uniform(-24, 24, 60),
            rng.uniform(-24, 24, 60),
            rng.uniform(0, np.pi, 60),
            strict=True,
        )
    ]
    counts = [draw(scene([o]))[0, agent_channel(3, AgentType.VEHICLE)].sum() for o in others]
    rel = np.array(counts) / (4.5 * 2.0 * CFG.high_res_ppm**2) - 1.0
    assert (
        abs(rel.mean()) < 0.02
        and np.quantile(np.abs(rel), 0.95) < 0.12
        and np.abs(rel).max() < 0.16
    )


def test_rotated_box_matches_its_outline_within_a_pixel():
    yaw, L, W = 0.7, 4.5, 2.0
    img = draw(scene([dict(x=6.3, y=4.1, yaw=yaw, length=L, width=W, type=AgentType.VEHICLE)]))[0]
    filled = img[agent_channel(3, AgentType.VEHICLE)].astype(bool)
    # the analytic outline in pixels (col, row), with the same heading-up map
    A = raster.world_to_pixel(np.zeros(3), CFG.high_res_ppm, CFG.size)
    corners = raster.box_corners(
        np.array([6.3]), np.array([4.1]), np.array([yaw]), np.array([L]), np.array([W])
    )[0]
    outline = corners @ A[:, :2].T + A[:, 2]
    rr, cc = np.mgrid[0 : CFG.size, 0 : CFG.size]
    centres = np.stack([cc.ravel(), rr.ravel()], -1).astype(float)
    inside = MplPath(outline).contains_points(centres).reshape(CFG.size, CFG.size)
    grown = MplPath(outline).contains_points(centres, radius=2.0).reshape(CFG.size, CFG.size)
    shrunk = MplPath(outline).contains_points(centres, radius=-2.0).reshape(CFG.size, CFG.size)
    # matplotlib's radius is signed by orientation; take the wider / narrower of the two
    wide, narrow = (grown, shrunk) if grown.sum() > shrunk.sum() else (shrunk, grown)
    assert not (filled & ~wide).any()  # nothing filled more than 1 px outside the outline
    assert not (narrow & ~filled).any()  # nothing left empty more than 1 px inside it
    assert inside.sum() > 100


def test_boxes_are_not_snapped_to_metres():
    """Moving a box by a quarter metre (1 px) moves it by about a pixel each time; the original's
    whole-metre snapping would not move it at all."""
    centroids = []
    for k in range(5):
        box = dict(x=10.0 + 0.25 * k, y=0.0, yaw=0.0, length=4.5, width=2.0, type=AgentType.VEHICLE)
        img = draw(scene([box]))
        centroids.append(np.nonzero(img[0, agent_channel(3, AgentType.VEHICLE)])[0].mean())
    steps = -np.diff(centroids)
    assert np.all(steps > 0) and sum(steps) == pytest.approx(4.0, abs=0.6)


def test_traffic_light_states_land_in_their_channels():
    lanes = [
        (MapType.LANE_CONNECTOR, f"c{k}", np.array([[-20.0 + 10 * k, -5.0], [-20.0 + 10 * k, 5.0]]))
        for k in range(4)
    ]
    states = np.tile(
        np.array(
            [[TrafficLight.GREEN, TrafficLight.RED, TrafficLight.YELLOW, TrafficLight.UNKNOWN]],
            np.int8,
        ),
        (T, 1),
    )
    tl = TrafficLights(lanes=np.arange(4, dtype=np.int32), states=states)
    img = draw(scene(elements=lanes, lights=tl, route_lanes=()))[0]
    A = raster.world_to_pixel(np.zeros(3), CFG.high_res_ppm, CFG.size)
    for k, state in enumerate(states[T0]):  # lane k crosses the view 10k - 20 m ahead: one row
        row = round(float((A @ np.array([-20.0 + 10 * k, 0.0, 1.0]))[1]))
        for s in range(4):
            on = img[LIGHTS + s][row - 1 : row + 2].any()
            assert on == (s == state), (k, s)
        assert img[ROAD_TYPES + MapType.LANE_CONNECTOR][row - 1 : row + 2].any()


def test_lights_follow_the_state_at_t0():
    lane = [(MapType.LANE_CONNECTOR, "c", np.array([[0.0, -5.0], [0.0, 5.0]]))]
    states = np.full((T, 1), TrafficLight.GREEN, np.int8)
    states[40:] = TrafficLight.RED
    s = scene(
        elements=lane,
        lights=TrafficLights(lanes=np.zeros(1, np.int32), states=states),
        route_lanes=(),
    )
    assert (
        draw(s, 30)[0, LIGHTS + TrafficLight.GREEN].any()
        and not draw(s, 30)[0, LIGHTS + TrafficLight.RED].any()
    )
    assert (
        draw(s, 50)[0, LIGHTS + TrafficLight.RED].any()
        and not draw(s, 50)[0, LIGHTS + TrafficLight.GREEN].any()
    )


def test_overlapping_areas_fill_as_a_union():
    square = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]])
    elements = [
        (MapType.ROADBLOCK, "a", square),
        (MapType.ROADBLOCK, "b", square + 5.0),
        (MapType.LANE, "l", np.array([[0.0, 0], [1.0, 0]])),
    ]
    img = draw(scene(elements=elements, route_lanes=(2,), route_blocks=(0, 1)))
    A = raster.world_to_pixel(np.zeros(3), CFG.high_res_ppm, CFG.size)
    col, row = (A @ np.array([7.5, 7.5, 1.0])).round().astype(int)  # inside both squares
    for channel in (ROAD_TYPES + MapType.ROADBLOCK, ROUTE):
        assert img[0, channel, row, col] == 1


def test_lines_are_two_pixels_wide_as_the_original():
    """A lane along +x is a vertical line in the heading-up view. It is drawn with OpenCV thickness
    2, like the route lane and a traffic light on a connector: the original's cv2.line(..., 2),
    which covers 3 px across (OpenCV's thickness t covers 2 floor(t / 2) + 1 px; 1 gives 1)."""
    lane = [(MapType.LANE, "l", np.array([[-50.0, 0.0], [50.0, 0.0]]))]
    states = np.full((T, 1), TrafficLight.RED, np.int8)
    tl = TrafficLights(lanes=np.zeros(1, np.int32), states=states)
    img = draw(scene(elements=lane, lights=tl))[0]
    for channel in (ROAD_TYPES + MapType.LANE, ROUTE_LANES, LIGHTS + TrafficLight.RED):
        widths = img[channel][20:200].sum(axis=1)  # pixels per image row along the lane
        assert set(widths.tolist()) == {3}, (channel, set(widths.tolist()))
    one_px = raster.rasterize(scene(elements=lane), T0, dataclasses.replace(CFG, line_px=1))
    assert set(one_px[0, ROAD_TYPES + MapType.LANE][20:200].sum(axis=1).tolist()) == {1}


@pytest.mark.parametrize(
    "kind",
    [
        MapType.INTERSECTION,
        MapType.STOP_LINE,
        MapType.CROSSWALK,
        MapType.WALKWAYS,
        MapType.CARPARK_AREA,
    ],
)
def test_polygons_are_outlines_except_the_filled_types(kind):
    """The original fills road types 5, 17, 18, 19 only; other polygons are 2 px closed outlines.
    `polygons="filled"` fills them all (the documented option)."""
    square = np.array([[2.0, -5.0], [12.0, -5.0], [12.0, 5.0], [2.0, 5.0]])
    elements = [(kind, "p", square), (MapType.ROADBLOCK, "r", square)]
    A = raster.world_to_pixel(np.zeros(3), CFG.high_res_ppm, CFG.size)
    col, row = (A @ np.array([7.0, 0.0, 1.0])).round().astype(int)  # the centre
    edge_col, edge_row = (A @ np.array([12.0, 0.0, 1.0])).round().astype(int)  # the far edge
    img = draw(scene(elements=elements, route_lanes=()))[0]
    assert img[ROAD_TYPES + kind, row, col] == 0  # hollow
    assert img[ROAD_TYPES + kind, edge_row - 1 : edge_row + 2, edge_col].any()  # outlined
    ring = img[ROAD_TYPES + kind].sum()
    assert 0.8 * 4 * 40 * 3 < ring < 1.2 * 4 * 40 * 3  # a 40 px square's perimeter x 3 px
    assert img[ROAD_TYPES + MapType.ROADBLOCK, row, col] == 1  # filled
    filled = raster.rasterize(
        scene(elements=elements, route_lanes=()), T0, dataclasses.replace(CFG, polygons="filled")
    )[0]
    assert filled[ROAD_TYPES + kind, row, col] == 1
    with pytest.raises(ValueError, match="polygons must be"):
        raster.RasterConfig(polygons="hollow")


def test_pack_unpack_identity():
    rng = np.random.default_rng(0)
    bits = rng.integers(0, 2, (3, DISTINCT, 224, 224)).astype(np.uint8)
    packed = raster.pack(bits)
    assert packed.shape == (3, DISTINCT, 224, 28) and packed.dtype == np.uint8
    assert np.array_equal(raster.unpack(packed), bits.astype(bool))
    import jax.numpy as jnp

    assert np.array_equal(np.asarray(raster.unpack(jnp.asarray(packed))), bits.astype(bool))
    frames = np.asarray(raster.frame_images(jnp.asarray(packed)))  # [3, 4, 224, 224, 34]
    assert frames.shape == (3, 4, 224, 224, 34)
    for f in range(4):
        assert np.array_equal(
            frames[:, f, ..., :MAP_CHANNELS],
            bits[:, :MAP_CHANNELS].transpose(0, 2, 3, 1).astype(bool),
        )
        agents = bits[:, MAP_CHANNELS + 8 * f : MAP_CHANNELS + 8 * (f + 1)].transpose(0, 2, 3, 1)
        assert np.array_equal(frames[:, f, ..., MAP_CHANNELS:], agents.astype(bool))


def test_host_to_device_bytes_packed_vs_unpacked():
    s = synthetic.generate(4)
    packed = raster.Rasterizer()(s, 60)
    frame_images_bytes = 2 * 4 * 34 * 224 * 224  # bool frame images, what the original ships
    assert packed.nbytes == 2 * DISTINCT * 224 * 28 == 727_552
    assert frame_images_bytes / packed.nbytes > 18


REAL = [AV2_FORECASTING, AV2_SENSOR, NUSCENES / "nuscenes_2/0.pkl", NUSCENES / "nuscenes_2/1.pkl"]


def read(p):
    return scenarionet.read(p) if str(p).endswith(".pkl") else av2.read(p)


@pytest.mark.parametrize("path", REAL, ids=lambda p: p.name)
def test_real_logs_fill_route_lane_and_agent_channels(path):
    s = read(path)
    img = draw(s, 20 if s.num_steps < 130 else 60)
    for canvas in (0, 1):
        assert img[canvas, ROUTE].sum() > 100 and img[canvas, ROUTE_LANES].sum() > 20
        assert img[canvas, ROAD_TYPES + MapType.LANE].sum() > 50
        assert img[canvas, ROAD_TYPES + MapType.DRIVABLE_AREA].sum() > 1000
        assert img[canvas, agent_channel(3, AgentType.VEHICLE)].sum() > 0
        assert img[canvas, agent_channel(3, raster.AGENT_CHANNELS - 1)].sum() > 0  # the ego
    ego = img[0, agent_channel(3, raster.AGENT_CHANNELS - 1)]
    assert ego[112, 112] == 1  # centred on the ego


@pytest.mark.parametrize(
    "source", ["synthetic-3", "synthetic-8", "av2-forecasting", "av2-sensor", "nuscenes"]
)
def test_fast_rasterizer_equals_the_reference(source):
    s = {
        "synthetic-3": lambda: synthetic.generate(3),
        "synthetic-8": lambda: synthetic.generate(8),
        "av2-forecasting": lambda: av2.read(AV2_FORECASTING),
        "av2-sensor": lambda: av2.read(AV2_SENSOR),
        "nuscenes": lambda: scenarionet.read(NUSCENES / "nuscenes_2/1.pkl"),
    }[source]()
    t0 = 20 if s.num_steps < 130 else 70
    fast = raster.frame_images(raster.Rasterizer()(s, t0))  # [2, F, H, W, 34]
    ref = rasterize_frames(s, t0).transpose(0, 1, 3, 4, 2).astype(bool)
    assert np.array_equal(fast, ref)


def test_plan_round_trips_and_reuses():
    s = synthetic.generate(8)
    plan = raster.prepare_map(s)
    back = raster.PreparedMap.from_arrays(plan.to_arrays())
    assert back.style == plan.style == raster.RasterConfig().plan_style
    a = raster.Rasterizer()(s, 60, prepared=back)
    assert np.array_equal(a, raster.Rasterizer()(s, 60))
    assert raster.PreparedMap.from_arrays({}) is None
