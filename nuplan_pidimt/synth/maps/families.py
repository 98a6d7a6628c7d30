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
from shapely.affinity import affine_transform
from shapely.geometry import MultiPoint, Polygon
from shapely.ops import unary_union

from nuplan_pidimt.geometry import planar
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
        self._check_lattice_and_lanes()
        self._check_variety()

    def _check_lattice_and_lanes(self) -> None:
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

    def _check_variety(self) -> None:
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
    for b in smap.boundaries.values():
        b.points = _mirror_xy(b.points, axis_x)
    _mirror_lanes(smap, axis_x)
    _mirror_connectors(smap, axis_x)
    _mirror_areas(smap, axis_x)
    smap.drive_on_left = True
    smap._drivable_area_cache = None


def _mirror_polygon(g, axis_x: float) -> Polygon:
    """Polygon ``g`` reflected about x = ``axis_x`` [m]."""
    return geo.as_polygon(affine_transform(g, [-1.0, 0.0, 0.0, 1.0, 2.0 * axis_x, 0.0]), "mirrored polygon")


def _mirror_lanes(smap: mm.SynthMap, axis_x: float) -> None:
    """Lanes (boundaries already mirrored: left and right swap) and roadblocks (lane order reversed)."""
    for lane in smap.lanes.values():
        lane.baseline = _mirror_xy(lane.baseline, axis_x)
        lane.left_boundary, lane.right_boundary = smap.boundaries[lane.right_boundary_fid].points, \
            smap.boundaries[lane.left_boundary_fid].points
        lane.left_boundary_fid, lane.right_boundary_fid = lane.right_boundary_fid, lane.left_boundary_fid
        lane.polygon = _mirror_polygon(lane.polygon, axis_x)
    for rb in smap.roadblocks.values():
        rb.lane_fids = rb.lane_fids[::-1]
        for i, f in enumerate(rb.lane_fids):
            smap.lanes[f].lane_index = i
        rb.polygon = _mirror_polygon(rb.polygon, axis_x)


def _mirror_connectors(smap: mm.SynthMap, axis_x: float) -> None:
    """Lane connectors (boundaries already mirrored: left and right swap, and so do left and right turns)."""
    swap = {mm.TURN_LEFT: mm.TURN_RIGHT, mm.TURN_RIGHT: mm.TURN_LEFT}
    for c in smap.lane_connectors.values():
        c.baseline = _mirror_xy(c.baseline, axis_x)
        c.left_boundary, c.right_boundary = smap.boundaries[c.right_boundary_fid].points, \
            smap.boundaries[c.left_boundary_fid].points
        c.left_boundary_fid, c.right_boundary_fid = c.right_boundary_fid, c.left_boundary_fid
        c.polygon = _mirror_polygon(c.polygon, axis_x)
        c.turn_type = swap.get(c.turn_type, c.turn_type)


def _mirror_areas(smap: mm.SynthMap, axis_x: float) -> None:
    """The polygon layers besides lanes and connectors, intersection centres, crosswalk ends, walkway centre lines
    and parking spots (headings reflected too)."""
    for layer in (smap.roadblock_connectors, smap.intersections, smap.stop_polygons, smap.crosswalks,
                  smap.walkways, smap.carpark_areas, smap.road_segments, smap.generic_drivable_areas):
        for obj in layer.values():
            obj.polygon = _mirror_polygon(obj.polygon, axis_x)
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
            spots[:, 2] = [planar.wrap_angle_float(math.pi - h) for h in cp.parking_spots[:, 2]]
            cp.parking_spots = spots


