"""Devkit side of the refiner: equivalence with the devkit's two-stage controller, and the adapter on a
synthetic map opened by the devkit's own map API."""
from __future__ import annotations

import warnings

import numpy as np
import pytest

pytest.importorskip("nuplan")

from nuplan.common.actor_state.agent import Agent  # noqa: E402
from nuplan.common.actor_state.dynamic_car_state import DynamicCarState  # noqa: E402
from nuplan.common.actor_state.ego_state import EgoState  # noqa: E402
from nuplan.common.actor_state.oriented_box import OrientedBox  # noqa: E402
from nuplan.common.actor_state.scene_object import SceneObjectMetadata  # noqa: E402
from nuplan.common.actor_state.state_representation import StateSE2, StateVector2D, TimePoint  # noqa: E402
from nuplan.common.actor_state.static_object import StaticObject  # noqa: E402
from nuplan.common.actor_state.tracked_objects import TrackedObjects  # noqa: E402
from nuplan.common.actor_state.tracked_objects_types import TrackedObjectType  # noqa: E402
from nuplan.common.actor_state.vehicle_parameters import get_pacifica_parameters  # noqa: E402
from nuplan.common.maps.maps_datatypes import (
    SemanticMapLayer,
    TrafficLightStatusData,
    TrafficLightStatusType,  # noqa: E402
)
from nuplan.planning.simulation.controller.motion_model.kinematic_bicycle import KinematicBicycleModel  # noqa: E402
from nuplan.planning.simulation.controller.tracker.lqr import LQRTracker  # noqa: E402
from nuplan.planning.simulation.observation.observation_type import DetectionsTracks  # noqa: E402
from nuplan.planning.simulation.simulation_time_controller.simulation_iteration import SimulationIteration  # noqa: E402
from nuplan.planning.simulation.trajectory.interpolated_trajectory import InterpolatedTrajectory  # noqa: E402

from nuplan_pidimt.geometry import planar  # noqa: E402
from nuplan_pidimt.nuplan import refine_adapter as ra  # noqa: E402
from nuplan_pidimt.refine import AgentType, RefineConfig, StateIndex, refine  # noqa: E402
from nuplan_pidimt.refine.config import MotionModelConfig, TrackerConfig  # noqa: E402
from nuplan_pidimt.refine.simulation.bicycle import propagate_bicycle  # noqa: E402
from nuplan_pidimt.refine.simulation.tracker import BatchLQRTracker  # noqa: E402

pytestmark = pytest.mark.devkit
PARAMS = get_pacifica_parameters()
DT = 0.1


def ego_state(x, y, h, v, t_us=0, steer=0.0, accel=0.0, yaw_rate=0.0):
    return EgoState.build_from_rear_axle(StateSE2(x, y, h), StateVector2D(v, 0.0), StateVector2D(accel, 0.0),
                                         tire_steering_angle=steer, time_point=TimePoint(t_us),
                                         vehicle_parameters=PARAMS, angular_vel=yaw_rate)


# --- equivalence with the devkit's controller --------------------------------------------------------------------
def test_bicycle_matches_devkit_kinematic_bicycle():
    model = KinematicBicycleModel(PARAMS)
    st = ego_state(1.0, 2.0, 0.3, 7.0, steer=0.05, accel=0.5, yaw_rate=7.0 * np.tan(0.05) / PARAMS.wheel_base)
    ideal = DynamicCarState.build_from_rear_axle(PARAMS.rear_axle_to_center, st.dynamic_car_state.rear_axle_velocity_2d,
                                                 StateVector2D(-1.2, 0.0), tire_steering_rate=0.2)
    nxt = model.propagate_state(st, ideal, TimePoint(int(DT * 1e6)))
    mine = np.zeros((1, len(StateIndex)))
    mine[0, :3] = (1.0, 2.0, 0.3)
    mine[0, StateIndex.VELOCITY], mine[0, StateIndex.ACCELERATION] = 7.0, 0.5
    mine[0, StateIndex.STEERING_ANGLE] = 0.05
    mine[0, StateIndex.YAW_RATE] = st.dynamic_car_state.angular_velocity
    out = propagate_bicycle(mine, np.array([-1.2]), np.array([0.2]), DT, PARAMS.wheel_base, MotionModelConfig())[0]
    assert out[StateIndex.X] == pytest.approx(nxt.rear_axle.x, abs=1e-12)
    assert out[StateIndex.Y] == pytest.approx(nxt.rear_axle.y, abs=1e-12)
    assert out[StateIndex.HEADING] == pytest.approx(nxt.rear_axle.heading, abs=1e-12)
    assert out[StateIndex.VELOCITY] == pytest.approx(nxt.dynamic_car_state.rear_axle_velocity_2d.x, abs=1e-12)
    assert out[StateIndex.ACCELERATION] == pytest.approx(nxt.dynamic_car_state.rear_axle_acceleration_2d.x, abs=1e-12)
    assert out[StateIndex.STEERING_ANGLE] == pytest.approx(nxt.tire_steering_angle, abs=1e-12)
    assert out[StateIndex.YAW_RATE] == pytest.approx(nxt.dynamic_car_state.angular_velocity, abs=1e-12)


