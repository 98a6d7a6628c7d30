"""Parameterised map families, assembled into one connected "town" per map.

A town is a jittered lattice of ``nx x ny`` junction nodes joined by two-way roads:

* interior nodes are **signalised 4-way intersections** (straight, left, right and, at some, U-turn connectors;
  traffic-light stop lines; crosswalks on every arm; four protected phases),
* border nodes are **unsignalised T-junctions**: the ring road is the major road, the stem pointing inwards
  has stop-sign stop lines,
* the lattice corners are replaced by **curved roads** (quarter-turn Bezier, radius about one block),
* every road gets a random lane count per direction, small random bends (arm-angle jitter), and with some
  probability a **merge** (n -> n-1 lanes) or **split** (n-1 -> n) half-way, over a taper of connectors,
* **walkways** run along both sides of every road; some inner roads get an unsignalised **mid-block
  crosswalk** (``Crosswalk.crossed_lane_fids`` are then lanes, not connectors),
* one road carries a **car park**: a one-way aisle beside the road with a row of bays, reached from the
  road's rightmost lane and rejoining it downstream.

The ring road is a loop (several hundred metres), and every lane has a successor, so any route can be
extended as far as needed. All geometry comes from one seeded ``numpy.random.Generator``.

Turn geometry: the set-back of an intersection's mouths from its centre is the widest approach half-width plus
``corner_radius_m`` (scaled for skewed arms), so kerb-side turns have radii of about ``corner_radius_m`` and
crossing turns much more (measured over 100 seeds x 2 handednesses: kerb turns >= 8.3 m, car-park access >= 9.8 m,
straight >= 34 m). U-turn connectors are tight (radius >= 3.4 m, as real U-turns at a median); the log writer's
expert should not route the ego through them (``random_route(allowed_turns=...)``). The devkit test drives the
devkit's LQR controller through the tightest turn of each kind: footprint corners stay >= 1 m (measured ~1.9 m)
inside the drivable area.

Left-hand traffic: ``TownConfig(drive_on_left=True)`` mirrors the finished town (see :func:`mirror_to_left_hand`);
off by default for every city, Singapore included.

World families (:data:`FAMILIES`, see ``docs/synth_families.md``): named range sets (``grid`` = ``TownConfig()``,
``arterial``, ``curvy``, ``skewed``, ``junctions`` for training; ``skewed_arterial``, ``twisty_skewed`` held out for
the ``gen`` split) that switch on the opt-in knobs: sheared / rotated lattices, 3-leg junctions, 5-leg junctions
(a diagonal road across a lattice cell), offset (staggered) T-junction pairs, bends, wide fast roads. The
knobs' defaults draw nothing from the generator, so ``TownConfig()`` towns are unchanged, byte for byte.
"""
from __future__ import annotations

import math
import zlib
from dataclasses import dataclass, field, replace
from typing import Dict, List, Optional, Sequence, Set, Tuple

import numpy as np
from shapely.geometry import MultiPoint, Polygon
from shapely.ops import unary_union

from nuplan_pidimt.synth import map_model as mm
from nuplan_pidimt.synth.maps import geometry as geo


@dataclass(frozen=True)
class TownConfig:
    """Ranges the town generator samples from. Lengths [m], speeds [m/s], angles [deg]."""

    nx: int = 4  # lattice nodes along x (>= 3)
    ny: int = 3  # lattice nodes along y (>= 3)
    block_m: Tuple[float, float] = (140.0, 185.0)  # node spacing
    node_jitter_m: float = 8.0
    arm_jitter_deg: float = 6.0  # bends roads (arm direction vs. straight line to the neighbour)
    lane_width_m: Tuple[float, float] = (3.3, 3.8)
    median_m: Tuple[float, float] = (1.0, 2.5)  # gap between the two directions
    shoulder_m: float = 2.5  # drivable margin beyond the outer lane edge
    corner_radius_m: Tuple[float, float] = (10.0, 14.0)
    ring_lanes: Tuple[int, ...] = (2,)  # lane counts per direction on the ring road
    inner_lanes: Tuple[int, ...] = (1, 2)  # lane counts per direction on inner roads
    speed_limits_mps: Tuple[float, ...] = (11.18, 13.41, 15.65)  # 25, 30, 35 mph
    merge_split_prob: float = 0.35  # chance per road direction of a merge or split
    taper_m: Tuple[float, float] = (35.0, 45.0)  # merge/split connector length
    uturn_prob: float = 0.5  # chance per signalised approach of a U-turn connector
    crosswalk_width_m: float = 4.0
    midblock_crosswalk_prob: float = 0.5  # chance per inner road of an unsignalised mid-block crosswalk
    walkway_width_m: float = 3.0
    carpark: bool = True
    step_m: float = 1.0  # baseline / boundary sampling
    drive_on_left: bool = False  # mirror the town into left-hand traffic (as in Singapore); see mirror_to_left_hand
    spawn_step_m: float = 10.0
    # --- opt-in variety (see the world families below); the defaults draw nothing and change nothing ---
    # Lattice shape: angle between the two lattice axes (90 = rectangular) and rotation of the whole lattice;
    # a shear is drawn from one of the (lo, hi) ranges, picked at random.
    shear_deg: Tuple[Tuple[float, float], ...] = ((90.0, 90.0),)
    rotation_deg: Tuple[float, float] = (0.0, 0.0)
    skew_setback_power: float = 1.0  # set-back factor (90 deg / tightest arm gap) ** power, for sharp arms
    drop_inner_edge_prob: float = 0.0  # chance per inner road to be left out (3-leg signalised junctions)
    ring_speed_limits_mps: Optional[Tuple[float, ...]] = None  # ring-road speeds (default: speed_limits_mps)
    # Bends: a fraction of the roads get a smooth lateral offset (modes sin(pi k s/L) sin(pi s/L), zero value and
    # slope at both ends) of the given amplitude, reduced until every lane baseline keeps >= bend_min_radius_m.
    bend_prob: float = 0.0
    bend_amplitude_m: Tuple[float, float] = (0.0, 0.0)
    bend_modes: Tuple[int, ...] = (1, 2, 3)
    bend_min_radius_m: float = 15.0
    # Add connectors until every lane is reachable from every other (roads of >= 3 lanes can leave a lane index
    # that only straight movements enter); the grid family's towns are connected without it.
    connect_lane_graph: bool = False
    # 5-leg junctions: a diagonal road across a lattice cell whose two diagonal corners are inner junctions, drawn
    # with this chance per such cell (each junction takes at most one); its arms bisect the lattice arms beside it.
    five_leg_prob: float = 0.0
    # Offset (staggered) junctions: an inner 4-way junction is split, with this chance, into two T-junctions
    # ``stagger_offset_m`` apart (centre to centre) along one lattice axis, joined by a short link road; the side
    # roads leave on opposite sides (stop signs on them, the through road is the major road).
    stagger_prob: float = 0.0
    stagger_offset_m: Tuple[float, float] = (55.0, 85.0)

    def __post_init__(self) -> None:
        if self.nx < 3 or self.ny < 3:
            raise ValueError(f"TownConfig needs nx, ny >= 3 (corners become curves), got {self.nx}x{self.ny}")
        for name in ("block_m", "lane_width_m", "median_m", "corner_radius_m", "taper_m"):
            lo, hi = getattr(self, name)
            if not 0 <= lo <= hi:
                raise ValueError(f"TownConfig.{name} must be an increasing non-negative range, got {(lo, hi)}")
        if self.block_m[0] < 110.0:
            raise ValueError(f"TownConfig.block_m must be >= 110 m to fit set-backs and tapers, got {self.block_m}")
        if not self.ring_lanes or not self.inner_lanes or min(self.ring_lanes + self.inner_lanes) < 1:
            raise ValueError("TownConfig lane counts must be >= 1")
        if self.step_m <= 0 or self.spawn_step_m <= 0:
            raise ValueError("TownConfig.step_m and spawn_step_m must be > 0")
        for lo, hi in self.shear_deg:
            if not 30.0 <= lo <= hi <= 150.0:
                raise ValueError(f"TownConfig.shear_deg ranges must lie in [30, 150] deg, got {(lo, hi)}")
        if not self.bend_modes or min(self.bend_modes) < 1 or not 0.0 <= self.bend_prob <= 1.0:
            raise ValueError("TownConfig.bend_modes must be >= 1 and bend_prob in [0, 1]")
        if self.bend_amplitude_m[0] > self.bend_amplitude_m[1] or self.bend_min_radius_m < 10.0:
            raise ValueError("TownConfig.bend_amplitude_m must be increasing and bend_min_radius_m >= 10 m")
        if not (0.0 <= self.five_leg_prob <= 1.0 and 0.0 <= self.stagger_prob <= 1.0):
            raise ValueError(f"TownConfig.five_leg_prob and stagger_prob must lie in [0, 1], got "
                             f"{self.five_leg_prob}, {self.stagger_prob}")
        if not 45.0 <= self.stagger_offset_m[0] <= self.stagger_offset_m[1]:
            raise ValueError(f"TownConfig.stagger_offset_m must be an increasing range >= 45 m (two junctions and a "
                             f"link road), got {self.stagger_offset_m}")
        if self.drop_inner_edge_prob > 0.0 and (self.five_leg_prob > 0.0 or self.stagger_prob > 0.0):
            raise ValueError("TownConfig.drop_inner_edge_prob cannot be combined with five_leg_prob / stagger_prob")

    @property
    def lattice_is_default(self) -> bool:
        """True when the lattice is rectangular and unrotated (the original draw order applies)."""
        return self.shear_deg == ((90.0, 90.0),) and self.rotation_deg == (0.0, 0.0)


