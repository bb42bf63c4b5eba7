"""The readers on real recorded logs (tests/fixtures/real, licences beside them)."""

import collections
import json
import os
import pickle
import shutil

import numpy as np
import pyarrow.feather as feather
import pytest
from conftest import AV2_FORECASTING, AV2_SENSOR, NUSCENES, SHARED_DATA

from str2_jax.data import geometry
from str2_jax.data.scenario import AgentType, MapType, ScenarioError, TrafficLight
from str2_jax.data.sources import av2, scenarionet

NUSCENES_FILES = sorted(scenarionet.find_inputs(NUSCENES))
ALL_FIXTURES = [AV2_FORECASTING, AV2_SENSOR, *NUSCENES_FILES]


def read_any(path):
    return scenarionet.read(path) if str(path).endswith(".pkl") else av2.read(path)


@pytest.fixture(scope="module")
def forecasting():
    return av2.read(AV2_FORECASTING)


@pytest.fixture(scope="module")
def sensor():
    return av2.read(AV2_SENSOR)


# ---------------------------------------------------------------------- Argoverse 2
def test_forecasting_scenario_shape_and_types(forecasting):
    s = forecasting
    assert s.num_steps == 110 and s.agents.num == 58
    assert s.agents.ids[s.agents.ego] == "AV"
    counts = collections.Counter(AgentType(t).name for t in s.agents.types)
    # vehicle 32 (incl. the AV), pedestrian 12, riderless_bicycle 4 -> BICYCLE, static 8 + background 2
    assert counts == {"VEHICLE": 32, "PEDESTRIAN": 12, "BICYCLE": 4, "GENERIC_STATIC": 10}
    assert s.agents.valid[s.agents.ego].all()
    assert s.metadata.location == "austin"
    assert np.allclose(s.ego_xy()[0], 0.0, atol=1e-3)  # the world frame starts at the ego


def test_forecasting_matches_the_parquet(forecasting):
    import pyarrow.parquet as pq

    t = pq.read_table(next(AV2_FORECASTING.glob("*.parquet"))).to_pydict()
    rows = [i for i, tid in enumerate(t["track_id"]) if tid == "AV"]
    k = rows[37]
    ox, oy = forecasting.metadata.origin_xy
    step = t["timestep"][k]
    e = forecasting.agents.ego
    assert forecasting.agents.x[e, step] == pytest.approx(t["position_x"][k] - ox, abs=1e-3)
    assert forecasting.agents.y[e, step] == pytest.approx(t["position_y"][k] - oy, abs=1e-3)
    assert forecasting.agents.yaw[e, step] == pytest.approx(t["heading"][k], abs=1e-6)


def test_forecasting_map(forecasting):
    m = forecasting.map
    archive = json.loads(next(AV2_FORECASTING.glob("log_map_archive_*.json")).read_text())
    n_lanes = len(m.of_type(MapType.LANE, MapType.LANE_CONNECTOR))
    assert n_lanes == len(archive["lane_segments"]) == 71
    assert len(m.of_type(MapType.CROSSWALK)) == 6
    assert len(m.of_type(MapType.DRIVABLE_AREA)) == 2
    lanes = m.of_type(MapType.LANE, MapType.LANE_CONNECTOR)
    assert (m.left_boundary[lanes] >= 0).all() and (m.parent[lanes] >= 0).all()
    assert len(forecasting.route.lanes) >= 1 and len(forecasting.route.roadblocks) >= 1


def test_sensor_log(sensor):
    s = sensor
    assert s.num_steps == 155 and s.metadata.source == "av2-sensor"
    ann = feather.read_table(AV2_SENSOR / "annotations.feather").to_pydict()
    uuids = collections.defaultdict(set)
    for u, c in zip(ann["track_uuid"], ann["category"], strict=True):
        uuids[c].add(u)
    assert s.agents.num == len({u for us in uuids.values() for u in us}) + 1  # + the ego
    counts = collections.Counter(AgentType(t).name for t in s.agents.types)
    assert counts["BARRIER"] == len(uuids["BOLLARD"])
    assert counts["CONE"] == len(uuids["CONSTRUCTION_CONE"])
    vehicles = sum(
        len(uuids[c]) for c in ("REGULAR_VEHICLE", "BUS", "BOX_TRUCK", "LARGE_VEHICLE", "TRUCK")
    )
    assert counts["VEHICLE"] == vehicles + 1
    # The sensor-log map has no centerlines: they are built midway between the two boundaries.
    # Arc-length averaging (as the AV2 API does) drifts where a lane tapers, so this is checked
    # over all centerline points rather than per lane.
    m = s.map
    offsets, widths = [], []
    for lane in m.of_type(MapType.LANE, MapType.LANE_CONNECTOR):
        center = m.element(int(lane)).astype(np.float64)
        dense = [
            geometry.resample_polyline(m.element(int(b)).astype(np.float64), 400)
            for b in (m.left_boundary[lane], m.right_boundary[lane])
        ]
        d_left, d_right = (np.linalg.norm(center[:, None] - d[None], axis=-1).min(1) for d in dense)
        offsets.append(np.abs(d_left - d_right))
        widths.append(d_left + d_right)
    offsets, widths = np.concatenate(offsets), np.concatenate(widths)
    assert np.quantile(offsets, 0.9) < 0.3
    assert np.median(widths) == pytest.approx(3.5, abs=0.8) and widths.max() < 10.0


