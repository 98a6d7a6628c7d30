"""Validity checks of a generated town, run on whatever the importing test module's ``town`` fixture gives: a test
module imports them (``from tests.helpers.town_checks import test_...``) and pytest collects them as its own tests
(the default towns' in ``tests/synth/test_map_geometry.py``, every world family's in
``tests/synth/test_families.py``)."""
from __future__ import annotations

import math

import numpy as np
import pytest
from shapely.geometry import Point
from shapely.strtree import STRtree

from nuplan_pidimt.geometry import planar
from nuplan_pidimt.synth import map_model as mm
from nuplan_pidimt.synth.maps import geometry as geo


def _all_polygon_objects(m: mm.SynthMap):
    for layer in (m.lanes, m.lane_connectors, m.roadblocks, m.roadblock_connectors, m.intersections,
                  m.stop_polygons, m.crosswalks, m.walkways, m.carpark_areas, m.road_segments,
                  m.generic_drivable_areas):
        yield from layer.values()


def test_polygons_valid_and_fids_unique(town):
    for obj in _all_polygon_objects(town):
        assert obj.polygon.geom_type == "Polygon", (type(obj).__name__, obj.fid)
        assert obj.polygon.is_valid and obj.polygon.area > 0.5, (type(obj).__name__, obj.fid)
    fids = town.all_fids()
    assert len(fids) == len(set(fids))
    assert min(fids) >= 1


def test_coordinates_in_city_utm_frame(town):
    frame = mm.CITY_FRAMES[town.location]
    minx, miny, maxx, maxy = town.drivable_area.bounds
    assert frame.origin_x_m - 200 < minx < maxx < frame.origin_x_m + 2000
    assert frame.origin_y_m - 200 < miny < maxy < frame.origin_y_m + 2000
    assert town.projected_coord_system == f"EPSG:{frame.epsg}"


def test_connectors_meet_their_lanes_end_to_end(town):
    for c in town.lane_connectors.values():
        a = town.lanes[c.exit_lane_fid]
        b = town.lanes[c.entry_lane_fid]
        assert np.linalg.norm(c.baseline[0] - a.baseline[-1]) < 0.01
        assert np.linalg.norm(c.baseline[-1] - b.baseline[0]) < 0.01
        turn = planar.wrap_angle_float(geo.start_heading(c.baseline) - geo.end_heading(a.baseline))
        assert abs(turn) < math.radians(1.0)
        turn = planar.wrap_angle_float(geo.end_heading(c.baseline) - geo.start_heading(b.baseline))
        assert abs(turn) < math.radians(1.0)
        # Boundaries start/end on the lanes' boundary ends.
        assert np.linalg.norm(c.left_boundary[0] - a.left_boundary[-1]) < 0.01
        assert np.linalg.norm(c.right_boundary[-1] - b.right_boundary[0]) < 0.01
        assert c.fid in a.successor_fids and c.fid in b.predecessor_fids