def _layout(cfg: TownConfig, rng: np.random.Generator, origin: np.ndarray
            ) -> Tuple[List[_Node], List[_Arm], List[_Edge]]:
    """Lattice nodes without corners; edges between lattice neighbours; corner curves between border nodes."""
    lay = _Layout(cfg, rng)
    # 1. the lattice and its nodes (the corners are left out: they become curves)
    lay.place_nodes(origin)
    # 2. opt-in junction shapes (nothing is drawn unless asked for): diagonals (5-leg) and offset junctions
    diagonals = _draw_diagonals(cfg, rng, lay.grid) if cfg.five_leg_prob > 0.0 else []
    lay.stagger = _draw_staggers(cfg, rng, lay.grid, lay.nodes, lay.ax, lay.ay, {n for d in diagonals for n in d}) \
        if cfg.stagger_prob > 0.0 else {}
    dropped = _dropped_inner_edges(cfg, rng, lay.grid) if cfg.drop_inner_edge_prob > 0.0 else set()
    # 3. roads: between lattice neighbours, the link roads of offset junctions, the diagonals of 5-leg junctions
    lay.add_lattice_edges(dropped)
    lay.add_link_roads()
    lay.add_diagonals(diagonals)
    # 4. corner curves between border nodes
    lay.add_corner_curves()
    # 5. tee stems
    lay.set_tee_stems()
    # 6. lane counts, merges, splits; room for U-turns; the car park
    lay.draw_lane_counts()
    lay.widen_for_uturns()
    if cfg.carpark:
        lay.add_carpark()
    return lay.nodes, lay.arms, lay.edges


