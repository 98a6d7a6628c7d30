"""Write a :class:`~nuplan_pidimt.synth.map_model.SynthMap` as a nuPlan ``map.gpkg`` (OGC GeoPackage 1.3).

Why a self-written writer: a GeoPackage is an SQLite file with a few metadata tables and geometries stored as
a small binary header + WKB. Writing it with the standard library's ``sqlite3`` and shapely's WKB encoder
needs nothing beyond the package's own dependencies (geopandas/pyogrio/GDAL are devkit dependencies, much
heavier, and GDAL stamps ``gpkg_contents.last_change`` with the wall clock and may add rtree triggers), and the
output is byte-identical for the same map: rows are written in fid order, ``last_change`` is a fixed value and
no spatial index is built (the devkit reads whole layers with ``pyogrio.read_dataframe`` and filters in
geopandas; it needs no index). The devkit-side tests read the file back with pyogrio/geopandas exactly as
``GPKGMapsDB.load_vector_layer`` does and compare with what was written.

Layout written (what the devkit v1.2.2's ``GPKGMapsDB`` reads):

* ``gpkg_spatial_ref_sys`` with the three rows the standard requires and the map's UTM zone (WKT with EPSG
  authority, so GDAL/pyproj identify it as ``EPSG:<epsg>`` and ``to_crs`` is the identity),
* one feature table per layer (``fid INTEGER PRIMARY KEY``, ``geom`` + the columns the devkit reads), each
  registered in ``gpkg_contents`` and ``gpkg_geometry_columns`` with the map's srs id,
* ``meta``: an attributes table (``key``, ``value``) with ``projectedCoordSystem = EPSG:<epsg>``.

Column conventions the devkit relies on: integer fids (never NULL where it casts them with ``astype(int)`` or
``str()``), ``traffic_light_stop_line_fids`` as comma-separated text with ``''`` (never NULL) when there is
none, ``baseline_paths.lane_fid`` / ``lane_connector_fid`` NULL for the other kind, and
``lane_group_connectors.intersection_fid`` NULL outside intersections.
"""
from __future__ import annotations

import os
import sqlite3
import struct
from typing import Any, Dict, List, Optional, Sequence, Tuple

import shapely
from shapely.geometry import LineString

from nuplan_pidimt.synth import map_model as mm

# Fixed so that the same map gives the same bytes (GeoPackage wants an ISO-8601 UTC timestamp here).
LAST_CHANGE = "2021-01-01T00:00:00.000Z"
GPKG_APPLICATION_ID = 0x47504B47  # "GPKG"
GPKG_USER_VERSION = 10300  # GeoPackage 1.3.0

# (name, sqlite type) per layer, after fid and geom; geometry type name per layer.
LAYER_SCHEMAS: Dict[str, Tuple[str, List[Tuple[str, str]]]] = {
    "lanes_polygons": ("POLYGON", [("lane_fid", "INTEGER"), ("lane_group_fid", "INTEGER"),
                                   ("lane_index", "INTEGER"), ("left_boundary_fid", "INTEGER"),
                                   ("right_boundary_fid", "INTEGER"), ("speed_limit_mps", "REAL"),
                                   ("width_m", "REAL")]),
    "lane_groups_polygons": ("POLYGON", []),
    "lane_connectors": ("LINESTRING", [("exit_lane_fid", "INTEGER"), ("entry_lane_fid", "INTEGER"),
                                       ("lane_group_connector_fid", "INTEGER"), ("speed_limit_mps", "REAL"),
                                       ("traffic_light_stop_line_fids", "TEXT"), ("turn_type", "TEXT"),
                                       ("intersection_fid", "INTEGER")]),
    "gen_lane_connectors_scaled_width_polygons": ("POLYGON", [("lane_connector_fid", "INTEGER"),
                                                              ("left_boundary_fid", "INTEGER"),
                                                              ("right_boundary_fid", "INTEGER")]),
    "lane_group_connectors": ("POLYGON", [("from_lane_group_fid", "INTEGER"), ("to_lane_group_fid", "INTEGER"),
                                          ("intersection_fid", "INTEGER")]),
    "baseline_paths": ("LINESTRING", [("lane_fid", "INTEGER"), ("lane_connector_fid", "INTEGER")]),
    "boundaries": ("LINESTRING", []),
    "intersections": ("POLYGON", [("is_signalised", "INTEGER")]),
    "crosswalks": ("POLYGON", []),
    "walkways": ("POLYGON", []),
    "carpark_areas": ("POLYGON", []),
    "road_segments": ("POLYGON", []),
    "generic_drivable_areas": ("POLYGON", []),
    "stop_polygons": ("POLYGON", [("stop_polygon_type_fid", "INTEGER")]),
}
META_TABLE = "meta"


