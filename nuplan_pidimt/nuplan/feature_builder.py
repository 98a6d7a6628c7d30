"""Thin extraction from devkit objects into :class:`~nuplan_pidimt.features.raw.RawScene` (no vectorisation here).

Two entry points feed the one feature function :func:`nuplan_pidimt.features.builder.build_features`:

* :func:`raw_scene_from_simulation` - from a simulation's ``PlannerInput`` (its history buffer, traffic lights);
* :func:`raw_scene_from_scenario` - from a scenario at an iteration (training cache), built as the *same* ego
  state / observation lists the devkit's ``SimulationHistoryBuffer`` holds, so both paths meet in
  :func:`raw_scene_from_history` and give identical tensors (tested by
  ``test_scenario_and_simulation_paths_give_identical_features`` in the devkit integration tests).

Route: corrected once against the ego state at the scenario's start (iteration 0) - what the planner does on its
first step - with :func:`nuplan_pidimt.features.route.correct_route` on a graph read by :func:`route_graph`.
"""
from __future__ import annotations

from collections import deque
from typing import Dict, Iterable, List, Optional, Sequence, Tuple

import numpy as np
from shapely.geometry import Point

from nuplan.common.actor_state.ego_state import EgoState
from nuplan.common.actor_state.state_representation import Point2D
from nuplan.common.actor_state.tracked_objects_types import TrackedObjectType
from nuplan.common.maps.abstract_map import AbstractMap
from nuplan.common.maps.maps_datatypes import TrafficLightStatusData
from nuplan.planning.scenario_builder.abstract_scenario import AbstractScenario
from nuplan.planning.simulation.observation.observation_type import DetectionsTracks
from nuplan.planning.simulation.planner.abstract_planner import PlannerInitialization, PlannerInput

from nuplan_pidimt.config import FeatureConfig
from nuplan_pidimt.features.builder import Features, build_features, build_targets, scene_frame
from nuplan_pidimt.features.raw import EgoTrack, ObjectFrame, RawFuture, RawScene, TrafficLight
from nuplan_pidimt.features.route import RoadblockGraph, RouteCorrectionConfig, correct_route
from nuplan_pidimt.geometry.planar import wrap_angle
from nuplan_pidimt.nuplan.map_reader import AGENT_TYPES, ROADBLOCK_LAYERS, STATIC_TYPES, MapReader, roadblock


# --- objects ---------------------------------------------------------------------------------------------------
def ego_track(ego_states: Sequence[EgoState]) -> EgoTrack:
    """History of ego states (ascending, last = current) -> :class:`EgoTrack` (rear axle, body-frame dynamics)."""
    n = len(ego_states)
    if n == 0:
        raise ValueError("ego history is empty")
    t = np.array([s.time_point.time_s for s in ego_states], dtype=np.float64)
    poses = np.array([[s.rear_axle.x, s.rear_axle.y, s.rear_axle.heading] for s in ego_states])
    dyn = [s.dynamic_car_state for s in ego_states]
    vel = np.array([[d.rear_axle_velocity_2d.x, d.rear_axle_velocity_2d.y] for d in dyn])
    acc = np.array([[d.rear_axle_acceleration_2d.x, d.rear_axle_acceleration_2d.y] for d in dyn])
    steer = np.array([s.tire_steering_angle for s in ego_states], dtype=np.float64)
    yaw_rate = np.array([d.angular_velocity for d in dyn], dtype=np.float64)
    params = ego_states[-1].car_footprint.vehicle_parameters
    return EgoTrack(t, poses, vel, acc, steer, yaw_rate, width_m=float(params.width), length_m=float(params.length))


def object_frame(observation: DetectionsTracks, timestamp_s: float, types: Dict[TrackedObjectType, int]
                 ) -> ObjectFrame:
    """The tracked objects of the given types in one observation -> :class:`ObjectFrame` (global frame)."""
    objs = observation.tracked_objects.get_tracked_objects_of_types(list(types))
    if not objs:
        return ObjectFrame.empty(timestamp_s)
    tokens = [o.track_token for o in objs]
    kinds = np.array([int(types[o.tracked_object_type]) for o in objs], dtype=np.int64)
    poses = np.array([[o.center.x, o.center.y, o.center.heading] for o in objs], dtype=np.float64)
    vel = np.array([[o.velocity.x, o.velocity.y] if getattr(o, "velocity", None) is not None else [0.0, 0.0]
                    for o in objs], dtype=np.float64)
    vel = np.where(np.isfinite(vel), vel, 0.0)  # static objects carry no (or NaN) velocity
    sizes = np.array([[o.box.width, o.box.length] for o in objs], dtype=np.float64)
    return ObjectFrame(timestamp_s, tokens, kinds, poses, vel, sizes)


