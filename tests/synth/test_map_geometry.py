"""Synthetic map generator: geometry validity, lane graph, coverage, families present, determinism (no devkit)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from nuplan_pidimt.geometry import planar
from nuplan_pidimt.synth import map_model as mm
from nuplan_pidimt.synth.maps import geometry as geo
from nuplan_pidimt.synth.maps.families import TownConfig, build_town

# The town checks shared with the world families' tests (pytest collects them with this module's `town`).
from tests.helpers.town_checks import (  # noqa: F401  (collected as tests of this module)
    test_boundaries_consistent_and_shared, test_connectors_meet_their_lanes_end_to_end,
    test_coordinates_in_city_utm_frame, test_drivable_area_covers_lanes_and_connectors_with_margin,
    test_lane_graph_has_no_dead_ends_and_long_routes, test_lanes_and_roadblocks_do_not_overlap,
    test_phases_are_conflict_free_in_opposing_groups, test_polygons_valid_and_fids_unique,
    test_route_search_reaches_every_lane, test_spawn_points_on_their_lanes,
    test_traffic_handedness)

# (location, seed, left-hand traffic)
TOWNS = (("us-nv-las-vegas-strip", 0, False), ("us-nv-las-vegas-strip", 1, False), ("us-ma-boston", 7, False),
         ("sg-one-north", 3, True))


@pytest.fixture(scope="module", params=TOWNS, ids=lambda t: f"{t[0]}-{t[1]}{'-lht' if t[2] else ''}")
def town(request) -> mm.SynthMap:
    location, seed, lht = request.param
    return build_town(location, seed, TownConfig(drive_on_left=lht))


def test_turn_radii_are_drivable(town):
    kerb, crossing = (mm.TURN_LEFT, mm.TURN_RIGHT) if town.drive_on_left else (mm.TURN_RIGHT, mm.TURN_LEFT)
    floors = {mm.TURN_STRAIGHT: 20.0, crossing: 10.0, kerb: 8.0, mm.TURN_UTURN: 3.5}
    for c in town.lane_connectors.values():
        if town.intersections[c.intersection_fid].kind == "carpark_access":
            assert geo.min_radius_m(c.baseline) > 8.0
            continue
        assert geo.min_radius_m(c.baseline) > floors[c.turn_type], (c.fid, c.turn_type)
    for ln in town.lanes.values():
        assert geo.min_radius_m(ln.baseline) > 30.0


def test_families_present(town):
    kinds = [i.kind for i in town.intersections.values()]
    assert kinds.count("signalised") == 2 and kinds.count("tee") == 6
    turns = {c.turn_type for c in town.lane_connectors.values()}
    assert turns == set(mm.TURN_TYPES)
    # Curved roads: the ring's corners are quarter turns.
    assert min(geo.min_radius_m(ln.baseline) for ln in town.lanes.values()) < 300.0
    # Car park with bays inside it, reachable from and leaving to the road.
    (cp,) = town.carpark_areas.values()
    assert len(cp.parking_spots) >= 8
    for x, y, h in cp.parking_spots:
        assert cp.polygon.contains(geo.rectangle(np.array([x, y]), h, 4.8, 2.0))
    entry, leave = (town.lane_connectors[f] for f in cp.access_connector_fids)
    assert entry.entry_lane_fid in cp.aisle_lane_fids and leave.exit_lane_fid in cp.aisle_lane_fids
    assert town.walkways and town.crosswalks and town.generic_drivable_areas


def test_merges_and_splits_exist_over_seeds():
    counts = {"merge": 0, "split": 0}
    for seed in range(6):
        m = build_town("us-ma-boston", seed)
        for rbc in m.roadblock_connectors.values():
            if m.intersections[rbc.intersection_fid].kind != "taper":
                continue
            na = len(m.roadblocks[rbc.from_roadblock_fid].lane_fids)
            nb = len(m.roadblocks[rbc.to_roadblock_fid].lane_fids)
            counts["merge"] += na > nb
            counts["split"] += na < nb
    assert counts["merge"] > 0 and counts["split"] > 0


def test_signals_stop_lines_and_phases(town):
    for inter in town.intersections.values():
        if inter.kind == "signalised":
            assert inter.signalised
            phased = [c for p in inter.traffic_light_phases for c in p]
            assert sorted(phased) == sorted(inter.connector_fids)  # every connector in exactly one phase
            for c in inter.connector_fids:
                conn = town.lane_connectors[c]
                assert conn.traffic_light_stop_line_fids
                for s in conn.traffic_light_stop_line_fids:
                    stop = town.stop_polygons[s]
                    assert stop.stop_type == mm.STOP_TRAFFIC_LIGHT and c in stop.connector_fids
                    assert stop.polygon.intersects(conn.polygon)
        else:
            assert not inter.traffic_light_phases
            for c in inter.connector_fids:
                assert not town.lane_connectors[c].traffic_light_stop_line_fids
        if inter.kind == "tee":
            signed = [c for c in inter.connector_fids if town.lane_connectors[c].stop_sign_fids]
            assert 2 <= len(signed) < len(inter.connector_fids)  # stem stops, the major road does not
            for c in signed:
                for s in town.lane_connectors[c].stop_sign_fids:
                    assert town.stop_polygons[s].stop_type == mm.STOP_SIGN
    n_midblock = 0
    for cw in town.crosswalks.values():
        assert cw.crossed_lane_fids
        assert all(town.lane_or_connector(f).polygon.intersects(cw.polygon) for f in cw.crossed_lane_fids)
        midblock = all(f in town.lanes for f in cw.crossed_lane_fids)
        n_midblock += midblock
        if midblock:  # both directions crossed, kerb to kerb
            assert len({town.lanes[f].roadblock_fid for f in cw.crossed_lane_fids}) == 2
            assert np.linalg.norm(np.subtract(cw.start_xy, cw.end_xy)) > 2 * town.lanes[cw.crossed_lane_fids[0]].width_m
    assert len(town.crosswalks) - n_midblock == 8  # four arms x two signalised intersections


def test_determinism_and_seed_sensitivity():
    a = build_town("sg-one-north", 3)
    b = build_town("sg-one-north", 3)
    c = build_town("sg-one-north", 4)
    assert sorted(a.lanes) == sorted(b.lanes)
    for f in a.lanes:
        assert np.array_equal(a.lanes[f].baseline, b.lanes[f].baseline)
    assert a.drivable_area.equals(b.drivable_area)
    assert not a.drivable_area.equals(c.drivable_area)


def test_config_validation_names_the_problem():
    with pytest.raises(ValueError, match="nx, ny >= 3"):
        TownConfig(nx=2)
    with pytest.raises(ValueError, match="block_m"):
        TownConfig(block_m=(90.0, 100.0))
    with pytest.raises(ValueError, match="location"):
        build_town("us-ca-nowhere", 0)


def test_geometry_helpers_hand_computed():
    # A quarter circle of radius 10 via the arc-matched Bezier: radius within 3 %, ends exact.
    pts = geo.bezier(np.array([0.0, 0.0]), 0.0, np.array([10.0, 10.0]), math.pi / 2, 0.1)
    assert np.allclose(pts[0], [0, 0]) and np.allclose(pts[-1], [10, 10])
    r = np.linalg.norm(pts - np.array([0.0, 10.0]), axis=1)
    assert np.all(np.abs(r - 10.0) < 0.3)
    assert planar.polyline_length_m(np.array([[0, 0], [3, 4], [3, 10]])) == pytest.approx(11.0)
    off = geo.offset(np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]]), 1.5)
    assert np.allclose(off[:, 1], 1.5)
    assert geo.min_radius_m(np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]])) == pytest.approx(1.0)


