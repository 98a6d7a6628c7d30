"""Thin devkit adapter of the refiner: builds :class:`~nuplan_pidimt.refine.RefineInputs` from devkit objects.

All the logic lives in the devkit-free :mod:`nuplan_pidimt.refine`; this module only reads the map (through the
run's :class:`~nuplan_pidimt.nuplan.map_reader.MapReader`, whose lane cache it shares with the feature extraction),
the ego state, the detections and the traffic lights, and converts the refiner's global trajectory back to the
planner's ego frame.

Planner hook: :func:`build_refiner` -> :class:`DevkitRefiner`, whose ``refine(plan, raw, current_input)`` takes the
model's ego-frame plan [T, 3] (None in refine-only mode) and returns the refined ego-frame plan [T, 3].
"""
from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np
import shapely
from nuplan.common.actor_state.agent import Agent
from nuplan.common.actor_state.ego_state import EgoState
from nuplan.common.actor_state.state_representation import Point2D
from nuplan.common.actor_state.tracked_objects_types import TrackedObjectType
from nuplan.common.actor_state.vehicle_parameters import VehicleParameters
from nuplan.common.maps.abstract_map import AbstractMap
from nuplan.common.maps.maps_datatypes import SemanticMapLayer, TrafficLightStatusData, TrafficLightStatusType
from nuplan.planning.simulation.observation.observation_type import DetectionsTracks
from shapely.geometry import Point

from nuplan_pidimt.geometry.planar import poses_to_global, poses_to_local, wrap_angle_atan2
from nuplan_pidimt.nuplan.map_reader import AGENT_TYPES, MapReader, polyline_coords, roadblock
from nuplan_pidimt.refine import (
    AgentsArray,
    AgentType,
    LaneItem,
    RefineConfig,
    RefineInputs,
    Refiner,
    RefineResult,
    StateIndex,
    VehicleDims,
)
from nuplan_pidimt.refine.observation.centerline import (
    LaneGraph,
    LaneNode,
    build_centerline,
    lanes_containing,
    route_lane_search,
    start_lane,
)

logger = logging.getLogger(__name__)

_AGENT_TYPES = {t: AgentType[kind.name] for t, kind in AGENT_TYPES.items()}  # the features' agents, by name
_DRIVABLE_LAYERS = [SemanticMapLayer.ROADBLOCK, SemanticMapLayer.ROADBLOCK_CONNECTOR, SemanticMapLayer.CARPARK_AREA,
                    SemanticMapLayer.INTERSECTION]


@dataclass(frozen=True)
class RefineAdapterConfig:
    """What the adapter reads from the map around the ego."""

    map_radius_m: float = 80.0  # [m] drivable area, lanes and agents within this radius of the ego
    max_route_roadblocks: int = 30  # roadblocks ahead in the centerline search (PDM-Closed)
    centerline_resolution_m: float = 1.0  # [m]

    def __post_init__(self) -> None:
        if self.map_radius_m <= 0 or self.max_route_roadblocks < 1 or self.centerline_resolution_m <= 0:
            raise ValueError(f"RefineAdapterConfig values must be positive, got {self}")


# --- devkit objects -> arrays ------------------------------------------------------------------------------------
def ego_array(ego_state: EgoState) -> np.ndarray:
    """[9] x, y, heading, vx, vy, ax, ay, steering angle, yaw rate at the rear axle (body-frame dynamics)."""
    dyn = ego_state.dynamic_car_state
    return np.array([ego_state.rear_axle.x, ego_state.rear_axle.y, ego_state.rear_axle.heading,
                     dyn.rear_axle_velocity_2d.x, dyn.rear_axle_velocity_2d.y,
                     dyn.rear_axle_acceleration_2d.x, dyn.rear_axle_acceleration_2d.y,
                     ego_state.tire_steering_angle, dyn.angular_velocity], dtype=np.float64)