def test_sensor_boxes_move_the_way_they_face(sensor):
    """Velocity (finite differences of city-frame positions) agrees with the box heading: this
    fails if the ego-to-city transform or the yaw composition is wrong."""
    a = sensor.agents
    moving = (a.types == AgentType.VEHICLE) & a.valid.all(axis=1)
    speed = np.hypot(a.vx, a.vy)
    sel = moving[:, None] & (speed > 3.0)
    heading_of_motion = np.arctan2(a.vy, a.vx)[sel]
    err = np.abs((heading_of_motion - a.yaw[sel] + np.pi) % (2 * np.pi) - np.pi)
    err = np.minimum(err, np.pi - err)  # boxes are symmetric front/back
    assert sel.sum() > 100
    assert np.median(err) < np.deg2rad(5)


@pytest.mark.parametrize("path", ALL_FIXTURES, ids=lambda p: p.name)
def test_ego_inside_drivable_area(path):
    s = read_any(path)
    inside = geometry.points_in_drivable_area(s.map, s.ego_xy())
    assert inside.mean() >= 0.95
    assert len(s.route.lanes) >= 1


@pytest.mark.skipif(not SHARED_DATA.exists(), reason="../shared/data is not beside this checkout")
def test_every_shared_log_reads_and_stays_on_the_road():
    paths = av2.find_inputs(SHARED_DATA / "argoverse2") + scenarionet.find_inputs(
        SHARED_DATA / "nuscenes-mini-scenarionet"
    )
    assert len(paths) == 12
    for p in paths:
        s = read_any(p)
        assert geometry.points_in_drivable_area(s.map, s.ego_xy()).mean() >= 0.95, p


def test_truncated_parquet(tmp_path):
    d = tmp_path / AV2_FORECASTING.name
    shutil.copytree(AV2_FORECASTING, d)
    f = next(d.glob("*.parquet"))
    f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
    with pytest.raises(ScenarioError) as info:
        av2.read(d)
    assert info.value.file == str(f) and info.value.field == "<parquet>"
    assert "unreadable parquet" in str(info.value)


def test_map_json_with_a_missing_key(tmp_path):
    d = tmp_path / AV2_FORECASTING.name
    shutil.copytree(AV2_FORECASTING, d)
    f = next(d.glob("log_map_archive_*.json"))
    archive = json.loads(f.read_text())
    lane_id = sorted(archive["lane_segments"])[3]
    del archive["lane_segments"][lane_id]["left_lane_boundary"]
    f.write_text(json.dumps(archive))
    with pytest.raises(ScenarioError) as info:
        av2.read(d)
    assert info.value.file == str(f)
    assert info.value.field == f"lane_segments[{lane_id}].left_lane_boundary"
    assert "missing key" in str(info.value)


# ---------------------------------------------------------------------- ScenarioNet / nuScenes
@pytest.fixture(scope="module")
def nuscenes():
    return scenarionet.read(NUSCENES / "nuscenes_2/0.pkl")


def test_nuscenes_scene(nuscenes):
    s = nuscenes
    assert s.metadata.scenario_id == "scene-0757" and s.num_steps == 201
    assert s.metadata.source == "scenarionet:nuscenes"
    e = s.agents.ego
    assert s.agents.ids[e] == "ego"
    # the converter's swapped ego box is swapped back: Renault Zoe 4.08 x 1.73 m
    assert s.agents.length[e, 0] == pytest.approx(4.08) and s.agents.width[e, 0] == pytest.approx(
        1.73
    )
    counts = collections.Counter(AgentType(t).name for t in s.agents.types)
    assert counts == {"VEHICLE": 22, "PEDESTRIAN": 2, "BICYCLE": 1, "CONE": 5}
    m = s.map
    assert m.drivable_rule == 1  # even-odd over the road outline rings
    assert len(m.of_type(MapType.DRIVABLE_AREA)) > 0 and len(m.of_type(MapType.LANE)) > 0
    lanes = m.of_type(MapType.LANE, MapType.LANE_CONNECTOR)
    assert np.isfinite(m.speed_limit[lanes]).any()