class _Layout:
    """The road layout of one town being drawn: nodes, arms and edges on a (possibly sheared, rotated) lattice.

    ``grid`` maps lattice indices (i, j) to nodes; ``stagger`` is what :func:`_draw_staggers` drew;
    ``minor_edges`` maps the node of an offset junction to its side road (the T's stem).
    """

    def __init__(self, cfg: TownConfig, rng: np.random.Generator) -> None:
        self.cfg = cfg
        self.rng = rng
        self.nodes: List[_Node] = []
        self.arms: List[_Arm] = []
        self.edges: List[_Edge] = []
        self.grid: Dict[Tuple[int, int], int] = {}
        self.stagger: Dict[int, Tuple[int, int, int, int]] = {}
        self.minor_edges: Dict[int, int] = {}
        self.corners = {(0, 0), (cfg.nx - 1, 0), (0, cfg.ny - 1), (cfg.nx - 1, cfg.ny - 1)}
        # lattice axes (x: angle rot, y: angle rot + shear) [rad] and vectors [m]; set by place_nodes
        self.rot, self.shear = 0.0, math.pi / 2.0
        self.skewed = not cfg.lattice_is_default
        self.ax = self.ay = np.zeros(2)

    def place_nodes(self, origin: np.ndarray) -> None:
        """Draw the lattice (the rectangular default keeps the original draws) and its jittered nodes."""
        cfg, rng = self.cfg, self.rng
        sx = float(rng.uniform(*cfg.block_m))
        sy = float(rng.uniform(*cfg.block_m))
        if self.skewed:
            lo, hi = cfg.shear_deg[int(rng.integers(len(cfg.shear_deg)))]
            self.shear = math.radians(float(rng.uniform(lo, hi)))
            self.rot = math.radians(float(rng.uniform(*cfg.rotation_deg)))
        ax, ay = sx * geo.unit(self.rot), sy * geo.unit(self.rot + self.shear)
        self.ax, self.ay = ax, ay
        shift = -np.min([i * ax + j * ay for i in (0, cfg.nx - 1) for j in (0, cfg.ny - 1)], axis=0)
        for j in range(cfg.ny):
            for i in range(cfg.nx):
                if (i, j) in self.corners:
                    continue
                border = i in (0, cfg.nx - 1) or j in (0, cfg.ny - 1)
                lattice = shift + i * ax + j * ay if self.skewed else np.array([i * sx, j * sy])
                c = origin + lattice + rng.uniform(-cfg.node_jitter_m, cfg.node_jitter_m, 2)
                self.grid[(i, j)] = len(self.nodes)
                self.nodes.append(_Node(len(self.nodes), c, "tee" if border else "signal4"))

    def add_edge(self, na: int, ang_a: float, nb: int, ang_b: float, ring: bool) -> None:
        """A road from node ``na`` (arm angle ``ang_a``) to ``nb`` (``ang_b``) [rad] with a drawn speed limit."""
        cfg = self.cfg
        speeds = cfg.ring_speed_limits_mps if ring and cfg.ring_speed_limits_mps else cfg.speed_limits_mps
        e = _Edge(len(self.edges), -1, -1, ring, float(self.rng.choice(speeds)))
        for node, ang, start in ((na, ang_a, True), (nb, ang_b, False)):
            self.arms.append(_Arm(node, ang, e.idx, start))
            self.nodes[node].arms.append(len(self.arms) - 1)
        e.arm_a, e.arm_b = len(self.arms) - 2, len(self.arms) - 1
        self.edges.append(e)

    def end(self, node: int, toward: Tuple[int, int]) -> int:
        """The node an edge leaving ``node`` in lattice direction ``toward`` starts at (an offset junction's half)."""
        if node not in self.stagger:
            return node
        axis, a_node, b_node, a_minor = self.stagger[node]
        along = toward[0] if axis == 0 else toward[1]
        if along != 0:
            return b_node if along > 0 else a_node
        minor = toward[1] if axis == 0 else toward[0]
        return a_node if minor == a_minor else b_node

    def add_lattice_edges(self, dropped: Set[Tuple[int, int]]) -> None:
        """Roads between lattice neighbours (but the ``dropped`` ones), arm directions jittered."""
        cfg, rng, grid, nodes, stagger = self.cfg, self.rng, self.grid, self.nodes, self.stagger
        jit = math.radians(cfg.arm_jitter_deg)
        for (i, j), na in sorted(grid.items()):
            for di, dj in ((1, 0), (0, 1)):
                nb = grid.get((i + di, j + dj))
                if nb is None or (na, nb) in dropped:
                    continue
                na_, nb_ = self.end(na, (di, dj)), self.end(nb, (-di, -dj))
                d = nodes[nb_].center - nodes[na_].center
                ang = math.atan2(d[1], d[0])
                ring = (dj == 0 and j in (0, cfg.ny - 1)) or (di == 0 and i in (0, cfg.nx - 1))
                self.add_edge(na_, ang + rng.uniform(-jit, jit), nb_, ang + math.pi + rng.uniform(-jit, jit), ring)
                for node, ij in ((na_, (i, j)), (nb_, (i + di, j + dj))):
                    if grid[ij] in stagger and (di if stagger[grid[ij]][0] == 1 else dj) != 0:
                        self.minor_edges[node] = len(self.edges) - 1

    def add_link_roads(self) -> None:
        """The link road between the two halves of each offset junction."""
        for node in sorted(self.stagger):
            axis, a_node, b_node, _ = self.stagger[node]
            d = self.nodes[b_node].center - self.nodes[a_node].center
            ang = math.atan2(d[1], d[0])
            self.add_edge(a_node, ang, b_node, ang + math.pi, False)
            self.edges[-1].link = True

    def arm_towards(self, node: int, other: int) -> _Arm:
        """The arm of ``node`` whose road leads to lattice node ``other`` (or a half of it)."""
        arms, edges = self.arms, self.edges
        halves = {other, self.stagger[other][2]} if other in self.stagger else {other}
        for a in self.nodes[node].arms:
            e = edges[arms[a].edge]
            if arms[e.arm_b if e.arm_a == a else e.arm_a].node in halves:
                return arms[a]
        raise AssertionError(f"node {node} has no road to node {other}")

    def add_diagonals(self, diagonals: List[Tuple[Tuple[int, int], Tuple[int, int]]]) -> None:
        """5-leg junctions: a road along each diagonal, its arms bisecting the two lattice arms beside it."""
        grid = self.grid
        min_half = math.radians(FIVE_LEG_MIN_GAP_DEG)
        for a_ij, b_ij in diagonals:
            angs = []
            for here, there in ((a_ij, b_ij), (b_ij, a_ij)):
                arm1 = self.arm_towards(grid[here], grid[(there[0], here[1])])
                arm2 = self.arm_towards(grid[here], grid[(here[0], there[1])])
                half = 0.5 * planar.wrap_angle_float(arm2.angle_rad - arm1.angle_rad)
                mid = arm1.angle_rad + half
                if abs(half) < min_half:  # jitter closed the two lattice arms: open them (their roads bend a little)
                    half = math.copysign(min_half, half)
                    arm1.angle_rad, arm2.angle_rad = mid - half, mid + half
                angs.append(mid)
            self.add_edge(grid[a_ij], angs[0], grid[b_ij], angs[1], False)

    def add_corner_curves(self) -> None:
        """Ring roads round the corners: e.g. bottom-left joins (1, 0) [arm pointing west] and (0, 1) [arm
        pointing south]."""
        nx, ny = self.cfg.nx, self.cfg.ny
        for (ci, cj) in sorted(self.corners):
            hi = (1 if ci == 0 else nx - 2, cj)  # horizontal neighbour on the corner's row
            vi = (ci, 1 if cj == 0 else ny - 2)  # vertical neighbour on the corner's column
            ang_h = math.pi if ci == 0 else 0.0
            ang_v = -math.pi / 2 if cj == 0 else math.pi / 2
            if self.skewed:
                ang_h = planar.wrap_angle_float(self.rot + (math.pi if ci == 0 else 0.0))
                ang_v = planar.wrap_angle_float(self.rot + self.shear + (math.pi if cj == 0 else 0.0))
            self.add_edge(self.grid[hi], ang_h, self.grid[vi], ang_v, True)

    def set_tee_stems(self) -> None:
        """The stem of each tee: the arm that is not on the ring (at an offset junction: its side road)."""
        arms, edges = self.arms, self.edges
        for n in self.nodes:
            if n.idx in self.minor_edges:
                n.stem_arm = next(a for a in n.arms if arms[a].edge == self.minor_edges[n.idx])
            elif n.kind == "tee":
                stems = [a for a in n.arms if not edges[arms[a].edge].ring]
                if len(n.arms) != 3 or len(stems) != 1:
                    raise AssertionError(f"border node {n.idx} has {len(n.arms)} arms / {len(stems)} stems")
                n.stem_arm = stems[0]

    def draw_lane_counts(self) -> None:
        """Lane counts per road direction, some with a merge or a split."""
        cfg, rng = self.cfg, self.rng
        for e in self.edges:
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

    def _out_spec(self, a: int) -> _DirSpec:
        """The lanes leaving the node of arm ``a`` along its road."""
        arm = self.arms[a]
        return self.edges[arm.edge].fwd if arm.at_start else self.edges[arm.edge].bwd

    def widen_for_uturns(self) -> None:
        """Every signalised intersection gets an approach wide enough (2 outgoing lanes) for a U-turn."""
        for n in self.nodes:
            if n.kind != "signal4":
                continue
            if all(self._out_spec(a).lane_counts[0] < 2 for a in n.arms):  # first section = the one at the node
                self._out_spec(n.arms[0]).lane_counts[0] = 2

    def add_carpark(self) -> None:
        """The first corner curve (a long ring road) carries the car park on its forward (right-hand) side."""
        e = self.edges[len(self.edges) - 4]
        n = e.fwd.lane_counts[0]
        e.fwd = _DirSpec([n, n, n], [0.2, 0.8], taper_m=8.0, carpark=True)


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
    for na, nb in pairs:
        if degree[na] < 4 or degree[nb] < 4:  # border nodes (tees) and already dropped junctions keep theirs
            continue
        if rng.uniform() < cfg.drop_inner_edge_prob and _connected(degree, pairs + corner_links, pairs[0][0],
                                                                   dropped | {(na, nb)}):
            dropped.add((na, nb))
            degree[na] -= 1
            degree[nb] -= 1
    return dropped


