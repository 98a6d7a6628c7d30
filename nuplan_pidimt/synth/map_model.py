"""In-memory model of a synthetic nuPlan map: the interface between the map generator and the log writer.

Plain dataclasses holding numpy arrays and shapely geometries; no devkit import. The map generator
(:mod:`nuplan_pidimt.synth.maps`) fills a :class:`SynthMap`; :mod:`nuplan_pidimt.synth.maps.gpkg` writes it
as a nuPlan ``map.gpkg``; the log writer reads lanes, connectors, lights and spawn points from it.

Coordinates
    Metres in the projected (UTM) frame of the map's city, the frame the devkit uses for maps and logs
    (``meta.projectedCoordSystem`` in the GPKG, ego/agent ``x, y`` in the log DB). Each city gets its real UTM
    zone and an origin close to where the real nuPlan map lies (see :data:`CITY_FRAMES`): e.g. Las Vegas
    EPSG:32611 near (664 000, 3 997 000) m. Absolute coordinates are float64 everywhere (ulp ~5e-10 m at
    4e6 m); never store them in float32 (ulp 0.25-0.5 m) - convert to an ego-centred frame first.

Headings
    [rad], counter-clockwise from the +x (east) axis. Baseline paths point in the direction of travel.
    Boundaries also point in the direction of travel of the lane(s) they bound.

Fids
    Positive ints, unique across *all* layers of one map (the devkit looks a route id up as a roadblock, then as
    a roadblock connector), including the rows of ``baseline_paths`` (``Lane/LaneConnector.baseline_path_fid``)
    and ``gen_lane_connectors_scaled_width_polygons`` (``LaneConnector.polygon_fid``). In the GPKG they are the
    rows' ``fid``; the devkit turns them into strings. Every lane connector (and roadblock connector) belongs to
    an :class:`Intersection` (kinds: signalised, tee, taper, carpark_access).

Lane graph
    Lane -> LaneConnector -> Lane, never lane -> lane directly (as in nuPlan). ``Lane.successor_fids`` are
    the connectors leaving the lane, ``Lane.predecessor_fids`` the connectors entering it; a connector's
    predecessor is ``exit_lane_fid`` and its successor ``entry_lane_fid``. Lanes of one roadblock are ordered
    by ``lane_index`` (0 = leftmost in the direction of travel); adjacent lanes share one :class:`Boundary`
    (lane i's right boundary fid == lane i+1's left boundary fid).

Map name / version rule (how a log points at a map)
    The devkit opens ``$NUPLAN_MAPS_ROOT/nuplan-maps-v1.0.json`` (the scenario builder's ``map_version``
    ``nuplan-maps-v1.0``), whose entries are ``{"<location>": {"version": "<folder>"}}``, and reads
    ``<location>/<folder>/map.gpkg``. A log's ``log.map_version`` column is the *map name* passed to
    ``get_maps_api(map_root, "nuplan-maps-v1.0", map_name)``, i.e. the **location** (one of :data:`LOCATIONS`),
    not the folder. Hence one synthetic map per location: a log written on a :class:`SynthMap` ``m`` must set
    ``log.map_version = m.location`` (and ``log.location = m.location``). ``m.version`` is only the folder
    name in the json. Locations without a synthetic map get an empty stub GPKG (the devkit opens the
    ``lane_connectors`` layer of all four cities at start-up).

Glossary: N points of a polyline; roadblock = nuPlan "lane group"; roadblock connector = "lane group connector".
"""
from __future__ import annotations

import heapq
from dataclasses import dataclass, field
from typing import Dict, Iterable, List, Optional, Sequence, Tuple, Union

import numpy as np
from shapely.geometry import LineString, Polygon
from shapely.ops import unary_union

from nuplan_pidimt.geometry.planar import polyline_length_m

# The four nuPlan cities; the devkit hard-codes this set (gpkg_mapsdb.MAP_LOCATIONS).
LOCATIONS = ("sg-one-north", "us-ma-boston", "us-nv-las-vegas-strip", "us-pa-pittsburgh-hazelwood")


@dataclass(frozen=True)
class CityFrame:
    """Projected frame of one city: EPSG code of its UTM zone and an origin near the real nuPlan map [m]."""

    epsg: int
    origin_x_m: float
    origin_y_m: float


