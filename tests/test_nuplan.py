"""The nuPlan reader on a log and a map the tests make (tests/helpers/nuplan_fixture.py, not real
nuPlan data): positions, headings, 20 -> 10 Hz, boxes, categories, lights, route, speed limits, the
devkit's scenario listing, pixels of its raster, errors that name file, table and row, and the
cache build over processes."""

import shutil
import sqlite3
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent / "helpers"))

import nuplan_fixture as nf

from str2_jax.data import cache, raster
from str2_jax.data.cache_source import ScenarioCache
from str2_jax.data.scenario import AgentType, MapType, ScenarioError, TrafficLight
from str2_jax.data.sources import nuplan


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("nuplan")
    db = nf.write_log(root / "data" / "splits" / "mini" / "log1.db")
    maps = nf.write_maps(root / "maps")
    (scenario,) = [s for _, s in nuplan.read_log(db, maps)]
    return db, maps, scenario


def test_ego_agents_and_resampling(world):
    _, _, s = world
    anchor_t = nf.frame_time(nf.ANCHOR)
    t = anchor_t - 5.0 + np.arange(171) * 0.1  # 2 s of history + 3 s before the tag .. 12 s after
    assert s.num_steps == 171 and np.allclose(s.timestamps, np.arange(171) * 0.1)
    a = s.agents
    # the ego: rear axle -> centre 1.461 m ahead; its first position is the origin
    origin_x = -80.0 + 10.0 * t[0] + 1.461
    assert s.metadata.origin_xy == pytest.approx((nf.BASE[0] + origin_x, nf.BASE[1]), abs=1e-6)
    assert np.allclose(a.x[a.ego], 10.0 * (t - t[0]), atol=1e-4)
    assert np.allclose(a.y[a.ego], 0.0) and np.allclose(a.yaw[a.ego], 0.0)
    assert np.allclose(a.vx[a.ego], 10.0) and np.allclose(a.vy[a.ego], 0.0)
    assert (a.length[a.ego, 0], a.width[a.ego, 0]) == pytest.approx((5.176, 2.297))
    by_id = {str(i): k for k, i in enumerate(a.ids)}
    A, B, P = (by_id[nf.token(1, 4, k).hex()] for k in range(3))
    assert a.types[A] == a.types[B] == AgentType.VEHICLE and a.types[P] == AgentType.PEDESTRIAN
    assert np.allclose(a.x[A], 150.0 + 8.0 * (t - 15.0) - origin_x, atol=1e-4)
    assert np.allclose(a.yaw[A], -0.05) and np.allclose(a.vx[A], 8.0)
    assert (a.length[A, 0], a.width[A, 0]) == pytest.approx((4.5, 2.0))  # length along yaw
    # B is parked from 10 s to 25 s (steps 0 .. 100 here), with no velocity logged
    assert np.array_equal(np.flatnonzero(a.valid[B]), np.arange(101))
    assert np.allclose(a.x[B, :101], 50.0 - origin_x) and np.allclose(a.y[B, :101], 6.0)
    assert np.allclose(a.yaw[B, :101], np.pi / 2) and np.allclose(a.vx[B], 0.0)
    # the pedestrian crosses from 15 s to 31 s
    assert np.array_equal(np.flatnonzero(a.valid[P]), np.arange(161))
    assert np.allclose(a.y[P, :161], -8.0 + (t[:161] - 15.0), atol=1e-4)
    assert np.allclose(a.vy[P, :161], 1.0)
    assert s.metadata.scenario_id == nf.token(1, 7, nf.ANCHOR).hex()
    assert s.metadata.scenario_type == nf.TAG and s.metadata.location == nf.LOCATION