def traffic_lights(data: Optional[Iterable[TrafficLightStatusData]]) -> Dict[str, TrafficLight]:
    """Traffic-light data -> {lane connector id: status}."""
    out: Dict[str, TrafficLight] = {}
    for d in data or ():
        out[str(d.lane_connector_id)] = TrafficLight(int(d.status))
    return out


# --- route -----------------------------------------------------------------------------------------------------
def start_roadblocks(map_api: AbstractMap, ego_state: EgoState, search_radius_m: float = 5.0) -> List[str]:
    """Roadblocks (and connectors) that contain the ego rear axle, best heading alignment first; when none
    contains it, those within ``search_radius_m``, nearest first."""
    pt = Point2D(ego_state.rear_axle.x, ego_state.rear_axle.y)
    heading = ego_state.rear_axle.heading
    scored: List[Tuple[float, float, str]] = []
    for layer in ROADBLOCK_LAYERS:
        for rb in map_api.get_all_map_objects(pt, layer):
            err = np.pi
            for lane in rb.interior_edges:
                pose = lane.baseline_path.get_nearest_pose_from_position(pt)
                err = min(err, abs(float(wrap_angle(np.array(pose.heading - heading)))))
            scored.append((err, 0.0, str(rb.id)))
    if not scored:
        objs = map_api.get_proximal_map_objects(pt, search_radius_m, list(ROADBLOCK_LAYERS))
        for layer in ROADBLOCK_LAYERS:
            for rb in objs.get(layer, []):
                scored.append((0.0, float(rb.polygon.distance(Point(pt.x, pt.y))), str(rb.id)))
    scored.sort()
    return [s[2] for s in scored]


def route_graph(map_api: AbstractMap, seeds: Sequence[str], max_depth: int) -> RoadblockGraph:
    """Successor lists of every roadblock reachable from ``seeds`` within ``max_depth`` outgoing edges."""
    succ: Dict[str, Tuple[str, ...]] = {}
    depth: Dict[str, int] = {}
    queue: deque = deque()
    for s in seeds:
        if str(s) not in depth:
            depth[str(s)] = 0
            queue.append(str(s))
    while queue:
        rid = queue.popleft()
        obj = roadblock(map_api, rid)
        nxt = tuple(str(e.id) for e in obj.outgoing_edges) if obj is not None else ()  # type: ignore[attr-defined]
        succ[rid] = nxt
        if depth[rid] >= max_depth:
            continue
        for n in nxt:
            if n not in depth:
                depth[n] = depth[rid] + 1
                queue.append(n)
    return RoadblockGraph(succ)


def corrected_route(map_api: AbstractMap, route_roadblock_ids: Sequence[str], ego_state: EgoState,
                    cfg: Optional[RouteCorrectionConfig] = None) -> List[str]:
    """The route after :func:`correct_route` against the ego state (off-route start, gaps, loops); ``cfg``
    defaults to :class:`RouteCorrectionConfig`'s defaults."""
    cfg = cfg if cfg is not None else RouteCorrectionConfig()
    route = [str(r) for r in route_roadblock_ids]
    starts = start_roadblocks(map_api, ego_state)
    graph = route_graph(map_api, list(dict.fromkeys(starts + route)), cfg.max_search_depth)
    return correct_route(route, starts, graph, cfg)


# --- the shared path -------------------------------------------------------------------------------------------
def raw_scene_from_history(ego_states: Sequence[EgoState], observations: Sequence[DetectionsTracks],
                           traffic_light_data: Optional[Iterable[TrafficLightStatusData]], map_api: AbstractMap,
                           route_roadblock_ids: Sequence[str], cfg: FeatureConfig,
                           map_reader: Optional[MapReader] = None) -> RawScene:
    """Aligned ego / observation histories (ascending, last = now) -> :class:`RawScene`.

    Only entries inside the history window (``cfg.history_s`` plus half a step) are converted; the feature
    function matches them to its grid by timestamp.

    :param map_reader: the run's reader of ``map_api`` (its lane cache is kept across steps); a fresh one when None.
    """
    if len(ego_states) != len(observations):
        raise ValueError(f"{len(ego_states)} ego states but {len(observations)} observations")
    if map_reader is None:
        map_reader = MapReader(map_api)
    elif map_reader.map_api is not map_api:
        raise ValueError("raw_scene_from_history: map_reader reads another map API than map_api")
    t_now = ego_states[-1].time_point.time_s
    keep = [i for i, s in enumerate(ego_states) if t_now - s.time_point.time_s <= cfg.history_s + 0.5 * cfg.past_dt_s]
    ego_states = [ego_states[i] for i in keep]
    observations = [observations[i] for i in keep]
    ego = ego_track(ego_states)
    frames = [object_frame(o, s.time_point.time_s, AGENT_TYPES) for s, o in zip(ego_states, observations)]
    static = object_frame(observations[-1], t_now, STATIC_TYPES)
    x, y, _ = ego.current_pose
    lanes = map_reader.map_lanes(x, y, cfg.map_radius_m)
    return RawScene(ego=ego, agent_frames=frames, static_objects=static, lanes=lanes,
                    traffic_lights=traffic_lights(traffic_light_data), route_roadblock_ids=tuple(route_roadblock_ids))


