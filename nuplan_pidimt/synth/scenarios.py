"""One synthetic log: populate a map with traffic, simulate it at 20 Hz, tag it, lay out scenes.

:func:`simulate_log` returns a :class:`~nuplan_pidimt.synth.logdb.LogData` ready for
:func:`~nuplan_pidimt.synth.logdb.write_log_db`, plus the tags found (see :mod:`nuplan_pidimt.synth.tags`).

Log layout (so that every tagged scenario is loadable by the devkit): the log has ``num_scenes`` scenes of
equal length; the devkit only starts scenarios in scenes ranked >= 3 and < count - 1, and a tagged scenario
spans [tag - 3 s, tag + 12 s] - tags are kept only where >= 2 s of history precede and >= 8 s of future follow
the scenario, and where the scenario window is collision-free for the ego.

Dense traffic (platoons at 1-2 s headway, braking leads, cut-ins, stop-and-go; :mod:`nuplan_pidimt.synth.traffic.dense`)
and road works closing a lane on the ego's way (:mod:`nuplan_pidimt.synth.traffic.roadworks`) are opt-in:
``LogConfig(dense=DenseTraffic(), road_works=RoadWorks())``. Without them a log is what it always was, byte for byte.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
from shapely.geometry import LineString, Point, Polygon
from shapely.prepared import prep
from shapely.ops import unary_union

from nuplan_pidimt.synth import tags as tagging
from nuplan_pidimt.synth.logdb import FRAME_DT_S, EgoLog, LogData, SceneSpec, TagSpec, TrackLog
from nuplan_pidimt.synth.map_model import TURN_LEFT, TURN_RIGHT, TURN_STRAIGHT, SpawnPoint, SynthMap
from nuplan_pidimt.synth.traffic.dense import DenseInfo, DenseTraffic, add_dense_traffic, cut_in_entry, dense_spawns
from nuplan_pidimt.synth.traffic.lights import light_schedule
from nuplan_pidimt.synth.traffic.planning import plan_length_m, plan_route
from nuplan_pidimt.synth.traffic.roadworks import Closure, RoadWorks, choose_closure, works_objects
from nuplan_pidimt.synth.traffic.world import DT_S as SIM_DT_S
from nuplan_pidimt.synth.traffic.world import FRAMES_PER_STEP, map_cache
from nuplan_pidimt.synth.traffic.world import (EGO_HEIGHT_M, EGO_LENGTH_M, EGO_REAR_AXLE_TO_CENTER_M, EGO_WIDTH_M,
                                               DriverParams, Pedestrian, SimVehicle, World)

ROUTE_LOOKAHEAD_ROADBLOCKS = 2  # roadblocks of the ego's plan kept in the route beyond where the log ends
SCENARIO_OFFSET_S = -3.0  # [s] scenario start relative to its tag (nuplan_scenario_mapping)
SCENARIO_DURATION_S = 15.0  # [s]
HISTORY_MARGIN_S = 2.0  # [s] needed before a scenario's start
FUTURE_MARGIN_S = 8.0  # [s] needed after a scenario's end


@dataclass(frozen=True)
class LogConfig:
    """Size and density of one simulated log."""

    duration_s: float = 60.0  # [s] recorded length
    warmup_s: float = 5.0  # [s] simulated before recording starts (lets traffic settle)
    num_scenes: int = 20
    traffic_radius_m: float = 130.0  # [m] traffic is only simulated near the ego's route / the ego
    sensor_range_m: float = 120.0  # [m] objects are logged only while this close to the ego
    vehicle_density_per_km: float = 14.0  # vehicles per km of lane at the start
    inflow_rate_hz: float = 0.03  # per entry lane and second
    long_vehicle_prob: float = 0.12
    bicycle_prob: float = 0.06
    pedestrians_per_crosswalk: Tuple[int, int] = (0, 2)
    parked_fraction: float = 0.6
    static_objects: Tuple[int, int] = (2, 6)
    lead_vehicles_on_route: Tuple[int, int] = (0, 3)
    tag_spacing_s: float = 4.0  # [s] minimal spacing of two tags of one type
    dense: Optional[DenseTraffic] = None  # dense traffic (platoons, braking leads, cut-ins); None: as always
    road_works: Optional[RoadWorks] = None  # a lane closed by road works on the ego's way; None: as always

    def __post_init__(self) -> None:
        if self.num_scenes < 5:
            raise ValueError(f"LogConfig.num_scenes must be >= 5 (devkit starts scenarios in scenes ranked "
                             f">= 3 and < count - 1), got {self.num_scenes}")
        need = HISTORY_MARGIN_S + SCENARIO_DURATION_S + FUTURE_MARGIN_S
        if self.duration_s < need + 2.0:
            raise ValueError(f"LogConfig.duration_s must be >= {need + 2.0} s to hold one scenario with its "
                             f"margins, got {self.duration_s}")
        if self.warmup_s < 0:
            raise ValueError(f"LogConfig.warmup_s must be >= 0, got {self.warmup_s}")
        if self.dense is not None and not isinstance(self.dense, DenseTraffic):
            raise ValueError(f"LogConfig.dense must be a DenseTraffic or None, got {type(self.dense).__name__}")
        if self.road_works is not None and not isinstance(self.road_works, RoadWorks):
            raise ValueError(f"LogConfig.road_works must be a RoadWorks or None, got {type(self.road_works).__name__}")


@dataclass
class SimRecord:
    """What the tagger needs beyond the log arrays (all per recorded frame)."""

    ego_fid: np.ndarray  # (N,) lane / connector fid of the ego
    ego_reason: np.ndarray  # (N,) binding constraint code
    ego_lane_change_frames: List[int]
    ego_connector_entries: List[Tuple[int, int]]  # (frame, connector fid) when the ego's front entered it
    vehicle_present: np.ndarray  # (V, N) bool
    vehicle_xy: np.ndarray  # (V, N, 2)
    vehicle_yaw: np.ndarray  # (V, N)
    vehicle_speed: np.ndarray  # (V, N)
    vehicle_fids: List[List[Tuple[int, float]]]  # per frame: unused placeholder
    vehicle_lead: np.ndarray  # (N,) index into tracks of the ego's leader (-1 none)
    vehicle_lead_gap: np.ndarray  # (N,) [m]
    ped_on_crosswalk: np.ndarray  # (P, N) bool
    ped_crosswalk: List[int]
    ego_crosswalk_ahead: np.ndarray  # (N,) crosswalk fid within 10 m ahead of the ego's front (-1 none)
    collisions: np.ndarray  # (N,) bool: ego footprint overlaps another object
    track_of_vehicle: List[int]  # vehicle index -> index into LogData.tracks
    track_of_ped: List[int]
    dense: Optional[DenseInfo] = None  # what dense traffic placed (vehicle indices), when the log has it
    # (frame the change began, vehicle index, gap left in front of the ego [m], ego speed [m/s]) of every cut-in
    cut_ins: List[Tuple[int, int, float, float]] = field(default_factory=list)
    road_works: Optional[Closure] = None  # the lane closed by road works, when the log has them


def _uniform(rng: np.random.Generator, lo: float, hi: float) -> float:
    """A uniform draw in [lo, hi]; ``lo`` when the range is empty (the draw is still consumed)."""
    u = float(rng.random())
    return lo + u * (hi - lo) if hi > lo else lo


def _car_dims(rng: np.random.Generator, long_prob: float) -> Tuple[float, float, float, bool]:
    if rng.random() < long_prob:
        return float(rng.uniform(9.0, 12.5)), float(rng.uniform(2.4, 2.6)), float(rng.uniform(3.0, 3.8)), True
    return float(rng.uniform(4.2, 5.1)), float(rng.uniform(1.75, 2.0)), float(rng.uniform(1.4, 1.8)), False


def _npc_params(rng: np.random.Generator, long_vehicle: bool, bicycle: bool) -> DriverParams:
    if bicycle:
        return DriverParams(a_max_mps2=0.8, b_comf_mps2=1.5, speed_factor=float(rng.uniform(0.3, 0.4)),
                            a_lat_max_mps2=1.5, headway_s=1.2, min_gap_m=2.0)
    return DriverParams(a_max_mps2=float(rng.uniform(1.0, 1.6)) * (0.7 if long_vehicle else 1.0),
                        b_comf_mps2=float(rng.uniform(1.8, 2.4)), speed_factor=float(rng.uniform(0.8, 1.0)),
                        headway_s=float(rng.uniform(1.2, 1.8)), min_gap_m=float(rng.uniform(2.0, 3.0)),
                        a_lat_max_mps2=float(rng.uniform(1.6, 2.4)))


def _footprint(x: float, y: float, yaw: float, length: float, width: float) -> Polygon:
    c, s = math.cos(yaw), math.sin(yaw)
    hl, hw = 0.5 * length, 0.5 * width
    pts = [(x + c * dx - s * dy, y + s * dx + c * dy) for dx, dy in ((hl, hw), (-hl, hw), (-hl, -hw), (hl, -hw))]
    return Polygon(pts)


def _lane_union(m: SynthMap):
    cache = map_cache(m)
    if "lane_union" not in cache:
        polys = [l.polygon for l in m.lanes.values()] + [c.polygon for c in m.lane_connectors.values()]
        cache["lane_union"] = unary_union(polys)
    return cache["lane_union"]


def simulate_log(m: SynthMap, log_name: str, seed: int, config: LogConfig = LogConfig(),
                 start_timestamp_us: int = 1_620_000_000_000_000, focus: Optional[str] = None
                 ) -> Tuple[LogData, SimRecord, List[TagSpec]]:
    """Simulate one log on map ``m``; deterministic in (map, log_name, seed, config, focus).

    :param focus: a scenario type to make likely (route choice, leads, density, pedestrians); the tags are
        still computed from what the simulation produced, so the focus may or may not occur.
    """
    rng = np.random.default_rng(seed)
    n_warm = 2 * int(round(config.warmup_s / SIM_DT_S))
    n_rec = 2 * int(round(config.duration_s / SIM_DT_S))
    n_total = n_warm + n_rec
    lights = light_schedule(m, n_total, FRAME_DT_S, rng)
    world = World(m, rng, lights, n_warm)
    world.strict_leaders = config.dense is not None or config.road_works is not None
    light_conns = set(lights)
    world.replanner = lambda fid: plan_route(m, fid, 0.0, 500.0, rng, light_conns, p_voluntary_change=0.0,
                                             p_needed_change=0.0, blocked=world.blocked or None)[0]

    # 1. the ego: a long route from a random spawn point, biased to include turns and lane changes
    ego_params = DriverParams(speed_factor=float(rng.uniform(0.85, 0.95)), a_max_mps2=float(rng.uniform(1.1, 1.5)),
                              b_comf_mps2=2.0, a_lat_max_mps2=float(rng.uniform(1.9, 2.4)),
                              headway_s=float(rng.uniform(1.4, 1.8)), min_gap_m=3.0, jerk_max_mps3=2.0,
                              jerk_emergency_mps3=3.5)  # the devkit's comfort bound: |lon jerk| <= 4.13
    need_m = 16.0 * (config.duration_s + config.warmup_s) + 60.0
    dense = config.dense
    want_cut_in = False
    cut_lane = None
    if dense is not None:
        # fast roads need longer plans (the ego must not reach the end of its plan inside the log)
        top_mps = max(lane.speed_limit_mps for lane in m.lanes.values())
        need_m = max(16.0, 0.95 * top_mps) * (config.duration_s + config.warmup_s) + 60.0
        want_cut_in = bool(rng.random() < dense.cut_in_prob)
    turn_weights = {TURN_STRAIGHT: 1.0, TURN_LEFT: 1.0, TURN_RIGHT: 1.0}
    if focus == "starting_left_turn":
        turn_weights = {TURN_STRAIGHT: 0.3, TURN_LEFT: 3.0, TURN_RIGHT: 0.3}
    elif focus == "starting_right_turn":
        turn_weights = {TURN_STRAIGHT: 0.3, TURN_LEFT: 0.3, TURN_RIGHT: 3.0}
    elif focus == "starting_straight_traffic_light_intersection_traversal":
        turn_weights = {TURN_STRAIGHT: 4.0, TURN_LEFT: 0.3, TURN_RIGHT: 0.3}
    p_change = 1.0 if focus == "changing_lane" else 0.35
    p_needed = 0.7
    spawns = list(m.spawn_points)
    forced: Dict[int, int] = {}
    target_conn = None
    if focus == "traversing_pickup_dropoff" and m.carpark_areas:
        # drive through a car park's aisle
        cp = m.carpark_areas[sorted(m.carpark_areas)[int(rng.integers(len(m.carpark_areas)))]]
        entries = [c for c in cp.access_connector_fids if m.lane_connectors[c].exit_lane_fid not in cp.aisle_lane_fids]
        target_conn = entries[0] if entries else None
    elif focus in ("starting_straight_traffic_light_intersection_traversal", "waiting_for_pedestrian_to_cross"):
        # cross a signalised intersection (straight; or turning, across a crosswalk of the exit arm)
        want = TURN_STRAIGHT if focus.startswith("starting_straight") else TURN_RIGHT
        options = sorted(c for c in lights if m.lane_connectors[c].turn_type == want)
        if options:
            target_conn = options[int(rng.integers(len(options)))]
    if target_conn is not None:
        # far enough back that the event falls after the warm-up and the first (invalid) scenes
        sp0, forced = _start_before(m, m.lane_connectors[target_conn], _uniform(rng, 110.0, 170.0))
        spawns = [sp0]
        p_change = 0.0
    elif dense is not None:
        spawns, fast = dense_spawns(m, spawns, rng, dense)
        if (fast or want_cut_in) and focus not in ("starting_left_turn", "starting_right_turn"):
            turn_weights = dict(zip((TURN_STRAIGHT, TURN_LEFT, TURN_RIGHT), dense.fast_turn_weights))
        entry = cut_in_entry(m, rng, dense, fast) if want_cut_in else None
        if entry is not None:
            cut_lane = m.lane_connectors[entry].entry_lane_fid
            # start so that the ego enters a long lane with a lane beside it early in the recording
            conn = m.lane_connectors[entry]
            v_est = 0.85 * m.lanes[conn.entry_lane_fid].speed_limit_mps
            back = v_est * (config.warmup_s + _uniform(rng, *dense.cut_in_arrival_s))
            sp0, forced = _start_before(m, conn, back)
            spawns = [sp0]
        if want_cut_in:
            p_change = p_needed = 0.0  # the ego keeps its lane, so that the cut-in finds it there
    closure = None
    if config.road_works is not None and target_conn is None:
        closure = choose_closure(m, rng, config.road_works)
        if closure is not None:
            # start so that the ego enters the lane with the road works early in the recording
            conn = m.lane_connectors[closure.entry_fid]
            back = 0.85 * m.lanes[closure.lane_fid].speed_limit_mps * (
                config.warmup_s + _uniform(rng, *config.road_works.arrival_s))
            sp0, forced = _start_before(m, conn, back)
            spawns = [sp0]
            world.blocked[closure.lane_fid] = (closure.start_m, closure.end_m)
    best = None
    for _ in range(12):
        sp = spawns[int(rng.integers(len(spawns)))]
        legs, cstart = plan_route(m, sp.lane_fid, sp.s_m, need_m, rng, light_conns, turn_weights=turn_weights,
                                  p_voluntary_change=p_change, p_needed_change=p_needed, forced_next=forced,
                                  avoid_revisits=dense is not None, blocked=world.blocked or None)
        length = plan_length_m(m, legs, sp.s_m)
        if best is None or length > best[0]:
            best = (length, sp, legs, cstart)
        if length >= need_m:
            break
    _, sp, legs, cstart = best
    ego = SimVehicle(world, 0, "vehicle", EGO_LENGTH_M, EGO_WIDTH_M, EGO_HEIGHT_M, legs, sp.s_m,
                     v_mps=float(rng.uniform(3.0, 8.0)), params=ego_params, is_ego=True,
                     ref_to_center_m=EGO_REAR_AXLE_TO_CENTER_M, change_start_lane_s=cstart)
    world.vehicles.append(ego)

    # 2. traffic: vehicles spread over all lanes, a few placed ahead of the ego on its route
    route_line = LineString(np.concatenate([m.lane_or_connector(f).baseline for leg in legs for f in leg.fids]))
    near_route = route_line.buffer(config.traffic_radius_m)
    lane_fids = [f for f in sorted(m.lanes) if near_route.intersects(LineString(m.lanes[f].baseline))]
    lane_len = np.array([m.lanes[f].length_m for f in lane_fids])
    density = config.vehicle_density_per_km * (2.2 if focus in ("near_multiple_vehicles", "stationary_in_traffic")
                                               else 1.0)
    fill_fids, fill_len = lane_fids, lane_len
    if dense is not None:
        density *= dense.density_factor
        # only where traffic is simulated from the start (farther vehicles are switched off at once)
        here = Point(*ego.pose()[:2]).buffer(config.traffic_radius_m + 50.0)
        fill_fids = [f for f in lane_fids if here.intersects(LineString(m.lanes[f].baseline))]
        fill_len = np.array([m.lanes[f].length_m for f in fill_fids])
    n_init = int(rng.poisson(density * fill_len.sum() / 1000.0))
    placed: List[Tuple[float, float]] = [(ego.pose()[0], ego.pose()[1])]

    def try_add_vehicle(lane_fid: int, s_m: float, bicycle: bool = False, live: bool = False,
                        long_vehicle: Optional[bool] = None, min_sep_m: float = 18.0,
                        dims: Optional[Tuple[float, float, float, bool]] = None, v_mps: Optional[float] = None,
                        tune=None, forced: Optional[Dict[int, int]] = None, legs=None,
                        change_start: Optional[Dict[int, float]] = None) -> Optional[SimVehicle]:
        """Add a vehicle at ``s_m`` on ``lane_fid`` (None where it does not fit). The keywords after
        ``min_sep_m`` (dense traffic) fix its size, speed, driver (``tune(params) -> params``), route choices or
        whole plan; left out, everything is drawn as always."""
        lane = m.lanes[lane_fid]
        if s_m < 1.0 or s_m > lane.length_m - 3.0:
            return None
        works = world.blocked.get(lane_fid) if world.blocked else None
        if works is not None and works[0] - 10.0 <= s_m <= works[1] + 3.0:
            return None  # not in the road works
        base = lane.baseline
        seg = np.linalg.norm(np.diff(base, axis=0), axis=1)
        cs = np.concatenate([[0.0], np.cumsum(seg)])
        x = float(np.interp(s_m, cs, base[:, 0]))
        y = float(np.interp(s_m, cs, base[:, 1]))
        if not live:
            for px, py in placed:
                if (px - x) ** 2 + (py - y) ** 2 < min_sep_m ** 2:
                    return None
        if bicycle:
            length, width, height, long_v = 1.8, 0.65, 1.7, False
        elif dims is not None:
            length, width, height, long_v = dims
        else:
            prob = config.long_vehicle_prob if long_vehicle is None else float(long_vehicle)
            length, width, height, long_v = _car_dims(rng, prob)
        params = _npc_params(rng, long_v, bicycle)
        if tune is not None:
            params = tune(params)
        if legs is None:
            vlegs, vcs = plan_route(m, lane_fid, s_m, 450.0, rng, light_conns,
                                    p_voluntary_change=0.0 if bicycle else 0.08, p_needed_change=0.5,
                                    forced_next=forced, blocked=world.blocked or None)
        else:
            vlegs, vcs = legs, dict(change_start or {})
        v0 = float(rng.uniform(0.4, 0.8)) * lane.speed_limit_mps * params.speed_factor if v_mps is None else v_mps
        veh = SimVehicle(world, len(world.vehicles), "bicycle" if bicycle else "vehicle", length, width, height,
                         vlegs, s_m, v_mps=v0, params=params, change_start_lane_s=vcs)
        world.vehicles.append(veh)
        placed.append((x, y))
        return veh

    dense_info = None
    if dense is not None:
        # platoons around the ego, a cut-in, braking leads and stop-and-go (instead of the few leads below)
        dense_info = add_dense_traffic(m, world, ego, legs, sp, rng, dense, try_add_vehicle,
                                       lambda: _car_dims(rng, config.long_vehicle_prob), light_conns,
                                       config.warmup_s, config.duration_s, want_cut_in, cut_lane)
    n_dense = len(world.vehicles) - 1

    # leads on the ego's route
    n_leads = int(rng.integers(config.lead_vehicles_on_route[0], config.lead_vehicles_on_route[1] + 1))
    if focus in ("following_lane_with_lead", "stopping_with_lead", "behind_long_vehicle"):
        n_leads = max(n_leads, 2)
    if dense is not None:
        n_leads = 0  # the platoon ahead leads
    route_lanes = [f for leg in legs for f in leg.fids if f in m.lanes]
    for k in range(n_leads):
        if len(route_lanes) < 2:
            break
        f = route_lanes[min(len(route_lanes) - 1, k)]
        if f == sp.lane_fid:
            s0 = sp.s_m + (14.0 if k == 0 and focus == "behind_long_vehicle" else 25.0) + 30.0 * k
        else:
            s0 = _uniform(rng, 5.0, m.lanes[f].length_m - 5.0)
        try_add_vehicle(f, s0, long_vehicle=True if (k == 0 and focus == "behind_long_vehicle") else None,
                        min_sep_m=12.0)
    attempts = 0
    while len(world.vehicles) < n_init + 1 + n_leads + n_dense and attempts < 6 * (n_init + 1):
        attempts += 1
        f = fill_fids[int(rng.choice(len(fill_fids), p=fill_len / fill_len.sum()))]
        bike = rng.random() < config.bicycle_prob and m.adjacent_lanes(f)[1] is None
        if dense_info is not None and f in dense_info.lanes:
            continue  # the platoons keep their gaps
        try_add_vehicle(f, _uniform(rng, 2.0, m.lanes[f].length_m - 4.0), bicycle=bike)
    entry_lanes = [f for f in lane_fids if not m.lanes[f].predecessor_fids]
    if not entry_lanes:
        # closed road network: feed traffic in at lanes on the edge of the simulated area
        inner = prep(near_route.buffer(-20.0))
        entry_lanes = [f for f in lane_fids if not inner.contains(LineString(m.lanes[f].baseline[:2]))]

    # 3. pedestrians on crosswalks
    for cw_fid in sorted(m.crosswalks):
        cw = m.crosswalks[cw_fid]
        a = np.array(cw.start_xy, dtype=np.float64)
        b = np.array(cw.end_xy, dtype=np.float64)
        if np.linalg.norm(b - a) < 2.0:
            continue
        k = int(rng.integers(config.pedestrians_per_crosswalk[0], config.pedestrians_per_crosswalk[1] + 1))
        if focus == "waiting_for_pedestrian_to_cross" and route_line.distance(cw.polygon) < 1.0:
            k = max(k, 3)
        for _ in range(k):
            if rng.random() < 0.5:
                a, b = b, a
            world.pedestrians.append(Pedestrian(len(world.pedestrians), cw_fid, a.copy(), b.copy(),
                                                float(rng.uniform(1.1, 1.6)), float(rng.uniform(0.0, 12.0)), rng,
                                                float(rng.uniform(-1.2, 1.2))))

    # 4. static things: parked cars in bays, cones / barriers on shoulders
    statics: List[TrackLog] = []
    spots = m.parking_spots
    # bays beside the aisle's entry and exit stay free: cars turning in or out sweep across them
    access = [LineString(m.lane_connectors[c].baseline) for cp in m.carpark_areas.values()
              for c in cp.access_connector_fids if c in m.lane_connectors]
    for i in range(spots.shape[0]):
        if rng.random() < config.parked_fraction:
            if any(a.distance(Point(spots[i, 0], spots[i, 1])) < 12.0 for a in access):
                continue
            length, width, height, _ = _car_dims(rng, 0.0)
            statics.append(_static_track("vehicle", length, width, height, spots[i, 0], spots[i, 1], spots[i, 2],
                                         n_rec))
    lane_union = prep(_lane_union(m))
    drivable = prep(m.drivable_area)
    n_static = int(rng.integers(config.static_objects[0], config.static_objects[1] + 1))
    tries = 0
    while n_static > 0 and tries < 200:
        tries += 1
        f = lane_fids[int(rng.integers(len(lane_fids)))]
        lane = m.lanes[f]
        if m.adjacent_lanes(f)[1] is not None or lane.right_boundary.shape[0] < 2:
            continue
        rb = lane.right_boundary
        i = int(rng.integers(rb.shape[0] - 1))
        d = rb[i + 1] - rb[i]
        nrm = np.array([d[1], -d[0]]) / max(np.linalg.norm(d), 1e-6)  # points right, away from the lane
        cat = "traffic_cone" if rng.random() < 0.6 else "barrier"
        size = (0.4, 0.4, 0.7) if cat == "traffic_cone" else (2.0, 0.6, 1.0)
        xy = rb[i] + nrm * float(rng.uniform(0.9, 1.6))
        yaw = math.atan2(d[1], d[0])
        fp = _footprint(xy[0], xy[1], yaw, size[0], size[1])
        if lane_union.intersects(fp.buffer(0.3)) or not drivable.contains(fp):
            continue
        statics.append(_static_track(cat, size[0], size[1], size[2], xy[0], xy[1], yaw, n_rec))
        n_static -= 1

    if closure is not None:  # the road works' cones and barrier
        for cat, (length, width, height), x, y, yaw in works_objects(m, closure, config.road_works):
            statics.append(_static_track(cat, length, width, height, x, y, yaw, n_rec))

    # 5. simulate (0.1 s steps, two 20 Hz frames per step)
    rec = _Recorder(world, n_rec)
    inflow_hz = config.inflow_rate_hz * (dense.inflow_factor if dense is not None else 1.0)
    entry_next = {f: float(rng.exponential(1.0 / inflow_hz)) for f in entry_lanes}
    for k in range(n_total // FRAMES_PER_STEP):
        t = k * SIM_DT_S
        decisions = world.step(t)
        if k % 10 == 0:
            ex, ey = world.vehicles[0].pose()[:2]
            for veh in world.vehicles[1:]:
                if veh.active:
                    vx, vy = veh.pose()[:2]
                    if (vx - ex) ** 2 + (vy - ey) ** 2 > (config.traffic_radius_m + 50.0) ** 2:
                        veh.active = False
                        veh.reserved.clear()
        f_end = (k + 1) * FRAMES_PER_STEP - 1 - n_warm
        if f_end - 1 >= 0:
            rec.capture(f_end - 1, decisions, mid=True)
            rec.capture(f_end, decisions, mid=False)
        for f in entry_lanes:
            if t >= entry_next[f]:
                entry_next[f] = t + float(rng.exponential(1.0 / inflow_hz))
                if not any(veh.active and fid == f and ls < 35.0 for veh in world.vehicles
                           for fid, ls in veh.occupancy()):
                    try_add_vehicle(f, 2.0, live=True)
    log, record = rec.finish(m, log_name, statics, legs, start_timestamp_us, config)
    record.road_works = closure
    if dense_info is not None:
        record.dense = dense_info
        for t_s, idx, gap_m, v_mps in world.cut_ins:
            record.cut_ins.append((int(round(t_s / FRAME_DT_S)) - world.warmup_frames, idx, gap_m, v_mps))
    tags = tagging.find_tags(log, record, m, config)
    log.tags = tags
    return log, record, tags


def _start_before(m: SynthMap, conn, back_m: float) -> Tuple[SpawnPoint, Dict[int, int]]:
    """A start ``back_m`` metres of lane before connector ``conn`` and the forced choices that lead into it."""
    forced = {conn.exit_lane_fid: conn.fid}
    fid = conn.exit_lane_fid
    s0 = m.lanes[fid].length_m - back_m
    while s0 < 0.0 and m.lanes[fid].predecessor_fids:
        prev = m.lane_connectors[sorted(m.lanes[fid].predecessor_fids)[0]]
        forced[prev.exit_lane_fid] = prev.fid
        fid = prev.exit_lane_fid
        s0 += prev.length_m + m.lanes[fid].length_m
    s0 = min(max(0.0, s0), m.lanes[fid].length_m - 1.0)
    x, y = m.lanes[fid].baseline[0]
    return SpawnPoint(fid, s0, float(x), float(y), 0.0), forced


def _static_track(cat: str, length: float, width: float, height: float, x: float, y: float, yaw: float,
                  n: int) -> TrackLog:
    frames = np.arange(n)
    return TrackLog(cat, width, length, height, frames, np.full(n, float(x)), np.full(n, float(y)),
                    np.full(n, float(yaw)), np.zeros(n), np.zeros(n))


class _Recorder:
    """Collects per-frame states of the ego, vehicles and pedestrians after the warm-up."""

    def __init__(self, world: World, n: int) -> None:
        self.world = world
        self.n = n
        self.ego = {k: np.zeros(n) for k in ("x", "y", "yaw", "v", "a", "kappa")}
        self.ego_fid = np.zeros(n, dtype=np.int64)
        self.ego_reason = np.zeros(n, dtype=np.int64)
        self.veh: Dict[int, Dict[str, list]] = {}
        self.ped: Dict[int, Dict[str, list]] = {}
        self.conn_entries: List[Tuple[int, int]] = []
        self._last_front_fid: Optional[int] = None

    def capture(self, i: int, decisions: Sequence[Tuple[float, int]], mid: bool) -> None:
        """Record frame ``i``: the end of the last step, or (``mid``) half-way through it."""
        w = self.world
        ego = w.vehicles[0]
        if mid:
            s_e, v_e, a_e = ego.mid_state()
        else:
            s_e, v_e, a_e = ego.s, ego.v, ego.a
        x, y, h, k = ego.path.interp(np.array([s_e]))
        e = self.ego
        e["x"][i], e["y"][i], e["yaw"][i], e["v"][i], e["a"][i], e["kappa"][i] = x[0], y[0], h[0], v_e, a_e, k[0]
        g = ego.path.segment_at(s_e)
        self.ego_fid[i] = g.fid
        self.ego_reason[i] = decisions[0][1]
        front_fid = ego.path.segment_at(s_e + ego.front_m).fid
        if front_fid != self._last_front_fid and front_fid in w.map.lane_connectors and i > 0:
            self.conn_entries.append((i, front_fid))
        self._last_front_fid = front_fid
        for veh in w.vehicles[1:]:
            if not veh.active:
                continue
            d = self.veh.setdefault(veh.idx, {"f": [], "path": [], "s": [], "v": []})
            if mid:
                s_v, v_v, _ = veh.mid_state()
            else:
                s_v, v_v = veh.s, veh.v
            d["f"].append(i)
            d["path"].append(veh.path)
            d["s"].append(s_v)
            d["v"].append(v_v)
        for ped in w.pedestrians:
            d = self.ped.setdefault(ped.idx, {"f": [], "x": [], "y": [], "yaw": [], "v": [], "on": []})
            p = ped.xy()
            hd = ped.heading
            if mid:
                p = 0.5 * (p + ped.prev_xy)
                hd = ped.prev_heading + 0.5 * ((ped.heading - ped.prev_heading + np.pi) % (2 * np.pi) - np.pi)
            d["f"].append(i)
            d["x"].append(float(p[0]))
            d["y"].append(float(p[1]))
            d["yaw"].append(hd)
            d["v"].append(ped.v if ped.on_crosswalk else 0.0)
            d["on"].append(ped.on_crosswalk)

    def finish(self, m: SynthMap, log_name: str, statics: List[TrackLog], legs, start_us: int,
               config: LogConfig) -> Tuple[LogData, SimRecord]:
        w = self.world
        n = self.n
        e = self.ego
        ego_log = EgoLog(x_m=e["x"], y_m=e["y"], yaw_rad=np.unwrap(e["yaw"]), vx_mps=e["v"], vy_mps=np.zeros(n),
                         ax_mps2=e["a"], ay_mps2=e["v"] ** 2 * e["kappa"], yaw_rate_rps=e["v"] * e["kappa"])
        ego_log.yaw_rad = (ego_log.yaw_rad + np.pi) % (2 * np.pi) - np.pi
        tracks: List[TrackLog] = []
        track_of_vehicle = [-1] * len(w.vehicles)
        V = len(w.vehicles)
        present = np.zeros((V, n), dtype=bool)
        vxy = np.zeros((V, n, 2))
        vyaw = np.zeros((V, n))
        vspeed = np.zeros((V, n))
        for idx in sorted(self.veh):
            d = self.veh[idx]
            veh = w.vehicles[idx]
            f = np.asarray(d["f"], dtype=np.int64)
            if f.size < 2:
                continue
            s_arr = np.asarray(d["s"])
            xs = np.zeros(f.size)
            ys = np.zeros(f.size)
            yaw = np.zeros(f.size)
            paths = d["path"]
            k0 = 0
            while k0 < f.size:
                k1 = k0
                while k1 < f.size and paths[k1] is paths[k0]:
                    k1 += 1
                px, py, ph, _ = paths[k0].interp(s_arr[k0:k1])
                xs[k0:k1], ys[k0:k1], yaw[k0:k1] = px, py, ph
                k0 = k1
            yaw = np.unwrap(yaw)
            d = {"x": xs, "y": ys}
            sp = np.asarray(self.veh[idx]["v"])
            track_of_vehicle[idx] = len(tracks)
            wrapped = (yaw + np.pi) % (2 * np.pi) - np.pi
            tracks.append(TrackLog(veh.category, veh.width_m, veh.length_m, veh.height_m, f, np.asarray(d["x"]),
                                   np.asarray(d["y"]), wrapped, sp * np.cos(yaw), sp * np.sin(yaw)))
            present[idx, f] = True
            vxy[idx, f, 0] = d["x"]
            vxy[idx, f, 1] = d["y"]
            vyaw[idx, f] = yaw
            vspeed[idx, f] = sp
        track_of_ped = []
        P = len(w.pedestrians)
        ped_on = np.zeros((P, n), dtype=bool)
        for idx in sorted(self.ped):
            d = self.ped[idx]
            f = np.asarray(d["f"], dtype=np.int64)
            yaw = np.asarray(d["yaw"])
            px, py = np.asarray(d["x"]), np.asarray(d["y"])
            # velocity from the positions themselves (central differences), consistent with the track
            pvx = np.gradient(px, FRAME_DT_S) if px.size > 1 else np.zeros_like(px)
            pvy = np.gradient(py, FRAME_DT_S) if py.size > 1 else np.zeros_like(py)
            track_of_ped.append(len(tracks))
            tracks.append(TrackLog("pedestrian", 0.7, 0.7, 1.75, f, px, py, (yaw + np.pi) % (2 * np.pi) - np.pi,
                                   pvx, pvy))
            ped_on[idx, f] = np.asarray(d["on"], dtype=bool)
        tracks.extend(statics)
        # sensor range: keep each track only on frames within config.sensor_range_m of the ego
        ego_xy = np.stack([e["x"], e["y"]], axis=1)
        kept: List[TrackLog] = []
        remap: Dict[int, int] = {}
        for j, t in enumerate(tracks):
            d2 = (t.x_m - ego_xy[t.frames, 0]) ** 2 + (t.y_m - ego_xy[t.frames, 1]) ** 2
            sel = d2 <= config.sensor_range_m ** 2
            if sel.sum() < 2:
                continue
            remap[j] = len(kept)
            kept.append(t if sel.all() else TrackLog(t.category, t.width_m, t.length_m, t.height_m, t.frames[sel],
                                                     t.x_m[sel], t.y_m[sel], t.yaw_rad[sel], t.vx_mps[sel],
                                                     t.vy_mps[sel]))
        tracks = kept
        track_of_vehicle = [remap.get(j, -1) for j in track_of_vehicle]
        track_of_ped = [remap.get(j, -1) for j in track_of_ped]
        # lights: the connectors of signalised intersections the ego comes within sensor range of
        lights = {}
        for inter in m.intersections.values():
            if not inter.signalised:
                continue
            cx, cy = inter.center_xy
            if np.min((ego_xy[:, 0] - cx) ** 2 + (ego_xy[:, 1] - cy) ** 2) > config.sensor_range_m ** 2:
                continue
            for c in inter.connector_fids:
                if c in w.light_states:
                    lights[c] = w.light_states[c][w.warmup_frames:]

        # ego lane changes, converted to recorded frames
        ego = w.vehicles[0]
        lc_frames = [int(round(t / FRAME_DT_S)) - w.warmup_frames for t, _, _ in ego.lane_change_events]
        # the ego's acceleration is piecewise constant per step; report it as the step-centred average so
        # that the logged signal is continuous (its jerk is the step's jerk)
        lc_frames = [f for f in lc_frames if 0 <= f < n]

        # scenes: equal slices; route (roadblocks of everything the ego drives, incl. lane-change targets)
        route_rbs: List[int] = []
        for fid in ego.route_history:
            rb = m.roadblock_of(fid)
            if rb not in route_rbs:
                route_rbs.append(rb)
        # keep only roadblocks from where the recording starts (the ego's fid at frame 0)
        first_rb = m.roadblock_of(int(self.ego_fid[0]))
        if first_rb in route_rbs:
            route_rbs = route_rbs[route_rbs.index(first_rb):]
        last_rb = m.roadblock_of(int(self.ego_fid[-1]))
        if last_rb in route_rbs:
            # the route goes on past the log's end along the ego's plan (planners need >= 2 roadblocks)
            route_rbs = route_rbs[:route_rbs.index(last_rb) + 1 + ROUTE_LOOKAHEAD_ROADBLOCKS]
        fid = int(self.ego_fid[-1])
        while len(route_rbs) < 2 and m.successors(fid):
            fid = sorted(m.successors(fid))[0]
            rb = m.roadblock_of(fid)
            if rb not in route_rbs:
                route_rbs.append(rb)
        scene_len = n // config.num_scenes
        scenes = []
        for k in range(config.num_scenes):
            s0 = k * scene_len
            s1 = n if k == config.num_scenes - 1 else (k + 1) * scene_len
            scenes.append(SceneSpec(name=f"{log_name}-scene-{k:03d}", start_frame=s0, end_frame=s1,
                                    goal_frame=n - 1, roadblock_ids=[str(r) for r in route_rbs]))
        log = LogData(log_name=log_name, map_version=m.location, ego=ego_log, start_timestamp_us=start_us,
                      tracks=tracks, scenes=scenes, lights=lights,
                      vehicle_name="synth-veh-0", epsg=m.epsg, location=m.location)

        # leader of the ego per frame, crosswalks ahead, collisions
        lead = np.full(n, -1, dtype=np.int64)
        lead_gap = np.full(n, np.inf)
        record = SimRecord(ego_fid=self.ego_fid, ego_reason=self.ego_reason, ego_lane_change_frames=lc_frames,
                           ego_connector_entries=self.conn_entries, vehicle_present=present, vehicle_xy=vxy,
                           vehicle_yaw=vyaw, vehicle_speed=vspeed, vehicle_fids=[], vehicle_lead=lead,
                           vehicle_lead_gap=lead_gap, ped_on_crosswalk=ped_on,
                           ped_crosswalk=[p.crosswalk_fid for p in w.pedestrians],
                           ego_crosswalk_ahead=np.full(n, -1, dtype=np.int64), collisions=np.zeros(n, dtype=bool),
                           track_of_vehicle=track_of_vehicle, track_of_ped=track_of_ped)
        tagging.annotate_geometry(log, record, m)
        return log, record