def test_batched_lqr_matches_devkit_lqr_tracker():
    # a curving, accelerating reference; the ego off by 0.4 m and 0.05 rad
    t = np.arange(81) * DT
    v = 6.0 + 0.5 * t
    s = np.concatenate([[0.0], np.cumsum(v[:-1] * DT)])
    th = s / 40.0
    poses = np.stack([40.0 * np.sin(th), 40.0 * (1 - np.cos(th)), th], axis=1)
    traj = InterpolatedTrajectory([ego_state(*p, vi, t_us=int(round(ti * 1e6))) for p, vi, ti in zip(poses, v, t)])
    tracker = LQRTracker(q_longitudinal=[10.0], r_longitudinal=[1.0], q_lateral=[1.0, 10.0, 0.0], r_lateral=[1.0],
                         discretization_time=DT, tracking_horizon=10, jerk_penalty=1e-4, curvature_rate_penalty=1e-2,
                         stopping_proportional_gain=0.5, stopping_velocity=0.2, vehicle=PARAMS)
    mine = BatchLQRTracker(poses[None], PARAMS.wheel_base, TrackerConfig())
    for k in (0, 7, 35):
        ref = poses[k]
        st = ego_state(ref[0] - 0.4 * np.sin(ref[2]), ref[1] + 0.4 * np.cos(ref[2]), ref[2] + 0.05, v[k] - 0.3,
                       t_us=int(round(t[k] * 1e6)), steer=0.03)
        it = SimulationIteration(TimePoint(int(round(t[k] * 1e6))), k)
        nxt = SimulationIteration(TimePoint(int(round(t[k + 1] * 1e6))), k + 1)
        dyn = tracker.track_trajectory(it, nxt, st, traj)
        arr = np.zeros((1, len(StateIndex)))
        arr[0, :3] = (st.rear_axle.x, st.rear_axle.y, st.rear_axle.heading)
        arr[0, StateIndex.VELOCITY], arr[0, StateIndex.STEERING_ANGLE] = v[k] - 0.3, 0.03
        accel, steer_rate = mine.commands(k, arr)
        assert accel[0] == pytest.approx(dyn.rear_axle_acceleration_2d.x, abs=1e-6)
        assert steer_rate[0] == pytest.approx(dyn.tire_steering_rate, abs=1e-6)


# --- the adapter on a synthetic town -----------------------------------------------------------------------------
@pytest.fixture(scope="module")
def town_api(tmp_path_factory):
    from nuplan.common.maps.nuplan_map.map_factory import NuPlanMapFactory, get_maps_db

    from nuplan_pidimt.synth.maps.build import MAPS_JSON_NAME, write_maps
    from nuplan_pidimt.synth.maps.families import build_town

    town = build_town("us-nv-las-vegas-strip", 21)
    root = str(tmp_path_factory.mktemp("maps_root"))
    write_maps(root, [town])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        api = NuPlanMapFactory(get_maps_db(root, MAPS_JSON_NAME)).build_map_from_name(town.location)
        api.initialize_all_layers()
    return town, api


def _route_from(api, lane_id, hops=8):
    """Roadblock ids following the first successor of each lane / connector from ``lane_id``."""
    route, obj = [], api.get_map_object(str(lane_id), SemanticMapLayer.LANE)
    for _ in range(hops):
        rid = str(obj.get_roadblock_id())
        if not route or route[-1] != rid:
            route.append(rid)
        if not obj.outgoing_edges:
            break
        obj = obj.outgoing_edges[0]
    return route


def _metadata(token):
    return SceneObjectMetadata(timestamp_us=0, token=token, track_id=None, track_token=token)