def raw_scene_from_simulation(current_input: PlannerInput, initialization: PlannerInitialization,
                              cfg: FeatureConfig, route_roadblock_ids: Optional[Sequence[str]] = None,
                              map_reader: Optional[MapReader] = None) -> RawScene:
    """A simulation step -> :class:`RawScene`.

    :param route_roadblock_ids: the corrected route (the planner corrects once, on its first step); defaults to
        ``initialization.route_roadblock_ids`` as given.
    :param map_reader: the planner's reader of ``initialization.map_api`` (one per run: its lane cache is kept).
    """
    history = current_input.history
    route = initialization.route_roadblock_ids if route_roadblock_ids is None else route_roadblock_ids
    return raw_scene_from_history(list(history.ego_states), list(history.observations),
                                  current_input.traffic_light_data, initialization.map_api, route, cfg, map_reader)


def scenario_history(scenario: AbstractScenario, iteration: int, cfg: FeatureConfig
                     ) -> Tuple[List[EgoState], List[DetectionsTracks]]:
    """Ego states and observations of the history window at ``iteration``, as a simulation buffer holds them."""
    n_past = cfg.past_frames - 1
    past_ego = list(scenario.get_ego_past_trajectory(iteration, cfg.history_s, num_samples=n_past))
    past_obs = list(scenario.get_past_tracked_objects(iteration, cfg.history_s, num_samples=n_past))
    if len(past_ego) != len(past_obs):
        raise ValueError(f"scenario {scenario.token}: {len(past_ego)} past ego states, {len(past_obs)} past frames")
    return (past_ego + [scenario.get_ego_state_at_iteration(iteration)],
            past_obs + [scenario.get_tracked_objects_at_iteration(iteration)])


def raw_scene_from_scenario(scenario: AbstractScenario, iteration: int, cfg: FeatureConfig,
                            route_roadblock_ids: Optional[Sequence[str]] = None) -> RawScene:
    """A scenario at an iteration -> :class:`RawScene` (the training path).

    :param route_roadblock_ids: the corrected route; by default the scenario's route corrected against its
        initial ego state (what the planner does on its first simulation step).
    """
    if route_roadblock_ids is None:
        route_roadblock_ids = corrected_route(scenario.map_api, scenario.get_route_roadblock_ids(),
                                              scenario.initial_ego_state)
    ego_states, observations = scenario_history(scenario, iteration, cfg)
    tl = list(scenario.get_traffic_light_status_at_iteration(iteration))
    return raw_scene_from_history(ego_states, observations, tl, scenario.map_api, route_roadblock_ids, cfg)


def raw_future_from_scenario(scenario: AbstractScenario, iteration: int, cfg: FeatureConfig) -> RawFuture:
    """Future ego poses and agent frames over ``cfg.horizon_s`` after ``iteration``."""
    ego = list(scenario.get_ego_future_trajectory(iteration, cfg.horizon_s, num_samples=cfg.future_steps))
    obs = list(scenario.get_future_tracked_objects(iteration, cfg.horizon_s, num_samples=cfg.future_steps))
    t = np.array([s.time_point.time_s for s in ego], dtype=np.float64)
    poses = np.array([[s.rear_axle.x, s.rear_axle.y, s.rear_axle.heading] for s in ego]).reshape(-1, 3)
    frames = [object_frame(o, s.time_point.time_s, AGENT_TYPES) for s, o in zip(ego, obs)]
    return RawFuture(t, poses, frames)


def targets_from_scenario(scenario: AbstractScenario, iteration: int, cfg: FeatureConfig,
                          raw: Optional[RawScene] = None) -> Features:
    """Training targets (``agents_future``, ``agents_future_mask``) of a scenario at an iteration."""
    raw = raw_scene_from_scenario(scenario, iteration, cfg) if raw is None else raw
    return build_targets(raw, raw_future_from_scenario(scenario, iteration, cfg), cfg)


def features_from_scenario(scenario: AbstractScenario, iteration: int, cfg: FeatureConfig,
                           with_targets: bool = True) -> Features:
    """Convenience for the training cache: inputs (+ targets) of one sample, no batch dim."""
    raw = raw_scene_from_scenario(scenario, iteration, cfg)
    frame = scene_frame(raw, cfg)  # one reference line for inputs and targets
    out = build_features(raw, cfg, frame)
    if with_targets:
        out.update(build_targets(raw, raw_future_from_scenario(scenario, iteration, cfg), cfg, frame))
    return out