FIVE_LEG_MIN_GAP_DEG = 43.0  # [deg] arms of a 5-leg junction are at least this far apart (the diagonal bisects)
# Road surfaces of the two directions overlap by this much across the centre line [m], so that resampled
# edges leave no slivers in the drivable-area union.
_OVERLAP_M = 0.1
_MIN_SECTION_M = 15.0  # shortest roadblock a merge / split may leave [m]


# --------------------------------------------------------------------------------------------- topology
@dataclass
class _Arm:
    node: int
    angle_rad: float  # outward direction from the node centre
    edge: int
    at_start: bool  # True when the edge starts at this node (edge forward direction leaves the node)
    setback_m: float = 0.0


@dataclass
class _Node:
    idx: int
    center: np.ndarray
    kind: str  # "signal4" | "tee"
    arms: List[int] = field(default_factory=list)  # arm indices
    stem_arm: Optional[int] = None  # tee: the minor arm


@dataclass
class _DirSpec:
    lane_counts: List[int]  # per section
    cuts_frac: List[float] = field(default_factory=list)  # section boundaries as fraction of length
    taper_m: float = 0.0
    carpark: bool = False


@dataclass
class _Edge:
    idx: int
    arm_a: int
    arm_b: int
    ring: bool
    speed_mps: float
    fwd: _DirSpec = field(default_factory=lambda: _DirSpec([1]))
    bwd: _DirSpec = field(default_factory=lambda: _DirSpec([1]))
    centerline: Optional[np.ndarray] = None
    link: bool = False  # the short road between the two T-junctions of an offset junction
    # results: per direction, list of sections: list of lane fids (by index) and the roadblock fid
    sections: Dict[str, List[Tuple[int, List[int]]]] = field(default_factory=dict)
    surface_fids: List[int] = field(default_factory=list)  # its road segments


class _Builder:
    """Accumulates map objects with sequential, layer-unique fids."""

    def __init__(self, smap: mm.SynthMap, lane_width_m: float, step_m: float) -> None:
        self.m = smap
        self.w = lane_width_m
        self.step = step_m
        self._next = 1
        self._rbc: Dict[Tuple[int, int], int] = {}

    def fid(self) -> int:
        f = self._next
        self._next += 1
        return f

    def boundary(self, points: np.ndarray) -> int:
        f = self.fid()
        self.m.boundaries[f] = mm.Boundary(f, points)
        return f

    def roadblock(self, baselines: List[np.ndarray], bounds: List[np.ndarray],
                  speed_mps: float) -> Tuple[int, List[int]]:
        """A roadblock from lane baselines (leftmost first) and the n+1 boundaries (leftmost first)."""
        rb = self.fid()
        bfids = [self.boundary(b) for b in bounds]
        lane_fids = []
        for i, base in enumerate(baselines):
            lf = self.fid()
            poly = geo.strip_polygon(bounds[i], bounds[i + 1])
            self.m.lanes[lf] = mm.Lane(
                fid=lf, roadblock_fid=rb, lane_index=i, baseline=base, left_boundary_fid=bfids[i],
                right_boundary_fid=bfids[i + 1], left_boundary=bounds[i], right_boundary=bounds[i + 1], polygon=poly,
                speed_limit_mps=speed_mps, width_m=self.w, baseline_path_fid=self.fid())
            lane_fids.append(lf)
        poly = geo.strip_polygon(bounds[0], bounds[-1])
        self.m.roadblocks[rb] = mm.Roadblock(rb, lane_fids, poly)
        return rb, lane_fids

    def connector(self, from_lane: int, to_lane: int, turn: str, speed_mps: float,
                  intersection: Optional[int] = None, tangent_scale: float = 1.0) -> int:
        a = self.m.lanes[from_lane]
        b = self.m.lanes[to_lane]
        h0, h1 = geo.end_heading(a.baseline), geo.start_heading(b.baseline)
        plain = geo.bezier(a.baseline[-1], h0, b.baseline[0], h1, self.step / 4.0, tangent_scale)
        left = geo.offset(plain, self.w / 2.0)
        right = geo.offset(plain, -self.w / 2.0)
        # Extra vertices 2 cm from the ends: first/last segment headings match the lanes' (< 1 deg).
        base = geo.with_end_tangents(plain, h0, h1)
        # Ends of the connector boundaries coincide with the lanes' boundary ends.
        left[0], right[0] = a.left_boundary[-1], a.right_boundary[-1]
        left[-1], right[-1] = b.left_boundary[0], b.right_boundary[0]
        key = (a.roadblock_fid, b.roadblock_fid)
        if key not in self._rbc:
            self._rbc[key] = self.fid()
            self.m.roadblock_connectors[self._rbc[key]] = mm.RoadblockConnector(
                self._rbc[key], a.roadblock_fid, b.roadblock_fid, [], Polygon(), intersection)
        rbc = self._rbc[key]
        cf = self.fid()
        conn = mm.LaneConnector(
            fid=cf, roadblock_connector_fid=rbc, exit_lane_fid=from_lane, entry_lane_fid=to_lane, baseline=base,
            left_boundary_fid=self.boundary(left), right_boundary_fid=self.boundary(right), left_boundary=left,
            right_boundary=right, polygon=geo.strip_polygon(left, right), speed_limit_mps=speed_mps, width_m=self.w,
            turn_type=turn, intersection_fid=intersection, baseline_path_fid=self.fid(), polygon_fid=self.fid())
        self.m.lane_connectors[cf] = conn
        self.m.roadblock_connectors[rbc].connector_fids.append(cf)
        a.successor_fids.append(cf)
        b.predecessor_fids.append(cf)
        return cf

    def finish_roadblock_connectors(self) -> None:
        for rbc in self.m.roadblock_connectors.values():
            polys = [self.m.lane_connectors[c].polygon for c in rbc.connector_fids]
            rbc.polygon = geo.as_polygon(unary_union(polys), f"roadblock connector {rbc.fid}")


# --------------------------------------------------------------------------------------------- generator
def build_town(location: str, seed: int, config: Optional[TownConfig] = None, version: Optional[str] = None,
               name: Optional[str] = None) -> mm.SynthMap:
    """Generate one town map for ``location`` from ``seed``.

    :param location: one of :data:`nuplan_pidimt.synth.map_model.LOCATIONS`.
    :param seed: seed of the ``numpy.random.Generator`` that draws every random choice.
    :param version: folder name in the maps json (default ``synth-<seed>``).
    """
    cfg = config or TownConfig()
    if location not in mm.CITY_FRAMES:
        raise ValueError(f"unknown location {location!r}; expected one of {mm.LOCATIONS}")
    rng = np.random.default_rng(seed)
    frame = mm.CITY_FRAMES[location]
    smap = mm.SynthMap(name=name or f"town-{location}-{seed}", location=location,
                       version=version or f"synth-{seed}", epsg=frame.epsg)
    w = float(rng.uniform(*cfg.lane_width_m))
    median = float(rng.uniform(*cfg.median_m))
    b = _Builder(smap, w, cfg.step_m)
    origin = np.array([frame.origin_x_m, frame.origin_y_m])

    nodes, arms, edges = _layout(cfg, rng, origin)
    _set_setbacks(cfg, rng, nodes, arms, edges, w, median)
    for e in edges:
        _build_edge(cfg, rng, b, nodes, arms, e, w, median)
    for n in nodes:
        _build_junction(cfg, rng, b, n, arms, edges, w, median)
    if cfg.connect_lane_graph:
        _connect_lane_graph(b)
    b.finish_roadblock_connectors()
    if cfg.drive_on_left:
        centre_x = float(np.mean([n.center[0] for n in nodes]))
        mirror_to_left_hand(smap, centre_x)
    _spawn_points(cfg, smap)
    return smap


