"""nuPlan's GeoPackage maps, read with `sqlite3` and shapely (no GDAL), cropped into `MapData`.

Layout (nuplan-devkit's NUPLAN_MAPS_ROOT):

    MAPS/nuplan-maps-v1.0.json                       {"<location>": {"version": "9.15.1915", ...}}
    MAPS/<location>/<version>/map.gpkg               one GeoPackage per location

A GeoPackage is SQLite: every layer is a table whose geometry column holds a GeoPackage blob (the
"GP" header, an optional envelope, then WKB; OGC 12-128r18 section 2.1.3). Each layer is read once
per process (`load_map`, cached per file), its geometries moved to the map's projected frame (the
`meta` table's `projectedCoordSystem`, a UTM zone, as the devkit's `to_crs` does) and indexed in an
STRtree; a scenario takes the elements whose bounding boxes meet its crop box (`crop`).

What becomes which MapType (nuPlan's SemanticMapLayer numbering, which MapType follows):
- LANE: a lane's baseline path (`baseline_paths` row with `lane_fid`), with `speed_limit_mps`, its
  roadblock (`lane_group_fid` -> ROADBLOCK), its left / right boundaries (BOUNDARIES) and its left /
  right neighbours (the lanes of its lane group with `lane_index` - 1 / + 1, as the devkit);
- LANE_CONNECTOR: a connector's baseline path (`lane_connector_fid`, else its own line), parent
  `lane_group_connector_fid` -> ROADBLOCK_CONNECTOR; successors: a lane's connectors are those whose
  `exit_lane_fid` is the lane, a connector's successor is its `entry_lane_fid` lane;
- ROADBLOCK (`lane_groups_polygons`), ROADBLOCK_CONNECTOR (`lane_group_connectors`), INTERSECTION,
  STOP_LINE (`stop_polygons`; TURN_STOP where `stop_polygon_type_fid` is 3), CROSSWALK, WALKWAYS,
  CARPARK_AREA: polygon exteriors;
- DRIVABLE_AREA: `road_segments`, `intersections`, `generic_drivable_areas` and `carpark_areas`, the
  devkit's synthesised drivable_area layer, under DrivableRule.UNION.
Multi-part polygons become one element per part.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import sqlite3
import struct
from pathlib import Path

import numpy as np

from str2_jax.data.scenario import DrivableRule, MapData, MapType, ScenarioError, build_map

MAPS_VERSION = "nuplan-maps-v1.0"
TURN_STOP_TYPE = 3  # nuPlan StopLineType.TURN_STOP
_ENVELOPE_BYTES = {0: 0, 1: 32, 2: 48, 3: 48, 4: 64}

#: layer -> the attribute columns read; the first six layers must be present.
LAYERS: dict[str, tuple[str, ...]] = {
    "lanes_polygons": ("lane_fid", "lane_group_fid", "lane_index", "left_boundary_fid", "right_boundary_fid", "speed_limit_mps"),
    "baseline_paths": ("lane_fid", "lane_connector_fid"),
    "lane_connectors": ("exit_lane_fid", "entry_lane_fid", "lane_group_connector_fid", "speed_limit_mps"),
    "lane_groups_polygons": (),
    "lane_group_connectors": (),
    "boundaries": (),
    "intersections": (),
    "stop_polygons": ("stop_polygon_type_fid",),
    "crosswalks": (),
    "walkways": (),
    "carpark_areas": (),
    "generic_drivable_areas": (),
    "road_segments": (),
}  # fmt: skip
REQUIRED_LAYERS = tuple(LAYERS)[:6]
POLYGON_LAYERS = {
    "lane_groups_polygons": MapType.ROADBLOCK,
    "lane_group_connectors": MapType.ROADBLOCK_CONNECTOR,
    "intersections": MapType.INTERSECTION,
    "stop_polygons": MapType.STOP_LINE,
    "crosswalks": MapType.CROSSWALK,
    "walkways": MapType.WALKWAYS,
    "carpark_areas": MapType.CARPARK_AREA,
}
DRIVABLE_LAYERS = ("road_segments", "intersections", "generic_drivable_areas", "carpark_areas")


def geometry_from_blob(blob: bytes, where: str):
    """The shapely geometry of a GeoPackage geometry blob (None when it is empty)."""
    import shapely

    if blob is None:
        return None
    blob = bytes(blob)
    if len(blob) < 8 or blob[:2] != b"GP":
        raise ScenarioError(
            where[0], where[1], where[2], "not a GeoPackage geometry (no 'GP' magic)"
        )
    flags = blob[3]
    if flags & 0x10:
        return None
    envelope = _ENVELOPE_BYTES.get((flags >> 1) & 7)
    if envelope is None:
        raise ScenarioError(where[0], where[1], where[2], f"bad envelope code in flags {flags:#x}")
    try:
        return shapely.from_wkb(blob[8 + envelope :])
    except shapely.errors.GEOSException as e:
        raise ScenarioError(where[0], where[1], where[2], f"undecodable WKB: {e}") from e


def blob_from_geometry(geom, srs_id: int) -> bytes:
    """A GeoPackage geometry blob (little-endian, xy envelope) of a shapely geometry."""
    import shapely

    minx, miny, maxx, maxy = geom.bounds
    header = b"GP" + bytes([0, 0b0000_0011]) + struct.pack("<i", srs_id)
    return header + struct.pack("<4d", minx, maxx, miny, maxy) + shapely.to_wkb(geom, byte_order=1)


@dataclasses.dataclass(frozen=True)
class Layer:
    """One map layer in the projected frame: fids [n] int64, geometries [n], columns [n] each."""

    fids: np.ndarray
    geoms: np.ndarray  # shapely geometries, metres in the map's UTM frame
    columns: dict[str, np.ndarray]
    tree: object  # shapely.STRtree over geoms

    def rows_in(self, box) -> np.ndarray:
        """Sorted row indices whose geometries meet the shapely box."""
        return np.sort(self.tree.query(box, predicate="intersects"))


@dataclasses.dataclass(frozen=True)
class NuPlanMap:
    """The layers of one map, and the lookups every scenario's crop and route use (made once)."""

    location: str
    file: str
    layers: dict[str, Layer]
    lane_baseline: dict[int, int]  # lane fid -> its row in baseline_paths
    connector_baseline: dict[int, int]  # lane connector fid -> its row in baseline_paths
    boundary_row: dict[int, int]  # boundary fid -> its row in boundaries
    roadblock_layer: dict[int, str]  # roadblock (connector) fid -> its layer

    @classmethod
    def indexed(cls, location: str, file: str, layers: dict[str, Layer]) -> NuPlanMap:
        baselines = layers["baseline_paths"]
        roadblock_layer = {}
        for layer in ("lane_group_connectors", "lane_groups_polygons"):  # a roadblock wins a tie
            roadblock_layer.update({int(f): layer for f in layers[layer].fids})
        return cls(
            location,
            file,
            layers,
            lane_baseline=_first_row_by(baselines, "lane_fid"),
            connector_baseline=_first_row_by(baselines, "lane_connector_fid"),
            boundary_row={int(f): i for i, f in enumerate(layers["boundaries"].fids)},
            roadblock_layer=roadblock_layer,
        )


