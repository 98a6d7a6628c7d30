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
from nuplan_pidimt.synth.log_model import LogConfig, SimRecord
from nuplan_pidimt.synth.logdb import FRAME_DT_S, EgoLog, LogData, SceneSpec, TagSpec, TrackLog
from nuplan_pidimt.synth.map_model import TURN_LEFT, TURN_RIGHT, TURN_STRAIGHT, SpawnPoint, SynthMap
from nuplan_pidimt.synth.traffic.dense import DenseInfo, add_dense_traffic, cut_in_entry, dense_spawns
from nuplan_pidimt.synth.traffic.lights import light_schedule
from nuplan_pidimt.synth.traffic.planning import plan_length_m, plan_route
from nuplan_pidimt.synth.traffic.roadworks import Closure, choose_closure, works_objects
from nuplan_pidimt.synth.traffic.world import DT_S as SIM_DT_S
from nuplan_pidimt.synth.traffic.world import FRAMES_PER_STEP, map_cache
from nuplan_pidimt.synth.traffic.world import (EGO_HEIGHT_M, EGO_LENGTH_M, EGO_REAR_AXLE_TO_CENTER_M, EGO_WIDTH_M,
                                               DriverParams, Pedestrian, SimVehicle, World)

ROUTE_LOOKAHEAD_ROADBLOCKS = 2  # roadblocks of the ego's plan kept in the route beyond where the log ends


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


def simulate_log(m: SynthMap, log_name: str, seed: int, config: Optional[LogConfig] = None,
                 start_timestamp_us: int = 1_620_000_000_000_000, focus: Optional[str] = None
                 ) -> Tuple[LogData, SimRecord, List[TagSpec]]:
    """Simulate one log on map ``m``; deterministic in (map, log_name, seed, config, focus).

    :param config: the log's size and density (default ``LogConfig()``).
    :param focus: a scenario type to make likely (route choice, leads, density, pedestrians); the tags are
        still computed from what the simulation produced, so the focus may or may not occur.
    """
    config = LogConfig() if config is None else config
    sim = _LogSimulation(m, seed, config, focus)
    # 1. the ego: a long route from a random spawn point, biased to include turns and lane changes
    ego, ego_plan = sim.add_ego()
    # 2. traffic: vehicles spread over all lanes, a few placed ahead of the ego on its route
    area = sim.traffic_area(ego, ego_plan)
    dense_info = sim.add_traffic(area, ego, ego_plan)
    entry_lanes = sim.entry_lanes(area)
    # 3. pedestrians on crosswalks
    sim.add_pedestrians(area.route_line)
    # 4. static things: parked cars in bays, cones / barriers on shoulders, the road works' cones and barrier
    statics = sim.parked_cars() + sim.shoulder_objects(area.lane_fids) + sim.road_works_objects(ego_plan.closure)
    # 5. simulate (0.1 s steps, two 20 Hz frames per step)
    rec = sim.run(entry_lanes)
    log, record = rec.finish(m, log_name, statics, start_timestamp_us, config)
    record.road_works = ego_plan.closure
    if dense_info is not None:
        record.dense = dense_info
        for t_s, idx, gap_m, v_mps in sim.world.cut_ins:
            record.cut_ins.append((int(round(t_s / FRAME_DT_S)) - sim.world.warmup_frames, idx, gap_m, v_mps))
    # 6. tags
    tags = tagging.find_tags(log, record, m, config)
    log.tags = tags
    return log, record, tags


def _ego_driver(rng: np.random.Generator) -> DriverParams:
    """The ego's driver (four draws)."""
    return DriverParams(speed_factor=float(rng.uniform(0.85, 0.95)), a_max_mps2=float(rng.uniform(1.1, 1.5)),
                        b_comf_mps2=2.0, a_lat_max_mps2=float(rng.uniform(1.9, 2.4)),
                        headway_s=float(rng.uniform(1.4, 1.8)), min_gap_m=3.0, jerk_max_mps3=2.0,
                        jerk_emergency_mps3=3.5)  # the devkit's comfort bound: |lon jerk| <= 4.13


def _focus_turn_weights(focus: Optional[str]) -> Dict[str, float]:
    """Relative weights of the ego's turn choices, biased toward the focus scenario type."""
    if focus == "starting_left_turn":
        return {TURN_STRAIGHT: 0.3, TURN_LEFT: 3.0, TURN_RIGHT: 0.3}
    if focus == "starting_right_turn":
        return {TURN_STRAIGHT: 0.3, TURN_LEFT: 0.3, TURN_RIGHT: 3.0}
    if focus == "starting_straight_traffic_light_intersection_traversal":
        return {TURN_STRAIGHT: 4.0, TURN_LEFT: 0.3, TURN_RIGHT: 0.3}
    return {TURN_STRAIGHT: 1.0, TURN_LEFT: 1.0, TURN_RIGHT: 1.0}