CITY_FRAMES: Dict[str, CityFrame] = {
    "sg-one-north": CityFrame(32648, 365_500.0, 143_500.0),
    "us-ma-boston": CityFrame(32619, 331_000.0, 4_690_500.0),
    "us-nv-las-vegas-strip": CityFrame(32611, 664_000.0, 3_997_000.0),
    "us-pa-pittsburgh-hazelwood": CityFrame(32617, 587_000.0, 4_476_500.0),
}

# stop_polygons.stop_polygon_type_fid values (nuplan StopLineType).
STOP_PEDESTRIAN_CROSSING = 0
STOP_SIGN = 1
STOP_TRAFFIC_LIGHT = 2
STOP_TURN = 3
STOP_YIELD = 4
STOP_UNKNOWN = 5

# LaneConnector.turn_type values.
TURN_STRAIGHT = "straight"
TURN_LEFT = "left"
TURN_RIGHT = "right"
TURN_UTURN = "uturn"
TURN_TYPES = (TURN_STRAIGHT, TURN_LEFT, TURN_RIGHT, TURN_UTURN)


@dataclass
class Boundary:
    """A lane / connector edge line (``boundaries`` layer). ``points``: (N, 2) [m], in the direction of travel."""

    fid: int
    points: np.ndarray

    @property
    def linestring(self) -> LineString:
        return LineString(self.points)


@dataclass
class Lane:
    """A lane of a roadblock (``lanes_polygons`` + its ``baseline_paths`` row).

    :param baseline: (N, 2) [m] centre line in the direction of travel.
    :param left_boundary / right_boundary: (N', 2) [m] edge polylines (copies of the Boundary rows' points).
    :param predecessor_fids: lane connectors whose ``entry_lane_fid`` is this lane.
    :param successor_fids: lane connectors whose ``exit_lane_fid`` is this lane.
    """

    fid: int
    roadblock_fid: int
    lane_index: int
    baseline: np.ndarray
    left_boundary_fid: int
    right_boundary_fid: int
    left_boundary: np.ndarray
    right_boundary: np.ndarray
    polygon: Polygon
    speed_limit_mps: float
    width_m: float
    predecessor_fids: List[int] = field(default_factory=list)
    successor_fids: List[int] = field(default_factory=list)
    baseline_path_fid: int = 0  # fid of its ``baseline_paths`` row

    @property
    def length_m(self) -> float:
        return polyline_length_m(self.baseline)

    @property
    def is_connector(self) -> bool:
        return False


@dataclass
class LaneConnector:
    """A lane connector (``lane_connectors`` + ``gen_lane_connectors_scaled_width_polygons`` + baseline row).

    :param exit_lane_fid: the lane it leaves (its predecessor).
    :param entry_lane_fid: the lane it enters (its successor).
    :param traffic_light_stop_line_fids: stop polygons of type 2 controlling it (empty when unsignalised);
        written comma-separated into ``traffic_light_stop_line_fids``.
    :param stop_sign_fids: stop polygons of type 1 (stop sign) at its start; not a devkit column, for the
        log writer's expert (stop, then go).
    :param turn_type: one of :data:`TURN_TYPES`.
    :param intersection_fid: the intersection (junction) it belongs to; set for every generated connector.
    """

    fid: int
    roadblock_connector_fid: int
    exit_lane_fid: int
    entry_lane_fid: int
    baseline: np.ndarray
    left_boundary_fid: int
    right_boundary_fid: int
    left_boundary: np.ndarray
    right_boundary: np.ndarray
    polygon: Polygon
    speed_limit_mps: float
    width_m: float
    turn_type: str = TURN_STRAIGHT
    traffic_light_stop_line_fids: List[int] = field(default_factory=list)
    stop_sign_fids: List[int] = field(default_factory=list)
    intersection_fid: Optional[int] = None
    baseline_path_fid: int = 0  # fid of its ``baseline_paths`` row
    polygon_fid: int = 0  # fid of its ``gen_lane_connectors_scaled_width_polygons`` row

    @property
    def length_m(self) -> float:
        return polyline_length_m(self.baseline)

    @property
    def is_connector(self) -> bool:
        return True

    @property
    def predecessor_fids(self) -> List[int]:
        return [self.exit_lane_fid]

    @property
    def successor_fids(self) -> List[int]:
        return [self.entry_lane_fid]


LaneLike = Union[Lane, LaneConnector]