def _connected(nodes, links: List[Tuple[int, int]], start: int, without: Set[Tuple[int, int]]) -> bool:
    """Whether every one of ``nodes`` is reached from ``start`` along the undirected ``links`` not ``without``."""
    adj: Dict[int, List[int]] = {n: [] for n in nodes}
    for a, b in links:
        if (a, b) not in without:
            adj[a].append(b)
            adj[b].append(a)
    seen, todo = {start}, [start]
    while todo:
        for nb in adj[todo.pop()]:
            if nb not in seen:
                seen.add(nb)
                todo.append(nb)
    return len(seen) == len(nodes)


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
    length = planar.polyline_length_m(e.centerline)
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
    length = planar.polyline_length_m(cl)
    amp = min(float(rng.uniform(*cfg.bend_amplitude_m)), 0.15 * length) * (1.0 if rng.uniform() < 0.5 else -1.0)
    u = planar.arc_lengths(cl) / length
    shape = np.sin(math.pi * k * u) * np.sin(math.pi * u) ** 2
    shape[0] = shape[-1] = 0.0
    for _ in range(16):
        bent = geo.offset(cl, amp * shape)
        if geo.min_radius_m(bent) >= min_radius_m:
            out = planar.resample_by_step(bent, cfg.step_m)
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
        p, h = planar.point_at_arc_length(e.centerline, frac * length)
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
        p, h = planar.point_at_arc_length(cl, float(s))
        c = p + bay_center_off * geo.left_normal(h)
        spots.append([c[0], c[1], planar.wrap_angle_float(h + math.pi / 2)])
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
    rel = planar.wrap_angle_float(out_angle - in_heading)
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
    """The connectors, stop lines, crosswalks and intersection of one node (fids drawn in this order)."""
    j = _Junction(b, node, arms, edges)
    # 1. movements from every arm into every other (U-turns on some signalised approaches)
    uturn_arms = _uturn_arms(cfg, rng, j, w, median)
    for ai in node.arms:
        j.add_movements(ai, ai in uturn_arms)
    # 2. outgoing lanes that no movement enters
    j.connect_unreached_outgoing()
    # 3. stop lines: traffic-light (signalised) on every approach lane, stop signs on the tee's stem
    j.add_stop_lines(w)
    # 4. crosswalks across every arm of a signalised intersection, just inside the mouth
    mouths = j.add_crosswalks(cfg, w, median)
    # 5. the intersection: its polygon (round the mouths, connectors and crosswalks) and phases
    j.add_intersection(mouths)