def find_map(maps_root: str | Path, location: str, where: tuple[str, str]) -> Path:
    """The GeoPackage of a location: the version named in nuplan-maps-v1.0.json, else the one
    version folder there is. `where` (file, record) names the log asking, for the error."""
    root = Path(maps_root)
    index = root / f"{MAPS_VERSION}.json"
    version = None
    if index.exists():
        try:
            version = json.loads(index.read_text()).get(location, {}).get("version")
        except (json.JSONDecodeError, AttributeError) as e:
            raise ScenarioError(
                str(index), location, "version", f"unreadable map index: {e}"
            ) from e
    if version is not None:
        candidates = [root / location / str(version) / "map.gpkg"]
    else:
        candidates = sorted((root / location).glob("*/map.gpkg"))
    found = [c for c in candidates if c.is_file()]
    if len(found) != 1:
        expected = (
            candidates[0] if version is not None else root / location / "<version>" / "map.gpkg"
        )
        problem = (
            "several map versions; name one in " + str(index)
            if len(found) > 1
            else (f"no map for location {location!r} under {root} (expected {expected})")
        )
        raise ScenarioError(where[0], where[1], "log.map_version", problem)
    return found[0]


@functools.lru_cache(maxsize=4)
def load_map(file: str, location: str) -> NuPlanMap:
    """Every layer of `LAYERS` from the GeoPackage, in the projected frame (cached per file)."""
    import shapely

    try:
        con = sqlite3.connect(f"file:{file}?mode=ro", uri=True)
    except sqlite3.Error as e:
        raise ScenarioError(file, "-", "<database>", f"cannot open the GeoPackage: {e}") from e
    try:
        tables = {r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type='table'")}
        for name in REQUIRED_LAYERS + ("gpkg_geometry_columns",):
            if name not in tables:
                raise ScenarioError(file, "-", f"table {name}", "missing table")
        geometry_columns = {
            r[0]: (r[1], int(r[2]))
            for r in con.execute(
                "SELECT table_name, column_name, srs_id FROM gpkg_geometry_columns"
            )
        }
        target = _projected_crs(con, tables, file)
        layers = {}
        for name, columns in LAYERS.items():
            if name not in tables:
                continue
            if name not in geometry_columns:
                raise ScenarioError(file, "-", f"table {name}", "not in gpkg_geometry_columns")
            geom_col, srs_id = geometry_columns[name]
            have = {r[1] for r in con.execute(f"PRAGMA table_info('{name}')")}
            for c in ("fid", geom_col, *columns):
                if c not in have:
                    raise ScenarioError(file, "-", f"{name}.{c}", "missing column")
            cols = ", ".join(f'"{c}"' for c in ("fid", geom_col, *columns))
            rows = con.execute(f'SELECT {cols} FROM "{name}" ORDER BY fid').fetchall()
            geoms = [geometry_from_blob(r[1], (file, f"{name} fid {r[0]}", geom_col)) for r in rows]
            keep = [i for i, g in enumerate(geoms) if g is not None]
            geoms = np.array([geoms[i] for i in keep], dtype=object)
            if target is not None and srs_id != target:
                geoms = _reproject(geoms, srs_id, target)
            values = {
                c: np.array([_number(rows[i][2 + j]) for i in keep], np.float64)
                for j, c in enumerate(columns)
            }
            layers[name] = Layer(
                fids=np.array([rows[i][0] for i in keep], np.int64),
                geoms=geoms,
                columns=values,
                tree=shapely.STRtree(geoms),
            )
    except sqlite3.DatabaseError as e:
        raise ScenarioError(file, "-", "<database>", f"not a readable GeoPackage: {e}") from e
    finally:
        con.close()
    return NuPlanMap.indexed(location, file, layers)


def _number(v) -> float:
    """A numeric attribute; NULL, '' and text that is no number become NaN."""
    try:
        return float(v) if v not in (None, "") else np.nan
    except (TypeError, ValueError):
        return np.nan


def _projected_crs(con: sqlite3.Connection, tables: set[str], file: str) -> int | None:
    """The EPSG code of the map's projected frame (meta.projectedCoordSystem), None if absent."""
    if "meta" not in tables:
        return None
    row = con.execute("SELECT value FROM meta WHERE key = 'projectedCoordSystem'").fetchone()
    if row is None:
        return None
    text = str(row[0]).strip().lower()
    if not text.startswith("epsg:") or not text[5:].isdigit():
        raise ScenarioError(
            file, "meta", "projectedCoordSystem", f"expected 'EPSG:<code>', got {row[0]!r}"
        )
    return int(text[5:])


def _reproject(geoms: np.ndarray, source: int, target: int) -> np.ndarray:
    import pyproj
    import shapely

    transformer = pyproj.Transformer.from_crs(source, target, always_xy=True)

    def move(xy: np.ndarray) -> np.ndarray:
        x, y = transformer.transform(xy[:, 0], xy[:, 1])
        return np.column_stack([x, y])

    return shapely.transform(geoms, move)


# ---------------------------------------------------------------------- one scenario's map
@dataclasses.dataclass(frozen=True)
class CroppedMap:
    map: MapData
    element: dict[tuple[str, int], int]  # (layer, fid) -> element index (the first part)


def crop(nmap: NuPlanMap, box, origin: np.ndarray) -> CroppedMap:
    """The map elements meeting the shapely `box` (projected metres), shifted by -origin."""
    L = nmap.layers
    elements: list[tuple[MapType, str, np.ndarray]] = []
    element: dict[tuple[str, int], int] = {}
    speed, parent, left, right = {}, {}, {}, {}
    successors: dict[int, list[int]] = {}

    def rings(geom) -> list[np.ndarray]:
        parts = geom.geoms if hasattr(geom, "geoms") else [geom]
        out = []
        for g in parts:
            ring = np.asarray(g.exterior.coords if hasattr(g, "exterior") else g.coords, np.float64)
            if len(ring) > 1 and np.array_equal(ring[0], ring[-1]):
                ring = ring[:-1]
            if len(ring) >= 3:
                out.append(ring[:, :2])
        return out

    def polygons(layer: str, kind_of) -> None:
        if layer not in L:
            return
        lay = L[layer]
        for i in lay.rows_in(box):
            fid = int(lay.fids[i])
            for k, ring in enumerate(rings(lay.geoms[i])):
                m = len(elements)
                elements.append(
                    (kind_of(lay, i), f"{layer}:{fid}" + (f":{k}" if k else ""), ring - origin)
                )
                element.setdefault((layer, fid), m)

    for layer, kind in POLYGON_LAYERS.items():
        if layer == "stop_polygons":
            polygons(
                layer,
                lambda lay, i: (
                    MapType.TURN_STOP
                    if lay.columns["stop_polygon_type_fid"][i] == TURN_STOP_TYPE
                    else MapType.STOP_LINE
                ),
            )
        else:
            polygons(layer, lambda lay, i, kind=kind: kind)
    for layer in DRIVABLE_LAYERS:
        if layer in L:
            lay = L[layer]
            for i in lay.rows_in(box):
                for k, ring in enumerate(rings(lay.geoms[i])):
                    elements.append(
                        (
                            MapType.DRIVABLE_AREA,
                            f"drivable:{layer}:{int(lay.fids[i])}:{k}",
                            ring - origin,
                        )
                    )

    baselines = L["baseline_paths"]
    lane_baseline, connector_baseline = nmap.lane_baseline, nmap.connector_baseline
    boundaries, boundary_row = L["boundaries"], nmap.boundary_row
    lanes, connectors = L["lanes_polygons"], L["lane_connectors"]

    def line(geom) -> np.ndarray:
        return np.asarray(geom.coords, np.float64)[:, :2]

    def boundary(fid: float) -> int:
        if not np.isfinite(fid) or int(fid) not in boundary_row:
            return -1
        if ("boundaries", int(fid)) not in element:
            m = len(elements)
            elements.append(
                (
                    MapType.BOUNDARIES,
                    f"boundaries:{int(fid)}",
                    line(boundaries.geoms[boundary_row[int(fid)]]) - origin,
                )
            )
            element[("boundaries", int(fid))] = m
        return element[("boundaries", int(fid))]

    lane_rows = lanes.rows_in(box)
    slot: dict[tuple[float, float], int] = {}  # (lane group, lane index) -> element
    connector_rows = connectors.rows_in(box)
    for i in lane_rows:
        fid = (
            int(lanes.columns["lane_fid"][i])
            if np.isfinite(lanes.columns["lane_fid"][i])
            else int(lanes.fids[i])
        )
        if fid in lane_baseline:
            points = line(baselines.geoms[lane_baseline[fid]])
        else:  # no baseline: the polygon's exterior would not be a centreline; skip the lane
            continue
        m = len(elements)
        elements.append((MapType.LANE, f"lane:{fid}", points - origin))
        element[("lane", fid)] = m
        speed[m] = lanes.columns["speed_limit_mps"][i]
        parent[m] = ("lane_groups_polygons", lanes.columns["lane_group_fid"][i])
        left[m] = boundary(lanes.columns["left_boundary_fid"][i])
        right[m] = boundary(lanes.columns["right_boundary_fid"][i])
        slot[(lanes.columns["lane_group_fid"][i], lanes.columns["lane_index"][i])] = m
    # neighbours as the devkit's adjacent_edges: the same lane group, lane_index - 1 (left) / + 1
    neighbours = {}
    for (group, index), m in slot.items():
        if np.isfinite(group) and np.isfinite(index):
            neighbours[m] = (slot.get((group, index - 1), -1), slot.get((group, index + 1), -1))
    for i in connector_rows:
        fid = int(connectors.fids[i])
        geom = (
            baselines.geoms[connector_baseline[fid]]
            if fid in connector_baseline
            else connectors.geoms[i]
        )
        m = len(elements)
        elements.append((MapType.LANE_CONNECTOR, f"lane_connector:{fid}", line(geom) - origin))
        element[("lane_connector", fid)] = m
        speed[m] = connectors.columns["speed_limit_mps"][i]
        parent[m] = ("lane_group_connectors", connectors.columns["lane_group_connector_fid"][i])
    for i in connector_rows:
        c = element[("lane_connector", int(connectors.fids[i]))]
        exit_lane, entry_lane = (
            connectors.columns[k][i] for k in ("exit_lane_fid", "entry_lane_fid")
        )
        if np.isfinite(exit_lane) and ("lane", int(exit_lane)) in element:
            successors.setdefault(element[("lane", int(exit_lane))], []).append(c)
        if np.isfinite(entry_lane) and ("lane", int(entry_lane)) in element:
            successors.setdefault(c, []).append(element[("lane", int(entry_lane))])
    parents = {
        m: element[(layer, int(fid))]
        for m, (layer, fid) in parent.items()
        if np.isfinite(fid) and (layer, int(fid)) in element
    }
    data = build_map(
        [(k, i, p.astype(np.float32)) for k, i, p in elements],
        speed_limit={m: v for m, v in speed.items() if np.isfinite(v)},
        left_boundary={m: b for m, b in left.items() if b >= 0},
        right_boundary={m: b for m, b in right.items() if b >= 0},
        parent=parents,
        successors={m: sorted(set(s)) for m, s in successors.items()},
        left_neighbour={m: a for m, (a, _) in neighbours.items() if a >= 0},
        right_neighbour={m: b for m, (_, b) in neighbours.items() if b >= 0},
        drivable_rule=DrivableRule.UNION,
    )
    return CroppedMap(data, element)


def _first_row_by(layer: Layer, column: str) -> dict[int, int]:
    """fid in `column` -> the first row holding it."""
    out: dict[int, int] = {}
    for i, v in enumerate(layer.columns[column]):
        if np.isfinite(v):
            out.setdefault(int(v), i)
    return out