def _connect_lane_graph(b: _Builder) -> None:
    """Make the lane graph strongly connected: a lane that cannot be reached from the first lane gets a copy of a
    connector entering its neighbour lane (same exit lane, turn, stop lines and phase), a lane that cannot reach it
    a copy of one leaving its neighbour; repeated until none is left (straight / taper copies first)."""
    m = b.m
    root = min(m.lanes)

    def reach(forward: bool) -> set:
        seen, todo = {root}, [root]
        while todo:
            for nxt in (m.successors(todo.pop()) if forward else m.predecessors(todo.pop())):
                if nxt not in seen:
                    seen.add(nxt)
                    todo.append(nxt)
        return seen

    def neighbours(lane: mm.Lane) -> List[int]:
        fids = m.roadblocks[lane.roadblock_fid].lane_fids
        return [fids[i] for i in (lane.lane_index - 1, lane.lane_index + 1) if 0 <= i < len(fids)]

    for _ in range(4 * len(m.lanes)):
        added = False
        for forward in (True, False):
            seen = reach(forward)
            for fid in sorted(set(m.lanes) - seen):
                lane = m.lanes[fid]
                cands = [m.lane_connectors[c] for n in neighbours(lane)
                         for c in (m.lanes[n].predecessor_fids if forward else m.lanes[n].successor_fids)]
                cands = [c for c in cands if (c.exit_lane_fid if forward else c.entry_lane_fid) in seen]
                if not cands:
                    continue
                c = min(cands, key=lambda c: (c.turn_type != mm.TURN_STRAIGHT, c.fid))
                src, dst = (c.exit_lane_fid, fid) if forward else (fid, c.entry_lane_fid)
                _copy_connector(b, c, src, dst)
                added = True
                break
            if added:
                break
        if not added:
            return
    raise AssertionError(f"map {m.name}: lane graph could not be connected")


def _copy_connector(b: _Builder, like: mm.LaneConnector, src: int, dst: int) -> int:
    """A connector src -> dst in the intersection (phase, stop lines) of ``like``."""
    m = b.m
    cf = b.connector(src, dst, like.turn_type, like.speed_limit_mps, like.intersection_fid)
    conn = m.lane_connectors[cf]
    inter = m.intersections[like.intersection_fid]
    inter.connector_fids.append(cf)
    for phase in inter.traffic_light_phases:
        if like.fid in phase:
            phase.append(cf)
    # stop lines sit on the exit lane: those of src's other connectors into this intersection
    for other in m.lanes[src].successor_fids:
        o = m.lane_connectors[other]
        if other == cf or o.intersection_fid != like.intersection_fid:
            continue
        for sf in o.traffic_light_stop_line_fids:
            if sf not in conn.traffic_light_stop_line_fids:
                conn.traffic_light_stop_line_fids.append(sf)
                m.stop_polygons[sf].connector_fids.append(cf)
        for sf in o.stop_sign_fids:
            if sf not in conn.stop_sign_fids:
                conn.stop_sign_fids.append(sf)
                m.stop_polygons[sf].connector_fids.append(cf)
    for cw in m.crosswalks.values():
        if like.fid in cw.crossed_lane_fids and cw.polygon.intersects(conn.polygon):
            cw.crossed_lane_fids.append(cf)
    pad = 1.5 if inter.kind in ("signalised", "tee") else 0.5
    if not inter.polygon.buffer(0.01).contains(conn.polygon.buffer(0.3 if pad > 1.0 else 0.0)):
        inter.polygon = geo.as_polygon(unary_union([inter.polygon, conn.polygon.buffer(pad, join_style=2)])
                                       .convex_hull, f"intersection {inter.fid}")
    return cf


def _mirror_xy(points: np.ndarray, axis_x: float) -> np.ndarray:
    out = np.array(points, dtype=np.float64, copy=True)
    out[..., 0] = 2.0 * axis_x - out[..., 0]
    return out


def mirror_to_left_hand(smap: mm.SynthMap, axis_x: float) -> None:
    """Turn a right-hand-traffic map into a left-hand one in place by reflecting x about ``axis_x`` [m].

    A reflection keeps every baseline's order (so the lane graph, routes and phases are unchanged) but swaps
    left and right: lane indices are reversed within each roadblock (0 stays the leftmost lane), left/right
    boundaries of lanes and connectors are swapped, and left/right turn types are exchanged (U-turns now turn
    right, the kerb turn is the left one). Must run before spawn points are computed.
    """
    if smap.spawn_points:
        raise ValueError("mirror_to_left_hand: mirror before computing spawn points")
    from shapely.affinity import affine_transform

    matrix = [-1.0, 0.0, 0.0, 1.0, 2.0 * axis_x, 0.0]

    def poly(g):
        return geo.as_polygon(affine_transform(g, matrix), "mirrored polygon")

    for b in smap.boundaries.values():
        b.points = _mirror_xy(b.points, axis_x)
    for lane in smap.lanes.values():
        lane.baseline = _mirror_xy(lane.baseline, axis_x)
        lane.left_boundary, lane.right_boundary = smap.boundaries[lane.right_boundary_fid].points, \
            smap.boundaries[lane.left_boundary_fid].points
        lane.left_boundary_fid, lane.right_boundary_fid = lane.right_boundary_fid, lane.left_boundary_fid
        lane.polygon = poly(lane.polygon)
    for rb in smap.roadblocks.values():
        rb.lane_fids = rb.lane_fids[::-1]
        for i, f in enumerate(rb.lane_fids):
            smap.lanes[f].lane_index = i
        rb.polygon = poly(rb.polygon)
    swap = {mm.TURN_LEFT: mm.TURN_RIGHT, mm.TURN_RIGHT: mm.TURN_LEFT}
    for c in smap.lane_connectors.values():
        c.baseline = _mirror_xy(c.baseline, axis_x)
        c.left_boundary, c.right_boundary = smap.boundaries[c.right_boundary_fid].points, \
            smap.boundaries[c.left_boundary_fid].points
        c.left_boundary_fid, c.right_boundary_fid = c.right_boundary_fid, c.left_boundary_fid
        c.polygon = poly(c.polygon)
        c.turn_type = swap.get(c.turn_type, c.turn_type)
    for layer in (smap.roadblock_connectors, smap.intersections, smap.stop_polygons, smap.crosswalks,
                  smap.walkways, smap.carpark_areas, smap.road_segments, smap.generic_drivable_areas):
        for obj in layer.values():
            obj.polygon = poly(obj.polygon)
    for i in smap.intersections.values():
        i.center_xy = (2.0 * axis_x - i.center_xy[0], i.center_xy[1])
    for cw in smap.crosswalks.values():
        cw.start_xy = (2.0 * axis_x - cw.start_xy[0], cw.start_xy[1])
        cw.end_xy = (2.0 * axis_x - cw.end_xy[0], cw.end_xy[1])
    for w in smap.walkways.values():
        if w.centerline is not None:
            w.centerline = _mirror_xy(w.centerline, axis_x)
    for cp in smap.carpark_areas.values():
        if len(cp.parking_spots):
            spots = _mirror_xy(cp.parking_spots, axis_x)
            spots[:, 2] = [geo.wrap_angle(math.pi - h) for h in cp.parking_spots[:, 2]]
            cp.parking_spots = spots
    smap.drive_on_left = True
    smap._drivable_area_cache = None