def _uturn_arms(cfg: TownConfig, rng: np.random.Generator, j: "_Junction", w: float, median: float) -> Set[int]:
    """The arms of a signalised junction whose approach gets a U-turn connector (none at a tee)."""
    # U-turns only into >= 2 lanes (a U-turn into one lane would be tighter than any car turns); at least one
    # per signalised intersection where possible.
    # Also wide enough that the U-turn radius is >= 3.6 m (always so in the grid family: median + 2 lanes >= 7.6 m).
    eligible = [ai for ai in j.node.arms if len(j.approach(ai)[1]) >= 2
                and median + len(j.approach(ai)[1]) * w >= 7.2] if j.signal else []
    uturn_arms = {ai for ai in eligible if rng.uniform() < cfg.uturn_prob}
    if eligible and not uturn_arms:
        uturn_arms = {eligible[0]}
    return uturn_arms


def _lane_pairs(turn: str, incoming: List[int], outgoing: List[int]) -> List[Tuple[int, int]]:
    """(incoming lane, outgoing lane) pairs a movement of type ``turn`` connects (lanes leftmost first)."""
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
    return pairs


class _Junction:
    """The connectors of one junction being built: all of them, by (arm in, turn), and the movement (turn type)
    of each (arm in, arm out)."""

    def __init__(self, b: _Builder, node: _Node, arms: List[_Arm], edges: List[_Edge]) -> None:
        self.b = b
        self.m = b.m
        self.node = node
        self.arms = arms
        self.edges = edges
        self.ifid = b.fid()
        self.signal = node.kind == "signal4"
        self.movements: Dict[Tuple[int, int], str] = {}
        self.conns_by_arm_turn: Dict[Tuple[int, str], List[int]] = {}
        self.conn_fids: List[int] = []

    def approach(self, ai: int) -> Tuple[List[int], List[int]]:
        """(incoming, outgoing) lane fids of arm ``ai`` at the node, leftmost first."""
        return _approach(self.edges[self.arms[ai].edge], self.arms[ai])

    def speed_mps(self, ai: int, aj: int) -> float:
        """Speed limit of a movement from arm ``ai`` into arm ``aj``: the lower of the two roads'."""
        return min(self.edges[self.arms[ai].edge].speed_mps, self.edges[self.arms[aj].edge].speed_mps)

    def add(self, src: int, dst: int, turn: str, speed_mps: float, ai: int) -> None:
        """A connector ``src`` -> ``dst`` of the movement leaving arm ``ai``."""
        cf = self.b.connector(src, dst, turn, speed_mps, self.ifid)
        self.conn_fids.append(cf)
        self.conns_by_arm_turn.setdefault((ai, turn), []).append(cf)

    def add_movements(self, ai: int, allow_uturn: bool) -> None:
        """The movements from arm ``ai`` into every other arm (and back into it when ``allow_uturn``)."""
        arm = self.arms[ai]
        incoming, _ = self.approach(ai)
        in_heading = arm.angle_rad + math.pi
        lane_out_count: Dict[int, int] = {f: 0 for f in incoming}
        for aj in self.node.arms:
            if aj == ai and not allow_uturn:
                continue
            _, outgoing = self.approach(aj)
            turn = _turn_type(in_heading, self.arms[aj].angle_rad, aj == ai)
            self.movements[(ai, aj)] = turn
            speed = self.speed_mps(ai, aj)
            for src, dst in _lane_pairs(turn, incoming, outgoing):
                self.add(src, dst, turn, speed, ai)
                lane_out_count[src] += 1
        # Lanes that got no movement (e.g. a middle lane at a tee) continue straight or turn like their neighbour.
        for i, src in enumerate(incoming):
            if lane_out_count[src]:
                continue
            candidates = sorted((aj for aj in self.node.arms if aj != ai and (ai, aj) in self.movements),
                                key=lambda aj: self.movements[(ai, aj)] != mm.TURN_STRAIGHT)
            if candidates:
                aj = candidates[0]
                _, outgoing = self.approach(aj)
                self.add(src, outgoing[min(i, len(outgoing) - 1)], self.movements[(ai, aj)], self.speed_mps(ai, aj),
                         ai)

    def _sources_into(self, aj: int) -> List[int]:
        """Arms with a movement into arm ``aj``, the straight one first."""
        return sorted((ai for ai in self.node.arms if ai != aj and (ai, aj) in self.movements),
                      key=lambda ai: self.movements[(ai, aj)] != mm.TURN_STRAIGHT)

    def connect_unreached_outgoing(self) -> None:
        """Outgoing lanes that no movement enters (e.g. the middle of three lanes leaving a tee along its stem,
        reached only by turns) get a connector of the movement into their arm, straight first, from the lane that
        turn leaves (the grid family never has such lanes)."""
        reached = {self.m.lane_connectors[c].entry_lane_fid for c in self.conn_fids}
        for aj in self.node.arms:
            _, outgoing = self.approach(aj)
            for i, dst in enumerate(outgoing):
                sources = self._sources_into(aj)
                if dst in reached or not sources:
                    continue
                ai = sources[0]
                incoming, _ = self.approach(ai)
                turn = self.movements[(ai, aj)]
                src = {mm.TURN_LEFT: incoming[0], mm.TURN_RIGHT: incoming[-1]}.get(
                    turn, incoming[min(i, len(incoming) - 1)])
                self.add(src, dst, turn, self.speed_mps(ai, aj), ai)
                reached.add(dst)

    def add_stop_lines(self, w: float) -> None:
        """Traffic-light stop lines on every approach lane of a signalised junction, stop signs on a tee's stem
        (``w`` [m] wide)."""
        m, signal = self.m, self.signal
        for ai in self.node.arms:
            incoming, _ = self.approach(ai)
            if not signal and ai != self.node.stem_arm:
                continue
            for lf in incoming:
                lane = m.lanes[lf]
                p, h = planar.point_at_arc_length(lane.baseline, lane.length_m - 1.0)
                poly = geo.rectangle(p + 0.1 * geo.unit(h), h, 2.4, w)
                sf = self.b.fid()
                controlled = list(lane.successor_fids)
                stype = mm.STOP_TRAFFIC_LIGHT if signal else mm.STOP_SIGN
                m.stop_polygons[sf] = mm.StopPolygon(sf, stype, poly, controlled)
                for cf in controlled:
                    if signal:
                        m.lane_connectors[cf].traffic_light_stop_line_fids.append(sf)
                    else:
                        m.lane_connectors[cf].stop_sign_fids.append(sf)

    def add_crosswalks(self, cfg: TownConfig, w: float, median: float) -> List[np.ndarray]:
        """Crosswalks across every arm of a signalised junction, just inside the mouth.

        :return: the corners (2,) [m] of every arm's mouth (road edge to road edge, shoulders included).
        """
        m, node = self.m, self.node
        mouths = []
        for ai in node.arms:
            arm = self.arms[ai]
            e = self.edges[arm.edge]
            hw = _half_width_m(e, w, median) + cfg.shoulder_m
            u = geo.unit(arm.angle_rad)
            nrm = geo.left_normal(arm.angle_rad)
            mouth_c = node.center + arm.setback_m * u
            mouths += [mouth_c + hw * nrm, mouth_c - hw * nrm]
            if self.signal:
                c = node.center + (arm.setback_m - 1.0 - cfg.crosswalk_width_m / 2.0) * u
                poly = geo.rectangle(c, arm.angle_rad, cfg.crosswalk_width_m, 2.0 * hw)
                cw = self.b.fid()
                crossed = [f for f in self.conn_fids if m.lane_connectors[f].polygon.intersects(poly)]
                m.crosswalks[cw] = mm.Crosswalk(cw, poly, tuple(c + hw * nrm), tuple(c - hw * nrm), crossed)
        return mouths

    def add_intersection(self, mouths: List[np.ndarray]) -> None:
        """The intersection: the convex hull of the mouths and connectors (and of its crosswalks where the hull
        cuts them), its phases when signalised and its approaches."""
        m, b, ifid, node, signal = self.m, self.b, self.ifid, self.node, self.signal
        pieces = [MultiPoint([tuple(p) for p in mouths]).convex_hull]
        pieces += [m.lane_connectors[f].polygon.buffer(1.5, join_style=2) for f in self.conn_fids]
        poly = geo.as_polygon(unary_union(pieces).convex_hull.buffer(0.3, join_style=2), f"intersection {ifid}")
        crosswalks = [m.crosswalks[f].polygon for f in range(ifid + 1, b._next) if f in m.crosswalks]
        if any(not poly.contains(cw) for cw in crosswalks):  # sharply skewed arms: the hull of the mouths cuts them
            pieces += crosswalks
            poly = geo.as_polygon(unary_union(pieces).convex_hull.buffer(0.3, join_style=2), f"intersection {ifid}")
        phases: List[List[int]] = []
        if signal:
            phases = _phases(node, self.arms, self.conns_by_arm_turn)
        m.intersections[ifid] = mm.Intersection(
            ifid, poly, signal, self.conn_fids, phases,
            sorted({m.lanes[f].roadblock_fid for ai in node.arms for f in self.approach(ai)[0]}),
            (float(node.center[0]), float(node.center[1])), "signalised" if signal else "tee")


def _phases(node: _Node, arms: List[_Arm], conns: Dict[Tuple[int, str], List[int]]) -> List[List[int]]:
    """Four protected phases: axis A straight+right, axis A left+U, axis B straight+right, axis B left+U.
    Axis A is the first arm and the arm most opposite it. A 5-leg junction has axis A's two phases, then one phase
    per other arm with all of its movements (split phasing)."""
    order = list(node.arms)
    first = order[0]
    opp = max(order[1:], key=lambda a: abs(planar.wrap_angle_float(arms[a].angle_rad - arms[first].angle_rad)))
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
            p, h = planar.point_at_arc_length(lane.baseline, float(s))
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
