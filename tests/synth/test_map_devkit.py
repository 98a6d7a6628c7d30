"""The devkit's own map API opens the synthetic maps and returns what was written."""
from __future__ import annotations

import warnings

import numpy as np
import pytest

pytest.importorskip("nuplan")

import pyogrio  # noqa: E402
from nuplan.common.actor_state.state_representation import Point2D  # noqa: E402
from nuplan.common.maps.maps_datatypes import SemanticMapLayer  # noqa: E402
from nuplan.common.maps.nuplan_map.map_factory import NuPlanMapFactory, get_maps_db  # noqa: E402
from shapely.geometry import LineString, Point, box  # noqa: E402

from nuplan_pidimt.synth import map_model as mm  # noqa: E402
from nuplan_pidimt.synth.maps.build import MAPS_JSON_NAME, write_maps  # noqa: E402
from nuplan_pidimt.synth.maps.families import TownConfig, build_town  # noqa: E402

pytestmark = pytest.mark.devkit
L = SemanticMapLayer


@pytest.fixture(scope="module")
def town() -> mm.SynthMap:
    return build_town("us-nv-las-vegas-strip", 21)


@pytest.fixture(scope="module")
def api_and_root(tmp_path_factory, town):
    root = str(tmp_path_factory.mktemp("maps_root"))
    write_maps(root, [town])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        db = get_maps_db(root, MAPS_JSON_NAME)  # opens lane_connectors of all four cities
        api = NuPlanMapFactory(db).build_map_from_name(town.location)
        api.initialize_all_layers()
    return api, root


def _ids(objs):
    return sorted(int(o.id) for o in objs)


def _expected_in_patch(layer_objs, patch):
    return sorted(f for f, o in layer_objs.items() if o.polygon.intersects(patch))


def test_proximal_queries_return_what_was_written(api_and_root, town):
    api, _ = api_and_root
    layers = {L.LANE: town.lanes, L.ROADBLOCK: town.roadblocks, L.ROADBLOCK_CONNECTOR: town.roadblock_connectors,
              L.STOP_LINE: town.stop_polygons, L.CROSSWALK: town.crosswalks, L.INTERSECTION: town.intersections,
              L.WALKWAYS: town.walkways, L.CARPARK_AREA: town.carpark_areas}
    signal = next(i for i in town.intersections.values() if i.kind == "signalised")
    for center in (signal.center_xy, town.spawn_points[0]):
        xy = center if isinstance(center, tuple) else (center.x_m, center.y_m)
        radius = 40.0
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            got = api.get_proximal_map_objects(Point2D(*xy), radius, list(layers) + [L.LANE_CONNECTOR])
        patch = box(xy[0] - radius, xy[1] - radius, xy[0] + radius, xy[1] + radius)
        for layer, objs in layers.items():
            assert _ids(got[layer]) == _expected_in_patch(objs, patch), layer
        # Lane connectors are selected by their baseline (the lane_connectors layer is LineStrings).
        want = sorted(f for f, c in town.lane_connectors.items() if patch.intersects(LineString(c.baseline)))
        assert _ids(got[L.LANE_CONNECTOR]) == want
    assert got[L.LANE] and got[L.ROADBLOCK]


def test_lane_objects(api_and_root, town):
    api, _ = api_and_root
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for lane in list(town.lanes.values())[::4]:
            obj = api.get_map_object(str(lane.fid), L.LANE)
            assert obj.get_roadblock_id() == str(lane.roadblock_fid)
            assert obj.index == lane.lane_index
            assert obj.speed_limit_mps == pytest.approx(lane.speed_limit_mps)
            assert _ids(obj.outgoing_edges) == sorted(lane.successor_fids)
            assert _ids(obj.incoming_edges) == sorted(lane.predecessor_fids)
            path = np.array([[p.x, p.y] for p in obj.baseline_path.discrete_path])
            assert np.array_equal(path, lane.baseline)
            assert np.array_equal(np.array(obj.left_boundary.linestring.coords), lane.left_boundary)
            assert np.array_equal(np.array(obj.right_boundary.linestring.coords), lane.right_boundary)
            assert obj.polygon.equals_exact(lane.polygon, 0.0)
            left, right = obj.adjacent_edges
            exp_left, exp_right = town.adjacent_lanes(lane.fid)
            assert (left.id if left else None) == (str(exp_left) if exp_left else None)
            assert (right.id if right else None) == (str(exp_right) if exp_right else None)