def _layout(cfg: TownConfig, rng: np.random.Generator, origin: np.ndarray
            ) -> Tuple[List[_Node], List[_Arm], List[_Edge]]:
    """Lattice nodes without corners; edges between lattice neighbours; corner curves between border nodes."""
    sx = float(rng.uniform(*cfg.block_m))
    sy = float(rng.uniform(*cfg.block_m))
    # Lattice axes (x: angle rot, y: angle rot + shear); the rectangular default keeps the original draws.
    rot, shear = 0.0, math.pi / 2.0
    skewed = not cfg.lattice_is_default
    if skewed:
        lo, hi = cfg.shear_deg[int(rng.integers(len(cfg.shear_deg)))]
        shear = math.radians(float(rng.uniform(lo, hi)))
        rot = math.radians(float(rng.uniform(*cfg.rotation_deg)))
    ax, ay = sx * geo.unit(rot), sy * geo.unit(rot + shear)
    shift = -np.min([i * ax + j * ay for i in (0, cfg.nx - 1) for j in (0, cfg.ny - 1)], axis=0)
    grid: Dict[Tuple[int, int], int] = {}
    nodes: List[_Node] = []
    corners = {(0, 0), (cfg.nx - 1, 0), (0, cfg.ny - 1), (cfg.nx - 1, cfg.ny - 1)}
    for j in range(cfg.ny):
        for i in range(cfg.nx):
            if (i, j) in corners:
                continue
            border = i in (0, cfg.nx - 1) or j in (0, cfg.ny - 1)
            lattice = shift + i * ax + j * ay if skewed else np.array([i * sx, j * sy])
            c = origin + lattice + rng.uniform(-cfg.node_jitter_m, cfg.node_jitter_m, 2)
            grid[(i, j)] = len(nodes)
            nodes.append(_Node(len(nodes), c, "tee" if border else "signal4"))
    arms: List[_Arm] = []
    edges: List[_Edge] = []

    def add_edge(na: int, ang_a: float, nb: int, ang_b: float, ring: bool) -> None:
        speeds = cfg.ring_speed_limits_mps if ring and cfg.ring_speed_limits_mps else cfg.speed_limits_mps
        e = _Edge(len(edges), -1, -1, ring, float(rng.choice(speeds)))
        for node, ang, start in ((na, ang_a, True), (nb, ang_b, False)):
            arms.append(_Arm(node, ang, e.idx, start))
            nodes[node].arms.append(len(arms) - 1)
        e.arm_a, e.arm_b = len(arms) - 2, len(arms) - 1
        edges.append(e)

    jit = math.radians(cfg.arm_jitter_deg)
    # Opt-in junction shapes (nothing is drawn unless asked for): diagonals (5-leg) and offset junctions.
    diagonals = _draw_diagonals(cfg, rng, grid) if cfg.five_leg_prob > 0.0 else []
    stagger = _draw_staggers(cfg, rng, grid, nodes, ax, ay, {n for d in diagonals for n in d}) \
        if cfg.stagger_prob > 0.0 else {}
    dropped = _dropped_inner_edges(cfg, rng, grid) if cfg.drop_inner_edge_prob > 0.0 else set()
    minor_edges: Dict[int, int] = {}  # node of an offset junction -> its side road (the T's stem)

    def end(node: int, toward: Tuple[int, int]) -> int:
        """The node an edge leaving ``node`` in lattice direction ``toward`` starts at (an offset junction's half)."""
        if node not in stagger:
            return node
        axis, a_node, b_node, a_minor = stagger[node]
        along = toward[0] if axis == 0 else toward[1]
        if along != 0:
            return b_node if along > 0 else a_node
        minor = toward[1] if axis == 0 else toward[0]
        return a_node if minor == a_minor else b_node

    for (i, j), na in sorted(grid.items()):
        for di, dj in ((1, 0), (0, 1)):
            nb = grid.get((i + di, j + dj))
            if nb is None or (na, nb) in dropped:
                continue
            na_, nb_ = end(na, (di, dj)), end(nb, (-di, -dj))
            d = nodes[nb_].center - nodes[na_].center
            ang = math.atan2(d[1], d[0])
            ring = (dj == 0 and j in (0, cfg.ny - 1)) or (di == 0 and i in (0, cfg.nx - 1))
            add_edge(na_, ang + rng.uniform(-jit, jit), nb_, ang + math.pi + rng.uniform(-jit, jit), ring)
            for node, ij in ((na_, (i, j)), (nb_, (i + di, j + dj))):
                if grid[ij] in stagger and (di if stagger[grid[ij]][0] == 1 else dj) != 0:
                    minor_edges[node] = len(edges) - 1
    for node in sorted(stagger):  # the link road of each offset junction
        axis, a_node, b_node, _ = stagger[node]
        d = nodes[b_node].center - nodes[a_node].center
        ang = math.atan2(d[1], d[0])
        add_edge(a_node, ang, b_node, ang + math.pi, False)
        edges[-1].link = True
    def arm_towards(node: int, other: int) -> _Arm:
        """The arm of ``node`` whose road leads to lattice node ``other`` (or a half of it)."""
        halves = {other, stagger[other][2]} if other in stagger else {other}
        for a in nodes[node].arms:
            e = edges[arms[a].edge]
            if arms[e.arm_b if e.arm_a == a else e.arm_a].node in halves:
                return arms[a]
        raise AssertionError(f"node {node} has no road to node {other}")

    min_half = math.radians(FIVE_LEG_MIN_GAP_DEG)
    for a_ij, b_ij in diagonals:  # 5-leg junctions: arms bisecting the two lattice arms beside the diagonal
        angs = []
        for here, there in ((a_ij, b_ij), (b_ij, a_ij)):
            arm1 = arm_towards(grid[here], grid[(there[0], here[1])])
            arm2 = arm_towards(grid[here], grid[(here[0], there[1])])
            half = 0.5 * geo.wrap_angle(arm2.angle_rad - arm1.angle_rad)
            mid = arm1.angle_rad + half
            if abs(half) < min_half:  # jitter closed the two lattice arms: open them (their roads bend a little)
                half = math.copysign(min_half, half)
                arm1.angle_rad, arm2.angle_rad = mid - half, mid + half
            angs.append(mid)
        add_edge(grid[a_ij], angs[0], grid[b_ij], angs[1], False)
    # Corner curves: e.g. bottom-left joins (1, 0) [arm pointing west] and (0, 1) [arm pointing south].
    nx, ny = cfg.nx, cfg.ny
    for (ci, cj) in sorted(corners):
        hi = (1 if ci == 0 else nx - 2, cj)  # horizontal neighbour on the corner's row
        vi = (ci, 1 if cj == 0 else ny - 2)  # vertical neighbour on the corner's column
        ang_h = math.pi if ci == 0 else 0.0
        ang_v = -math.pi / 2 if cj == 0 else math.pi / 2
        if skewed:
            ang_h = geo.wrap_angle(rot + (math.pi if ci == 0 else 0.0))
            ang_v = geo.wrap_angle(rot + shear + (math.pi if cj == 0 else 0.0))
        add_edge(grid[hi], ang_h, grid[vi], ang_v, True)
    # Tee stems: the arm that is not on the ring (at an offset junction: its side road).
    for n in nodes:
        if n.idx in minor_edges:
            n.stem_arm = next(a for a in n.arms if arms[a].edge == minor_edges[n.idx])
        elif n.kind == "tee":
            stems = [a for a in n.arms if not edges[arms[a].edge].ring]
            if len(n.arms) != 3 or len(stems) != 1:
                raise AssertionError(f"border node {n.idx} has {len(n.arms)} arms / {len(stems)} stems")
            n.stem_arm = stems[0]
    # Lane counts, merges, splits.
    for e in edges:
        choices = cfg.ring_lanes if e.ring else cfg.inner_lanes
        for side in ("fwd", "bwd"):
            n = int(rng.choice(choices))
            spec = _DirSpec([n])
            u = rng.uniform()
            if n >= 2 and u < cfg.merge_split_prob:
                if rng.uniform() < 0.5:
                    spec = _DirSpec([n, n - 1], [float(rng.uniform(0.35, 0.5))])  # merge
                else:
                    spec = _DirSpec([n - 1, n], [float(rng.uniform(0.35, 0.5))])  # split
                spec.taper_m = float(rng.uniform(*cfg.taper_m))
            setattr(e, side, spec)
    # Every signalised intersection gets an approach wide enough (2 outgoing lanes) for a U-turn.
    for n in nodes:
        if n.kind != "signal4":
            continue
        def out_spec(a: int) -> _DirSpec:
            return edges[arms[a].edge].fwd if arms[a].at_start else edges[arms[a].edge].bwd
        if all(out_spec(a).lane_counts[0] < 2 for a in n.arms):  # first section = the one at the node
            out_spec(n.arms[0]).lane_counts[0] = 2
    if cfg.carpark:
        # The first corner curve (a long ring road) carries the car park on its forward (right-hand) side.
        e = edges[len(edges) - 4]
        n = e.fwd.lane_counts[0]
        e.fwd = _DirSpec([n, n, n], [0.2, 0.8], taper_m=8.0, carpark=True)
    return nodes, arms, edges


def _draw_diagonals(cfg: TownConfig, rng: np.random.Generator, grid: Dict[Tuple[int, int], int]
                    ) -> List[Tuple[Tuple[int, int], Tuple[int, int]]]:
    """Diagonals (lattice corner a, corner b) across cells whose two diagonal corners are inner junctions, each cell
    with chance ``five_leg_prob`` (main or anti-diagonal at random); a junction takes at most one."""
    inner = {ij for ij in grid if 0 < ij[0] < cfg.nx - 1 and 0 < ij[1] < cfg.ny - 1}
    used: Set[Tuple[int, int]] = set()
    out = []
    for i in range(1, cfg.nx - 2):
        for j in range(1, cfg.ny - 2):
            if rng.uniform() >= cfg.five_leg_prob:
                continue
            pairs = [((i, j), (i + 1, j + 1)), ((i + 1, j), (i, j + 1))]
            if rng.uniform() < 0.5:
                pairs.reverse()
            for a, b in pairs:
                if a in inner and b in inner and a not in used and b not in used:
                    out.append((a, b))
                    used.update((a, b))
                    break
    return out


def _draw_staggers(cfg: TownConfig, rng: np.random.Generator, grid: Dict[Tuple[int, int], int], nodes: List[_Node],
                   ax: np.ndarray, ay: np.ndarray, taken: Set[Tuple[int, int]]
                   ) -> Dict[int, Tuple[int, int, int, int]]:
    """Split inner 4-way junctions (not ``taken`` by a diagonal) into offset T-junctions, each with chance
    ``stagger_prob``: node -> (axis 0 = lattice x / 1 = y, node of the half towards -axis (the original node,
    moved), node of the half towards +axis (appended), side (+1 / -1 along the other axis) of the first half's
    side road). Both halves become "tee" nodes ``stagger_offset_m`` apart. Without diagonals one inner junction
    always stays a signalised 4-way one."""
    out: Dict[int, Tuple[int, int, int, int]] = {}
    candidates = [ij for ij in sorted(grid) if 0 < ij[0] < cfg.nx - 1 and 0 < ij[1] < cfg.ny - 1 and ij not in taken]
    for k, ij in enumerate(candidates):
        if rng.uniform() >= cfg.stagger_prob:
            continue
        if not taken and k == len(candidates) - 1 and len(out) == k:
            continue  # a town keeps at least one signalised junction
        axis = int(rng.integers(2))
        offset = float(rng.uniform(*cfg.stagger_offset_m))
        a_minor = 1 if rng.uniform() < 0.5 else -1
        u = (ax if axis == 0 else ay) / np.linalg.norm(ax if axis == 0 else ay)
        a = nodes[grid[ij]]
        centre = a.center.copy()
        a.center, a.kind = centre - 0.5 * offset * u, "tee"
        nodes.append(_Node(len(nodes), centre + 0.5 * offset * u, "tee"))
        out[grid[ij]] = (axis, a.idx, len(nodes) - 1, a_minor)
    return out


