"""Small nuPlan files made by the tests (not real nuPlan data): a 40 s log `.db` written with the
devkit's schema (nuplan/database/nuplan_db/test/minimal_db_test_utils.py, nuplan_db_orm/) and a
GeoPackage map of one location, with geometries stored as WGS84 lon/lat and a UTM `meta`
projection as the real maps have them.

The world, in UTM metres relative to BASE (zone 11N, EPSG:32611, Las Vegas):
- lane 1 (y = 0, x -100 .. 100, 15 m/s) and lane 3 on its right (y = -3.5, sharing boundary 202), connector 50 (x 100 .. 120, 10 m/s, traffic light), lane 2
  (x 120 .. 300, 20 m/s); roadblocks 100 and 101, roadblock connector 300, an intersection over
  the connector, a crosswalk at x 102 .. 106, a stop polygon at x 97 .. 99, a drivable area;
- the ego (rear axle) at x = -80 + 10 t, y = 0, heading +x, 10 m/s;
- vehicle A at x = 150 + 8 (t - 15), yaw -0.05, 4.5 x 2.0 m, all the time; vehicle B parked at
  (50, 6), yaw pi/2, 4.0 x 1.8 m, 10 s <= t <= 25 s, no velocity logged; a pedestrian crossing at
  x = 104, y = -8 + (t - 15), 15 s <= t <= 31 s;
- the light of connector 50: green before 22 s, yellow to 25 s, red after, and no row at 30 s;
- 5 scenes of 8 s (only scene-2 is valid for the devkit's listing), route "100 300 101";
- tags: frame 400 (t = 20 s) 'starting_straight_traffic_light_intersection_traversal' and
  'changing_lane'; frame 420 the first type again (within 15 s: not a second scenario); frame 40
  'stationary' (an invalid scene).
Frame i is at BASE_US + 50 000 i + 1000 ((i % 3) - 1) us: 20 Hz with 1 ms of jitter.
"""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path

import numpy as np

BASE = np.array([664_400.0, 3_999_300.0])
EPSG = 32611
LOCATION, VERSION = "us-nv-las-vegas-strip", "9.15.1915"
BASE_US = 1_620_000_000_000_000
FRAMES = 801  # 40 s at 20 Hz
SCENE_FRAMES = 160
ANCHOR = 400
TAG = "starting_straight_traffic_light_intersection_traversal"
CATEGORY_NAMES = ["vehicle", "bicycle", "pedestrian", "traffic_cone", "barrier", "czone_sign", "generic_object"]  # fmt: skip

LOG_SCHEMA = """
CREATE TABLE log (token BLOB NOT NULL, vehicle_name VARCHAR(64), date VARCHAR(64), timestamp INTEGER,
    logfile VARCHAR(64), location VARCHAR(64), map_version VARCHAR(64), PRIMARY KEY (token));
CREATE TABLE lidar (token BLOB NOT NULL, log_token BLOB NOT NULL, channel VARCHAR(64), model VARCHAR(64),
    translation BLOB, rotation BLOB, PRIMARY KEY (token));
CREATE TABLE lidar_pc (token BLOB NOT NULL, next_token BLOB, prev_token BLOB, ego_pose_token BLOB NOT NULL,
    lidar_token BLOB NOT NULL, scene_token BLOB, filename VARCHAR(128), timestamp INTEGER, PRIMARY KEY (token));
CREATE TABLE ego_pose (token BLOB NOT NULL, timestamp INTEGER, x FLOAT, y FLOAT, z FLOAT,
    qw FLOAT, qx FLOAT, qy FLOAT, qz FLOAT, vx FLOAT, vy FLOAT, vz FLOAT,
    acceleration_x FLOAT, acceleration_y FLOAT, acceleration_z FLOAT,
    angular_rate_x FLOAT, angular_rate_y FLOAT, angular_rate_z FLOAT,
    epsg INTEGER, log_token BLOB NOT NULL, PRIMARY KEY (token));
CREATE TABLE lidar_box (token BLOB NOT NULL, lidar_pc_token BLOB NOT NULL, track_token BLOB NOT NULL,
    next_token BLOB, prev_token BLOB, x FLOAT, y FLOAT, z FLOAT, width FLOAT, length FLOAT, height FLOAT,
    vx FLOAT, vy FLOAT, vz FLOAT, yaw FLOAT, confidence FLOAT, PRIMARY KEY (token));
CREATE TABLE track (token BLOB NOT NULL, category_token BLOB NOT NULL, width FLOAT, length FLOAT,
    height FLOAT, PRIMARY KEY (token));
CREATE TABLE category (token BLOB NOT NULL, name VARCHAR(64), description TEXT, PRIMARY KEY (token));
CREATE TABLE scene (token BLOB NOT NULL, log_token BLOB NOT NULL, name TEXT, goal_ego_pose_token BLOB,
    roadblock_ids TEXT, PRIMARY KEY (token));
CREATE TABLE scenario_tag (token BLOB NOT NULL, lidar_pc_token BLOB NOT NULL, type TEXT,
    agent_track_token BLOB, PRIMARY KEY (token));
CREATE TABLE traffic_light_status (token BLOB NOT NULL, lidar_pc_token BLOB NOT NULL,
    lane_connector_id INTEGER, status VARCHAR(8), PRIMARY KEY (token));
-- indexes on the frame keys, which the devkit's per-frame queries (and this reader's) select by
CREATE INDEX lidar_box_lidar_pc_token ON lidar_box (lidar_pc_token);
CREATE INDEX traffic_light_status_lidar_pc_token ON traffic_light_status (lidar_pc_token);
"""


