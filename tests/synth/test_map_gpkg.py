"""Synthetic map GPKG + maps root: schema read back with stdlib sqlite3, byte determinism, stubs (no devkit)."""
from __future__ import annotations

import hashlib
import json
import os
import sqlite3
import struct

import pytest
import shapely

from nuplan_pidimt.synth import map_model as mm
from nuplan_pidimt.synth.maps import gpkg
from nuplan_pidimt.synth.maps.build import MAPS_JSON_NAME, STUB_VERSION, write_maps
from nuplan_pidimt.synth.maps.families import build_town


@pytest.fixture(scope="module")
def town() -> mm.SynthMap:
    return build_town("us-pa-pittsburgh-hazelwood", 5)


@pytest.fixture(scope="module")
def written(tmp_path_factory, town):
    root = str(tmp_path_factory.mktemp("maps"))
    return root, write_maps(root, [town])


def _md5(path: str) -> str:
    with open(path, "rb") as f:
        return hashlib.md5(f.read()).hexdigest()


def _decode(blob: bytes):
    assert blob[:2] == b"GP" and blob[2] == 0
    flags = blob[3]
    assert flags & 1 == 1  # little endian
    assert (flags >> 1) & 7 == 1  # xy envelope
    srs_id = struct.unpack("<i", blob[4:8])[0]
    env = struct.unpack("<4d", blob[8:40])
    return srs_id, env, shapely.from_wkb(blob[40:])


def test_folder_layout_json_and_stubs(written, town):
    root, paths = written
    with open(os.path.join(root, MAPS_JSON_NAME + ".json")) as f:
        entries = json.load(f)
    assert sorted(entries) == sorted(mm.LOCATIONS)
    assert entries[town.location]["version"] == town.version
    for loc in mm.LOCATIONS:
        version = entries[loc]["version"]
        assert paths[loc] == os.path.join(root, loc, version, "map.gpkg") and os.path.isfile(paths[loc])
        if loc != town.location:
            assert version == STUB_VERSION
            con = sqlite3.connect(paths[loc])
            assert con.execute("SELECT COUNT(*) FROM lane_connectors").fetchone()[0] == 0
            meta = dict(con.execute("SELECT key, value FROM meta").fetchall())
            assert meta["projectedCoordSystem"] == f"EPSG:{mm.CITY_FRAMES[loc].epsg}"
            con.close()