def utm_wkt(epsg: int) -> str:
    """WKT1 of ``WGS 84 / UTM zone <n><N|S>`` for EPSG 326nn / 327nn, with EPSG authorities."""
    if not (32601 <= epsg <= 32660 or 32701 <= epsg <= 32760):
        raise ValueError(f"utm_wkt: EPSG:{epsg} is not a WGS 84 / UTM zone code (326nn or 327nn)")
    zone = epsg % 100
    north = epsg < 32700
    central_meridian = -183 + 6 * zone
    return (
        f'PROJCS["WGS 84 / UTM zone {zone}{"N" if north else "S"}",GEOGCS["WGS 84",DATUM["WGS_1984",'
        'SPHEROID["WGS 84",6378137,298.257223563,AUTHORITY["EPSG","7030"]],AUTHORITY["EPSG","6326"]],'
        'PRIMEM["Greenwich",0,AUTHORITY["EPSG","8901"]],UNIT["degree",0.0174532925199433,AUTHORITY["EPSG","9122"]],'
        'AUTHORITY["EPSG","4326"]],PROJECTION["Transverse_Mercator"],PARAMETER["latitude_of_origin",0],'
        f'PARAMETER["central_meridian",{central_meridian}],PARAMETER["scale_factor",0.9996],'
        f'PARAMETER["false_easting",500000],PARAMETER["false_northing",{0 if north else 10000000}],'
        'UNIT["metre",1,AUTHORITY["EPSG","9001"]],AXIS["Easting",EAST],AXIS["Northing",NORTH],'
        f'AUTHORITY["EPSG","{epsg}"]]'
    )


_WGS84_WKT = (
    'GEOGCS["WGS 84",DATUM["WGS_1984",SPHEROID["WGS 84",6378137,298.257223563,AUTHORITY["EPSG","7030"]],'
    'AUTHORITY["EPSG","6326"]],PRIMEM["Greenwich",0,AUTHORITY["EPSG","8901"]],UNIT["degree",0.0174532925199433,'
    'AUTHORITY["EPSG","9122"]],AXIS["Latitude",NORTH],AXIS["Longitude",EAST],AUTHORITY["EPSG","4326"]]'
)


def gpkg_geometry_blob(geometry: Any, srs_id: int) -> bytes:
    """GeoPackage binary geometry: 'GP', version 0, flags (little endian, xy envelope), srs id, envelope, WKB."""
    if geometry.is_empty:
        raise ValueError("gpkg_geometry_blob: empty geometry")
    min_x, min_y, max_x, max_y = geometry.bounds
    header = b"GP" + bytes([0, 0b00000011]) + struct.pack("<i", srs_id)
    envelope = struct.pack("<4d", min_x, max_x, min_y, max_y)
    wkb = shapely.to_wkb(geometry, output_dimension=2, byte_order=1, include_srid=False)
    return header + envelope + wkb