@dataclass
class Roadblock:
    """A lane group: parallel lanes travelling the same way (``lane_groups_polygons``). lane_fids by lane_index."""

    fid: int
    lane_fids: List[int]
    polygon: Polygon


@dataclass
class RoadblockConnector:
    """A lane group connector (``lane_group_connectors``): all connectors from one roadblock to another."""

    fid: int
    from_roadblock_fid: int
    to_roadblock_fid: int
    connector_fids: List[int]
    polygon: Polygon
    intersection_fid: Optional[int] = None


@dataclass
class Intersection:
    """An intersection polygon (``intersections``; part of the drivable area).

    :param traffic_light_phases: for a signalised intersection, the cycle of phases; each phase is the list of
        connector fids that are green together (protected movements). Consecutive phases are conflict-free
        groups; the log writer cycles green -> yellow -> red per phase. Empty when unsignalised.
    :param approach_roadblock_fids: roadblocks whose lanes end at this intersection.
    """

    fid: int
    polygon: Polygon
    signalised: bool
    connector_fids: List[int] = field(default_factory=list)
    traffic_light_phases: List[List[int]] = field(default_factory=list)
    approach_roadblock_fids: List[int] = field(default_factory=list)
    center_xy: Tuple[float, float] = (0.0, 0.0)
    # "signalised" (4-way), "tee" (stop signs on the stem), "taper" (merge / split / lane-continuation
    # connectors along a road) or "carpark_access". Every roadblock connector belongs to one intersection,
    # because the devkit's RoadBlockConnector.intersection cannot handle a NULL intersection_fid.
    kind: str = "signalised"


@dataclass
class StopPolygon:
    """A stop polygon (``stop_polygons``): type in 0..5 (see ``STOP_*``), the connectors it controls."""

    fid: int
    stop_type: int
    polygon: Polygon
    connector_fids: List[int] = field(default_factory=list)


@dataclass
class Crosswalk:
    """A pedestrian crossing (``crosswalks``). ``start_xy``/``end_xy``: the two kerb ends [m] for pedestrians;
    ``crossed_lane_fids``: lanes and connectors whose polygons it overlaps."""

    fid: int
    polygon: Polygon
    start_xy: Tuple[float, float] = (0.0, 0.0)
    end_xy: Tuple[float, float] = (0.0, 0.0)
    crossed_lane_fids: List[int] = field(default_factory=list)


@dataclass
class Walkway:
    """A sidewalk polygon (``walkways``); ``centerline``: (N, 2) [m] line pedestrians may walk along."""

    fid: int
    polygon: Polygon
    centerline: Optional[np.ndarray] = None


@dataclass
class CarparkArea:
    """A car park polygon (``carpark_areas``; part of the drivable area). ``parking_spots``: (M, 3) [x_m, y_m,
    heading_rad] centres of the bays (vehicles parked there sit fully inside the polygon)."""

    fid: int
    polygon: Polygon
    parking_spots: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    aisle_lane_fids: List[int] = field(default_factory=list)  # lanes driving through the car park
    access_connector_fids: List[int] = field(default_factory=list)  # connectors road -> aisle and aisle -> road


@dataclass
class RoadSegment:
    """A road surface polygon (``road_segments``; part of the drivable area, includes shoulders)."""

    fid: int
    polygon: Polygon


@dataclass
class GenericDrivableArea:
    """Extra drivable surface (``generic_drivable_areas``), e.g. merge/split tapers or shoulders at bends."""

    fid: int
    polygon: Polygon


@dataclass
class SpawnPoint:
    """A place where the log writer may start an agent or the ego: ``lane_fid`` at arc length ``s_m`` [m]."""

    lane_fid: int
    s_m: float
    x_m: float
    y_m: float
    heading_rad: float