def test_adapter_builds_inputs_and_refines(town_api):
    town, api = town_api
    sp = next(p for p in town.spawn_points if p.lane_fid in town.lanes)
    route = _route_from(api, sp.lane_fid)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ego = ego_state(sp.x_m, sp.y_m, sp.heading_rad, 6.0)
        empty = DetectionsTracks(TrackedObjects([]))
        inputs = ra.build_refine_inputs(ego, empty, api, route)
    # the centerline starts on the ego's lane, heads its way and is long enough for the horizon
    cl = inputs.centerline
    d = np.hypot(cl[:, 0] - sp.x_m, cl[:, 1] - sp.y_m)
    i = int(np.argmin(d))
    assert d[i] < 0.5
    assert abs(np.arctan2(np.sin(cl[i, 2] - sp.heading_rad), np.cos(cl[i, 2] - sp.heading_rad))) < 0.1
    assert np.sum(np.linalg.norm(np.diff(cl[i:, :2], axis=0), axis=1)) > 40.0
    assert np.all(np.isfinite(inputs.centerline_speed_limits_mps))
    assert inputs.drivable_area.contains(ra.Point(sp.x_m, sp.y_m))
    assert inputs.lanes and len(inputs.agents) == 0
    assert inputs.ego_dims.wheel_base_m == PARAMS.wheel_base
    # a car 25 m ahead on the centerline and a cone beside the road become agents with their types
    k = i + int(25.0 / 1.0)
    car = Agent(TrackedObjectType.VEHICLE, OrientedBox(StateSE2(*cl[k]), 4.8, 2.0, 1.8),
                StateVector2D(3.0 * np.cos(cl[k, 2]), 3.0 * np.sin(cl[k, 2])), _metadata("car"))
    cone = StaticObject(TrackedObjectType.TRAFFIC_CONE, OrientedBox(StateSE2(sp.x_m, sp.y_m + 30.0, 0.0),
                                                                     0.5, 0.5, 1.0), _metadata("cone"))
    far = Agent(TrackedObjectType.PEDESTRIAN, OrientedBox(StateSE2(sp.x_m + 500.0, sp.y_m, 0.0), 0.5, 0.5, 1.7),
                StateVector2D(0.0, 0.0), _metadata("far"))
    obs = DetectionsTracks(TrackedObjects([car, cone, far]))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        inputs = ra.build_refine_inputs(ego, obs, api, route)
    assert len(inputs.agents) == 2  # the far pedestrian is beyond the map radius
    by_id = dict(zip(inputs.agents.ids, range(len(inputs.agents))))
    assert inputs.agents.types[by_id["car"]] == AgentType.VEHICLE
    assert inputs.agents.types[by_id["cone"]] == AgentType.STATIC_OBJECT
    np.testing.assert_allclose(np.hypot(*inputs.agents.states[by_id["car"], 3:5]), 3.0)
    res = refine(inputs, RefineConfig(mode="refine_only"))
    assert np.all(np.isfinite(res.trajectory))
    # the chosen plan stays behind the car (its rear edge 2.4 m behind its centre, moving at 3 m/s)
    assert res.metrics["no_at_fault_collision"][res.best_index] == 1.0


def test_red_light_on_route_becomes_an_obstacle(town_api):
    town, api = town_api
    sp = next(p for p in town.spawn_points if p.lane_fid in town.lanes)
    route = _route_from(api, sp.lane_fid)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        conns = [c for c in town.lane_connectors.values() if str(c.roadblock_connector_fid) in route]
        off = [c for c in town.lane_connectors.values() if str(c.roadblock_connector_fid) not in route]
        assert conns and off
        lights = [TrafficLightStatusData(TrafficLightStatusType.RED, int(conns[0].fid), 0),
                  TrafficLightStatusData(TrafficLightStatusType.GREEN, int(conns[-1].fid), 0),
                  TrafficLightStatusData(TrafficLightStatusType.RED, int(off[0].fid), 0)]
        polys = ra.red_light_polygons(api, lights, route)
    expected = 1 if conns[0].fid != conns[-1].fid else 0
    assert len(polys) == expected
    if expected:
        assert polys[0].equals_exact(conns[0].polygon, 1e-9)


