"""Devkit simulation log (``*.msgpack.xz`` / ``*.pkl.xz``) -> :class:`~nuplan_pidimt.viz.scene.ScenarioRun`.

Works for any planner's log: the scene, the ego, the agents, the traffic lights and the planned trajectory come
from the devkit's ``SimulationHistory``; the expert from the scenario's log DB (skipped with a warning when the
DB is not reachable); our planner's extra record (``planner.debug_record``, see
:mod:`nuplan_pidimt.nuplan.debug_record`) is read by duck typing when present.
"""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

import numpy as np

from nuplan_pidimt.viz.scene import AGENT_BICYCLE, AGENT_OTHER, AGENT_PEDESTRIAN, AGENT_VEHICLE, Frame, \
    MapGeometry, Polygon, ScenarioRun, box_corners

logger = logging.getLogger(__name__)

MAP_MARGIN_M = 60.0  # [m] map drawn beyond the driven / expert paths


def load_log(path: Path) -> Any:
    """The devkit's ``SimulationLog`` object stored at ``path``."""
    from nuplan.planning.simulation.simulation_log import SimulationLog

    return SimulationLog.load_data(Path(path))


def _rings(geom: Any) -> List[Polygon]:
    """shapely (Multi)Polygon -> list of polygons as rings."""
    if geom is None or geom.is_empty:
        return []
    if geom.geom_type == "MultiPolygon":
        return [r for g in geom.geoms for r in _rings(g)]
    if geom.geom_type != "Polygon":
        return []
    return [[np.asarray(geom.exterior.coords, dtype=np.float64)[:, :2]]
            + [np.asarray(i.coords, dtype=np.float64)[:, :2] for i in geom.interiors]]


def _line(obj: Any) -> np.ndarray:
    return np.asarray(obj.baseline_path.linestring.coords, dtype=np.float64)[:, :2]


def map_geometry(map_api: Any, bounds: Tuple[float, float, float, float]) -> MapGeometry:
    """Lanes, lane connectors, crosswalks, stop lines and the drivable area within ``bounds`` (xmin, ymin, xmax,
    ymax)."""
    from nuplan.common.actor_state.state_representation import Point2D
    from nuplan.common.maps.maps_datatypes import SemanticMapLayer as L

    xmin, ymin, xmax, ymax = bounds
    centre = Point2D((xmin + xmax) / 2, (ymin + ymax) / 2)
    radius = float(np.hypot(xmax - xmin, ymax - ymin) / 2)
    layers = [L.LANE, L.LANE_CONNECTOR, L.CROSSWALK, L.STOP_LINE]
    objs = map_api.get_proximal_map_objects(centre, radius, layers)
    geo = MapGeometry()
    for lane in objs.get(L.LANE, []):
        geo.lanes += _rings(lane.polygon)
        geo.lane_centerlines.append(_line(lane))
    for conn in objs.get(L.LANE_CONNECTOR, []):
        geo.connectors += _rings(conn.polygon)
        geo.connector_centerlines.append(_line(conn))
        geo.connector_ids.append(str(conn.id))
    for cw in objs.get(L.CROSSWALK, []):
        geo.crosswalks += _rings(cw.polygon)
    for sl in objs.get(L.STOP_LINE, []):
        geo.stop_lines += _rings(sl.polygon)
    geo.drivable = _drivable(map_api, bounds, objs)
    return geo


def _drivable(map_api: Any, bounds: Tuple[float, float, float, float], objs: Dict[Any, list]) -> List[Polygon]:
    """The map's drivable-area layer within ``bounds``; where a map has none, the lanes and connectors."""
    import shapely.geometry as sg
    from nuplan.common.maps.maps_datatypes import SemanticMapLayer as L

    try:
        layer = map_api._get_vector_map_layer(L.DRIVABLE_AREA)  # the devkit's own drivable area (a GeoDataFrame)
        box = sg.box(*bounds)
        geoms = [g for g in layer.geometry.values if g is not None and g.intersects(box)]
        return [r for g in geoms for r in _rings(g)]
    except Exception as e:  # noqa: BLE001 - a map without the layer still gets a picture
        logger.warning("no drivable-area layer (%s: %s); drawing lanes and connectors as drivable", type(e).__name__,
                       e)
        return [r for k in (L.LANE, L.LANE_CONNECTOR) for o in objs.get(k, []) for r in _rings(o.polygon)]


def _agent_kind(tracked_object_type: Any) -> int:
    name = getattr(tracked_object_type, "name", str(tracked_object_type)).upper()
    return {"VEHICLE": AGENT_VEHICLE, "PEDESTRIAN": AGENT_PEDESTRIAN, "BICYCLE": AGENT_BICYCLE}.get(name, AGENT_OTHER)