def _dropped_inner_edges(cfg: TownConfig, rng: np.random.Generator, grid: Dict[Tuple[int, int], int]
                         ) -> Set[Tuple[int, int]]:
    """Lattice edges (node a, node b) between two 4-arm junctions to leave out, each with probability
    ``drop_inner_edge_prob``; both junctions keep >= 3 arms and the lattice (with its corner curves) stays
    connected."""
    pairs = []
    degree: Dict[int, int] = {n: 0 for n in grid.values()}
    for (i, j), na in sorted(grid.items()):
        for di, dj in ((1, 0), (0, 1)):
            nb = grid.get((i + di, j + dj))
            if nb is not None:
                pairs.append((na, nb))
                degree[na] += 1
                degree[nb] += 1
    nx, ny = cfg.nx, cfg.ny
    corner_links = [(grid[(1, 0)], grid[(0, 1)]), (grid[(nx - 2, 0)], grid[(nx - 1, 1)]),
                    (grid[(1, ny - 1)], grid[(0, ny - 2)]), (grid[(nx - 2, ny - 1)], grid[(nx - 1, ny - 2)])]
    dropped: Set[Tuple[int, int]] = set()

    def connected(without: set) -> bool:
        adj: Dict[int, List[int]] = {n: [] for n in degree}
        for a, b in pairs + corner_links:
            if (a, b) not in without:
                adj[a].append(b)
                adj[b].append(a)
        seen, todo = {pairs[0][0]}, [pairs[0][0]]
        while todo:
            for nb in adj[todo.pop()]:
                if nb not in seen:
                    seen.add(nb)
                    todo.append(nb)
        return len(seen) == len(degree)

    for na, nb in pairs:
        if degree[na] < 4 or degree[nb] < 4:  # border nodes (tees) and already dropped junctions keep theirs
            continue
        if rng.uniform() < cfg.drop_inner_edge_prob and connected(dropped | {(na, nb)}):
            dropped.add((na, nb))
            degree[na] -= 1
            degree[nb] -= 1
    return dropped


def _half_width_m(e: _Edge, w: float, median: float) -> float:
    """Widest half-width of an edge's lanes (centre line to outer lane edge) [m]."""
    return median / 2.0 + w * max(max(e.fwd.lane_counts), max(e.bwd.lane_counts))


def _set_setbacks(cfg: TownConfig, rng: np.random.Generator, nodes: List[_Node], arms: List[_Arm],
                  edges: List[_Edge], w: float, median: float) -> None:
    for n in nodes:
        hw = max(_half_width_m(edges[arms[a].edge], w, median) for a in n.arms)
        radius = float(rng.uniform(*cfg.corner_radius_m))
        angs = sorted(arms[a].angle_rad % (2 * math.pi) for a in n.arms)
        gaps = [(angs[(k + 1) % len(angs)] - angs[k]) % (2 * math.pi) for k in range(len(angs))]
        skew = max(1.0, math.radians(90.0) / max(min(gaps), 0.3))  # tighter corners -> larger set-back
        if cfg.skew_setback_power != 1.0:
            skew = skew ** cfg.skew_setback_power
        for a in n.arms:
            arms[a].setback_m = hw + cfg.crosswalk_width_m * (n.kind == "signal4") + radius * skew


def _dir_centerline(e: _Edge, side: str) -> np.ndarray:
    return e.centerline if side == "fwd" else e.centerline[::-1].copy()


def _lane_offsets(n: int, w: float, median: float) -> Tuple[List[float], List[float]]:
    """Lateral offsets (left positive) of the n lane centres and n+1 boundaries, leftmost first."""
    centers = [-(median / 2.0 + (i + 0.5) * w) for i in range(n)]
    bounds = [-(median / 2.0 + i * w) for i in range(n + 1)]
    return centers, bounds


def _build_edge(cfg: TownConfig, rng: np.random.Generator, b: _Builder, nodes: List[_Node], arms: List[_Arm],
                e: _Edge, w: float, median: float) -> None:
    aa, ab = arms[e.arm_a], arms[e.arm_b]
    pa = nodes[aa.node].center + aa.setback_m * geo.unit(aa.angle_rad)
    pb = nodes[ab.node].center + ab.setback_m * geo.unit(ab.angle_rad)
    e.centerline = geo.bezier(pa, aa.angle_rad, pb, ab.angle_rad + math.pi, cfg.step_m)
    hw_out = _half_width_m(e, w, median) + cfg.shoulder_m
    if cfg.bend_prob > 0.0 and not (e.fwd.carpark or e.bwd.carpark):
        # the innermost lane centre keeps bend_min_radius_m; the inner walkway edge stays a valid offset
        r_req = max(cfg.bend_min_radius_m + _half_width_m(e, w, median) - w / 2.0,
                    hw_out + cfg.walkway_width_m + 3.0)
        e.centerline = _bend(cfg, rng, e.centerline, r_req)
    length = geo.polyline_length_m(e.centerline)
    for side in ("fwd", "bwd"):
        spec: _DirSpec = getattr(e, side)
        cl = _dir_centerline(e, side)
        cuts = [0.0]
        for frac in spec.cuts_frac:
            s = frac * length
            cuts += [s, s + spec.taper_m]
        cuts.append(length)
        if min(np.diff(cuts)[::2]) < _MIN_SECTION_M:
            if spec.carpark:
                raise AssertionError(f"edge {e.idx} ({length:.0f} m) is too short for the car park")
            spec = _DirSpec([spec.lane_counts[0]])  # road too short for its taper: no merge / split
            setattr(e, side, spec)
            cuts = [0.0, length]
        sections: List[Tuple[int, List[int]]] = []
        for k, n in enumerate(spec.lane_counts):
            s0, s1 = cuts[2 * k], cuts[2 * k + 1]
            piece = geo.slice_by_s(cl, s0, s1, cfg.step_m)
            c_off, b_off = _lane_offsets(n, w, median)
            rb, lanes = b.roadblock([geo.offset(piece, o) for o in c_off], [geo.offset(piece, o) for o in b_off],
                                    e.speed_mps)
            sections.append((rb, lanes))
            # Road surface of this direction: centre line to outer lane edge + shoulder, 0.5 m overlap.
            surf = geo.slice_by_s(cl, max(0.0, s0 - 0.5), min(length, s1 + 0.5), cfg.step_m)
            outer = -(median / 2.0 + n * w + cfg.shoulder_m)
            f = b.fid()
            b.m.road_segments[f] = mm.RoadSegment(
                f, geo.strip_polygon(geo.offset(surf, _OVERLAP_M), geo.offset(surf, outer)))
            e.surface_fids.append(f)
        junctions: List[Tuple[int, List[int]]] = []
        for k in range(len(sections) - 1):
            ifid = b.fid()
            junctions.append((ifid, _transition(b, sections[k][1], sections[k + 1][1], e.speed_mps, ifid)))
            s0, s1 = cuts[2 * k + 1], cuts[2 * k + 2]
            surf = geo.slice_by_s(cl, s0 - 0.5, s1 + 0.5, cfg.step_m)
            outer = -(median / 2.0 + max(spec.lane_counts[k], spec.lane_counts[k + 1]) * w + cfg.shoulder_m)
            f = b.fid()
            b.m.generic_drivable_areas[f] = mm.GenericDrivableArea(
                f, geo.strip_polygon(geo.offset(surf, _OVERLAP_M), geo.offset(surf, outer)))
        e.sections[side] = sections
        walk_offsets = [(-hw_out, -hw_out - cfg.walkway_width_m)]
        if spec.carpark:
            _carpark(cfg, b, e, cl, cuts, sections, w, median, junctions)
            walk_offsets = []
        for ifid, conns in junctions:
            kind = "carpark_access" if spec.carpark else "taper"
            poly = geo.as_polygon(unary_union([b.m.lane_connectors[c].polygon.buffer(0.5, join_style=2)
                                               for c in conns]).convex_hull, f"junction {ifid}")
            p = np.mean([b.m.lane_connectors[c].baseline.mean(axis=0) for c in conns], axis=0)
            approaches = sorted({b.m.lanes[b.m.lane_connectors[c].exit_lane_fid].roadblock_fid for c in conns})
            b.m.intersections[ifid] = mm.Intersection(
                ifid, poly, False, list(conns), [], approaches, (float(p[0]), float(p[1])), kind)
        for inner, outer in walk_offsets:
            f = b.fid()
            wl = geo.offset(cl, (inner + outer) / 2.0)
            b.m.walkways[f] = mm.Walkway(f, geo.strip_polygon(geo.offset(cl, inner), geo.offset(cl, outer)), wl)
    if not e.ring and not e.link and rng.uniform() < cfg.midblock_crosswalk_prob:
        _midblock_crosswalk(cfg, b, e, hw_out, length)