def _init_gpkg(con: sqlite3.Connection, epsg: int) -> None:
    con.execute(
        "CREATE TABLE gpkg_spatial_ref_sys (srs_name TEXT NOT NULL, srs_id INTEGER NOT NULL PRIMARY KEY, "
        "organization TEXT NOT NULL, organization_coordsys_id INTEGER NOT NULL, definition TEXT NOT NULL, "
        "description TEXT)")
    con.executemany("INSERT INTO gpkg_spatial_ref_sys VALUES (?, ?, ?, ?, ?, ?)", [
        ("Undefined cartesian SRS", -1, "NONE", -1, "undefined", "undefined cartesian coordinate reference system"),
        ("Undefined geographic SRS", 0, "NONE", 0, "undefined", "undefined geographic coordinate reference system"),
        ("WGS 84 geodetic", 4326, "EPSG", 4326, _WGS84_WKT, "longitude/latitude coordinates in decimal degrees"),
        (f"WGS 84 / UTM zone {epsg % 100}{'N' if epsg < 32700 else 'S'}", epsg, "EPSG", epsg, utm_wkt(epsg), None),
    ])
    con.execute(
        "CREATE TABLE gpkg_contents (table_name TEXT NOT NULL PRIMARY KEY, data_type TEXT NOT NULL, "
        "identifier TEXT UNIQUE, description TEXT DEFAULT '', last_change DATETIME NOT NULL, min_x DOUBLE, "
        "min_y DOUBLE, max_x DOUBLE, max_y DOUBLE, srs_id INTEGER, "
        "CONSTRAINT fk_gc_r_srs_id FOREIGN KEY (srs_id) REFERENCES gpkg_spatial_ref_sys(srs_id))")
    con.execute(
        "CREATE TABLE gpkg_geometry_columns (table_name TEXT NOT NULL, column_name TEXT NOT NULL, "
        "geometry_type_name TEXT NOT NULL, srs_id INTEGER NOT NULL, z TINYINT NOT NULL, m TINYINT NOT NULL, "
        "CONSTRAINT pk_geom_cols PRIMARY KEY (table_name, column_name), "
        "CONSTRAINT uk_gc_table_name UNIQUE (table_name), "
        "CONSTRAINT fk_gc_tn FOREIGN KEY (table_name) REFERENCES gpkg_contents(table_name), "
        "CONSTRAINT fk_gc_srs FOREIGN KEY (srs_id) REFERENCES gpkg_spatial_ref_sys (srs_id))")


def _write_layer(con: sqlite3.Connection, name: str, epsg: int, rows: Sequence[Tuple[int, Any, Sequence[Any]]]) -> None:
    geom_type, columns = LAYER_SCHEMAS[name]
    col_sql = "".join(f', "{c}" {t}' for c, t in columns)
    con.execute(f'CREATE TABLE "{name}" (fid INTEGER PRIMARY KEY NOT NULL, geom {geom_type}{col_sql})')
    placeholders = ", ".join("?" * (2 + len(columns)))
    ordered = sorted(rows, key=lambda r: r[0])
    for fid, geometry, values in ordered:
        if len(values) != len(columns):
            raise ValueError(f"layer {name}: row {fid} has {len(values)} values for {len(columns)} columns")
        con.execute(f'INSERT INTO "{name}" VALUES ({placeholders})',
                    (int(fid), gpkg_geometry_blob(geometry, epsg), *values))
    if ordered:
        bounds = shapely.total_bounds([r[1] for r in ordered])
        extent: Tuple[Optional[float], ...] = tuple(float(v) for v in bounds)
    else:
        extent = (None, None, None, None)
    con.execute("INSERT INTO gpkg_contents VALUES (?, 'features', ?, '', ?, ?, ?, ?, ?, ?)",
                (name, name, LAST_CHANGE, *extent, epsg))
    con.execute("INSERT INTO gpkg_geometry_columns VALUES (?, 'geom', ?, ?, 0, 0)", (name, geom_type, epsg))


def _write_meta(con: sqlite3.Connection, items: Sequence[Tuple[str, str]]) -> None:
    con.execute(f'CREATE TABLE "{META_TABLE}" (fid INTEGER PRIMARY KEY NOT NULL, "key" TEXT, "value" TEXT)')
    con.executemany(f'INSERT INTO "{META_TABLE}" VALUES (?, ?, ?)',
                    [(i + 1, k, v) for i, (k, v) in enumerate(items)])
    con.execute("INSERT INTO gpkg_contents (table_name, data_type, identifier, description, last_change) "
                "VALUES (?, 'attributes', ?, '', ?)", (META_TABLE, META_TABLE, LAST_CHANGE))


def _csv(fids: Sequence[int]) -> str:
    return ",".join(str(int(f)) for f in fids)