def token(log: int, table: int, i: int) -> bytes:
    """An 8-byte token, unique per (log, table, i), like the devkit fixture's offset ranges."""
    return ((log << 48) | (table << 40) | i).to_bytes(8, "big")


def frame_time(i: int) -> float:
    """Nominal time (s) of frame i."""
    return i * 0.05


def frame_us(i: int) -> int:
    return BASE_US + 50_000 * i + 1000 * ((i % 3) - 1)


def light(t: float) -> str:
    return "green" if t < 22 else "yellow" if t < 25 else "red"


def write_log(path: Path, log: int = 1, parked: int = 0, tag_every: int = 0) -> Path:
    """The log `.db` (see the module docstring); `log` makes its tokens distinct from other logs'.
    For benchmarks: `parked` more parked vehicles along the road, and a tag on every `tag_every`-th
    frame of scene-2."""
    path.parent.mkdir(parents=True, exist_ok=True)
    con = sqlite3.connect(path)
    con.executescript(LOG_SCHEMA)
    T = lambda table, i: token(log, table, i)  # noqa: E731
    con.execute(
        "INSERT INTO log VALUES (?,?,?,?,?,?,?)",
        (T(1, 0), "veh-35", "2021.05.12", BASE_US, f"2021.05.12.22.00.38_veh-35_{log:05d}", "las_vegas", LOCATION),
    )  # fmt: skip
    con.execute(
        "INSERT INTO lidar VALUES (?,?,?,?,?,?)",
        (T(2, 0), T(1, 0), "MergedPointCloud", "m", b"", b""),
    )
    for c, name in enumerate(CATEGORY_NAMES):
        con.execute("INSERT INTO category VALUES (?,?,?)", (T(3, c), name, name))
    tracks = {"A": (0, 2.0, 4.5), "B": (0, 1.8, 4.0), "P": (2, 0.6, 0.6)}
    tracks |= {f"V{k}": (0, 1.9, 4.6) for k in range(parked)}
    for k, (cat, w, length) in enumerate(tracks.values()):
        con.execute("INSERT INTO track VALUES (?,?,?,?,?)", (T(4, k), T(3, cat), w, length, 1.5))
    for s in range(5):
        con.execute(
            "INSERT INTO scene VALUES (?,?,?,?,?)",
            (T(5, s), T(1, 0), f"scene-{s}", T(6, min((s + 1) * SCENE_FRAMES, FRAMES - 1)), "100 300 101"),
        )  # fmt: skip
    rows_pc, rows_ep, rows_box, rows_tl = [], [], [], []
    for i in range(FRAMES):
        t = frame_time(i)
        prev = T(7, i - 1) if i > 0 else None
        nxt = T(7, i + 1) if i < FRAMES - 1 else None
        scene = T(5, min(i // SCENE_FRAMES, 4))
        rows_pc.append(
            (T(7, i), nxt, prev, T(6, i), T(2, 0), scene, f"MergedPointCloud/{i}.pcd", frame_us(i))
        )
        x, y = BASE + [-80.0 + 10.0 * t, 0.0]
        rows_ep.append((T(6, i), frame_us(i) + 333, x, y, 0.0, 1.0, 0.0, 0.0, 0.0, 10.0, 0.0, 0.0,
                        0.0, 0.0, 0.0, 0.0, 0.0, 0.0, EPSG, T(1, 0)))  # fmt: skip
        boxes = [("A", 0, 150.0 + 8.0 * (t - 15.0), 0.0, -0.05, 8.0, 0.0)]
        if 10.0 <= t <= 25.0 + 1e-9:
            boxes.append(("B", 1, 50.0, 6.0, np.pi / 2, None, None))
        if 15.0 - 1e-9 <= t <= 31.0 + 1e-9:
            boxes.append(("P", 2, 104.0, -8.0 + (t - 15.0), np.pi / 2, 0.0, 1.0))
        boxes += [(f"V{k}", 3 + k, -90.0 + 6.0 * k, -4.0, 0.0, 0.0, 0.0) for k in range(parked)]
        for name, k, bx, by, yaw, vx, vy in boxes:
            _, w, length = tracks[name]
            gx, gy = BASE + [bx, by]
            rows_box.append((T(8, i * (len(tracks) + 1) + k), T(7, i), T(4, k), None, None, gx, gy, 0.0, w, length, 1.5,
                             vx, vy, 0.0, yaw, 1.0))  # fmt: skip
        if abs(t - 30.0) > 1e-9:
            rows_tl.append((T(9, i), T(7, i), 50, light(t)))
    con.executemany("INSERT INTO lidar_pc VALUES (?,?,?,?,?,?,?,?)", rows_pc)
    con.executemany(f"INSERT INTO ego_pose VALUES ({','.join('?' * 20)})", rows_ep)
    con.executemany(f"INSERT INTO lidar_box VALUES ({','.join('?' * 16)})", rows_box)
    con.executemany("INSERT INTO traffic_light_status VALUES (?,?,?,?)", rows_tl)
    tags = [(ANCHOR, TAG), (ANCHOR, "changing_lane"), (420, TAG), (40, "stationary")]
    if tag_every:
        tags += [(i, "bench") for i in range(2 * SCENE_FRAMES, 3 * SCENE_FRAMES, tag_every)]
    for k, (i, kind) in enumerate(tags):
        con.execute("INSERT INTO scenario_tag VALUES (?,?,?,?)", (T(10, k), T(7, i), kind, None))
    con.commit()
    con.close()
    return path


# ---------------------------------------------------------------------- the GeoPackage
GPKG_SCHEMA = """
CREATE TABLE gpkg_spatial_ref_sys (srs_name TEXT NOT NULL, srs_id INTEGER NOT NULL PRIMARY KEY,
  organization TEXT NOT NULL, organization_coordsys_id INTEGER NOT NULL, definition TEXT NOT NULL,
  description TEXT);
CREATE TABLE gpkg_contents (table_name TEXT NOT NULL PRIMARY KEY, data_type TEXT NOT NULL,
  identifier TEXT UNIQUE, description TEXT DEFAULT '', last_change DATETIME NOT NULL DEFAULT
  (strftime('%Y-%m-%dT%H:%M:%fZ','now')), min_x DOUBLE, min_y DOUBLE, max_x DOUBLE, max_y DOUBLE,
  srs_id INTEGER);
CREATE TABLE gpkg_geometry_columns (table_name TEXT NOT NULL, column_name TEXT NOT NULL,
  geometry_type_name TEXT NOT NULL, srs_id INTEGER NOT NULL, z TINYINT NOT NULL, m TINYINT NOT NULL,
  CONSTRAINT pk_geom_cols PRIMARY KEY (table_name, column_name));
CREATE TABLE meta (fid INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL, key TEXT, value TEXT);
"""


def rect(x0, x1, y0, y1) -> list[tuple[float, float]]:
    return [(x0, y0), (x1, y0), (x1, y1), (x0, y1), (x0, y0)]


#: layer -> (geometry type, {column: SQL type}, rows of (fid, points (UTM m rel. BASE), {column: value}))
LAYERS = {
    "lanes_polygons": ("POLYGON", {"lane_fid": "INTEGER", "lane_group_fid": "INTEGER", "lane_index": "INTEGER",
                                   "left_boundary_fid": "INTEGER", "right_boundary_fid": "INTEGER", "speed_limit_mps": "REAL"}, [
        (1, rect(-100, 100, -1.75, 1.75), dict(lane_fid=1, lane_group_fid=100, lane_index=0, left_boundary_fid=201, right_boundary_fid=202, speed_limit_mps=15.0)),
        (2, rect(120, 300, -1.75, 1.75), dict(lane_fid=2, lane_group_fid=101, lane_index=0, left_boundary_fid=203, right_boundary_fid=204, speed_limit_mps=20.0)),
        (3, rect(-100, 100, -5.25, -1.75), dict(lane_fid=3, lane_group_fid=100, lane_index=1, left_boundary_fid=202, right_boundary_fid=205, speed_limit_mps=15.0)),
    ]),
    "baseline_paths": ("LINESTRING", {"lane_fid": "INTEGER", "lane_connector_fid": "INTEGER"}, [
        (11, [(-100, 0), (0, 0), (100, 0)], dict(lane_fid=1, lane_connector_fid=None)),
        (12, [(100, 0), (110, 0), (120, 0)], dict(lane_fid=None, lane_connector_fid=50)),
        (13, [(120, 0), (300, 0)], dict(lane_fid=2, lane_connector_fid=None)),
        (14, [(-100, -3.5), (100, -3.5)], dict(lane_fid=3, lane_connector_fid=None)),
    ]),
    "lane_connectors": ("LINESTRING", {"exit_lane_fid": "INTEGER", "entry_lane_fid": "INTEGER",
                                       "lane_group_connector_fid": "INTEGER", "speed_limit_mps": "REAL",
                                       "traffic_light_stop_line_fids": "TEXT"}, [
        (50, [(100, 0), (120, 0)], dict(exit_lane_fid=1, entry_lane_fid=2, lane_group_connector_fid=300, speed_limit_mps=10.0, traffic_light_stop_line_fids="600")),
    ]),
    "lane_groups_polygons": ("POLYGON", {}, [(100, rect(-100, 100, -5.25, 1.75), {}), (101, rect(120, 300, -1.75, 1.75), {})]),
    "lane_group_connectors": ("POLYGON", {"from_lane_group_fid": "INTEGER", "to_lane_group_fid": "INTEGER"}, [
        (300, rect(100, 120, -1.75, 1.75), dict(from_lane_group_fid=100, to_lane_group_fid=101)),
    ]),
    "boundaries": ("LINESTRING", {}, [
        (201, [(-100, 1.75), (100, 1.75)], {}), (202, [(-100, -1.75), (100, -1.75)], {}),
        (203, [(120, 1.75), (300, 1.75)], {}), (204, [(120, -1.75), (300, -1.75)], {}),
        (205, [(-100, -5.25), (100, -5.25)], {}),
    ]),
    "intersections": ("POLYGON", {}, [(400, rect(100, 120, -10, 10), {})]),
    "crosswalks": ("POLYGON", {}, [(500, rect(102, 106, -8, 8), {})]),
    "stop_polygons": ("POLYGON", {"stop_polygon_type_fid": "INTEGER"}, [(600, rect(97, 99, -1.75, 1.75), dict(stop_polygon_type_fid=2))]),
    "generic_drivable_areas": ("POLYGON", {}, [(700, rect(-100, 300, -5, 5), {})]),
}  # fmt: skip


def write_maps(root: Path) -> Path:
    """MAPS_ROOT with nuplan-maps-v1.0.json and LOCATION/VERSION/map.gpkg; returns root."""
    import pyproj
    import shapely

    from str2_jax.data.sources.nuplan_map import blob_from_geometry

    gpkg = root / LOCATION / VERSION / "map.gpkg"
    gpkg.parent.mkdir(parents=True, exist_ok=True)
    (root / "nuplan-maps-v1.0.json").write_text(
        json.dumps({LOCATION: {"version": VERSION, "layers": {}}})
    )
    to_lonlat = pyproj.Transformer.from_crs(EPSG, 4326, always_xy=True)
    con = sqlite3.connect(gpkg)
    con.execute("PRAGMA application_id = 1196444487")
    con.execute("PRAGMA user_version = 10200")
    con.executescript(GPKG_SCHEMA)
    for srs_id, wkt in (
        (4326, pyproj.CRS.from_epsg(4326).to_wkt()),
        (EPSG, pyproj.CRS.from_epsg(EPSG).to_wkt()),
    ):
        con.execute(
            "INSERT INTO gpkg_spatial_ref_sys VALUES (?,?,?,?,?,?)",
            (f"EPSG:{srs_id}", srs_id, "EPSG", srs_id, wkt, ""),
        )
    con.execute(
        "INSERT INTO meta (key, value) VALUES ('projectedCoordSystem', ?)", (f"epsg:{EPSG}",)
    )
    con.execute(
        "INSERT INTO gpkg_contents (table_name, data_type, identifier) VALUES ('meta','attributes','meta')"
    )
    for name, (kind, columns, rows) in LAYERS.items():
        extra = "".join(f", {c} {t}" for c, t in columns.items())
        con.execute(
            f"CREATE TABLE {name} (fid INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL, geom {kind}{extra})"
        )
        con.execute(
            "INSERT INTO gpkg_contents (table_name, data_type, identifier, srs_id) VALUES (?,?,?,4326)",
            (name, "features", name),
        )
        con.execute(
            "INSERT INTO gpkg_geometry_columns VALUES (?,?,?,4326,0,0)", (name, "geom", kind)
        )
        for fid, points, values in rows:
            utm = np.asarray(points, np.float64) + BASE
            lon, lat = to_lonlat.transform(utm[:, 0], utm[:, 1])
            xy = np.column_stack([lon, lat])
            geom = shapely.Polygon(xy) if kind == "POLYGON" else shapely.LineString(xy)
            cols = ["fid", "geom", *columns]
            con.execute(
                f"INSERT INTO {name} ({', '.join(cols)}) VALUES ({','.join('?' * len(cols))})",
                (fid, blob_from_geometry(geom, 4326), *(values.get(c) for c in columns)),
            )
    con.commit()
    con.close()
    return root