def _focus_connector(m: SynthMap, rng: np.random.Generator, focus: Optional[str], lights) -> Optional[int]:
    """The connector the ego is started toward for its focus (None: no such target)."""
    if focus == "traversing_pickup_dropoff" and m.carpark_areas:
        # drive through a car park's aisle
        cp = m.carpark_areas[sorted(m.carpark_areas)[int(rng.integers(len(m.carpark_areas)))]]
        entries = [c for c in cp.access_connector_fids if m.lane_connectors[c].exit_lane_fid not in cp.aisle_lane_fids]
        return entries[0] if entries else None
    if focus in ("starting_straight_traffic_light_intersection_traversal", "waiting_for_pedestrian_to_cross"):
        # cross a signalised intersection (straight; or turning, across a crosswalk of the exit arm)
        want = TURN_STRAIGHT if focus.startswith("starting_straight") else TURN_RIGHT
        options = sorted(c for c in lights if m.lane_connectors[c].turn_type == want)
        if options:
            return options[int(rng.integers(len(options)))]
    return None


@dataclass
class _EgoPlan:
    """How the ego's route is drawn (start candidates, turn weights, lane-change chances, forced connector choices
    lane fid -> connector fid, the plan length wanted [m]), what is set up on its way, and the route drawn."""

    spawns: List[SpawnPoint]
    turn_weights: Dict[str, float]
    p_change: float
    need_m: float
    p_needed: float = 0.7
    forced: Dict[int, int] = field(default_factory=dict)
    want_cut_in: bool = False
    cut_lane: Optional[int] = None  # the lane the cut-in happens in
    target_conn: Optional[int] = None  # the connector the focus starts the ego toward
    closure: Optional[Closure] = None  # the road works on the ego's way
    # the route drawn: its start, legs and lane-change starts (see plan_route)
    start: Optional[SpawnPoint] = None
    legs: list = field(default_factory=list)
    change_start: Dict[int, float] = field(default_factory=dict)


@dataclass
class _TrafficArea:
    """Where traffic is simulated: around the ego's route (``lane_fids``), filled at the start on ``fill_fids``
    (lengths ``fill_len`` [m]) at ``density_per_km``."""

    route_line: LineString
    near_route: Polygon
    lane_fids: List[int]
    fill_fids: List[int]
    fill_len: np.ndarray
    density_per_km: float