def test_schema_tables_columns_types(written, town):
    _, paths = written
    con = sqlite3.connect(paths[town.location])
    assert con.execute("PRAGMA application_id").fetchone()[0] == 0x47504B47
    assert con.execute("PRAGMA user_version").fetchone()[0] == 10300
    tables = {r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type='table'")}
    assert set(gpkg.LAYER_SCHEMAS) | {"meta", "gpkg_contents", "gpkg_geometry_columns",
                                      "gpkg_spatial_ref_sys"} <= tables
    contents = {r[0]: r for r in con.execute("SELECT table_name, data_type, last_change, srs_id FROM gpkg_contents")}
    for name, (geom_type, columns) in gpkg.LAYER_SCHEMAS.items():
        info = [(r[1], r[2]) for r in con.execute(f'PRAGMA table_info("{name}")')]
        assert info == [("fid", "INTEGER"), ("geom", geom_type)] + columns
        assert contents[name][1:] == ("features", gpkg.LAST_CHANGE, town.epsg)
        gc = con.execute("SELECT geometry_type_name, srs_id FROM gpkg_geometry_columns WHERE table_name=?",
                         (name,)).fetchone()
        assert gc == (geom_type, town.epsg)
    assert contents["meta"][1] == "attributes"
    srs = con.execute("SELECT organization, organization_coordsys_id, definition FROM gpkg_spatial_ref_sys "
                      "WHERE srs_id=?", (town.epsg,)).fetchone()
    assert srs[:2] == ("EPSG", town.epsg) and f'AUTHORITY["EPSG","{town.epsg}"]]' in srs[2]
    meta = dict(con.execute("SELECT key, value FROM meta").fetchall())
    assert meta["projectedCoordSystem"] == town.projected_coord_system
    con.close()


def test_rows_round_trip(written, town):
    _, paths = written
    con = sqlite3.connect(paths[town.location])
    rows = con.execute("SELECT fid, geom, lane_fid, lane_group_fid, lane_index, left_boundary_fid, "
                       "right_boundary_fid, speed_limit_mps FROM lanes_polygons ORDER BY fid").fetchall()
    assert [r[0] for r in rows] == sorted(town.lanes)
    for fid, blob, lane_fid, rb, idx, lb, rbd, speed in rows:
        lane = town.lanes[fid]
        srs_id, env, geom = _decode(blob)
        assert srs_id == town.epsg and geom.equals_exact(lane.polygon, 0.0)
        minx, miny, maxx, maxy = lane.polygon.bounds
        assert env == (minx, maxx, miny, maxy)
        assert (lane_fid, rb, idx, lb, rbd, speed) == (fid, lane.roadblock_fid, lane.lane_index,
                                                      lane.left_boundary_fid, lane.right_boundary_fid,
                                                      lane.speed_limit_mps)
        assert all(isinstance(v, int) for v in (lane_fid, rb, idx, lb, rbd))
    tl = con.execute("SELECT fid, traffic_light_stop_line_fids, typeof(traffic_light_stop_line_fids), "
                     "exit_lane_fid, entry_lane_fid, lane_group_connector_fid FROM lane_connectors").fetchall()
    assert len(tl) == len(town.lane_connectors)
    n_signal = 0
    for fid, fids_text, typ, ex, en, rbc in tl:
        c = town.lane_connectors[fid]
        assert typ == "text"  # '' when unsignalised, never NULL
        assert fids_text == ",".join(str(s) for s in c.traffic_light_stop_line_fids)
        assert (ex, en, rbc) == (c.exit_lane_fid, c.entry_lane_fid, c.roadblock_connector_fid)
        n_signal += bool(fids_text)
    assert 0 < n_signal < len(tl)
    bp = con.execute("SELECT fid, geom, lane_fid, lane_connector_fid FROM baseline_paths").fetchall()
    assert len(bp) == len(town.lanes) + len(town.lane_connectors)
    for fid, blob, lane_fid, conn_fid in bp:
        assert (lane_fid is None) != (conn_fid is None)
        obj = town.lanes[lane_fid] if lane_fid is not None else town.lane_connectors[conn_fid]
        assert obj.baseline_path_fid == fid
        assert (_decode(blob)[2].coords[:] == [tuple(p) for p in obj.baseline])
    stops = dict(con.execute("SELECT fid, stop_polygon_type_fid FROM stop_polygons").fetchall())
    assert stops == {f: s.stop_type for f, s in town.stop_polygons.items()}
    rbc_rows = con.execute("SELECT fid, from_lane_group_fid, to_lane_group_fid, intersection_fid "
                           "FROM lane_group_connectors").fetchall()
    assert {r[0]: r[1:] for r in rbc_rows} == {
        f: (r.from_roadblock_fid, r.to_roadblock_fid, r.intersection_fid) for f, r in town.roadblock_connectors.items()}
    # fids unique across all layers of the file
    all_fids = []
    for name in gpkg.LAYER_SCHEMAS:
        all_fids += [r[0] for r in con.execute(f'SELECT fid FROM "{name}"')]
    assert len(all_fids) == len(set(all_fids))
    con.close()


def test_same_seed_same_bytes_different_seed_different(tmp_path):
    a = write_maps(str(tmp_path / "a"), [build_town("us-ma-boston", 11)])
    b = write_maps(str(tmp_path / "b"), [build_town("us-ma-boston", 11)])
    c = write_maps(str(tmp_path / "c"), [build_town("us-ma-boston", 12, version="synth-11")])
    for loc in mm.LOCATIONS:
        assert _md5(a[loc]) == _md5(b[loc])
    assert _md5(a["us-ma-boston"]) != _md5(c["us-ma-boston"])
    with open(tmp_path / "a" / (MAPS_JSON_NAME + ".json"), "rb") as fa, \
            open(tmp_path / "b" / (MAPS_JSON_NAME + ".json"), "rb") as fb:
        assert fa.read() == fb.read()


def test_bad_input_errors(tmp_path, town):
    with pytest.raises(ValueError, match="two maps for location"):
        write_maps(str(tmp_path), [town, town])
    with pytest.raises(ValueError, match="UTM"):
        gpkg.utm_wkt(4326)
    assert '"central_meridian",-117]' in gpkg.utm_wkt(32611)  # zone 11: -183 + 6 * 11
    with pytest.raises(ValueError, match="location"):
        mm.SynthMap("x", "us-ca-nowhere", "v", 32611)