def ego_history_array(ego_states: Sequence[EgoState], dt_s: float, max_steps: int) -> Optional[np.ndarray]:
    """The driven past before the last state of ``ego_states`` -> [H, len(StateIndex)] rear-axle states at ``dt_s``
    spacing, oldest first, H <= ``max_steps`` (the longest run of frames found at now - k dt, within dt / 4).

    :return: None when no earlier frame is on the grid or a value is not finite (the comfort check then looks at
        the proposals alone).
    """
    if max_steps <= 0 or len(ego_states) < 2:
        return None
    times = np.array([s.time_point.time_s for s in ego_states], dtype=np.float64)
    now = times[-1]
    rows: List[np.ndarray] = []
    for k in range(1, max_steps + 1):
        i = int(np.argmin(np.abs(times[:-1] - (now - k * dt_s))))
        if abs(times[i] - (now - k * dt_s)) > dt_s / 4:
            break
        s = ego_states[i]
        dyn = s.dynamic_car_state
        row = np.zeros(len(StateIndex))
        row[StateIndex.X], row[StateIndex.Y] = s.rear_axle.x, s.rear_axle.y
        row[StateIndex.HEADING] = s.rear_axle.heading
        row[StateIndex.VELOCITY] = dyn.rear_axle_velocity_2d.x
        row[StateIndex.ACCELERATION] = dyn.rear_axle_acceleration_2d.x
        row[StateIndex.STEERING_ANGLE] = s.tire_steering_angle
        row[StateIndex.STEERING_RATE] = dyn.tire_steering_rate
        row[StateIndex.YAW_RATE] = dyn.angular_velocity
        row[StateIndex.YAW_ACCEL] = dyn.angular_acceleration
        rows.append(row)
    if not rows:
        return None
    out = np.stack(rows[::-1])  # oldest first
    return out if np.all(np.isfinite(out)) else None


def vehicle_dims(params: VehicleParameters) -> VehicleDims:
    return VehicleDims(length_m=params.length, width_m=params.width,
                       rear_axle_to_center_m=params.rear_axle_to_center, wheel_base_m=params.wheel_base)


def agents_array(observation: DetectionsTracks, center_xy: Tuple[float, float], radius_m: float,
                 predictions_by_track: Optional[Mapping[str, np.ndarray]] = None, dt_s: float = 0.1) -> AgentsArray:
    """Tracked objects within ``radius_m`` (ego excluded): agents keep their velocity, static objects get none.

    :param predictions_by_track: optional track token -> [T, 3] predicted global box-centre poses at ``dt_s``
        (e.g. the model's neighbour predictions); agents without one get constant-velocity rows.
    """
    rows, sizes, types, ids = [], [], [], []
    cx, cy = center_xy
    for obj in observation.tracked_objects.tracked_objects:
        if obj.tracked_object_type == TrackedObjectType.EGO:
            continue
        c = obj.center
        if np.hypot(c.x - cx, c.y - cy) > radius_m:
            continue
        kind = _AGENT_TYPES.get(obj.tracked_object_type, AgentType.STATIC_OBJECT)
        vx, vy = (obj.velocity.x, obj.velocity.y) if isinstance(obj, Agent) and kind != AgentType.STATIC_OBJECT \
            else (0.0, 0.0)
        rows.append([c.x, c.y, c.heading, vx, vy])
        sizes.append([max(obj.box.length, 0.1), max(obj.box.width, 0.1)])
        types.append(int(kind))
        ids.append(str(obj.track_token))
    if not rows:
        return AgentsArray.empty()
    states = np.array(rows)
    predictions = None
    if predictions_by_track:
        steps = max(len(p) for p in predictions_by_track.values())
        t = np.arange(1, steps + 1) * dt_s
        predictions = np.empty((len(rows), steps, 3))  # constant velocity where no prediction is given
        predictions[:, :, 0] = states[:, None, 0] + states[:, None, 3] * t
        predictions[:, :, 1] = states[:, None, 1] + states[:, None, 4] * t
        predictions[:, :, 2] = states[:, None, 2]
        for i, token in enumerate(ids):
            pred = predictions_by_track.get(token)
            if pred is not None and len(pred):
                k = min(len(pred), steps)
                predictions[i, :k] = np.asarray(pred, dtype=np.float64)[:k, :3]
                predictions[i, k:] = predictions[i, k - 1]
    return AgentsArray(states, np.array(sizes), np.array(types), predictions=predictions, ids=ids)