def _bend(cfg: TownConfig, rng: np.random.Generator, cl: np.ndarray, min_radius_m: float) -> np.ndarray:
    """With probability ``bend_prob``, the centre line shifted sideways by ``a sin(pi k u) sin(pi u)^2``
    (u = s / length, k from ``bend_modes``): a C-bend (k = 1), S-bend (k = 2) or more, with zero offset, slope
    and curvature change at both ends, so mouths and junctions stay as laid out. The amplitude (at most 15 % of
    the length) shrinks until the centre line's radius is >= ``min_radius_m`` everywhere."""
    if rng.uniform() >= cfg.bend_prob:
        return cl
    k = int(rng.choice(cfg.bend_modes))
    length = geo.polyline_length_m(cl)
    amp = min(float(rng.uniform(*cfg.bend_amplitude_m)), 0.15 * length) * (1.0 if rng.uniform() < 0.5 else -1.0)
    u = geo.arc_lengths(cl) / length
    shape = np.sin(math.pi * k * u) * np.sin(math.pi * u) ** 2
    shape[0] = shape[-1] = 0.0
    for _ in range(16):
        bent = geo.offset(cl, amp * shape)
        if geo.min_radius_m(bent) >= min_radius_m:
            out = geo.resample(bent, cfg.step_m)
            out[0], out[-1] = cl[0], cl[-1]
            return out
        amp *= 0.8
    return cl


def _midblock_crosswalk(cfg: TownConfig, b: _Builder, e: _Edge, hw_out: float, length: float) -> None:
    """An unsignalised crosswalk across the whole road, placed where no taper connector lies."""
    lanes = [f for side in ("fwd", "bwd") for _, fids in e.sections[side] for f in fids]
    surface = unary_union([o.polygon for o in b.m.road_segments.values() if o.fid in e.surface_fids])
    edge_conns = [c for f in lanes for c in b.m.lanes[f].successor_fids
                  if b.m.intersections.get(b.m.lane_connectors[c].intersection_fid) is not None]
    for frac in (0.2, 0.8, 0.25, 0.75, 0.3, 0.7):
        p, h = geo.point_at_s(e.centerline, frac * length)
        poly = geo.rectangle(p, h, cfg.crosswalk_width_m, 2.0 * hw_out)
        if any(b.m.lane_connectors[c].polygon.intersects(poly) for c in edge_conns):
            continue
        poly = geo.as_polygon(poly.intersection(surface), "mid-block crosswalk")  # kerb to kerb
        crossed = sorted(f for f in lanes if b.m.lanes[f].polygon.intersects(poly))
        n = geo.left_normal(h)
        across = [float(np.dot(np.array(c) - p, n)) for c in poly.exterior.coords]
        f = b.fid()
        b.m.crosswalks[f] = mm.Crosswalk(f, poly, tuple(p + max(across) * n), tuple(p + min(across) * n), crossed)
        return


def _transition(b: _Builder, lanes_a: List[int], lanes_b: List[int], speed_mps: float, ifid: int) -> List[int]:
    """Connectors across a taper: i -> i; extra old lanes merge into the last new one; the last old lane splits
    into the extra new ones. Returns the connector fids."""
    na, nb = len(lanes_a), len(lanes_b)
    out = []
    for i in range(max(na, nb)):
        src = lanes_a[min(i, na - 1)]
        dst = lanes_b[min(i, nb - 1)]
        out.append(b.connector(src, dst, mm.TURN_STRAIGHT, speed_mps, ifid))
    return out


def _carpark(cfg: TownConfig, b: _Builder, e: _Edge, cl: np.ndarray, cuts: List[float],
             sections: List[Tuple[int, List[int]]], w: float, median: float,
             junctions: List[Tuple[int, List[int]]]) -> None:
    """Aisle beside the middle section: entered from the first section's kerb lane, left into the third's."""
    n = len(sections[0][1])
    kerb_off = -(median / 2.0 + (n - 0.5) * w)
    gap = 11.0  # [m] lateral distance kerb-lane centre -> aisle centre
    shift = 30.0  # [m] length of the access S-curves
    a0, a1 = cuts[1] + shift, cuts[4] - shift
    if a1 - a0 < 20.0:
        raise AssertionError(f"car-park aisle too short ({a1 - a0:.1f} m)")
    piece = geo.slice_by_s(cl, a0, a1, cfg.step_m)
    off = kerb_off - gap
    rb, aisle = b.roadblock([geo.offset(piece, off)], [geo.offset(piece, off + w / 2), geo.offset(piece, off - w / 2)],
                            min(e.speed_mps, 6.0))
    entry = b.connector(sections[0][1][-1], aisle[0], mm.TURN_RIGHT, 6.0, junctions[0][0])
    leave = b.connector(aisle[0], sections[2][1][-1], mm.TURN_LEFT, 6.0, junctions[1][0])
    junctions[0][1].append(entry)
    junctions[1][1].append(leave)
    # A row of perpendicular bays beyond the aisle (2.6 m x 5.2 m), nose towards the aisle.
    spots = []
    bay_center_off = off - w / 2 - 0.6 - 2.6
    for s in np.arange(a0 + 3.0, a1 - 3.0, 2.7):
        p, h = geo.point_at_s(cl, float(s))
        c = p + bay_center_off * geo.left_normal(h)
        spots.append([c[0], c[1], geo.wrap_angle(h + math.pi / 2)])
    spots_arr = np.array(spots)
    far = geo.slice_by_s(cl, a0, a1, cfg.step_m)
    bays = geo.strip_polygon(geo.offset(far, off - w / 2), geo.offset(far, bay_center_off - 3.2))
    parts = [b.m.lanes[aisle[0]].polygon, b.m.lane_connectors[entry].polygon, b.m.lane_connectors[leave].polygon,
             bays]
    poly = geo.as_polygon(unary_union([p.buffer(1.5, join_style=2) for p in parts]), "car park")
    f = b.fid()
    b.m.carpark_areas[f] = mm.CarparkArea(f, poly, spots_arr, aisle_lane_fids=list(aisle),
                                          access_connector_fids=[entry, leave])


def _turn_type(in_heading: float, out_angle: float, same_arm: bool) -> str:
    if same_arm:
        return mm.TURN_UTURN
    rel = geo.wrap_angle(out_angle - in_heading)
    if abs(rel) < math.radians(35.0):
        return mm.TURN_STRAIGHT
    return mm.TURN_LEFT if rel > 0 else mm.TURN_RIGHT


def _approach(e: _Edge, arm: _Arm) -> Tuple[List[int], List[int]]:
    """(incoming lane fids at the node, outgoing lane fids at the node), leftmost first."""
    if arm.at_start:  # forward leaves the node, backward arrives
        return e.sections["bwd"][-1][1], e.sections["fwd"][0][1]
    return e.sections["fwd"][-1][1], e.sections["bwd"][0][1]