def test_connector_objects_and_traffic_lights(api_and_root, town):
    api, _ = api_and_root
    n_signal = 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for c in list(town.lane_connectors.values())[::3]:
            obj = api.get_map_object(str(c.fid), L.LANE_CONNECTOR)
            assert _ids(obj.incoming_edges) == [c.exit_lane_fid]
            assert _ids(obj.outgoing_edges) == [c.entry_lane_fid]
            assert obj.get_roadblock_id() == str(c.roadblock_connector_fid)
            assert np.array_equal(np.array(obj.baseline_path.linestring.coords), c.baseline)
            assert np.array_equal(np.array(obj.left_boundary.linestring.coords), c.left_boundary)
            assert obj.polygon.equals_exact(c.polygon, 0.0)
            assert obj.has_traffic_lights() == bool(c.traffic_light_stop_line_fids)
            assert _ids(obj.stop_lines) == sorted(c.traffic_light_stop_line_fids)
            n_signal += obj.has_traffic_lights()
            assert obj.parent.intersection.id == str(c.intersection_fid)
    assert n_signal > 0
    # Point queries on connector polygons (used by IDM agents and the route extractor).
    c = next(c for c in town.lane_connectors.values() if c.turn_type == mm.TURN_LEFT)
    mid = c.baseline[len(c.baseline) // 2]
    assert c.fid in [int(o.id) for o in api.get_all_map_objects(Point2D(*mid), L.LANE_CONNECTOR)]


def test_roadblock_graph(api_and_root, town):
    api, _ = api_and_root
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for rb in list(town.roadblocks.values())[::3]:
            obj = api.get_map_object(str(rb.fid), L.ROADBLOCK)
            out = sorted(f for f, r in town.roadblock_connectors.items() if r.from_roadblock_fid == rb.fid)
            inc = sorted(f for f, r in town.roadblock_connectors.items() if r.to_roadblock_fid == rb.fid)
            assert _ids(obj.outgoing_edges) == out and _ids(obj.incoming_edges) == inc
            assert _ids(obj.interior_edges) == sorted(rb.lane_fids)
        for rbc in list(town.roadblock_connectors.values())[::5]:
            obj = api.get_map_object(str(rbc.fid), L.ROADBLOCK_CONNECTOR)
            assert _ids(obj.incoming_edges) == [rbc.from_roadblock_fid]
            assert _ids(obj.outgoing_edges) == [rbc.to_roadblock_fid]
            assert _ids(obj.interior_edges) == sorted(rbc.connector_fids)


def test_point_queries_distance_and_drivable_area(api_and_root, town):
    api, _ = api_and_root
    rng = np.random.default_rng(3)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for sp in [town.spawn_points[i] for i in rng.choice(len(town.spawn_points), 10, replace=False)]:
            p = Point2D(sp.x_m, sp.y_m)
            assert api.is_in_layer(p, L.DRIVABLE_AREA)
            lane = api.get_one_map_object(p, L.LANE)  # exactly one lane under a lane centre point
            assert int(lane.id) == sp.lane_fid
            fid, dist = api.get_distance_to_nearest_map_object(p, L.STOP_LINE)
            dists = {f: s.polygon.distance(Point(sp.x_m, sp.y_m)) for f, s in town.stop_polygons.items()}
            assert dist == pytest.approx(min(dists.values())) and dists[int(fid)] == pytest.approx(dist)
        far = Point2D(town.drivable_area.bounds[0] - 50.0, town.drivable_area.bounds[1] - 50.0)
        assert not api.is_in_layer(far, L.DRIVABLE_AREA)
        cp = next(iter(town.carpark_areas.values()))
        x, y, _ = cp.parking_spots[0]
        assert api.is_in_layer(Point2D(x, y), L.DRIVABLE_AREA)


def test_pyogrio_reads_written_values_and_dtypes(api_and_root, town):
    _, root = api_and_root
    path = f"{root}/{town.location}/{town.version}/map.gpkg"
    lanes = pyogrio.read_dataframe(path, layer="lanes_polygons", fid_as_index=True)
    assert str(lanes.crs) == town.projected_coord_system
    for col in ("lane_fid", "lane_group_fid", "lane_index", "left_boundary_fid", "right_boundary_fid"):
        assert lanes[col].dtype == np.int64, col
    assert sorted(lanes.index.tolist()) == sorted(town.lanes)
    conns = pyogrio.read_dataframe(path, layer="lane_connectors", fid_as_index=True)
    assert conns["traffic_light_stop_line_fids"].isna().sum() == 0
    assert set(conns["traffic_light_stop_line_fids"]) >= {""}
    for col in ("exit_lane_fid", "entry_lane_fid", "lane_group_connector_fid"):
        assert conns[col].dtype == np.int64, col
    polys = pyogrio.read_dataframe(path, layer="gen_lane_connectors_scaled_width_polygons", fid_as_index=True)
    assert sorted(polys["lane_connector_fid"].tolist()) == sorted(town.lane_connectors)
    stops = pyogrio.read_dataframe(path, layer="stop_polygons", fid_as_index=True)
    assert stops["stop_polygon_type_fid"].dtype == np.int64


# ----------------------------------------------------------------------------------------------- LQR check
def _expert_states(path: np.ndarray, speed_limit_mps: float, dt_s: float = 0.05):
    """Rear-axle states along ``path`` with a curvature-limited speed profile (|a_lat| <= 2 m/s^2,
    |a_lon| <= 1.5 m/s^2), sampled every ``dt_s``."""
    from nuplan.common.actor_state.ego_state import EgoState
    from nuplan.common.actor_state.state_representation import StateSE2, StateVector2D, TimePoint
    from nuplan.common.actor_state.vehicle_parameters import get_pacifica_parameters

    from nuplan_pidimt.geometry import planar

    vehicle = get_pacifica_parameters()
    path = planar.resample_by_step(path, 0.5)
    s = planar.arc_lengths(path)
    h = np.unwrap(planar.vertex_headings(path))
    kappa = np.gradient(h, s)
    kappa = np.convolve(kappa, np.ones(9) / 9, mode="same")
    v = np.minimum(speed_limit_mps, np.sqrt(2.0 / np.maximum(np.abs(kappa), 1e-4)))
    for i in range(1, len(v)):  # forward / backward acceleration limits
        v[i] = min(v[i], np.sqrt(v[i - 1] ** 2 + 2 * 1.5 * (s[i] - s[i - 1])))
    for i in range(len(v) - 2, -1, -1):
        v[i] = min(v[i], np.sqrt(v[i + 1] ** 2 + 2 * 1.5 * (s[i + 1] - s[i])))
    t = np.concatenate([[0.0], np.cumsum(np.diff(s) / (0.5 * (v[1:] + v[:-1])))])
    ts = np.arange(0.0, t[-1], dt_s)
    ss = np.interp(ts, t, s)
    vs = np.interp(ts, t, v)
    acc = np.gradient(vs, ts)
    states = []
    for k, (tk, sk) in enumerate(zip(ts, ss)):
        x, y = np.interp(sk, s, path[:, 0]), np.interp(sk, s, path[:, 1])
        yaw, kap = np.interp(sk, s, h), np.interp(sk, s, kappa)
        states.append(EgoState.build_from_rear_axle(
            StateSE2(x, y, yaw), StateVector2D(vs[k], 0.0), StateVector2D(acc[k], 0.0),
            float(np.arctan(vehicle.wheel_base * kap)), TimePoint(int(tk * 1e6)), vehicle,
            angular_vel=float(vs[k] * kap)))
    return states


def _track(states, drivable) -> float:
    """Closed-loop LQR + kinematic bicycle (the devkit's default two-stage controller, 10 Hz); returns the largest
    distance [m] of an ego footprint corner outside ``drivable``."""
    from nuplan.common.actor_state.vehicle_parameters import get_pacifica_parameters
    from nuplan.planning.simulation.controller.motion_model.kinematic_bicycle import KinematicBicycleModel
    from nuplan.planning.simulation.controller.tracker.lqr import LQRTracker
    from nuplan.planning.simulation.simulation_time_controller.simulation_iteration import SimulationIteration
    from nuplan.planning.simulation.trajectory.interpolated_trajectory import InterpolatedTrajectory

    tracker = LQRTracker(q_longitudinal=[10.0], r_longitudinal=[1.0], q_lateral=[1.0, 10.0, 0.0], r_lateral=[1.0],
                         discretization_time=0.1, tracking_horizon=10, jerk_penalty=1e-4,
                         curvature_rate_penalty=1e-2, stopping_proportional_gain=0.5, stopping_velocity=0.2)
    model = KinematicBicycleModel(get_pacifica_parameters())
    from shapely.prepared import prep

    inside = prep(drivable)
    trajectory = InterpolatedTrajectory(states)
    ego = states[0]
    worst = 0.0
    steps = int((states[-1].time_us - states[0].time_us) / 1e5) - 12  # keep the 1 s horizon inside
    for k in range(steps):
        now = SimulationIteration(states[0].time_point + _us(k * 100_000), k)
        nxt = SimulationIteration(states[0].time_point + _us((k + 1) * 100_000), k + 1)
        dyn = tracker.track_trajectory(now, nxt, ego, trajectory)
        ego = model.propagate_state(ego, dyn, nxt.time_point - now.time_point)
        for corner in ego.car_footprint.all_corners():
            p = Point(corner.x, corner.y)
            if not inside.contains(p):
                worst = max(worst, drivable.distance(p))
    return worst


def _us(us: int):
    from nuplan.common.actor_state.state_representation import TimeDuration

    return TimeDuration.from_us(us)


@pytest.mark.parametrize("location,seed,lht", [("us-nv-las-vegas-strip", 21, False), ("sg-one-north", 3, True)])
def test_lqr_controller_stays_inside_drivable_area_on_turns(location, seed, lht):
    """The devkit's controller tracking a perfect expert through the tightest turn of every kind keeps all four
    footprint corners at least 1 m inside the drivable area (measured: ~1.9 m on the tightest right turn)."""
    town = build_town(location, seed, TownConfig(drive_on_left=lht))
    drivable = town.drivable_area.buffer(-1.0)
    cases = {}
    for c in town.lane_connectors.values():
        kind = town.intersections[c.intersection_fid].kind
        key = "carpark" if kind == "carpark_access" else c.turn_type
        if key == mm.TURN_UTURN:
            continue  # too tight for the Pacifica; the expert does not take U-turns
        if key not in cases or c.length_m < cases[key].length_m:  # shortest = tightest turn of its kind
            cases[key] = c
    assert set(cases) == {mm.TURN_STRAIGHT, mm.TURN_LEFT, mm.TURN_RIGHT, "carpark"}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for key, c in sorted(cases.items()):
            a, b = town.lanes[c.exit_lane_fid], town.lanes[c.entry_lane_fid]
            route = [a.fid, c.fid, b.fid]
            if b.length_m < 25.0:
                route.append(b.successor_fids[0])
            path = town.path_for_route(route)
            start = max(0, len(a.baseline) - 30)  # ~30 m before the connector ...
            path = path[start:]
            s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
            path = path[s <= s[len(a.baseline) - 1 - start] + c.length_m + 30.0]  # ... to ~30 m after it
            worst = _track(_expert_states(path, a.speed_limit_mps), drivable)
            assert worst == 0.0, (key, c.fid, worst)