class _LogSimulation:
    """One log being set up and simulated: the map, the world and the random stream; the steps of
    :func:`simulate_log` draw from ``rng`` in the order of the steps."""

    def __init__(self, m: SynthMap, seed: int, config: LogConfig, focus: Optional[str]) -> None:
        self.m = m
        self.config = config
        self.focus = focus
        self.dense = config.dense
        self.rng = np.random.default_rng(seed)
        self.n_warm = 2 * int(round(config.warmup_s / SIM_DT_S))
        self.n_rec = 2 * int(round(config.duration_s / SIM_DT_S))
        self.n_total = self.n_warm + self.n_rec
        self.lights = light_schedule(m, self.n_total, FRAME_DT_S, self.rng)
        self.world = World(m, self.rng, self.lights, self.n_warm)
        self.world.strict_leaders = config.dense is not None or config.road_works is not None
        self.light_conns = set(self.lights)
        self.world.replanner = self._replan
        self.placed: List[Tuple[float, float]] = []  # where vehicles were placed, kept apart at the start

    def _replan(self, fid: int) -> list:
        """A new plan from lane ``fid`` for a driver whose plan ran out (no lane changes)."""
        return plan_route(self.m, fid, 0.0, 500.0, self.rng, self.light_conns, p_voluntary_change=0.0,
                          p_needed_change=0.0, blocked=self.world.blocked or None)[0]

    # ------------------------------------------------------------------------------------------- 1. the ego
    def add_ego(self) -> Tuple[SimVehicle, _EgoPlan]:
        """Draw the ego's driver and route (toward its focus, a cut-in or road works) and add it to the world."""
        ego_params = _ego_driver(self.rng)
        plan = self._ego_plan()
        plan.target_conn = _focus_connector(self.m, self.rng, self.focus, self.lights)
        if plan.target_conn is not None:
            # far enough back that the event falls after the warm-up and the first (invalid) scenes
            sp0, plan.forced = _start_before(self.m, self.m.lane_connectors[plan.target_conn],
                                             _uniform(self.rng, 110.0, 170.0))
            plan.spawns = [sp0]
            plan.p_change = 0.0
        elif self.dense is not None:
            self._dense_start(plan)
        if self.config.road_works is not None and plan.target_conn is None:
            self._road_works_start(plan)
        self._draw_ego_route(plan)
        ego = SimVehicle(self.world, 0, "vehicle", EGO_LENGTH_M, EGO_WIDTH_M, EGO_HEIGHT_M, plan.legs,
                         plan.start.s_m, v_mps=float(self.rng.uniform(3.0, 8.0)), params=ego_params, is_ego=True,
                         ref_to_center_m=EGO_REAR_AXLE_TO_CENTER_M, change_start_lane_s=plan.change_start)
        self.world.vehicles.append(ego)
        return ego, plan

    def _ego_plan(self) -> _EgoPlan:
        """The plan length, turn weights and lane-change chances of the ego's route before any start is chosen."""
        config, dense = self.config, self.dense
        need_m = 16.0 * (config.duration_s + config.warmup_s) + 60.0
        want_cut_in = False
        if dense is not None:
            # fast roads need longer plans (the ego must not reach the end of its plan inside the log)
            top_mps = max(lane.speed_limit_mps for lane in self.m.lanes.values())
            need_m = max(16.0, 0.95 * top_mps) * (config.duration_s + config.warmup_s) + 60.0
            want_cut_in = bool(self.rng.random() < dense.cut_in_prob)
        return _EgoPlan(spawns=list(self.m.spawn_points), turn_weights=_focus_turn_weights(self.focus),
                        p_change=1.0 if self.focus == "changing_lane" else 0.35, need_m=need_m,
                        want_cut_in=want_cut_in)

    def _dense_start(self, plan: _EgoPlan) -> None:
        """Dense traffic: start on the fastest roads (mostly straight on) or before a lane where a car cuts in."""
        m, dense = self.m, self.dense
        plan.spawns, fast = dense_spawns(m, plan.spawns, self.rng, dense)
        if (fast or plan.want_cut_in) and self.focus not in ("starting_left_turn", "starting_right_turn"):
            plan.turn_weights = dict(zip((TURN_STRAIGHT, TURN_LEFT, TURN_RIGHT), dense.fast_turn_weights))
        entry = cut_in_entry(m, self.rng, dense, fast) if plan.want_cut_in else None
        if entry is not None:
            plan.cut_lane = m.lane_connectors[entry].entry_lane_fid
            # start so that the ego enters a long lane with a lane beside it early in the recording
            conn = m.lane_connectors[entry]
            v_est = 0.85 * m.lanes[conn.entry_lane_fid].speed_limit_mps
            back = v_est * (self.config.warmup_s + _uniform(self.rng, *dense.cut_in_arrival_s))
            sp0, plan.forced = _start_before(m, conn, back)
            plan.spawns = [sp0]
        if plan.want_cut_in:
            plan.p_change = plan.p_needed = 0.0  # the ego keeps its lane, so that the cut-in finds it there

    def _road_works_start(self, plan: _EgoPlan) -> None:
        """Road works: close a lane and start the ego so that it enters that lane early in the recording."""
        m, config = self.m, self.config
        plan.closure = closure = choose_closure(m, self.rng, config.road_works)
        if closure is not None:
            conn = m.lane_connectors[closure.entry_fid]
            back = 0.85 * m.lanes[closure.lane_fid].speed_limit_mps * (
                config.warmup_s + _uniform(self.rng, *config.road_works.arrival_s))
            sp0, plan.forced = _start_before(m, conn, back)
            plan.spawns = [sp0]
            self.world.blocked[closure.lane_fid] = (closure.start_m, closure.end_m)

    def _draw_ego_route(self, plan: _EgoPlan) -> None:
        """The longest of up to 12 drawn routes (the first one at least ``need_m`` long)."""
        m = self.m
        best = None
        for _ in range(12):
            sp = plan.spawns[int(self.rng.integers(len(plan.spawns)))]
            legs, cstart = plan_route(m, sp.lane_fid, sp.s_m, plan.need_m, self.rng, self.light_conns,
                                      turn_weights=plan.turn_weights, p_voluntary_change=plan.p_change,
                                      p_needed_change=plan.p_needed, forced_next=plan.forced,
                                      avoid_revisits=self.dense is not None, blocked=self.world.blocked or None)
            length = plan_length_m(m, legs, sp.s_m)
            if best is None or length > best[0]:
                best = (length, sp, legs, cstart)
            if length >= plan.need_m:
                break
        _, plan.start, plan.legs, plan.change_start = best

    # ------------------------------------------------------------------------------------------- 2. traffic
    def traffic_area(self, ego: SimVehicle, plan: _EgoPlan) -> _TrafficArea:
        """The lanes near the ego's route, and the lanes (and density) the traffic at the start is spread over."""
        m, config, dense = self.m, self.config, self.dense
        route_line = LineString(np.concatenate([m.lane_or_connector(f).baseline for leg in plan.legs
                                                for f in leg.fids]))
        near_route = route_line.buffer(config.traffic_radius_m)
        lane_fids = [f for f in sorted(m.lanes) if near_route.intersects(LineString(m.lanes[f].baseline))]
        lane_len = np.array([m.lanes[f].length_m for f in lane_fids])
        density = config.vehicle_density_per_km * (2.2 if self.focus in ("near_multiple_vehicles",
                                                                          "stationary_in_traffic") else 1.0)
        fill_fids, fill_len = lane_fids, lane_len
        if dense is not None:
            density *= dense.density_factor
            # only where traffic is simulated from the start (farther vehicles are switched off at once)
            here = Point(*ego.pose()[:2]).buffer(config.traffic_radius_m + 50.0)
            fill_fids = [f for f in lane_fids if here.intersects(LineString(m.lanes[f].baseline))]
            fill_len = np.array([m.lanes[f].length_m for f in fill_fids])
        return _TrafficArea(route_line, near_route, lane_fids, fill_fids, fill_len, density)

    def add_traffic(self, area: _TrafficArea, ego: SimVehicle, plan: _EgoPlan) -> Optional[DenseInfo]:
        """Dense traffic (when asked for), leads on the ego's route and vehicles spread over ``area``.

        :return: what dense traffic placed (None without it).
        """
        n_init = int(self.rng.poisson(area.density_per_km * area.fill_len.sum() / 1000.0))
        self.placed = [(ego.pose()[0], ego.pose()[1])]
        dense_info = None
        if self.dense is not None:
            # platoons around the ego, a cut-in, braking leads and stop-and-go (instead of the few leads below)
            dense_info = add_dense_traffic(self.m, self.world, ego, plan.legs, plan.start, self.rng, self.dense,
                                           self.add_vehicle, self._draw_car_dims, self.light_conns,
                                           self.config.warmup_s, self.config.duration_s, plan.want_cut_in,
                                           plan.cut_lane)
        n_dense = len(self.world.vehicles) - 1
        n_leads = self._add_route_leads(plan)
        self._fill_lanes(area, n_init, n_init + 1 + n_leads + n_dense, dense_info)
        return dense_info

    def _draw_car_dims(self) -> Tuple[float, float, float, bool]:
        return _car_dims(self.rng, self.config.long_vehicle_prob)

    def _add_route_leads(self, plan: _EgoPlan) -> int:
        """Leads on the ego's route (none with dense traffic: the platoon ahead leads). :return: how many were
        asked for."""
        m, focus = self.m, self.focus
        n_leads = int(self.rng.integers(self.config.lead_vehicles_on_route[0],
                                        self.config.lead_vehicles_on_route[1] + 1))
        if focus in ("following_lane_with_lead", "stopping_with_lead", "behind_long_vehicle"):
            n_leads = max(n_leads, 2)
        if self.dense is not None:
            n_leads = 0  # the platoon ahead leads
        sp = plan.start
        route_lanes = [f for leg in plan.legs for f in leg.fids if f in m.lanes]
        for k in range(n_leads):
            if len(route_lanes) < 2:
                break
            f = route_lanes[min(len(route_lanes) - 1, k)]
            if f == sp.lane_fid:
                s0 = sp.s_m + (14.0 if k == 0 and focus == "behind_long_vehicle" else 25.0) + 30.0 * k
            else:
                s0 = _uniform(self.rng, 5.0, m.lanes[f].length_m - 5.0)
            self.add_vehicle(f, s0, long_vehicle=True if (k == 0 and focus == "behind_long_vehicle") else None,
                             min_sep_m=12.0)
        return n_leads

    def _fill_lanes(self, area: _TrafficArea, n_init: int, n_vehicles: int, dense_info: Optional[DenseInfo]
                    ) -> None:
        """Spread vehicles over ``area.fill_fids`` until the world holds ``n_vehicles`` (a bounded number of
        tries; the platoons' lanes are left as they are)."""
        m, rng = self.m, self.rng
        fill_fids, fill_len = area.fill_fids, area.fill_len
        attempts = 0
        while len(self.world.vehicles) < n_vehicles and attempts < 6 * (n_init + 1):
            attempts += 1
            f = fill_fids[int(rng.choice(len(fill_fids), p=fill_len / fill_len.sum()))]
            bike = rng.random() < self.config.bicycle_prob and m.adjacent_lanes(f)[1] is None
            if dense_info is not None and f in dense_info.lanes:
                continue  # the platoons keep their gaps
            self.add_vehicle(f, _uniform(rng, 2.0, m.lanes[f].length_m - 4.0), bicycle=bike)

    def entry_lanes(self, area: _TrafficArea) -> List[int]:
        """Lanes where traffic flows in during the simulation."""
        m = self.m
        entry_lanes = [f for f in area.lane_fids if not m.lanes[f].predecessor_fids]
        if not entry_lanes:
            # closed road network: feed traffic in at lanes on the edge of the simulated area
            inner = prep(area.near_route.buffer(-20.0))
            entry_lanes = [f for f in area.lane_fids if not inner.contains(LineString(m.lanes[f].baseline[:2]))]
        return entry_lanes

    def add_vehicle(self, lane_fid: int, s_m: float, bicycle: bool = False, live: bool = False,
                    long_vehicle: Optional[bool] = None, min_sep_m: float = 18.0,
                    dims: Optional[Tuple[float, float, float, bool]] = None, v_mps: Optional[float] = None,
                    tune=None, forced: Optional[Dict[int, int]] = None, legs=None,
                    change_start: Optional[Dict[int, float]] = None) -> Optional[SimVehicle]:
        """Add a vehicle at ``s_m`` on ``lane_fid`` (None where it does not fit). The keywords after
        ``min_sep_m`` (dense traffic) fix its size, speed, driver (``tune(params) -> params``), route choices or
        whole plan; left out, everything is drawn as always."""
        m, rng = self.m, self.rng
        lane = m.lanes[lane_fid]
        xy = self._free_spot(lane_fid, s_m, live, min_sep_m)
        if xy is None:
            return None
        length, width, height, long_v = self._vehicle_dims(bicycle, dims, long_vehicle)
        params = _npc_params(rng, long_v, bicycle)
        if tune is not None:
            params = tune(params)
        if legs is None:
            vlegs, vcs = plan_route(m, lane_fid, s_m, 450.0, rng, self.light_conns,
                                    p_voluntary_change=0.0 if bicycle else 0.08, p_needed_change=0.5,
                                    forced_next=forced, blocked=self.world.blocked or None)
        else:
            vlegs, vcs = legs, dict(change_start or {})
        v0 = float(rng.uniform(0.4, 0.8)) * lane.speed_limit_mps * params.speed_factor if v_mps is None else v_mps
        veh = SimVehicle(self.world, len(self.world.vehicles), "bicycle" if bicycle else "vehicle", length, width,
                         height, vlegs, s_m, v_mps=v0, params=params, change_start_lane_s=vcs)
        self.world.vehicles.append(veh)
        self.placed.append(xy)
        return veh

    def _free_spot(self, lane_fid: int, s_m: float, live: bool, min_sep_m: float) -> Optional[Tuple[float, float]]:
        """(x, y) [m] of ``s_m`` on lane ``lane_fid`` where a vehicle may be placed there (inside the lane, not in
        road works and, unless ``live``, ``min_sep_m`` from every vehicle placed); None elsewhere."""
        lane = self.m.lanes[lane_fid]
        if s_m < 1.0 or s_m > lane.length_m - 3.0:
            return None
        works = self.world.blocked.get(lane_fid) if self.world.blocked else None
        if works is not None and works[0] - 10.0 <= s_m <= works[1] + 3.0:
            return None  # not in the road works
        base = lane.baseline
        seg = np.linalg.norm(np.diff(base, axis=0), axis=1)
        cs = np.concatenate([[0.0], np.cumsum(seg)])
        x = float(np.interp(s_m, cs, base[:, 0]))
        y = float(np.interp(s_m, cs, base[:, 1]))
        if not live:
            for px, py in self.placed:
                if (px - x) ** 2 + (py - y) ** 2 < min_sep_m ** 2:
                    return None
        return x, y

    def _vehicle_dims(self, bicycle: bool, dims: Optional[Tuple[float, float, float, bool]],
                      long_vehicle: Optional[bool]) -> Tuple[float, float, float, bool]:
        """(length, width, height [m], long vehicle): a bicycle's, ``dims``, or drawn."""
        if bicycle:
            return 1.8, 0.65, 1.7, False
        if dims is not None:
            return dims
        prob = self.config.long_vehicle_prob if long_vehicle is None else float(long_vehicle)
        return _car_dims(self.rng, prob)

    # --------------------------------------------------------------------------------------- 3. pedestrians
    def add_pedestrians(self, route_line: LineString) -> None:
        """Pedestrians crossing on every crosswalk (more on the ego's route when waiting for them is the focus)."""
        m, rng, config = self.m, self.rng, self.config
        for cw_fid in sorted(m.crosswalks):
            cw = m.crosswalks[cw_fid]
            a = np.array(cw.start_xy, dtype=np.float64)
            b = np.array(cw.end_xy, dtype=np.float64)
            if np.linalg.norm(b - a) < 2.0:
                continue
            k = int(rng.integers(config.pedestrians_per_crosswalk[0], config.pedestrians_per_crosswalk[1] + 1))
            if self.focus == "waiting_for_pedestrian_to_cross" and route_line.distance(cw.polygon) < 1.0:
                k = max(k, 3)
            for _ in range(k):
                if rng.random() < 0.5:
                    a, b = b, a
                self.world.pedestrians.append(Pedestrian(len(self.world.pedestrians), cw_fid, a.copy(), b.copy(),
                                                         float(rng.uniform(1.1, 1.6)), float(rng.uniform(0.0, 12.0)),
                                                         rng, float(rng.uniform(-1.2, 1.2))))

    # ------------------------------------------------------------------------------------- 4. static things
    def parked_cars(self) -> List[TrackLog]:
        """Cars parked in the car parks' bays (those beside an aisle's entry and exit stay free)."""
        m, rng = self.m, self.rng
        statics: List[TrackLog] = []
        spots = m.parking_spots
        # bays beside the aisle's entry and exit stay free: cars turning in or out sweep across them
        access = [LineString(m.lane_connectors[c].baseline) for cp in m.carpark_areas.values()
                  for c in cp.access_connector_fids if c in m.lane_connectors]
        for i in range(spots.shape[0]):
            if rng.random() < self.config.parked_fraction:
                if any(a.distance(Point(spots[i, 0], spots[i, 1])) < 12.0 for a in access):
                    continue
                length, width, height, _ = _car_dims(rng, 0.0)
                statics.append(_static_track("vehicle", length, width, height, spots[i, 0], spots[i, 1],
                                             spots[i, 2], self.n_rec))
        return statics

    def shoulder_objects(self, lane_fids: List[int]) -> List[TrackLog]:
        """Traffic cones and barriers on the right shoulders of outer lanes (off the lanes, on the drivable area)."""
        m, rng = self.m, self.rng
        statics: List[TrackLog] = []
        lane_union = prep(_lane_union(m))
        drivable = prep(m.drivable_area)
        n_static = int(rng.integers(self.config.static_objects[0], self.config.static_objects[1] + 1))
        tries = 0
        while n_static > 0 and tries < 200:
            tries += 1
            f = lane_fids[int(rng.integers(len(lane_fids)))]
            lane = m.lanes[f]
            if m.adjacent_lanes(f)[1] is not None or lane.right_boundary.shape[0] < 2:
                continue
            cat, size, xy, yaw = _draw_shoulder_object(rng, lane.right_boundary)
            fp = _footprint(xy[0], xy[1], yaw, size[0], size[1])
            if lane_union.intersects(fp.buffer(0.3)) or not drivable.contains(fp):
                continue
            statics.append(_static_track(cat, size[0], size[1], size[2], xy[0], xy[1], yaw, self.n_rec))
            n_static -= 1
        return statics

    def road_works_objects(self, closure: Optional[Closure]) -> List[TrackLog]:
        """The road works' cones and barrier (none without road works)."""
        if closure is None:
            return []
        return [_static_track(cat, length, width, height, x, y, yaw, self.n_rec)
                for cat, (length, width, height), x, y, yaw in works_objects(self.m, closure, self.config.road_works)]

    # ------------------------------------------------------------------------------------------ 5. simulate
    def run(self, entry_lanes: List[int]) -> "_Recorder":
        """Simulate the warm-up and the recording; vehicles far from the ego are switched off, new ones flow in
        at ``entry_lanes``. :return: the recorded frames."""
        world = self.world
        rec = _Recorder(world, self.n_rec)
        inflow_hz = self.config.inflow_rate_hz * (self.dense.inflow_factor if self.dense is not None else 1.0)
        entry_next = {f: float(self.rng.exponential(1.0 / inflow_hz)) for f in entry_lanes}
        for k in range(self.n_total // FRAMES_PER_STEP):
            t = k * SIM_DT_S
            decisions = world.step(t)
            if k % 10 == 0:
                self._switch_off_far_vehicles()
            f_end = (k + 1) * FRAMES_PER_STEP - 1 - self.n_warm
            if f_end - 1 >= 0:
                rec.capture(f_end - 1, decisions, mid=True)
                rec.capture(f_end, decisions, mid=False)
            self._inflow(t, entry_lanes, entry_next, inflow_hz)
        return rec

    def _switch_off_far_vehicles(self) -> None:
        """Vehicles farther than the traffic radius (+ 50 m) from the ego stop being simulated."""
        world = self.world
        ex, ey = world.vehicles[0].pose()[:2]
        for veh in world.vehicles[1:]:
            if veh.active:
                vx, vy = veh.pose()[:2]
                if (vx - ex) ** 2 + (vy - ey) ** 2 > (self.config.traffic_radius_m + 50.0) ** 2:
                    veh.active = False
                    veh.reserved.clear()

    def _inflow(self, t: float, entry_lanes: List[int], entry_next: Dict[int, float], inflow_hz: float) -> None:
        """A new vehicle at the start of each entry lane whose next arrival time has come (where it is free)."""
        for f in entry_lanes:
            if t >= entry_next[f]:
                entry_next[f] = t + float(self.rng.exponential(1.0 / inflow_hz))
                if not any(veh.active and fid == f and ls < 35.0 for veh in self.world.vehicles
                           for fid, ls in veh.occupancy()):
                    self.add_vehicle(f, 2.0, live=True)


def _draw_shoulder_object(rng: np.random.Generator, rb: np.ndarray
                          ) -> Tuple[str, Tuple[float, float, float], np.ndarray, float]:
    """A cone or barrier beside a random segment of the right boundary ``rb``: (category, (length, width,
    height) [m], centre (2,) [m], yaw [rad])."""
    i = int(rng.integers(rb.shape[0] - 1))
    d = rb[i + 1] - rb[i]
    nrm = np.array([d[1], -d[0]]) / max(np.linalg.norm(d), 1e-6)  # points right, away from the lane
    cat = "traffic_cone" if rng.random() < 0.6 else "barrier"
    size = (0.4, 0.4, 0.7) if cat == "traffic_cone" else (2.0, 0.6, 1.0)
    xy = rb[i] + nrm * float(rng.uniform(0.9, 1.6))
    yaw = math.atan2(d[1], d[0])
    return cat, size, xy, yaw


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
        # the ego's acceleration is piecewise constant per step; the mid-step frame reports the step-centred
        # average, so that the logged signal is continuous (its jerk is the step's jerk)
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

    def finish(self, m: SynthMap, log_name: str, statics: List[TrackLog], start_us: int,
               config: LogConfig) -> Tuple[LogData, SimRecord]:
        """The log (tracks kept within the sensor range, scenes, route, lights) and the tagger's record."""
        w = self.world
        n = self.n
        e = self.ego
        ego_log = self._ego_log()
        tracks: List[TrackLog] = []
        present, vxy, vyaw, vspeed, track_of_vehicle = self._add_vehicle_tracks(tracks)
        ped_on, track_of_ped = self._add_pedestrian_tracks(tracks)
        tracks.extend(statics)
        # sensor range: keep each track only on frames within config.sensor_range_m of the ego
        ego_xy = np.stack([e["x"], e["y"]], axis=1)
        tracks, remap = _within_sensor_range(tracks, ego_xy, config.sensor_range_m)
        track_of_vehicle = [remap.get(j, -1) for j in track_of_vehicle]
        track_of_ped = [remap.get(j, -1) for j in track_of_ped]
        lights = self._lights_seen(m, ego_xy, config.sensor_range_m)
        lc_frames = self._lane_change_frames()
        # scenes: equal slices; route (roadblocks of everything the ego drives, incl. lane-change targets)
        scenes = _scenes(log_name, n, config.num_scenes, self._route_roadblocks(m))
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

    def _ego_log(self) -> EgoLog:
        """The ego's recorded states (heading wrapped to [-pi, pi), lateral terms from the path curvature)."""
        n = self.n
        e = self.ego
        ego_log = EgoLog(x_m=e["x"], y_m=e["y"], yaw_rad=np.unwrap(e["yaw"]), vx_mps=e["v"], vy_mps=np.zeros(n),
                         ax_mps2=e["a"], ay_mps2=e["v"] ** 2 * e["kappa"], yaw_rate_rps=e["v"] * e["kappa"])
        ego_log.yaw_rad = (ego_log.yaw_rad + np.pi) % (2 * np.pi) - np.pi
        return ego_log

    def _add_vehicle_tracks(self, tracks: List[TrackLog]):
        """Append a track per vehicle recorded on >= 2 frames to ``tracks``.

        :return: (V, N) present, (V, N, 2) positions [m], (V, N) yaw [rad] and speed [m/s] of every vehicle, and
            vehicle index -> index into ``tracks`` (-1 none).
        """
        w = self.world
        n = self.n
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
            xs, ys, yaw = _poses_along(d["path"], np.asarray(d["s"]))
            yaw = np.unwrap(yaw)
            sp = np.asarray(d["v"])
            track_of_vehicle[idx] = len(tracks)
            wrapped = (yaw + np.pi) % (2 * np.pi) - np.pi
            tracks.append(TrackLog(veh.category, veh.width_m, veh.length_m, veh.height_m, f, xs, ys, wrapped,
                                   sp * np.cos(yaw), sp * np.sin(yaw)))
            present[idx, f] = True
            vxy[idx, f, 0] = xs
            vxy[idx, f, 1] = ys
            vyaw[idx, f] = yaw
            vspeed[idx, f] = sp
        return present, vxy, vyaw, vspeed, track_of_vehicle

    def _add_pedestrian_tracks(self, tracks: List[TrackLog]) -> Tuple[np.ndarray, List[int]]:
        """Append a track per pedestrian to ``tracks``. :return: (P, N) on a crosswalk, and pedestrian index ->
        index into ``tracks``."""
        track_of_ped = []
        P = len(self.world.pedestrians)
        ped_on = np.zeros((P, self.n), dtype=bool)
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
        return ped_on, track_of_ped

    def _lights_seen(self, m: SynthMap, ego_xy: np.ndarray, range_m: float) -> Dict[int, np.ndarray]:
        """Recorded light states of the connectors of the signalised intersections the ego comes within
        ``range_m`` of."""
        w = self.world
        lights = {}
        for inter in m.intersections.values():
            if not inter.signalised:
                continue
            cx, cy = inter.center_xy
            if np.min((ego_xy[:, 0] - cx) ** 2 + (ego_xy[:, 1] - cy) ** 2) > range_m ** 2:
                continue
            for c in inter.connector_fids:
                if c in w.light_states:
                    lights[c] = w.light_states[c][w.warmup_frames:]
        return lights

    def _lane_change_frames(self) -> List[int]:
        """The recorded frames where the ego began a lane change."""
        w = self.world
        lc_frames = [int(round(t / FRAME_DT_S)) - w.warmup_frames for t, _, _ in w.vehicles[0].lane_change_events]
        return [f for f in lc_frames if 0 <= f < self.n]

    def _route_roadblocks(self, m: SynthMap) -> List[int]:
        """Roadblocks of everything the ego drives from where the recording starts, and of its plan a little
        past where the log ends (at least two)."""
        route_rbs: List[int] = []
        for fid in self.world.vehicles[0].route_history:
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
        return route_rbs


def _poses_along(paths: list, s_arr: np.ndarray) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """x, y [m] and heading [rad] at arc lengths ``s_arr`` [m], each on its frame's path (runs of one path
    interpolated at once)."""
    size = s_arr.shape[0]
    xs = np.zeros(size)
    ys = np.zeros(size)
    yaw = np.zeros(size)
    k0 = 0
    while k0 < size:
        k1 = k0
        while k1 < size and paths[k1] is paths[k0]:
            k1 += 1
        px, py, ph, _ = paths[k0].interp(s_arr[k0:k1])
        xs[k0:k1], ys[k0:k1], yaw[k0:k1] = px, py, ph
        k0 = k1
    return xs, ys, yaw


def _within_sensor_range(tracks: List[TrackLog], ego_xy: np.ndarray, range_m: float
                         ) -> Tuple[List[TrackLog], Dict[int, int]]:
    """Each track on its frames within ``range_m`` of the ego (dropped where fewer than 2 remain).

    :return: (tracks kept, index in ``tracks`` -> index in the tracks kept)
    """
    kept: List[TrackLog] = []
    remap: Dict[int, int] = {}
    for j, t in enumerate(tracks):
        d2 = (t.x_m - ego_xy[t.frames, 0]) ** 2 + (t.y_m - ego_xy[t.frames, 1]) ** 2
        sel = d2 <= range_m ** 2
        if sel.sum() < 2:
            continue
        remap[j] = len(kept)
        kept.append(t if sel.all() else TrackLog(t.category, t.width_m, t.length_m, t.height_m, t.frames[sel],
                                                 t.x_m[sel], t.y_m[sel], t.yaw_rad[sel], t.vx_mps[sel],
                                                 t.vy_mps[sel]))
    return kept, remap


def _scenes(log_name: str, n: int, num_scenes: int, route_rbs: List[int]) -> List[SceneSpec]:
    """``num_scenes`` equal slices of the ``n`` recorded frames (the last one takes the rest), each with the
    route ``route_rbs`` and the last frame as goal."""
    scene_len = n // num_scenes
    scenes = []
    for k in range(num_scenes):
        s0 = k * scene_len
        s1 = n if k == num_scenes - 1 else (k + 1) * scene_len
        scenes.append(SceneSpec(name=f"{log_name}-scene-{k:03d}", start_frame=s0, end_frame=s1,
                                goal_frame=n - 1, roadblock_ids=[str(r) for r in route_rbs]))
    return scenes