def _build_junction(cfg: TownConfig, rng: np.random.Generator, b: _Builder, node: _Node, arms: List[_Arm],
                    edges: List[_Edge], w: float, median: float) -> None:
    m = b.m
    ifid = b.fid()
    signal = node.kind == "signal4"
    movements: Dict[Tuple[int, int], str] = {}
    conns_by_arm_turn: Dict[Tuple[int, str], List[int]] = {}
    conn_fids: List[int] = []
    # U-turns only into >= 2 lanes (a U-turn into one lane would be tighter than any car turns); at least one
    # per signalised intersection where possible.
    # Also wide enough that the U-turn radius is >= 3.6 m (always so in the grid family: median + 2 lanes >= 7.6 m).
    eligible = [ai for ai in node.arms if len(_approach(edges[arms[ai].edge], arms[ai])[1]) >= 2
                and median + len(_approach(edges[arms[ai].edge], arms[ai])[1]) * w >= 7.2] if signal else []
    uturn_arms = {ai for ai in eligible if rng.uniform() < cfg.uturn_prob}
    if eligible and not uturn_arms:
        uturn_arms = {eligible[0]}
    for ai in node.arms:
        arm = arms[ai]
        e = edges[arm.edge]
        incoming, _ = _approach(e, arm)
        in_heading = arm.angle_rad + math.pi
        lane_out_count: Dict[int, int] = {f: 0 for f in incoming}
        allow_uturn = ai in uturn_arms
        for aj in node.arms:
            if aj == ai and not allow_uturn:
                continue
            out_arm = arms[aj]
            _, outgoing = _approach(edges[out_arm.edge], out_arm)
            turn = _turn_type(in_heading, out_arm.angle_rad, aj == ai)
            movements[(ai, aj)] = turn
            pairs: List[Tuple[int, int]]
            if turn == mm.TURN_STRAIGHT:
                k = min(len(incoming), len(outgoing))
                pairs = [(incoming[i], outgoing[i]) for i in range(k)]
                pairs += [(incoming[-1], outgoing[i]) for i in range(k, len(outgoing))]
            elif turn == mm.TURN_LEFT:  # into the nearest lane; also the next one on roads of >= 3 lanes, so
                pairs = [(incoming[0], outgoing[0])]  # that middle lanes are reached (never in the grid family)
                pairs += [(incoming[0], outgoing[1])] if len(outgoing) >= 3 else []
            elif turn == mm.TURN_RIGHT:
                pairs = [(incoming[-1], outgoing[-1])]
                pairs += [(incoming[-1], outgoing[-2])] if len(outgoing) >= 3 else []
            else:
                pairs = [(incoming[0], outgoing[-1])]
            speed = min(e.speed_mps, edges[out_arm.edge].speed_mps)
            for src, dst in pairs:
                cf = b.connector(src, dst, turn, speed, ifid)
                lane_out_count[src] += 1
                conn_fids.append(cf)
                conns_by_arm_turn.setdefault((ai, turn), []).append(cf)
        # Lanes that got no movement (e.g. a middle lane at a tee) continue straight or turn like their neighbour.
        for i, src in enumerate(incoming):
            if lane_out_count[src]:
                continue
            candidates = sorted((aj for aj in node.arms if aj != ai and (ai, aj) in movements),
                                key=lambda aj: movements[(ai, aj)] != mm.TURN_STRAIGHT)
            for aj in candidates:
                    _, outgoing = _approach(edges[arms[aj].edge], arms[aj])
                    turn = movements[(ai, aj)]
                    cf = b.connector(src, outgoing[min(i, len(outgoing) - 1)], turn,
                                     min(e.speed_mps, edges[arms[aj].edge].speed_mps), ifid)
                    conn_fids.append(cf)
                    conns_by_arm_turn.setdefault((ai, turn), []).append(cf)
                    break
    # Outgoing lanes that no movement enters (e.g. the middle of three lanes leaving a tee along its stem, reached
    # only by turns) get a connector of the movement into their arm, straight first, from the lane that turn
    # leaves (the grid family never has such lanes).
    reached = {m.lane_connectors[c].entry_lane_fid for c in conn_fids}
    for aj in node.arms:
        _, outgoing = _approach(edges[arms[aj].edge], arms[aj])
        for i, dst in enumerate(outgoing):
            sources = sorted((ai for ai in node.arms if ai != aj and (ai, aj) in movements),
                             key=lambda ai: movements[(ai, aj)] != mm.TURN_STRAIGHT)
            if dst in reached or not sources:
                continue
            ai = sources[0]
            incoming, _ = _approach(edges[arms[ai].edge], arms[ai])
            turn = movements[(ai, aj)]
            src = {mm.TURN_LEFT: incoming[0], mm.TURN_RIGHT: incoming[-1]}.get(
                turn, incoming[min(i, len(incoming) - 1)])
            speed = min(edges[arms[ai].edge].speed_mps, edges[arms[aj].edge].speed_mps)
            cf = b.connector(src, dst, turn, speed, ifid)
            conn_fids.append(cf)
            conns_by_arm_turn.setdefault((ai, turn), []).append(cf)
            reached.add(dst)
    # Stop lines: traffic-light (signalised) on every approach lane, stop signs on the tee's stem.
    for ai in node.arms:
        arm = arms[ai]
        incoming, _ = _approach(edges[arm.edge], arm)
        if not signal and ai != node.stem_arm:
            continue
        for lf in incoming:
            lane = m.lanes[lf]
            p, h = geo.point_at_s(lane.baseline, lane.length_m - 1.0)
            poly = geo.rectangle(p + 0.1 * geo.unit(h), h, 2.4, w)
            sf = b.fid()
            controlled = list(lane.successor_fids)
            stype = mm.STOP_TRAFFIC_LIGHT if signal else mm.STOP_SIGN
            m.stop_polygons[sf] = mm.StopPolygon(sf, stype, poly, controlled)
            for cf in controlled:
                if signal:
                    m.lane_connectors[cf].traffic_light_stop_line_fids.append(sf)
                else:
                    m.lane_connectors[cf].stop_sign_fids.append(sf)
    # Crosswalks across every arm of a signalised intersection, just inside the mouth.
    mouths = []
    for ai in node.arms:
        arm = arms[ai]
        e = edges[arm.edge]
        hw = _half_width_m(e, w, median) + cfg.shoulder_m
        u = geo.unit(arm.angle_rad)
        nrm = geo.left_normal(arm.angle_rad)
        mouth_c = node.center + arm.setback_m * u
        mouths += [mouth_c + hw * nrm, mouth_c - hw * nrm]
        if signal:
            c = node.center + (arm.setback_m - 1.0 - cfg.crosswalk_width_m / 2.0) * u
            poly = geo.rectangle(c, arm.angle_rad, cfg.crosswalk_width_m, 2.0 * hw)
            cw = b.fid()
            crossed = [f for f in conn_fids if m.lane_connectors[f].polygon.intersects(poly)]
            m.crosswalks[cw] = mm.Crosswalk(cw, poly, tuple(c + hw * nrm), tuple(c - hw * nrm), crossed)
    pieces = [MultiPoint([tuple(p) for p in mouths]).convex_hull]
    pieces += [m.lane_connectors[f].polygon.buffer(1.5, join_style=2) for f in conn_fids]
    poly = geo.as_polygon(unary_union(pieces).convex_hull.buffer(0.3, join_style=2), f"intersection {ifid}")
    crosswalks = [m.crosswalks[f].polygon for f in range(ifid + 1, b._next) if f in m.crosswalks]
    if any(not poly.contains(cw) for cw in crosswalks):  # sharply skewed arms: the hull of the mouths cuts them
        pieces += crosswalks
        poly = geo.as_polygon(unary_union(pieces).convex_hull.buffer(0.3, join_style=2), f"intersection {ifid}")
    phases: List[List[int]] = []
    if signal:
        phases = _phases(node, arms, conns_by_arm_turn)
    m.intersections[ifid] = mm.Intersection(
        ifid, poly, signal, conn_fids, phases,
        sorted({m.lanes[f].roadblock_fid for ai in node.arms for f in _approach(edges[arms[ai].edge], arms[ai])[0]}),
        (float(node.center[0]), float(node.center[1])), "signalised" if signal else "tee")


def _phases(node: _Node, arms: List[_Arm], conns: Dict[Tuple[int, str], List[int]]) -> List[List[int]]:
    """Four protected phases: axis A straight+right, axis A left+U, axis B straight+right, axis B left+U.
    Axis A is the first arm and the arm most opposite it. A 5-leg junction has axis A's two phases, then one phase
    per other arm with all of its movements (split phasing)."""
    order = list(node.arms)
    first = order[0]
    opp = max(order[1:], key=lambda a: abs(geo.wrap_angle(arms[a].angle_rad - arms[first].angle_rad)))
    axis_a = [first, opp]
    axis_b = [a for a in order if a not in axis_a]
    phases = []
    turns = (mm.TURN_STRAIGHT, mm.TURN_RIGHT, mm.TURN_LEFT, mm.TURN_UTURN)
    for axis in (axis_a, axis_b) if len(order) <= 4 else (axis_a,):
        phases.append([c for a in axis for t in (mm.TURN_STRAIGHT, mm.TURN_RIGHT) for c in conns.get((a, t), [])])
        phases.append([c for a in axis for t in (mm.TURN_LEFT, mm.TURN_UTURN) for c in conns.get((a, t), [])])
    if len(order) > 4:  # 5 legs: the three other arms one after the other, each with all of its movements
        phases += [[c for t in turns for c in conns.get((a, t), [])] for a in axis_b]
    return [p for p in phases if p]


def _spawn_points(cfg: TownConfig, smap: mm.SynthMap) -> None:
    for lane in smap.lanes.values():
        length = lane.length_m
        for s in np.arange(cfg.spawn_step_m / 2.0, length - 2.0, cfg.spawn_step_m):
            p, h = geo.point_at_s(lane.baseline, float(s))
            smap.spawn_points.append(mm.SpawnPoint(lane.fid, float(s), float(p[0]), float(p[1]), h))


def default_maps(seed: int, locations: Sequence[str] = mm.LOCATIONS,
                 config: Optional[TownConfig] = None) -> List[mm.SynthMap]:
    """One town per location, seeds derived from ``seed`` (location k gets ``seed * 10 + k``)."""
    return [build_town(loc, seed * 10 + k, config) for k, loc in enumerate(locations)]


# --------------------------------------------------------------------------------------------- world families
def _kmh(*speeds_kmh: float) -> Tuple[float, ...]:
    return tuple(round(v / 3.6, 2) for v in speeds_kmh)


def _varied(**ranges) -> TownConfig:
    """A family's town config: the given ranges, lane graph connected (see ``TownConfig.connect_lane_graph``)."""
    return TownConfig(connect_lane_graph=True, **ranges)


