"""The devkit map as both adapters read it: lanes near a point, roadblocks by id, the layers and object types.

:class:`MapReader` holds the one cache of lane objects of a map (the map is static): each lane or lane connector is
read from the map API once and kept as the features' :class:`~nuplan_pidimt.features.raw.MapLane` and the
refiner's :class:`~nuplan_pidimt.refine.types.LaneItem`, each built when first asked for. The planner builds one
reader per run in ``initialize`` and hands it to the feature extraction
(:mod:`nuplan_pidimt.nuplan.feature_builder`) and to the refinement adapter
(:mod:`nuplan_pidimt.nuplan.refine_adapter`); the training path builds one per sample.
"""
from __future__ import annotations

from typing import Any, Dict, List, Optional, Tuple

import numpy as np
from nuplan.common.actor_state.state_representation import Point2D
from nuplan.common.actor_state.tracked_objects_types import TrackedObjectType
from nuplan.common.maps.abstract_map import AbstractMap
from nuplan.common.maps.maps_datatypes import SemanticMapLayer

from nuplan_pidimt.features.raw import AgentKind, MapLane, StaticKind
from nuplan_pidimt.refine.types import LaneItem

#: Tracked objects the features see as agents, and as static objects (the refiner maps the same agent types).
AGENT_TYPES: Dict[TrackedObjectType, AgentKind] = {
    TrackedObjectType.VEHICLE: AgentKind.VEHICLE,
    TrackedObjectType.PEDESTRIAN: AgentKind.PEDESTRIAN,
    TrackedObjectType.BICYCLE: AgentKind.BICYCLE,
}
STATIC_TYPES: Dict[TrackedObjectType, StaticKind] = {
    TrackedObjectType.CZONE_SIGN: StaticKind.CZONE_SIGN,
    TrackedObjectType.BARRIER: StaticKind.BARRIER,
    TrackedObjectType.TRAFFIC_CONE: StaticKind.TRAFFIC_CONE,
    TrackedObjectType.GENERIC_OBJECT: StaticKind.GENERIC,
}
ROADBLOCK_LAYERS: Tuple[SemanticMapLayer, ...] = (SemanticMapLayer.ROADBLOCK, SemanticMapLayer.ROADBLOCK_CONNECTOR)
LANE_LAYERS: Tuple[SemanticMapLayer, ...] = (SemanticMapLayer.LANE, SemanticMapLayer.LANE_CONNECTOR)


def polyline_coords(polyline: Any) -> np.ndarray:
    """A devkit polyline map object (baseline path, boundary) -> [n, 2] x, y [m]."""
    return np.asarray(polyline.linestring.coords, dtype=np.float64)[:, :2]


def roadblock(map_api: AbstractMap, roadblock_id: str) -> Optional[Any]:
    """The roadblock or roadblock connector with this id, or None."""
    for layer in ROADBLOCK_LAYERS:
        obj = map_api.get_map_object(str(roadblock_id), layer)
        if obj is not None:
            return obj
    return None


class _Lane:
    """One lane or lane connector of the map API and its two views, each built on first use."""

    __slots__ = ("obj", "is_connector", "_map_lane", "_lane_item")

    def __init__(self, obj: Any, is_connector: bool) -> None:
        self.obj, self.is_connector = obj, is_connector
        self._map_lane: Optional[MapLane] = None
        self._lane_item: Optional[LaneItem] = None

    def map_lane(self) -> MapLane:
        if self._map_lane is None:
            obj, limit = self.obj, self.obj.speed_limit_mps
            self._map_lane = MapLane(str(obj.id), str(obj.get_roadblock_id()), polyline_coords(obj.baseline_path),
                                     polyline_coords(obj.left_boundary), polyline_coords(obj.right_boundary),
                                     float(limit) if limit is not None else None, self.is_connector)
        return self._map_lane

    def lane_item(self) -> LaneItem:
        if self._lane_item is None:
            obj, limit = self.obj, self.obj.speed_limit_mps
            self._lane_item = LaneItem(obj.polygon, polyline_coords(obj.baseline_path),
                                       float(limit) if limit is not None else float("nan"), str(obj.id))
        return self._lane_item


class MapReader:
    """Lane queries on one map API with one cache of lane objects by layer and id (see the module docstring).

    :param map_api: the devkit map.
    """

    def __init__(self, map_api: AbstractMap) -> None:
        self.map_api = map_api
        self._lanes: Dict[str, _Lane] = {}

    def __getstate__(self) -> Dict[str, Any]:
        # the simulation log pickles the planner: leave out the cached devkit lane objects (they reference the
        # map's whole vector layers); an unpickled reader reads them from the map again
        return {"map_api": self.map_api, "_lanes": {}}

    def _lanes_near(self, x: float, y: float, radius_m: float) -> List[_Lane]:
        """Lanes, then lane connectors, within ``radius_m`` of (x, y) (the map API's polygon query), in its order."""
        objs = self.map_api.get_proximal_map_objects(Point2D(x, y), radius_m, list(LANE_LAYERS))
        out: List[_Lane] = []
        for layer in LANE_LAYERS:
            for obj in objs.get(layer, []):
                key = f"{int(layer)}:{obj.id}"
                lane = self._lanes.get(key)
                if lane is None:
                    lane = self._lanes[key] = _Lane(obj, layer == SemanticMapLayer.LANE_CONNECTOR)
                out.append(lane)
        return out

    def map_lanes(self, x: float, y: float, radius_m: float) -> List[MapLane]:
        """The features' lanes and lane connectors within ``radius_m`` of (x, y), sorted by id."""
        out = [lane.map_lane() for lane in self._lanes_near(x, y, radius_m)]
        out.sort(key=lambda ln: (ln.lane_id, ln.is_connector))
        return out

    def lane_items(self, xy: Tuple[float, float], radius_m: float) -> List[LaneItem]:
        """The refiner's lanes and lane connectors (polygon, baseline, speed limit) within ``radius_m`` of ``xy``."""
        return [lane.lane_item() for lane in self._lanes_near(xy[0], xy[1], radius_m)]