def test_map_route_speed_limits_and_lights(world):
    _, _, s = world
    m = s.map
    ox = s.metadata.origin_xy[0] - nf.BASE[0]
    element = {str(i): k for k, i in enumerate(m.ids)}
    lane1, lane2, conn = element["lane:1"], element["lane:2"], element["lane_connector:50"]
    assert [MapType(m.types[k]) for k in (lane1, lane2, conn)] == [
        MapType.LANE, MapType.LANE, MapType.LANE_CONNECTOR,
    ]  # fmt: skip
    # lon/lat in the file, back to UTM: a round trip well under a millimetre
    assert np.allclose(m.element(lane1), [[-100 - ox, 0], [-ox, 0], [100 - ox, 0]], atol=1e-3)
    assert m.speed_limit[[lane1, conn, lane2]] == pytest.approx([15.0, 10.0, 20.0])
    assert list(m.successors_of(lane1)) == [conn] and list(m.successors_of(conn)) == [lane2]
    assert np.allclose(m.element(m.left_boundary[lane1])[:, 1], 1.75, atol=1e-3)
    assert np.allclose(m.element(m.right_boundary[lane1])[:, 1], -1.75, atol=1e-3)
    lane3 = element["lane:3"]  # lane_index 1 of lane group 100: lane 1's right neighbour
    assert (m.right_neighbour[lane1], m.left_neighbour[lane3]) == (lane3, lane1)
    assert m.left_neighbour[lane1] == m.right_neighbour[lane3] == m.left_neighbour[lane2] == -1
    assert m.left_boundary[lane3] == m.right_boundary[lane1]  # one element per boundary fid
    rb = [element[f"lane_groups_polygons:{f}"] for f in (100, 101)]
    rbc = element["lane_group_connectors:300"]
    assert m.parent[lane1] == rb[0] and m.parent[lane2] == rb[1] and m.parent[conn] == rbc
    assert list(s.route.roadblocks) == [rb[0], rbc, rb[1]]  # scene.roadblock_ids "100 300 101"
    assert list(s.route.lanes) == [lane1, lane3, conn, lane2]  # every lane of each roadblock
    kinds = {MapType(t) for t in m.types}
    assert {
        MapType.CROSSWALK,
        MapType.STOP_LINE,
        MapType.INTERSECTION,
        MapType.DRIVABLE_AREA,
    } <= kinds
    # lights: green before 22 s, yellow to 25 s, red after; the frame at 30 s has no row
    tl = s.traffic_lights
    assert list(tl.lanes) == [conn]
    t = nf.frame_time(nf.ANCHOR) - 5.0 + np.arange(171) * 0.1
    want = np.where(
        t < 22 - 1e-6,
        TrafficLight.GREEN,
        np.where(t < 25 - 1e-6, TrafficLight.YELLOW, TrafficLight.RED),
    )
    want[np.isclose(t, 30.0)] = TrafficLight.UNKNOWN
    assert np.array_equal(tl.states[:, 0], want)


def test_raster_pixels_by_hand(world):
    _, _, s = world
    t0 = 20  # t = 17 s: the ego centre at UTM x = 91.461 (relative to BASE), heading +x
    img = raster.rasterize(s, t0)[0]  # high-res: 4 px/m, forward = up
    row = lambda ahead_m: 112 - 4 * ahead_m  # noqa: E731
    col = lambda left_m: 112 - 4 * left_m  # noqa: E731
    ego_x = 91.461
    lane, conn = raster.ROAD_TYPES + MapType.LANE, raster.ROAD_TYPES + MapType.LANE_CONNECTOR
    assert (
        img[lane, round(row(3)), 112] and not img[lane, round(row(13)), 112]
    )  # lane 1 ends at 100
    assert img[conn, round(row(13)), 112] and not img[conn, round(row(3)), 112]
    # the stop polygon x 97 .. 99 is an outline: its edges are drawn, its inside is not
    stop = raster.ROAD_TYPES + MapType.STOP_LINE
    assert img[stop, round(row(97 - ego_x)), 112] and img[stop, round(row(99 - ego_x)), 112]
    assert not img[stop, round(row(98 - ego_x)), 112]
    cross = raster.ROAD_TYPES + MapType.CROSSWALK
    assert (
        img[cross, round(row(102 - ego_x)), col(0)] and img[cross, round(row(104 - ego_x)), col(-8)]
    )
    assert not img[cross, round(row(104 - ego_x)), col(0)]
    # the route's roadblock filled over its lanes (y -5.25 .. 1.75 m), not 3 m to the left
    assert img[raster.ROUTE, 112, 112] and img[raster.ROUTE, 112, col(-4)]
    assert not img[raster.ROUTE, 112, col(3)]
    # at 17 s the light is green on the connector
    assert img[raster.LIGHTS + TrafficLight.GREEN, round(row(110 - ego_x)), 112]
    assert not img[raster.LIGHTS + TrafficLight.RED].any()
    # the pedestrian at (104, -6) at 17 s, in the t0 frame's pedestrian channel
    ped = raster.MAP_CHANNELS + 3 * raster.AGENT_CHANNELS + AgentType.PEDESTRIAN
    assert img[ped, round(row(104 - ego_x)), col(-6)] and img[ped].sum() < 20