def _scene_dict(T=120, nan=False, lights=False):
    """A small, valid ScenarioDescription-shaped dict (plain containers and numpy arrays)."""
    ts = np.arange(T) * 0.1
    pos = np.stack([ts * 10.0, np.zeros(T), np.zeros(T)], -1)
    if nan:
        pos[40, 0] = np.nan

    def track(kind, raw, p):
        return {
            "type": kind,
            "state": {
                "position": p,
                "heading": np.zeros(T),
                "velocity": np.tile([10.0, 0.0], (T, 1)),
                "valid": np.ones(T),
                "length": np.full((T, 1), 4.5),
                "width": np.full((T, 1), 1.9),
                "height": np.full((T, 1), 1.5),
            },
            "metadata": {"type": raw},
        }

    lane = np.stack([np.linspace(-50, 250, 301), np.zeros(301)], -1)
    sd = {
        "id": "crafted",
        "length": T,
        "metadata": {"dataset": "waymo", "sample_rate": 0.1, "ts": ts, "sdc_id": "ego", "map": "x"},
        "tracks": {"ego": track("VEHICLE", "", pos), "b": track("PEDESTRIAN", "", pos + [5, 3, 0])},
        "map_features": {
            "l1": {"type": "LANE_SURFACE_STREET", "polyline": lane, "speed_limit_mph": 25.0},
            "e1": {"type": "ROAD_EDGE_BOUNDARY", "polyline": lane + [0, 2]},
            "c1": {
                "type": "CROSSWALK",
                "polygon": np.array([[10, -3], [14, -3], [14, 3], [10, 3.0]]),
            },
        },
        "dynamic_map_states": {},
    }
    if lights:
        states = (
            ["LANE_STATE_GO"] * 40
            + ["LANE_STATE_CAUTION"] * 10
            + ["LANE_STATE_STOP"] * (T - 51)
            + ["LANE_STATE_UNKNOWN"]
        )
        sd["dynamic_map_states"] = {
            "7": {"type": "TRAFFIC_LIGHT", "lane": "l1", "state": {"object_state": states}}
        }
    return sd


def test_crafted_scenarionet_pickle_with_lights(tmp_path):
    f = tmp_path / "crafted.pkl"
    f.write_bytes(pickle.dumps(_scene_dict(lights=True)))
    s = scenarionet.read(f)
    assert s.metadata.source == "scenarionet:waymo"
    tl = s.traffic_lights
    assert tl.lanes.tolist() == [int(s.map.of_type(MapType.LANE, MapType.LANE_CONNECTOR)[0])]
    col = tl.states[:, 0]
    assert col[0] == TrafficLight.GREEN and col[45] == TrafficLight.YELLOW
    assert col[60] == TrafficLight.RED and col[-1] == TrafficLight.UNKNOWN
    lane = int(s.map.of_type(MapType.LANE, MapType.LANE_CONNECTOR)[0])
    assert s.map.speed_limit[lane] == pytest.approx(25.0 / 2.2369363)
    assert s.route.lanes.tolist() == [lane]


class _Exploit:
    """Unpickling this would create a file; the restricted unpickler must never call it."""

    def __init__(self, path):
        self.path = path

    def __reduce__(self):
        return (open, (self.path, "w"))


def test_pickle_with_a_foreign_class_is_refused_not_executed(tmp_path):
    marker = tmp_path / "pwned"
    sd = _scene_dict()
    sd["metadata"]["evil"] = _Exploit(str(marker))
    f = tmp_path / "evil.pkl"
    f.write_bytes(pickle.dumps(sd))
    with pytest.raises(ScenarioError) as info:
        scenarionet.read(f)
    assert "refused to load class" in str(info.value) and "open" in str(info.value)
    assert info.value.file == str(f) and info.value.field == "<pickle>"
    assert not marker.exists()


def test_pickle_with_nan_positions(tmp_path):
    f = tmp_path / "nan.pkl"
    f.write_bytes(pickle.dumps(_scene_dict(nan=True)))
    with pytest.raises(ScenarioError) as info:
        scenarionet.read(f)
    assert info.value.field == "tracks[ego].state.x" and "step 40" in str(info.value)


def test_scenario_shorter_than_ten_seconds(tmp_path):
    f = tmp_path / "short.pkl"
    f.write_bytes(pickle.dumps(_scene_dict(T=80)))
    with pytest.raises(ScenarioError) as info:
        scenarionet.read(f)
    assert info.value.field == "timestamps" and "shorter than" in str(info.value)
    assert info.value.record == "crafted"


def test_truncated_pickle(tmp_path):
    f = tmp_path / "cut.pkl"
    data = (NUSCENES / "nuscenes_2/0.pkl").read_bytes()
    f.write_bytes(data[: len(data) // 3])
    with pytest.raises(ScenarioError, match="unreadable pickle"):
        scenarionet.read(f)
    assert os.path.exists(f)


@pytest.mark.parametrize("protocol", [4, 5])
def test_pickle_with_a_memo_slot_far_ahead_is_refused_before_unpickling(tmp_path, protocol):
    """A flipped bit that turns a float into bytes can make the C unpickler read
    `LONG_BINPUT 1149583431` and allocate a memo table of gigabytes (a fuzzer hang): refused from
    the opcodes, while honest pickles still load (protocol 5 writes arrays through _frombuffer)."""
    sd = _scene_dict()
    good = tmp_path / "good.pkl"
    good.write_bytes(pickle.dumps(sd, protocol=protocol))
    assert scenarionet.safe_load(good).keys() == sd.keys()
    scenarionet.read(good).validate()
    bomb = tmp_path / "bomb.pkl"
    bomb.write_bytes(b"\x80\x02]r" + (1149583431).to_bytes(4, "little") + b".")  # [] put 1.1e9
    with pytest.raises(ScenarioError, match="memo slot 1149583431 at byte 3, after 0 objects"):
        scenarionet.read(bomb)