@dataclass(frozen=True)
class WorldFamily:
    """A named range set for towns: lattice sizes to pick from and a :class:`TownConfig` whose ranges
    :func:`build_town` samples. ``held_out`` families are never drawn for train / val / test, only for the
    ``gen`` (generalisation) split."""

    name: str
    description: str
    config: TownConfig
    nx: Tuple[int, ...] = (4,)
    ny: Tuple[int, ...] = (3,)
    held_out: bool = False

    def sample_config(self, seed: int) -> TownConfig:
        """The town config for one town seed (lattice size drawn from a generator of its own)."""
        if len(self.nx) == 1 and len(self.ny) == 1 and (self.nx[0], self.ny[0]) == (self.config.nx, self.config.ny):
            return self.config
        rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, zlib.crc32(self.name.encode())])
        return replace(self.config, nx=int(rng.choice(self.nx)), ny=int(rng.choice(self.ny)))


_FAMILY_LIST = (
    WorldFamily("grid", "the original town: jittered 4 x 3 lattice, 1-2 lanes, 25-35 mph, nearly straight roads",
                TownConfig()),
    WorldFamily(
        "arterial", "wide multi-lane arterials: 2-4 lanes on the ring at 60-90 km/h, 1-3 inside at 40-60 km/h, "
        "lanes 3.4-3.9 m, long blocks (220-300 m), gentle C/S bends (radius >= 150 m), frequent lane drops",
        _varied(block_m=(220.0, 300.0), node_jitter_m=10.0, arm_jitter_deg=5.0, lane_width_m=(3.4, 3.9),
                median_m=(2.0, 4.0), corner_radius_m=(12.0, 16.0), ring_lanes=(2, 3, 4), inner_lanes=(1, 2, 3),
                speed_limits_mps=_kmh(40, 50, 60), ring_speed_limits_mps=_kmh(60, 70, 80, 90),
                merge_split_prob=0.7, taper_m=(45.0, 60.0), bend_prob=0.5, bend_amplitude_m=(4.0, 14.0),
                bend_modes=(1, 2), bend_min_radius_m=150.0),
        nx=(4, 5), ny=(3,)),
    WorldFamily(
        "curvy", "winding streets: most roads with C/S/double-S bends down to 15 m lane radius, 1-2 lanes of "
        "2.9-3.5 m, 20-50 km/h",
        _varied(block_m=(150.0, 210.0), node_jitter_m=10.0, arm_jitter_deg=8.0, lane_width_m=(2.9, 3.5),
                median_m=(0.5, 2.0), ring_lanes=(1, 2), inner_lanes=(1, 2), speed_limits_mps=_kmh(20, 30, 40),
                ring_speed_limits_mps=_kmh(40, 50), merge_split_prob=0.25, bend_prob=0.85,
                bend_amplitude_m=(8.0, 25.0), bend_modes=(1, 2, 3, 4), bend_min_radius_m=15.0),
        nx=(4,), ny=(3,)),
    WorldFamily(
        "skewed", "sheared, rotated lattices: arms 54-126 deg apart, some 3-leg signalised junctions, 1-3 lanes "
        "of 3.0-3.8 m, 30-60 km/h",
        _varied(block_m=(160.0, 220.0), node_jitter_m=12.0, arm_jitter_deg=8.0, lane_width_m=(3.0, 3.8),
                shear_deg=((62.0, 80.0), (100.0, 118.0)), rotation_deg=(-45.0, 45.0), skew_setback_power=1.5,
                drop_inner_edge_prob=0.35, ring_lanes=(1, 2), inner_lanes=(1, 2, 3),
                speed_limits_mps=_kmh(30, 40, 50, 60)),
        nx=(4, 5), ny=(3, 4)),
    WorldFamily(
        "junctions", "5-leg signalised junctions (a diagonal road across some lattice cells; arms ~45-90 deg apart, "
        "split phasing) and offset (staggered) T-junction pairs 55-85 m apart; 1-2 lanes of 3.1-3.7 m, 30-60 km/h, "
        "gentle bends",
        _varied(block_m=(160.0, 210.0), node_jitter_m=6.0, arm_jitter_deg=4.0, lane_width_m=(3.1, 3.7),
                skew_setback_power=1.5, ring_lanes=(1, 2), inner_lanes=(1, 2), speed_limits_mps=_kmh(30, 40, 50),
                ring_speed_limits_mps=_kmh(50, 60), merge_split_prob=0.3, bend_prob=0.3,
                bend_amplitude_m=(4.0, 12.0), bend_modes=(1, 2), bend_min_radius_m=60.0, five_leg_prob=0.6,
                stagger_prob=0.7),
        nx=(4, 5), ny=(4,)),
    # --- held out for the gen split: combinations and ranges the training families never draw
    WorldFamily(
        "skewed_arterial", "held out: skewed, rotated lattice with 3-4-lane arterials (lanes 3.7-4.0 m) at "
        "90-110 km/h, gentle bends (radius >= 120 m), lane drops on most roads",
        _varied(block_m=(240.0, 320.0), node_jitter_m=12.0, arm_jitter_deg=6.0, lane_width_m=(3.7, 4.0),
                median_m=(2.0, 4.0), corner_radius_m=(12.0, 16.0), shear_deg=((65.0, 80.0), (100.0, 115.0)),
                rotation_deg=(-60.0, 60.0), skew_setback_power=1.5, ring_lanes=(3, 4), inner_lanes=(2, 3),
                speed_limits_mps=_kmh(50, 60, 70), ring_speed_limits_mps=_kmh(90, 100, 110),
                merge_split_prob=0.8, taper_m=(45.0, 60.0), bend_prob=0.7, bend_amplitude_m=(5.0, 16.0),
                bend_modes=(1, 2, 3), bend_min_radius_m=120.0),
        nx=(4,), ny=(3,), held_out=True),
    WorldFamily(
        "twisty_skewed", "held out: winding roads (lane radius >= 15 m) on a sharply sheared lattice (arms "
        "about 45-135 deg apart), narrow 2.7-3.0 m lanes, many 3-leg junctions and lane drops, 20-50 km/h",
        _varied(block_m=(170.0, 230.0), node_jitter_m=4.0, arm_jitter_deg=2.0, lane_width_m=(2.7, 3.0),
                median_m=(0.5, 1.5), shear_deg=((48.0, 58.0), (122.0, 132.0)), rotation_deg=(-90.0, 90.0),
                skew_setback_power=1.5, drop_inner_edge_prob=0.5, ring_lanes=(1, 2), inner_lanes=(1, 2),
                speed_limits_mps=_kmh(20, 30, 40, 50), merge_split_prob=0.6, bend_prob=0.8,
                bend_amplitude_m=(8.0, 25.0), bend_modes=(1, 2, 3, 4), bend_min_radius_m=15.0),
        nx=(4, 5), ny=(3, 4), held_out=True),
)
#: All world families by name.
FAMILIES: Dict[str, WorldFamily] = {f.name: f for f in _FAMILY_LIST}
#: The family of the default benchmark (train / val / test of ``pidimt synth`` without ``--families``).
DEFAULT_FAMILIES: Tuple[str, ...] = ("grid",)
TRAIN_FAMILIES: Tuple[str, ...] = tuple(f.name for f in _FAMILY_LIST if not f.held_out)
GEN_FAMILIES: Tuple[str, ...] = tuple(f.name for f in _FAMILY_LIST if f.held_out)


def check_families(names: Sequence[str], held_out: bool) -> Tuple[str, ...]:
    """``names`` as a tuple after checking that they exist and are (``held_out``) / are not held out."""
    names = tuple(names)
    if not names:
        raise ValueError("no world family given")
    for n in names:
        if n not in FAMILIES:
            raise ValueError(f"unknown world family {n!r}; expected some of {', '.join(FAMILIES)}")
        if FAMILIES[n].held_out != held_out:
            which = "held out for the gen split" if FAMILIES[n].held_out else "a training family"
            raise ValueError(f"world family {n!r} is {which}; "
                             f"{'gen' if held_out else 'train / val / test'} families are: "
                             f"{', '.join(GEN_FAMILIES if held_out else TRAIN_FAMILIES)}")
    return names


def family_town(family: str, location: str, seed: int) -> mm.SynthMap:
    """One town of a world family (the ``grid`` family gives exactly ``build_town(location, seed)``)."""
    fam = FAMILIES[family]
    name = None if family == "grid" else f"{family}-{location}-{seed}"
    return build_town(location, seed, fam.sample_config(seed), name=name)


def family_maps(seed: int, families: Sequence[str] = DEFAULT_FAMILIES, locations: Sequence[str] = mm.LOCATIONS,
                town_seeds: Optional[Sequence[int]] = None) -> List[mm.SynthMap]:
    """One town per location; location k gets family ``families[k % len(families)]`` and town seed
    ``town_seeds[k]`` (default ``seed * 10 + k``, as :func:`default_maps`). ``family_maps(s)`` equals
    ``default_maps(s)``. The devkit resolves maps by location, so one maps root holds at most four towns."""
    if not families:
        raise ValueError("family_maps: no family given")
    seeds = [seed * 10 + k for k in range(len(locations))] if town_seeds is None else list(town_seeds)
    return [family_town(families[k % len(families)], loc, seeds[k]) for k, loc in enumerate(locations)]