@dataclass
class SynthMap:
    """A whole synthetic map of one location. All object dicts are keyed by fid.

    :param name: human-readable name (family mix and seed).
    :param location: one of :data:`LOCATIONS`; the value of ``log.map_version`` for logs on this map.
    :param version: folder name under ``<maps_root>/<location>/`` (the json's ``version``).
    :param epsg: EPSG code of the projected frame (``meta.projectedCoordSystem = "EPSG:<epsg>"``).
    :param drive_on_left: False for right-hand traffic (the default of every city, Singapore included, unless
        ``TownConfig(drive_on_left=True)``); True for a mirrored, left-hand-traffic town.
    """

    name: str
    location: str
    version: str
    epsg: int
    lanes: Dict[int, Lane] = field(default_factory=dict)
    lane_connectors: Dict[int, LaneConnector] = field(default_factory=dict)
    roadblocks: Dict[int, Roadblock] = field(default_factory=dict)
    roadblock_connectors: Dict[int, RoadblockConnector] = field(default_factory=dict)
    intersections: Dict[int, Intersection] = field(default_factory=dict)
    stop_polygons: Dict[int, StopPolygon] = field(default_factory=dict)
    crosswalks: Dict[int, Crosswalk] = field(default_factory=dict)
    walkways: Dict[int, Walkway] = field(default_factory=dict)
    carpark_areas: Dict[int, CarparkArea] = field(default_factory=dict)
    road_segments: Dict[int, RoadSegment] = field(default_factory=dict)
    generic_drivable_areas: Dict[int, GenericDrivableArea] = field(default_factory=dict)
    boundaries: Dict[int, Boundary] = field(default_factory=dict)
    spawn_points: List[SpawnPoint] = field(default_factory=list)
    drive_on_left: bool = False

    def __post_init__(self) -> None:
        if self.location not in LOCATIONS:
            raise ValueError(f"SynthMap.location must be one of {LOCATIONS}, got {self.location!r}")
        self._drivable_area_cache: Optional[Polygon] = None

    # ----------------------------------------------------------------------------------------------- lookups
    @property
    def projected_coord_system(self) -> str:
        """The GPKG ``meta.projectedCoordSystem`` value, e.g. ``'EPSG:32611'``."""
        return f"EPSG:{self.epsg}"

    def lane_or_connector(self, fid: int) -> LaneLike:
        """The lane or lane connector with this fid (KeyError naming the fid otherwise)."""
        if fid in self.lanes:
            return self.lanes[fid]
        if fid in self.lane_connectors:
            return self.lane_connectors[fid]
        raise KeyError(f"fid {fid} is neither a lane nor a lane connector of map {self.name!r}")

    def successors(self, fid: int) -> List[int]:
        """Lane-graph successors: a lane's outgoing connectors, or a connector's entry lane."""
        return list(self.lane_or_connector(fid).successor_fids)

    def predecessors(self, fid: int) -> List[int]:
        """Lane-graph predecessors: a lane's incoming connectors, or a connector's exit lane."""
        return list(self.lane_or_connector(fid).predecessor_fids)

    def roadblock_of(self, fid: int) -> int:
        """The roadblock (lane) or roadblock connector (connector) fid of a lane-graph element."""
        obj = self.lane_or_connector(fid)
        return obj.roadblock_connector_fid if isinstance(obj, LaneConnector) else obj.roadblock_fid

    def adjacent_lanes(self, lane_fid: int) -> Tuple[Optional[int], Optional[int]]:
        """(left, right) neighbour lane fids in the same roadblock (None where there is none)."""
        lane = self.lanes[lane_fid]
        fids = self.roadblocks[lane.roadblock_fid].lane_fids
        i = lane.lane_index
        left = fids[i - 1] if i > 0 else None
        right = fids[i + 1] if i + 1 < len(fids) else None
        return left, right

    # ----------------------------------------------------------------------------------------------- routes
    def route_lanes(self, start_fid: int, goal_fid: int) -> List[int]:
        """Shortest lane-graph path (by baseline length) from ``start_fid`` to ``goal_fid``, both included.

        :raises ValueError: if the goal cannot be reached from the start.
        """
        self.lane_or_connector(start_fid)
        self.lane_or_connector(goal_fid)
        dist: Dict[int, float] = {start_fid: 0.0}
        prev: Dict[int, int] = {}
        heap: List[Tuple[float, int]] = [(0.0, start_fid)]
        while heap:
            d, fid = heapq.heappop(heap)
            if fid == goal_fid:
                break
            if d > dist.get(fid, np.inf):
                continue
            for nxt in self.successors(fid):
                nd = d + self.lane_or_connector(fid).length_m
                if nd < dist.get(nxt, np.inf):
                    dist[nxt] = nd
                    prev[nxt] = fid
                    heapq.heappush(heap, (nd, nxt))
        if goal_fid not in dist:
            raise ValueError(f"goal {goal_fid} is not reachable from {start_fid} in map {self.name!r}")
        path = [goal_fid]
        while path[-1] != start_fid:
            path.append(prev[path[-1]])
        return path[::-1]

    def random_route(self, start_fid: int, min_length_m: float, rng: np.random.Generator,
                     allowed_turns: Sequence[str] = TURN_TYPES) -> List[int]:
        """A random walk along the lane graph from ``start_fid`` until its length reaches ``min_length_m`` [m].

        Connectors are drawn uniformly among those whose turn type is in ``allowed_turns`` (falls back to any
        connector when none qualifies). Length counts the whole of every element, the start included.

        :raises ValueError: on a dead end before the length is reached.
        """
        route = [start_fid]
        length_m = self.lane_or_connector(start_fid).length_m
        while length_m < min_length_m:
            options = self.successors(route[-1])
            if not options:
                raise ValueError(f"dead end at {route[-1]} after {length_m:.1f} m (wanted {min_length_m} m)")
            if isinstance(self.lane_or_connector(route[-1]), Lane):
                good = [c for c in options if self.lane_connectors[c].turn_type in allowed_turns]
                options = good or options
            nxt = int(options[int(rng.integers(len(options)))])
            route.append(nxt)
            length_m += self.lane_or_connector(nxt).length_m
        return route

    def is_connected_route(self, fids: Sequence[int]) -> bool:
        """True when each element of ``fids`` is a lane-graph successor of the previous one."""
        return all(b in self.successors(a) for a, b in zip(fids[:-1], fids[1:]))

    def path_for_route(self, fids: Sequence[int]) -> np.ndarray:
        """Concatenated baselines (K, 2) [m] of a connected route; shared end/start points appear once.

        :raises ValueError: if the route is empty or not connected.
        """
        if not fids:
            raise ValueError("path_for_route: empty route")
        if not self.is_connected_route(fids):
            raise ValueError(f"path_for_route: route {list(fids)} is not connected in the lane graph")
        parts = [self.lane_or_connector(fids[0]).baseline]
        for fid in fids[1:]:
            pts = self.lane_or_connector(fid).baseline
            if np.linalg.norm(pts[0] - parts[-1][-1]) < 1e-6:
                pts = pts[1:]
            parts.append(pts)
        return np.concatenate(parts, axis=0)

    def roadblock_ids_for_route(self, fids: Iterable[int]) -> List[int]:
        """Roadblock / roadblock-connector fids of a lane route, consecutive duplicates removed
        (the value of ``scene.roadblock_ids``, space-separated)."""
        out: List[int] = []
        for fid in fids:
            rb = self.roadblock_of(fid)
            if not out or out[-1] != rb:
                out.append(rb)
        return out

    # ----------------------------------------------------------------------------------------------- areas
    @property
    def drivable_area(self) -> Polygon:
        """Union of road segments, intersections, generic drivable areas and car parks (as the devkit does)."""
        if self._drivable_area_cache is None:
            polys = [o.polygon for o in self.road_segments.values()]
            polys += [o.polygon for o in self.intersections.values()]
            polys += [o.polygon for o in self.generic_drivable_areas.values()]
            polys += [o.polygon for o in self.carpark_areas.values()]
            self._drivable_area_cache = unary_union(polys)
        return self._drivable_area_cache

    @property
    def parking_spots(self) -> np.ndarray:
        """(M, 3) [x_m, y_m, heading_rad] of all car-park bays."""
        spots = [c.parking_spots for c in self.carpark_areas.values() if len(c.parking_spots)]
        return np.concatenate(spots, axis=0) if spots else np.zeros((0, 3))

    def all_fids(self) -> List[int]:
        """Every fid of every layer (to check uniqueness)."""
        out: List[int] = []
        for layer in (self.lanes, self.lane_connectors, self.roadblocks, self.roadblock_connectors,
                      self.intersections, self.stop_polygons, self.crosswalks, self.walkways,
                      self.carpark_areas, self.road_segments, self.generic_drivable_areas, self.boundaries):
            out.extend(layer.keys())
        out.extend(o.baseline_path_fid for o in self.lanes.values())
        out.extend(o.baseline_path_fid for o in self.lane_connectors.values())
        out.extend(o.polygon_fid for o in self.lane_connectors.values())
        return out