def route_lane_graph(map_api: AbstractMap, route_roadblock_ids: Sequence[str]) -> LaneGraph:
    """Lanes of the route's roadblocks as a :class:`LaneGraph` (successors, lengths, baselines, speed limits)."""
    graph = LaneGraph()
    for rid in dict.fromkeys(str(r) for r in route_roadblock_ids):
        rb = roadblock(map_api, rid)
        if rb is None:
            continue
        for lane in rb.interior_edges:
            limit = lane.speed_limit_mps
            graph.add(LaneNode(str(lane.id), rid, tuple(str(e.id) for e in lane.outgoing_edges),
                               float(lane.baseline_path.length), polyline_coords(lane.baseline_path),
                               float(limit) if limit is not None else float("nan"), lane.polygon))
    return graph


def drivable_area(map_api: AbstractMap, xy: Tuple[float, float], radius_m: float) -> Any:
    """Drivable surface within ``radius_m``: roadblocks, roadblock connectors, car parks and intersections (public
    API, PDM-Closed's choice) united with the devkit's ``DRIVABLE_AREA`` layer (road segments incl. shoulders,
    intersections, generic drivable areas, car parks: what ``drivable_area_compliance`` measures against), read
    through the map's vector layer when it has one."""
    objs = map_api.get_proximal_map_objects(Point2D(*xy), radius_m, _DRIVABLE_LAYERS)
    polys = [o.polygon for layer in _DRIVABLE_LAYERS for o in objs.get(layer, [])]
    get_layer = getattr(map_api, "_get_vector_map_layer", None)
    if get_layer is not None:
        try:
            layer = get_layer(SemanticMapLayer.DRIVABLE_AREA)
            if layer is not None and len(layer):
                patch = shapely.box(xy[0] - radius_m, xy[1] - radius_m, xy[0] + radius_m, xy[1] + radius_m)
                idx = layer.sindex.query(patch, predicate="intersects")
                polys.extend(layer.geometry.iloc[idx].tolist())
        except Exception as e:  # noqa: BLE001 - maps without the layer: the public layers alone
            logger.debug("refine adapter: no DRIVABLE_AREA vector layer (%s)", e)
    if not polys:
        return Point(*xy).buffer(0.01)
    return shapely.union_all(np.array(polys, dtype=object))


def red_light_polygons(map_api: AbstractMap, traffic_light_data: Optional[Sequence[TrafficLightStatusData]],
                       route_roadblock_ids: Sequence[str]) -> List[Any]:
    """Polygons of red lane connectors whose roadblock connector is on the route."""
    route = {str(r) for r in route_roadblock_ids}
    out = []
    for tl in traffic_light_data or []:
        if tl.status != TrafficLightStatusType.RED:
            continue
        conn = map_api.get_map_object(str(tl.lane_connector_id), SemanticMapLayer.LANE_CONNECTOR)
        if conn is not None and str(conn.get_roadblock_id()) in route:
            out.append(conn.polygon)
    return out


class MapCache:
    """Static-map queries reused across steps: drivable area and lanes per grid cell of ``cell_m`` (queried with
    the radius grown by a cell diagonal, so every ego position in the cell is covered); the lane items themselves
    come from the reader's one lane cache."""

    def __init__(self, map_reader: MapReader, cell_m: float = 10.0, max_cells: int = 64) -> None:
        self.map_reader = map_reader
        self.cell_m, self.max_cells = cell_m, max_cells
        self.cells: Dict[Tuple[int, int, float], Tuple[Any, List[LaneItem]]] = {}

    def get(self, xy: Tuple[float, float], radius_m: float) -> Tuple[Any, List[LaneItem]]:
        i, j = int(np.floor(xy[0] / self.cell_m)), int(np.floor(xy[1] / self.cell_m))
        key = (i, j, radius_m)
        if key not in self.cells:
            centre = ((i + 0.5) * self.cell_m, (j + 0.5) * self.cell_m)
            r = radius_m + self.cell_m * np.sqrt(2.0) / 2.0
            if len(self.cells) >= self.max_cells:
                self.cells.pop(next(iter(self.cells)))
            self.cells[key] = (drivable_area(self.map_reader.map_api, centre, r),
                               self.map_reader.lane_items(centre, r))
        return self.cells[key]