def layer_rows(smap: mm.SynthMap) -> Dict[str, List[Tuple[int, Any, List[Any]]]]:
    """Rows (fid, geometry, column values) of every layer, in :data:`LAYER_SCHEMAS` column order."""
    rows: Dict[str, List[Tuple[int, Any, List[Any]]]] = {name: [] for name in LAYER_SCHEMAS}
    for lane in smap.lanes.values():
        rows["lanes_polygons"].append((lane.fid, lane.polygon, [
            lane.fid, lane.roadblock_fid, lane.lane_index, lane.left_boundary_fid, lane.right_boundary_fid,
            float(lane.speed_limit_mps), float(lane.width_m)]))
        rows["baseline_paths"].append((lane.baseline_path_fid, LineString(lane.baseline), [lane.fid, None]))
    for c in smap.lane_connectors.values():
        rows["lane_connectors"].append((c.fid, LineString(c.baseline), [
            c.exit_lane_fid, c.entry_lane_fid, c.roadblock_connector_fid, float(c.speed_limit_mps),
            _csv(c.traffic_light_stop_line_fids), c.turn_type, c.intersection_fid]))
        rows["gen_lane_connectors_scaled_width_polygons"].append((c.polygon_fid, c.polygon, [
            c.fid, c.left_boundary_fid, c.right_boundary_fid]))
        rows["baseline_paths"].append((c.baseline_path_fid, LineString(c.baseline), [None, c.fid]))
    for rb in smap.roadblocks.values():
        rows["lane_groups_polygons"].append((rb.fid, rb.polygon, []))
    for rbc in smap.roadblock_connectors.values():
        rows["lane_group_connectors"].append((rbc.fid, rbc.polygon, [
            rbc.from_roadblock_fid, rbc.to_roadblock_fid, rbc.intersection_fid]))
    for b in smap.boundaries.values():
        rows["boundaries"].append((b.fid, LineString(b.points), []))
    for i in smap.intersections.values():
        rows["intersections"].append((i.fid, i.polygon, [int(i.signalised)]))
    for name, layer in (("crosswalks", smap.crosswalks), ("walkways", smap.walkways),
                        ("carpark_areas", smap.carpark_areas), ("road_segments", smap.road_segments),
                        ("generic_drivable_areas", smap.generic_drivable_areas)):
        for obj in layer.values():
            rows[name].append((obj.fid, obj.polygon, []))
    for s in smap.stop_polygons.values():
        rows["stop_polygons"].append((s.fid, s.polygon, [int(s.stop_type)]))
    return rows


def _write(path: str, epsg: int, rows: Dict[str, List[Tuple[int, Any, List[Any]]]],
           meta: Sequence[Tuple[str, str]]) -> None:
    tmp = path + ".tmp"
    if os.path.exists(tmp):
        os.remove(tmp)
    con = sqlite3.connect(tmp, isolation_level=None)  # explicit transaction: one commit for the whole file
    try:
        con.execute(f"PRAGMA application_id = {GPKG_APPLICATION_ID}")
        con.execute(f"PRAGMA user_version = {GPKG_USER_VERSION}")
        con.execute("BEGIN")
        _init_gpkg(con, epsg)
        for name in LAYER_SCHEMAS:
            _write_layer(con, name, epsg, rows.get(name, []))
        _write_meta(con, meta)
        con.execute("COMMIT")
    finally:
        con.close()
    os.replace(tmp, path)


def write_map_gpkg(smap: mm.SynthMap, path: str) -> None:
    """Write ``smap`` to ``path`` (a ``map.gpkg``), replacing any existing file.

    :raises ValueError: if fids repeat across layers.
    """
    fids = smap.all_fids()
    if len(fids) != len(set(fids)):
        seen, dup = set(), []
        for f in fids:
            if f in seen:
                dup.append(f)
            seen.add(f)
        raise ValueError(f"map {smap.name!r}: fids repeat across layers, e.g. {dup[:5]}")
    meta = [("projectedCoordSystem", smap.projected_coord_system), ("location", smap.location),
            ("version", smap.version), ("name", smap.name), ("generator", "nuplan_pidimt.synth")]
    _write(path, smap.epsg, layer_rows(smap), meta)


def write_stub_gpkg(location: str, path: str) -> None:
    """An empty map for a city the devkit opens at start-up: every layer present, no features."""
    frame = mm.CITY_FRAMES[location]
    meta = [("projectedCoordSystem", f"EPSG:{frame.epsg}"), ("location", location), ("name", "empty stub"),
            ("generator", "nuplan_pidimt.synth")]
    _write(path, frame.epsg, {}, meta)