def _agents(observation: Any) -> Tuple[np.ndarray, np.ndarray]:
    tracked = getattr(getattr(observation, "tracked_objects", None), "tracked_objects", None) or []
    corners, kinds = [], []
    for obj in tracked:
        b = obj.box
        corners.append(box_corners(b.center.x, b.center.y, b.center.heading, b.length, b.width))
        kinds.append(_agent_kind(obj.tracked_object_type))
    return np.array(corners, dtype=np.float64).reshape(-1, 4, 2), np.array(kinds, dtype=np.int64)


def ego_corners(ego_state: Any) -> np.ndarray:
    params = ego_state.car_footprint.vehicle_parameters
    c = ego_state.center
    return box_corners(c.x, c.y, c.heading, params.length, params.width)


def _plan_xy(trajectory: Any) -> np.ndarray:
    if trajectory is None:
        return np.zeros((0, 2))
    states = trajectory.get_sampled_trajectory()
    return np.array([[s.rear_axle.x, s.rear_axle.y] for s in states], dtype=np.float64).reshape(-1, 2)


def debug_steps(planner: Any) -> Dict[int, Any]:
    """``planner.debug_record`` by iteration ({} when the planner kept none)."""
    record = getattr(planner, "debug_record", None)
    steps = getattr(record, "steps", None) or []
    return {int(s.iteration): s for s in steps}


def _xy(step: Any, name: str) -> Optional[np.ndarray]:
    """Absolute x, y of a debug-record field (:meth:`StepDebug.xy`; plain global arrays also work)."""
    if step is None:
        return None
    if hasattr(step, "xy"):
        return step.xy(name)
    a = getattr(step, name, None)
    return None if a is None else np.asarray(a, dtype=np.float64)[..., :2]


def frames_from_history(history: Any, debug: Optional[Dict[int, Any]] = None) -> List[Frame]:
    frames: List[Frame] = []
    debug = debug or {}
    t0: Optional[int] = None
    for sample in history.data:
        ego = sample.ego_state
        t0 = ego.time_point.time_us if t0 is None else t0
        agents, kinds = _agents(sample.observation)
        lights = {str(tl.lane_connector_id): int(getattr(tl.status, "value", tl.status))
                  for tl in (sample.traffic_light_status or [])}
        it = int(sample.iteration.index)
        dbg = debug.get(it)
        frames.append(Frame(
            iteration=it, time_s=(ego.time_point.time_us - t0) * 1e-6,
            ego_pose=np.array([ego.rear_axle.x, ego.rear_axle.y, ego.rear_axle.heading]),
            ego_corners=ego_corners(ego), speed_mps=float(ego.dynamic_car_state.rear_axle_velocity_2d.x),
            agents_corners=agents, agents_kind=kinds, plan=_plan_xy(sample.trajectory), lights=lights,
            model_plan=_xy(dbg, "model_plan"), neighbours=_xy(dbg, "neighbours"), proposals=_xy(dbg, "proposals"),
            chosen=getattr(dbg, "chosen", None)))
    return frames


def expert_path(scenario: Any) -> Optional[np.ndarray]:
    try:
        states = list(scenario.get_expert_ego_trajectory())
    except Exception as e:  # noqa: BLE001 - the log DB may be gone; the picture goes without the expert
        logger.warning("expert trajectory not available (%s: %s)", type(e).__name__, e)
        return None
    return np.array([[s.rear_axle.x, s.rear_axle.y] for s in states], dtype=np.float64).reshape(-1, 2)


def scenario_run(log: Any, score: Optional[float] = None, margin_m: float = MAP_MARGIN_M,
                 with_expert: bool = True) -> ScenarioRun:
    """A loaded ``SimulationLog`` -> :class:`ScenarioRun` (map within ``margin_m`` of the paths)."""
    scenario, history, planner = log.scenario, log.simulation_history, log.planner
    frames = frames_from_history(history, debug_steps(planner))
    expert = expert_path(scenario) if with_expert else None
    pts = [f.ego_pose[None, :2] for f in frames] + ([expert] if expert is not None and len(expert) else [])
    allp = np.concatenate(pts, axis=0)
    bounds = (allp[:, 0].min() - margin_m, allp[:, 1].min() - margin_m, allp[:, 0].max() + margin_m,
              allp[:, 1].max() + margin_m)
    name = planner.name() if hasattr(planner, "name") else type(planner).__name__
    return ScenarioRun(token=str(scenario.token), scenario_type=str(scenario.scenario_type),
                       log_name=str(scenario.log_name), map_name=str(getattr(history.map_api, "map_name", "")),
                       planner_name=str(name), frames=frames, map=map_geometry(history.map_api, bounds),
                       expert_path=expert, score=score)


__all__ = ["debug_steps", "ego_corners", "expert_path", "frames_from_history", "load_log",
           "map_geometry", "scenario_run"]