def build_refine_inputs(ego_state: EgoState, observation: DetectionsTracks, map_api: AbstractMap,
                        route_roadblock_ids: Sequence[str],
                        traffic_light_data: Optional[Sequence[TrafficLightStatusData]] = None,
                        learned_trajectory_global: Optional[np.ndarray] = None,
                        cfg: RefineAdapterConfig = RefineAdapterConfig(), unknown_speed_limit_mps: float = 15.0,
                        graph: Optional[LaneGraph] = None, map_cache: Optional[MapCache] = None,
                        predictions_by_track: Optional[Mapping[str, np.ndarray]] = None, dt_s: float = 0.1,
                        ego_history: Optional[np.ndarray] = None) -> RefineInputs:
    """Everything the refiner needs for one step, from devkit objects.

    :param graph: the route's lane graph (built here when None; the map is static, so callers cache it).
    :param map_cache: reused drivable area / lanes over ``map_api`` (built fresh when None).
    :param predictions_by_track: optional predicted global poses per track token (see :func:`agents_array`).
    :param ego_history: optional driven past (:func:`ego_history_array`), for the comfort check.
    :raises ValueError: when the route has no lanes near the ego (the planner falls back).
    """
    ego = ego_array(ego_state)
    xy = (float(ego[0]), float(ego[1]))
    graph = graph if graph is not None else route_lane_graph(map_api, route_roadblock_ids)
    if not graph.lanes:
        raise ValueError("refine adapter: the route has no lanes")
    # candidates: route lanes containing the ego, else all route lanes of the first two route roadblocks
    inside = lanes_containing(graph, xy[0], xy[1])
    first = [str(r) for r in list(dict.fromkeys(route_roadblock_ids))[:2]]
    candidates = inside or [lid for lid, n in graph.lanes.items() if n.roadblock_id in first] or list(graph.lanes)
    start = start_lane(graph, xy[0], xy[1], float(ego[2]), candidates)
    lanes = route_lane_search(graph, [start], route_roadblock_ids, cfg.max_route_roadblocks)
    centerline, limits = build_centerline(graph, lanes, cfg.centerline_resolution_m, unknown_speed_limit_mps)
    if map_cache is None:
        map_cache = MapCache(MapReader(map_api))
    elif map_cache.map_reader.map_api is not map_api:
        raise ValueError("build_refine_inputs: map_cache reads another map API than map_api")
    area, lane_list = map_cache.get(xy, cfg.map_radius_m)
    return RefineInputs(
        ego_state=ego,
        centerline=centerline,
        centerline_speed_limits_mps=limits,
        agents=agents_array(observation, xy, cfg.map_radius_m, predictions_by_track, dt_s),
        drivable_area=area,
        ego_dims=vehicle_dims(ego_state.car_footprint.vehicle_parameters),
        lanes=lane_list,
        red_light_polygons=red_light_polygons(map_api, traffic_light_data, route_roadblock_ids),
        learned_trajectory=learned_trajectory_global,
        time_s=ego_state.time_point.time_s,
        ego_history=ego_history,
    )