def test_devkit_refiner_returns_ego_frame_plan(town_api):
    town, api = town_api
    sp = next(p for p in town.spawn_points if p.lane_fid in town.lanes)
    route = _route_from(api, sp.lane_fid)

    class Init:  # the planner passes PlannerInitialization; only map_api is read
        map_api = api

    refiner = ra.build_refiner(RefineConfig(), Init(), adapter=ra.RefineAdapterConfig(map_radius_m=60.0))
    ego = ego_state(sp.x_m, sp.y_m, sp.heading_rad, 5.0)
    t = np.arange(1, 81) * DT
    learned = np.stack([5.0 * t, np.zeros(80), np.zeros(80)], axis=1)  # straight on at 5 m/s (ego frame)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        plan = refiner.refine_step(ego, DetectionsTracks(TrackedObjects([])), route, [], learned)
    assert plan.shape == (80, 3) and np.all(np.isfinite(plan))
    assert 0.0 < plan[0, 0] < 1.0 and abs(plan[0, 1]) < 1.1  # first step ahead of the ego, within the offsets
    assert refiner.last_result is not None and len(refiner.last_result.scores) == 21
    pose = (1.0, 2.0, 0.7)  # the refiner's frame round trip: unwrapped out, atan2-wrapped back
    back = planar.poses_to_local(planar.poses_to_global(learned, pose, wrap=None), pose, wrap=planar.wrap_angle_atan2)
    np.testing.assert_allclose(back, learned, atol=1e-12)


def test_drivable_area_includes_road_shoulders(town_api):
    # the devkit's drivable_area_compliance measures against road segments (with shoulders), not only roadblocks
    from shapely.ops import unary_union

    town, api = town_api
    sp = next(p for p in town.spawn_points if p.lane_fid in town.lanes)
    disc = ra.Point(sp.x_m, sp.y_m).buffer(20.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        area = ra.drivable_area(api, (sp.x_m, sp.y_m), 60.0)
    roads = unary_union([rs.polygon for rs in town.road_segments.values()]).intersection(disc)
    blocks = unary_union([rb.polygon for rb in town.roadblocks.values()]
                         + [c.polygon for c in town.roadblock_connectors.values()]).intersection(disc)
    shoulders = roads.difference(blocks)
    assert shoulders.area > 1.0  # the map has shoulders here
    assert area.buffer(1e-6).covers(roads)


def test_agents_array_attaches_predictions_by_track():
    car = Agent(TrackedObjectType.VEHICLE, OrientedBox(StateSE2(10.0, 0.0, 0.0), 4.8, 2.0, 1.8),
                StateVector2D(2.0, 0.0), _metadata("car"))
    bike = Agent(TrackedObjectType.BICYCLE, OrientedBox(StateSE2(0.0, 5.0, 0.0), 1.8, 0.6, 1.5),
                 StateVector2D(0.0, 1.0), _metadata("bike"))
    pred = np.stack([10.0 + np.arange(1, 6) * 0.1, np.arange(1, 6) * 0.5, np.zeros(5)], axis=1)
    agents = ra.agents_array(DetectionsTracks(TrackedObjects([car, bike])), (0.0, 0.0), 100.0, {"car": pred})
    i_car, i_bike = agents.ids.index("car"), agents.ids.index("bike")
    np.testing.assert_allclose(agents.predictions[i_car], pred)
    # no prediction: constant velocity (0, 1 m/s) from (0, 5)
    np.testing.assert_allclose(agents.predictions[i_bike, :, 1], 5.0 + np.arange(1, 6) * 0.1)
    assert agents.types[i_bike] == AgentType.BICYCLE


def test_ego_history_array_samples_the_driven_past_on_the_grid():
    # 0.05 s buffer (20 Hz) over 1 s, accelerating at 1 m/s^2 from 5 m/s; want 0.1 s rows, oldest first
    states = [ego_state(x=float(k), y=0.0, h=0.0, v=5.0 + 0.05 * k, t_us=50_000 * k, accel=1.0) for k in range(21)]
    hist = ra.ego_history_array(states, DT, max_steps=5)
    assert hist.shape == (5, len(StateIndex))
    np.testing.assert_allclose(hist[:, StateIndex.X], [10.0, 12.0, 14.0, 16.0, 18.0])  # t = 0.5 .. 0.9 s
    np.testing.assert_allclose(hist[:, StateIndex.VELOCITY], [5.5, 5.6, 5.7, 5.8, 5.9])
    np.testing.assert_allclose(hist[:, StateIndex.ACCELERATION], 1.0)
    # asking for more than the buffer holds gives what is there (10 rows before now), a gap stops the run
    assert len(ra.ego_history_array(states, DT, max_steps=30)) == 10
    gappy = states[:12] + states[16:]  # frames at 0.60 .. 0.75 s missing
    assert len(ra.ego_history_array(gappy, DT, max_steps=5)) == 2  # 0.9, 0.8 s found; 0.7 s is not
    assert ra.ego_history_array(states[-1:], DT, max_steps=5) is None
    assert ra.ego_history_array(states, DT, max_steps=0) is None