def test_boundaries_consistent_and_shared(town):
    for rb in town.roadblocks.values():
        lanes = [town.lanes[f] for f in rb.lane_fids]
        assert [ln.lane_index for ln in lanes] == list(range(len(lanes)))
        for left, right in zip(lanes[:-1], lanes[1:]):
            assert left.right_boundary_fid == right.left_boundary_fid  # shared boundary
        for ln in lanes:
            assert np.array_equal(town.boundaries[ln.left_boundary_fid].points, ln.left_boundary)
            assert np.array_equal(town.boundaries[ln.right_boundary_fid].points, ln.right_boundary)
            # The baseline runs half a lane width from each boundary, and the left boundary is on its left.
            mid = len(ln.baseline) // 2
            p, h = ln.baseline[mid], planar.vertex_headings(ln.baseline)[mid]
            d_left = town.boundaries[ln.left_boundary_fid].linestring.distance(Point(p))
            d_right = town.boundaries[ln.right_boundary_fid].linestring.distance(Point(p))
            assert d_left == pytest.approx(ln.width_m / 2, abs=0.02)
            assert d_right == pytest.approx(ln.width_m / 2, abs=0.02)
            to_left = ln.left_boundary[mid] - p
            assert np.dot(to_left, geo.left_normal(h)) > 0
            assert ln.polygon.contains(Point(p))
    for c in town.lane_connectors.values():
        assert c.polygon.buffer(0.01).contains(Point(c.baseline[len(c.baseline) // 2]))


def test_lanes_and_roadblocks_do_not_overlap(town):
    # The devkit's route extraction asks for exactly one lane / roadblock under a point.
    for layer in (town.lanes, town.roadblocks):
        polys = [o.polygon for o in layer.values()]
        tree = STRtree(polys)
        for i, p in enumerate(polys):
            for j in tree.query(p):
                if j > i:
                    assert p.intersection(polys[j]).area < 1e-6


def test_drivable_area_covers_lanes_and_connectors_with_margin(town):
    margin_m = 1.0  # the devkit's LQR controller swings about 1 m wide on tight turns
    da = town.drivable_area
    for obj in list(town.lanes.values()) + list(town.lane_connectors.values()):
        assert obj.polygon.buffer(margin_m).difference(da).area < 1e-6, obj.fid
    for cw in town.crosswalks.values():
        assert cw.polygon.difference(da).area < 1e-6
    for i in town.intersections.values():
        for c in i.connector_fids:
            assert i.polygon.buffer(0.01).contains(town.lane_connectors[c].polygon.buffer(0.3 if i.kind in (
                "signalised", "tee") else 0.0))


def test_lane_graph_has_no_dead_ends_and_long_routes(town):
    rng = np.random.default_rng(0)
    for ln in town.lanes.values():
        assert ln.successor_fids, f"lane {ln.fid} has no successor"
        assert ln.predecessor_fids, f"lane {ln.fid} has no predecessor"
    for start in list(town.lanes)[::3]:
        route = town.random_route(start, 400.0, rng, allowed_turns=(mm.TURN_STRAIGHT, mm.TURN_LEFT, mm.TURN_RIGHT))
        assert town.is_connected_route(route)
        path = town.path_for_route(route)
        assert planar.polyline_length_m(path) >= 400.0
        steps = np.linalg.norm(np.diff(path, axis=0), axis=1)
        assert steps.max() < 1.5 and steps.min() > 0.0  # continuous, no repeated points
        rbs = town.roadblock_ids_for_route(route)
        assert all(a != b for a, b in zip(rbs[:-1], rbs[1:]))


def test_route_search_reaches_every_lane(town):
    lanes = sorted(town.lanes)
    start = lanes[0]
    for goal in lanes[1:]:
        route = town.route_lanes(start, goal)
        assert route[0] == start and route[-1] == goal
        assert town.is_connected_route(route)
    with pytest.raises(ValueError, match="not connected"):
        town.path_for_route([lanes[0], lanes[0]])


def test_phases_are_conflict_free_in_opposing_groups(town):
    # Within a phase, movements come from at most two (opposite) approaches.
    for inter in town.intersections.values():
        for phase in inter.traffic_light_phases:
            approaches = {town.lanes[town.lane_connectors[c].exit_lane_fid].roadblock_fid for c in phase}
            assert len(approaches) <= 2


def test_spawn_points_on_their_lanes(town):
    assert len(town.spawn_points) > 50
    for sp in town.spawn_points[::7]:
        lane = town.lanes[sp.lane_fid]
        assert lane.polygon.contains(Point(sp.x_m, sp.y_m))
        p, h = planar.point_at_arc_length(lane.baseline, sp.s_m)
        assert np.allclose(p, [sp.x_m, sp.y_m]) and h == pytest.approx(sp.heading_rad)


def test_traffic_handedness(town):
    """U-turns turn towards the far side (left in right-hand traffic, right in left-hand traffic); the car-park
    aisle lies on the kerb side of its road; the kerb turn is the tighter one."""
    sign = -1.0 if town.drive_on_left else 1.0
    for c in town.lane_connectors.values():
        turned = float(np.sum(np.diff(np.unwrap(planar.vertex_headings(c.baseline)))))
        if c.turn_type == mm.TURN_UTURN:
            assert sign * turned == pytest.approx(math.pi, abs=0.1)
        elif c.turn_type == mm.TURN_LEFT and town.intersections[c.intersection_fid].kind != "carpark_access":
            assert turned > 0.5
        elif c.turn_type == mm.TURN_RIGHT and town.intersections[c.intersection_fid].kind != "carpark_access":
            assert turned < -0.5
    (cp,) = town.carpark_areas.values()
    entry = town.lane_connectors[cp.access_connector_fids[0]]
    road = town.lanes[entry.exit_lane_fid]
    h = geo.end_heading(road.baseline)
    side = float(np.dot(entry.baseline[-1] - road.baseline[-1], geo.left_normal(h)))
    assert sign * side < -5.0  # right of the road in RHT, left in LHT
    kerb, crossing = (mm.TURN_LEFT, mm.TURN_RIGHT) if town.drive_on_left else (mm.TURN_RIGHT, mm.TURN_LEFT)
    radius = {t: np.median([geo.min_radius_m(c.baseline) for c in town.lane_connectors.values()
                            if c.turn_type == t and town.intersections[c.intersection_fid].kind == "signalised"])
              for t in (kerb, crossing)}
    assert radius[kerb] < radius[crossing]