def test_scenario_listing_follows_the_devkit(world, tmp_path):
    db, _, _ = world
    log = nuplan.Log(str(db))
    try:
        # frame 400's two tags: the larger type; 420 repeats it within 15 s; 40 is in scene-0
        assert log.select(nuplan.ScenarioFilter()) == [(nf.ANCHOR, nf.TAG)]
        assert log.select(nuplan.ScenarioFilter(timestamp_threshold_s=0.5)) == [
            (nf.ANCHOR, nf.TAG), (420, nf.TAG),
        ]  # fmt: skip
        assert log.select(nuplan.ScenarioFilter(types=frozenset(["stationary"]))) == []
        tokens = tmp_path / "tokens.txt"
        tokens.write_text(f"# two frames of scene-2, one of scene-0\n{nf.token(1, 7, 330).hex()}\n"
                          f"{nf.token(1, 7, 400).hex()}\n{nf.token(1, 7, 40).hex()}\n")  # fmt: skip
        f = nuplan.ScenarioFilter.from_args(str(tokens), None)
        assert log.select(f) == [(330, "unknown"), (400, nf.TAG)]
    finally:
        log.close()
    val14 = nuplan.ScenarioFilter.from_args("val14", "a,b")
    assert val14.identity()["num_tokens"] == 1118 and val14.types == {"a", "b"}
    assert nuplan.ScenarioFilter.from_args("test14_hard", None).identity()["num_tokens"] == 272
    with pytest.raises(SystemExit, match="neither a split"):
        nuplan.ScenarioFilter.from_args("val15", None)


def _damage(kind: str, db: Path, maps: Path, out: Path) -> tuple[Path, Path]:
    copy = out / "log.db"
    shutil.copy(db, copy)
    if kind == "truncated":
        copy.write_bytes(db.read_bytes()[:3000])
        return copy, maps
    if kind == "map table":
        maps = Path(shutil.copytree(maps, out / "maps"))
        con = sqlite3.connect(next(maps.rglob("map.gpkg")))
        con.execute("DROP TABLE lane_connectors")
        con.commit()
        con.close()
        return copy, maps
    con = sqlite3.connect(copy)
    if kind == "missing table":
        con.execute("DROP TABLE ego_pose")
    elif kind == "map absent":
        con.execute("UPDATE log SET map_version = 'sg-one-north'")
    elif kind == "timestamps":
        a, b = (nf.token(1, 7, i) for i in (100, 101))
        con.execute("UPDATE lidar_pc SET timestamp = ? WHERE token = ?", (nf.frame_us(102), a))
        con.execute("UPDATE lidar_pc SET timestamp = ? WHERE token = ?", (nf.frame_us(99), b))
    con.commit()
    con.close()
    return copy, maps


@pytest.mark.parametrize(
    "kind, field, text",
    [
        ("missing table", "table ego_pose", "missing table"),
        ("map absent", "log.map_version", "no map for location 'sg-one-north'"),
        ("timestamps", "lidar_pc.timestamp", "not increasing"),
        ("truncated", "<database>", "not a readable nuPlan log"),
        ("map table", "table lane_connectors", "missing table"),
    ],
)
def test_bad_input_names_file_table_and_row(world, tmp_path, kind, field, text):
    db, maps, _ = world
    bad, maps = _damage(kind, db, maps, tmp_path)
    (_, error), *_ = list(nuplan.read_log(bad, maps))
    assert isinstance(error, ScenarioError)
    named = next(maps.rglob("map.gpkg")) if kind == "map table" else bad
    assert error.file == str(named) and error.field == field and text in error.problem
    if kind == "timestamps":
        assert error.record == f"lidar_pc {nf.token(1, 7, 101).hex()}"


def test_cache_build_with_workers_is_the_same_bytes(world, tmp_path, capsys):
    db, maps, _ = world
    data = tmp_path / "data"
    data.mkdir()
    shutil.copy(db, data / "a.db")
    nf.write_log(data / "b.db", log=2)
    args = ["--source", "nuplan", "--input", str(data), "--maps", str(maps), "--shards", "2"]
    assert cache.main([*args, "--output", str(tmp_path / "one")]) == 0
    assert "scenarios/s" in capsys.readouterr().err
    assert cache.main([*args, "--output", str(tmp_path / "two"), "--workers", "2"]) == 0
    one, two = ({p.name: p.read_bytes() for p in (tmp_path / d).iterdir()} for d in ("one", "two"))
    assert one == two
    c = ScenarioCache(tmp_path / "one")
    assert len(c) == 2 and {c.scenario(k).metadata.source for k in range(2)} == {"nuplan"}
    assert c.manifest["settings"]["scenario_filter"]["name"] is None