class DevkitRefiner:
    """The planner's refinement stage: devkit objects in, refined ego-frame plan out.

    :param refine_cfg: the refiner's configuration; :param adapter_cfg: what is read from the map.
    :param map_reader: the run's reader of ``map_api`` (shared with the feature extraction); a new one when None.
    """

    def __init__(self, map_api: AbstractMap, refine_cfg: RefineConfig,
                 adapter_cfg: RefineAdapterConfig = RefineAdapterConfig(),
                 map_reader: Optional[MapReader] = None) -> None:
        if map_reader is not None and map_reader.map_api is not map_api:
            raise ValueError("DevkitRefiner: map_reader reads another map API than map_api")
        self.map_api = map_api
        self.refiner = Refiner(refine_cfg)
        self.adapter_cfg = adapter_cfg
        self._graphs: Dict[Tuple[str, ...], LaneGraph] = {}
        self._map_cache = MapCache(map_reader if map_reader is not None else MapReader(map_api))
        self.last_result: Optional[RefineResult] = None

    @property
    def cfg(self) -> RefineConfig:
        return self.refiner.cfg

    def graph_for(self, route: Sequence[str]) -> LaneGraph:
        key = tuple(str(r) for r in route)
        if key not in self._graphs:
            self._graphs[key] = route_lane_graph(self.map_api, key)
        return self._graphs[key]

    def refine_step(self, ego_state: EgoState, observation: DetectionsTracks, route: Sequence[str],
                    traffic_light_data: Optional[Sequence[TrafficLightStatusData]],
                    plan_ego_frame: Optional[np.ndarray],
                    predictions_ego_frame: Optional[Mapping[str, np.ndarray]] = None,
                    ego_history: Optional[np.ndarray] = None) -> np.ndarray:
        """One step -> refined ego-frame plan [T, 3] (T = the refiner's output steps).

        :param predictions_ego_frame: optional track token -> [T, 3] predicted box-centre poses in the ego frame
            (the model's neighbour predictions; used when ``forecast: predictions``).
        """
        pose = (ego_state.rear_axle.x, ego_state.rear_axle.y, ego_state.rear_axle.heading)
        learned = poses_to_global(np.asarray(plan_ego_frame, dtype=np.float64)[:, :3], pose, wrap=None) \
            if plan_ego_frame is not None else None
        preds = {k: poses_to_global(np.asarray(v, dtype=np.float64)[:, :3], pose, wrap=None)
                 for k, v in (predictions_ego_frame or {}).items()}
        inputs = build_refine_inputs(ego_state, observation, self.map_api, route, traffic_light_data, learned,
                                     self.adapter_cfg, self.cfg.unknown_speed_limit_mps, self.graph_for(route),
                                     self._map_cache, preds or None, self.cfg.dt_s, ego_history)
        self.last_result = self.refiner(inputs)
        return poses_to_local(self.last_result.trajectory[1:, :3], pose, wrap=wrap_angle_atan2)

    def refine(self, plan: Optional[np.ndarray], raw: Any, current_input: Any,
               predictions_ego_frame: Optional[Mapping[str, np.ndarray]] = None) -> np.ndarray:
        """Planner hook: ``plan`` = model plan [T, 3] in the ego frame or None; ``raw`` = the step's RawScene (its
        corrected route is used); ``current_input`` = the devkit PlannerInput; ``predictions_ego_frame`` = optional
        neighbour predictions by track token (ego frame)."""
        ego_state, observation = current_input.history.current_state
        route = list(raw.route_roadblock_ids)
        steps = self.cfg.scoring.comfort.history_steps(self.cfg.dt_s)
        history = ego_history_array(list(current_input.history.ego_states), self.cfg.dt_s, steps) if steps else None
        return self.refine_step(ego_state, observation, route, current_input.traffic_light_data, plan,
                                predictions_ego_frame, history)


def build_refiner(cfg: RefineConfig, initialization: Any, features_cfg: Any = None,
                  map_reader: Optional[MapReader] = None,
                  adapter: Optional[RefineAdapterConfig] = None) -> DevkitRefiner:
    """Planner factory. ``cfg`` = the planner's refinement config (``PiDiMTPlannerConfig.refine``), ``adapter``
    its ``refine_adapter`` (None: the defaults). The output horizon follows ``features_cfg`` (future steps x dt)
    when given. ``map_reader``: the planner's reader of ``initialization.map_api`` (one lane cache for features and
    refiner).
    """
    adapter = adapter if adapter is not None else RefineAdapterConfig()
    if features_cfg is not None:
        dt = float(features_cfg.future_dt_s)
        if abs(dt - cfg.dt_s) > 1e-9:
            raise ValueError(f"refine dt_s={cfg.dt_s} must equal the features' future_dt_s={dt}")
        horizon = features_cfg.future_steps * dt
        cfg = dataclasses.replace(cfg, output_horizon_s=horizon,
                                  proposal_horizon_s=min(cfg.proposal_horizon_s, horizon))
    return DevkitRefiner(initialization.map_api, cfg, adapter, map_reader)
