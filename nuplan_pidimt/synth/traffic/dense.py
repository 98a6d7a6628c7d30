"""Dense traffic for a simulated log (opt-in: ``LogConfig(dense=DenseTraffic())``, ``pidimt synth --dense-traffic``).

Real roads are busier than the default logs: cars drive in platoons at 1-2 s time headway, leads brake, cars from
the next lane cut in, and queues stop and go. :func:`add_dense_traffic` adds, around the ego of one log:

* **platoons**: strings of vehicles ahead of and behind the ego in its lane, and in the lanes beside it, each
  vehicle at its follower's desired gap ``s0 + v T`` (``T`` drawn from ``headway_s`` is the follower's own IDM
  headway), all at the platoon speed (the ego's speed cap where it starts, less where a vehicle must be able to stop
  before its lane ends). The ego starts on the town's fastest roads with ``fast_start_prob`` and then mostly goes
  straight on, so platoons drive at 20-30 m/s wherever the speed limits allow it (arterial rings at 80-90 km/h, the
  gen split's 90-110 km/h). The vehicles in the ego's lane follow the ego's route, so the platoon holds together.
  Platoon drivers and the ego follow with the improved IDM (:attr:`DenseTraffic.iidm`), which keeps ``s0 + v T``
  at any speed below the desired one (plain IDM drifts to ~2.5 s there);
* **braking leads** (:class:`~nuplan_pidimt.synth.traffic.world.SpeedEvent`): the ego's lead brakes at 2-3.5 m/s^2
  to 30-70 % of its speed, holds it, and drives on (1-2 times per log);
* **stop-and-go**: the head of the ego's platoon stops and goes repeatedly, so waves run down the queue to the ego;
* **cut-ins** (:class:`~nuplan_pidimt.synth.traffic.world.CutIn`): the ego is started so that it enters a long lane
  with a lane beside it early in the recording, the cars beside it drive a little slower, and the first of them
  that would leave a gap of 0.6-1.4 s of the ego's speed in front of the ego changes into its lane (over 2.5-3.5 s;
  ordinary lane changes ask for about twice that gap) and follows the ego's route;
* more vehicles around the ego's start (``density_factor``) and more inflow (``inflow_factor``).

The ego's expert is the simulator's driver as in every log (IDM terms, lights, yields, comfort limits), here with
the improved IDM's following law; tags are computed as before from what happened, and windows with an ego collision
or a short time to collision are never tagged.

Glossary: T time headway [s], s0 standstill gap [m], v speed [m/s]; "gap" is always bumper to bumper [m].
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np

from nuplan_pidimt.synth.map_model import TURN_STRAIGHT, TURN_UTURN, SpawnPoint, SynthMap
from nuplan_pidimt.synth.traffic.planning import entry_into_long_lane
from nuplan_pidimt.synth.traffic.world import CutIn, DriverParams, Leg, SimVehicle, SpeedEvent

Range = Tuple[float, float]


@dataclass(frozen=True)
class DenseTraffic:
    """What dense traffic adds to a log. Times [s] are simulation times (the warm-up included)."""

    headway_s: Range = (1.0, 2.0)  # [s] IDM T of platoon drivers = their time gap when placed
    min_gap_m: Range = (2.0, 3.0)  # [m] IDM s0 of platoon drivers
    speed_factor: Range = (0.85, 1.0)  # platoon drivers' desired speed / speed limit
    platoon_speed_frac: Range = (0.85, 1.0)  # initial platoon speed / the ego's speed cap where it starts
    platoon_reach_m: float = 125.0  # [m] platoons reach this far ahead of and behind the ego
    max_per_platoon: int = 6  # vehicles per platoon side (ahead / behind) and lane
    adjacent_platoons: bool = True  # platoons in the lanes beside the ego's too
    fast_start_prob: float = 0.7  # the ego starts on one of the town's fastest roads, and mostly goes straight on
    fast_turn_weights: Tuple[float, float, float] = (4.0, 0.5, 0.5)  # (straight, left, right) there
    density_factor: float = 2.5  # x LogConfig.vehicle_density_per_km elsewhere
    inflow_factor: float = 3.0  # x LogConfig.inflow_rate_hz
    braking_lead_prob: float = 0.6  # per log: the ego's lead brakes 1-2 times
    brake_decel_mps2: Range = (2.0, 3.5)  # [m/s^2]
    brake_speed_frac: Range = (0.3, 0.7)  # speed after braking / before
    brake_hold_s: Range = (0.5, 3.0)  # [s]
    stop_and_go_prob: float = 0.35  # per log: the platoon's head stops and goes repeatedly
    stop_decel_mps2: Range = (1.5, 3.0)  # [m/s^2]
    stop_hold_s: Range = (2.0, 6.0)  # [s] standing
    go_s: Range = (6.0, 12.0)  # [s] driving between stops
    cut_in_prob: float = 0.6  # per log: a cut-in is set up (it happens when a car beside the ego meets the CutIn)
    cut_in_headway_s: Range = (0.6, 1.4)  # [s] accepted gap in front of the ego / the ego's speed
    cut_in_lane_change_s: Range = (2.5, 3.5)  # [s] duration of the cut-in's lane change
    cut_in_speed_frac: Range = (0.8, 0.92)  # cut-in driver's desired speed / the ego driver's
    cut_in_lead_headway_s: Range = (2.5, 4.0)  # [s] the ego's and the cut-in's leads start this far ahead
    cut_in_after_s: Range = (3.0, 6.0)  # [s] into the recording, the earliest time of the cut-in
    cut_in_lane_m: float = 160.0  # [m] the ego starts so that it enters a lane this long with a lane beside it
    cut_in_arrival_s: Range = (1.0, 4.0)  # [s] into the recording, when the ego enters that lane (about)
    event_window_s: Range = (6.0, 12.0)  # events start >= warm-up + [0] and end <= warm-up + duration - [1]
    # Platoon drivers and the ego follow with the improved IDM (``DriverParams.iidm``): their gap is s0 + v T
    # below their desired speed too, as in real dense traffic (plain IDM keeps ~2.5 s there).
    iidm: bool = True

    def __post_init__(self) -> None:
        for name in ("headway_s", "min_gap_m", "speed_factor", "platoon_speed_frac", "brake_decel_mps2",
                     "brake_speed_frac", "brake_hold_s", "stop_decel_mps2", "stop_hold_s", "go_s", "cut_in_headway_s",
                     "cut_in_lane_change_s", "cut_in_speed_frac", "cut_in_lead_headway_s", "cut_in_after_s",
                     "cut_in_arrival_s", "event_window_s"):
            lo, hi = getattr(self, name)
            if not 0.0 <= lo <= hi:
                raise ValueError(f"DenseTraffic.{name} must be an increasing non-negative range, got {(lo, hi)}")
        if self.headway_s[0] <= 0.0 or self.cut_in_headway_s[0] <= 0.0:
            raise ValueError(f"DenseTraffic headways must be > 0, got {self.headway_s}, {self.cut_in_headway_s}")
        for name in ("fast_start_prob", "braking_lead_prob", "stop_and_go_prob", "cut_in_prob"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"DenseTraffic.{name} must lie in [0, 1], got {getattr(self, name)}")
        if self.density_factor < 0 or self.inflow_factor < 0 or self.platoon_reach_m <= 0 or self.max_per_platoon < 0:
            raise ValueError("DenseTraffic: factors must be >= 0, platoon_reach_m > 0, max_per_platoon >= 0")


@dataclass
class DenseInfo:
    """What :func:`add_dense_traffic` placed (vehicle indices into ``World.vehicles``)."""

    platoon_speed_mps: float = 0.0
    ahead: List[int] = field(default_factory=list)  # ego's lane, nearest first
    behind: List[int] = field(default_factory=list)  # ego's lane, nearest first
    beside: List[int] = field(default_factory=list)  # adjacent lanes
    cut_in_planned: bool = False  # the world holds a cut-in plan (``World.cut_ins`` says whether it happened)
    cut_in_candidate: Optional[int] = None  # the car placed to cut in (another one may do it first)
    braking_lead: Optional[int] = None
    stop_and_go: Optional[int] = None
    lanes: List[int] = field(default_factory=list)  # lanes holding platoons (other traffic is not put there)


# ----------------------------------------------------------------------------------------------- pure helpers
def platoon_gaps_m(speed_mps: float, headways_s: Sequence[float], min_gaps_m: Sequence[float]) -> np.ndarray:
    """Bumper gaps [m] of a platoon at speed v: ``s0_k + v T_k`` (IDM's desired gap between equal speeds)."""
    return np.asarray(min_gaps_m, dtype=np.float64) + speed_mps * np.asarray(headways_s, dtype=np.float64)


def chain_ahead(front_m: float, gaps_m: Sequence[float], lengths_m: Sequence[float]) -> List[float]:
    """Centres (arc length) of vehicles placed one after the other ahead of a bumper at ``front_m``: vehicle k's
    rear is ``gaps_m[k]`` ahead of vehicle k-1's front."""
    out, front = [], float(front_m)
    for gap, length in zip(gaps_m, lengths_m):
        rear = front + float(gap)
        out.append(rear + 0.5 * float(length))
        front = rear + float(length)
    return out


def chain_behind(rear_m: float, gaps_m: Sequence[float], lengths_m: Sequence[float]) -> List[float]:
    """Centres of vehicles placed one behind the other behind a bumper at ``rear_m``: vehicle k's front is
    ``gaps_m[k]`` behind vehicle k-1's rear."""
    out, rear = [], float(rear_m)
    for gap, length in zip(gaps_m, lengths_m):
        front = rear - float(gap)
        out.append(front - 0.5 * float(length))
        rear = front - float(length)
    return out


def _preferred(m: SynthMap, connectors: Sequence[int]) -> Optional[int]:
    """Straight first, then the lowest fid; never a U-turn."""
    options = sorted((m.lane_connectors[c].turn_type != TURN_STRAIGHT, c) for c in connectors
                     if m.lane_connectors[c].turn_type != TURN_UTURN)
    return options[0][1] if options else None


def walk_lane_graph(m: SynthMap, lane_fid: int, lane_s_m: float, delta_m: float,
                    forced: Optional[Dict[int, int]] = None, snap_m: Optional[float] = None
                    ) -> Tuple[Optional[int], float, Dict[int, int], float]:
    """Move ``delta_m`` [m] along the lane graph from ``lane_s_m`` on ``lane_fid`` (backwards when negative).

    Forwards, a lane's next connector is ``forced[lane]`` where given, else straight first; backwards, the entering
    connector is straight first (never a U-turn). A point that falls on a connector is moved on (forwards: to
    ``snap_m`` into the lane after it; backwards: to ``snap_m`` before the end of the lane before it) when
    ``snap_m`` is given.

    :return: (lane fid, lane-local s, lane -> connector choices passed on the way, how much further the point was
        moved by snapping [m]); lane fid None when the point falls on a connector (no ``snap_m``) or the graph ends.
    """
    forced = forced or {}
    choices: Dict[int, int] = {}
    fid, s = lane_fid, float(lane_s_m) + float(delta_m)
    for _ in range(50):
        lane = m.lanes[fid]
        if 0.0 <= s <= lane.length_m:
            return fid, s, choices, 0.0
        if s > lane.length_m:
            conn = forced.get(fid) or _preferred(m, lane.successor_fids)
            if conn is None:
                return None, 0.0, choices, 0.0
            choices[fid] = conn
            s -= lane.length_m
            c = m.lane_connectors[conn]
            if s < c.length_m:
                if snap_m is None:
                    return None, 0.0, choices, 0.0
                return c.entry_lane_fid, snap_m, choices, c.length_m - s + snap_m
            s -= c.length_m
            fid = c.entry_lane_fid
        else:
            conn = _preferred(m, lane.predecessor_fids)
            if conn is None:
                return None, 0.0, choices, 0.0
            c = m.lane_connectors[conn]
            s += c.length_m
            fid = c.exit_lane_fid
            choices[fid] = conn
            if s > 0.0:
                if snap_m is None:
                    return None, 0.0, choices, 0.0
                return fid, m.lanes[fid].length_m - snap_m, choices, s + snap_m
            s += m.lanes[fid].length_m
    return None, 0.0, choices, 0.0


def route_choices(m: SynthMap, legs: Sequence[Leg]) -> Dict[int, int]:
    """lane -> connector taken next, along every leg of a plan (the first choice where a lane comes twice)."""
    out: Dict[int, int] = {}
    for leg in legs:
        for a, b in zip(leg.fids[:-1], leg.fids[1:]):
            if a in m.lanes and b in m.lane_connectors and a not in out:
                out[a] = b
    return out


def dense_spawns(m: SynthMap, spawns: Sequence[SpawnPoint], rng: np.random.Generator, cfg: DenseTraffic
                 ) -> Tuple[List[SpawnPoint], bool]:
    """The ego's start candidates in a dense log: on the town's fastest roads (with ``fast_start_prob``), else all
    of ``spawns``. :return: (candidates, whether they are on the fastest roads)"""
    out = list(spawns)
    if rng.random() < cfg.fast_start_prob:
        top = max(m.lanes[sp.lane_fid].speed_limit_mps for sp in out)
        on_top = [sp for sp in out if m.lanes[sp.lane_fid].speed_limit_mps >= 0.85 * top]
        if on_top:
            return on_top, True
    return out, False


def cut_in_entry(m: SynthMap, rng: np.random.Generator, cfg: DenseTraffic, fast: bool) -> Optional[int]:
    """A connector into a lane where a cut-in can happen: >= ``cut_in_lane_m`` long, bent at most
    ``CutIn.max_curvature``, with a lane beside it (on the fastest roads when ``fast``), entered without a light
    or stop sign (see :func:`~nuplan_pidimt.synth.traffic.planning.entry_into_long_lane`)."""
    return entry_into_long_lane(m, rng, cfg.cut_in_lane_m, CutIn.max_curvature, fastest=fast)


def start_speed_mps(m: SynthMap, lane_fid: int, s_m: float, speed_mps: float, decel_mps2: float = 2.0,
                    margin_m: float = 8.0) -> float:
    """``speed_mps``, or less where the vehicle could not otherwise stop at ``decel_mps2`` before the end of its
    lane (a light, stop line or yield may close the junction ahead): ``sqrt(2 b (remaining - margin))``."""
    remaining = m.lanes[lane_fid].length_m - s_m - margin_m
    return float(min(speed_mps, np.sqrt(2.0 * decel_mps2 * max(remaining, 0.0))))


# ----------------------------------------------------------------------------------------------- placement
#: ``add_vehicle(lane_fid, s_m, *, dims, v_mps, tune, forced, legs, change_start, min_sep_m)`` places one vehicle
#: (None where it does not fit); ``tune(params) -> params`` adjusts its drawn driver.
AddVehicle = Callable[..., Optional[SimVehicle]]
#: ``draw_dims() -> (length_m, width_m, height_m, long_vehicle)``
DrawDims = Callable[[], Tuple[float, float, float, bool]]


def braking_events(rng: np.random.Generator, cfg: DenseTraffic, window: Range) -> List[SpeedEvent]:
    """1-2 braking events of a lead, 12-20 s apart, starting inside ``window`` (simulation times)."""
    t0, t1 = window
    out: List[SpeedEvent] = []
    n = 1 + int(rng.random() < 0.5)
    t = float(rng.uniform(t0, max(t0, t0 + 0.5 * (t1 - t0))))
    for _ in range(n):
        if t > t1:
            break
        out.append(SpeedEvent(t, float(rng.uniform(*cfg.brake_decel_mps2)), float(rng.uniform(*cfg.brake_speed_frac)),
                              float(rng.uniform(*cfg.brake_hold_s))))
        t += 12.0 + float(rng.uniform(0.0, 8.0))
    return out


def stop_and_go_events(rng: np.random.Generator, cfg: DenseTraffic, window: Range, speed_mps: float
                       ) -> List[SpeedEvent]:
    """Stops of a platoon's head from ``window[0]`` on: brake to rest, stand ``stop_hold_s``, drive ``go_s``."""
    t0, t1 = window
    out: List[SpeedEvent] = []
    t = t0 + float(rng.uniform(0.0, 4.0))
    while t < t1:
        decel = float(rng.uniform(*cfg.stop_decel_mps2))
        hold = float(rng.uniform(*cfg.stop_hold_s))
        out.append(SpeedEvent(t, decel, 0.0, hold))
        t += speed_mps / decel + hold + float(rng.uniform(*cfg.go_s))
    return out


class _Placer:
    """Places platoon vehicles by lane-local arc length, keeping >= 2 m between bumpers on one lane."""

    def __init__(self, m: SynthMap, rng: np.random.Generator, cfg: DenseTraffic, add_vehicle: AddVehicle,
                 draw_dims: DrawDims, speed_mps: float) -> None:
        self.m, self.rng, self.cfg = m, rng, cfg
        self.add_vehicle, self.draw_dims = add_vehicle, draw_dims
        self.v = speed_mps
        self.occupied: Dict[int, List[Tuple[float, float]]] = {}  # lane -> (centre s, length)

    def occupy(self, lane: int, s_m: float, length_m: float) -> None:
        self.occupied.setdefault(lane, []).append((s_m, length_m))

    def fits(self, lane: int, s_m: float, length_m: float) -> bool:
        return all(abs(s_m - s2) >= 0.5 * (length_m + l2) + 2.0 for s2, l2 in self.occupied.get(lane, ()))

    def place(self, lane: int, s_m: float, dims, headway_s: float, min_gap_m: float, speed_factor: float,
              lane_change_s: Optional[float] = None, **kw) -> Optional[SimVehicle]:
        if not self.fits(lane, s_m, dims[0]):
            return None

        def tune(p: DriverParams) -> DriverParams:
            return replace(p, headway_s=headway_s, min_gap_m=min_gap_m, speed_factor=speed_factor,
                           lane_change_s=p.lane_change_s if lane_change_s is None else lane_change_s,
                           iidm=self.cfg.iidm)

        veh = self.add_vehicle(lane, s_m, dims=dims, v_mps=start_speed_mps(self.m, lane, s_m, self.v), tune=tune,
                               min_sep_m=3.0, **kw)
        if veh is not None:
            self.occupy(lane, s_m, veh.length_m)
        return veh

    def chain(self, lane0: int, bumper_s_m: float, ahead: bool, first: Optional[Tuple[float, float]],
              origin_s_m: float, route: Optional[Dict[int, int]], speed_factor: Optional[Range] = None) -> List[int]:
        """A platoon from the bumper at lane-local ``bumper_s_m`` of ``lane0`` (extended along the lane graph).

        Every gap is the follower's desired one, ``s0 + v T`` with the follower's own ``(T, s0)``: ahead, vehicle
        k's rear lies that far ahead of vehicle k-1's front (``first`` = the follower's ``(T, s0)`` for the first
        gap, e.g. the ego's); behind, vehicle k's front lies its own gap behind vehicle k-1's rear. Stops
        ``platoon_reach_m`` from ``origin_s_m``. Vehicles in the ego's lane get ``route``; ``speed_factor``
        replaces the configured range of desired speeds."""
        cfg = self.cfg
        out: List[int] = []
        bumper = float(bumper_s_m)
        follower = first
        for _ in range(cfg.max_per_platoon):
            t_h = float(self.rng.uniform(*cfg.headway_s))
            s0 = float(self.rng.uniform(*cfg.min_gap_m))
            factor = float(self.rng.uniform(*(speed_factor or cfg.speed_factor)))
            dims = self.draw_dims()
            length = dims[0]
            keeper = follower if (ahead and follower is not None) else (t_h, s0)  # who keeps this gap
            gap = float(platoon_gaps_m(self.v, [keeper[0]], [keeper[1]])[0])
            centre = (chain_ahead(bumper, [gap], [length]) if ahead else chain_behind(bumper, [gap], [length]))[0]
            bumper = centre + (0.5 if ahead else -0.5) * length
            follower = (t_h, s0)
            if abs(centre - origin_s_m) > cfg.platoon_reach_m:
                break
            lane, s, choices, shift = walk_lane_graph(self.m, lane0, 0.0, centre, forced=route,
                                                      snap_m=0.5 * length + 3.0)
            if lane is None:
                continue
            centre += shift if ahead else -shift
            bumper = centre + (0.5 if ahead else -0.5) * length
            if abs(centre - origin_s_m) > cfg.platoon_reach_m:
                break
            forced = dict(route or {})
            forced.update(choices)
            veh = self.place(lane, s, dims, t_h, s0, factor, forced=forced if route is not None or choices else None)
            if veh is not None:
                out.append(veh.idx)
        return out


def add_dense_traffic(m: SynthMap, world, ego: SimVehicle, ego_legs: Sequence[Leg], start: SpawnPoint,
                      rng: np.random.Generator, cfg: DenseTraffic, add_vehicle: AddVehicle, draw_dims: DrawDims,
                      light_conns: set, warmup_s: float, duration_s: float, want_cut_in: bool,
                      cut_lane: Optional[int] = None) -> DenseInfo:
    """Place platoons, a cut-in and speed events around ``ego`` (see the module docstring); ``ego`` starts at the
    platoon speed.

    :param world: the :class:`~nuplan_pidimt.synth.traffic.world.World` the vehicles are added to.
    :param want_cut_in: this log gets a cut-in (drawn by the caller).
    :param cut_lane: a long lane with a lane beside it on the ego's route (see :func:`cut_in_entry`), where the
        cut-in is set up.
    """
    info = DenseInfo()
    v_p = float(rng.uniform(*cfg.platoon_speed_frac)) * ego.path.value_at(ego.v_cap, 1.0)
    info.platoon_speed_mps = v_p
    ego.v = ego.prev_v = start_speed_mps(m, start.lane_fid, start.s_m + ego.front_m, v_p)
    ego.params = replace(ego.params, iidm=cfg.iidm)
    route = route_choices(m, ego_legs)
    placer = _Placer(m, rng, cfg, add_vehicle, draw_dims, v_p)
    placer.occupy(start.lane_fid, start.s_m + ego.ref_to_center_m, ego.length_m)
    window = (warmup_s + cfg.event_window_s[0], warmup_s + duration_s - cfg.event_window_s[1])

    # 1. a cut-in: a car from the lane beside the ego changes in just ahead of it, once, during the recording (the
    #    world picks whichever car first meets the CutIn conditions). One candidate is placed so that it drives into
    #    the lane beside ``cut_lane`` a little ahead of the ego and a little slower; the ego's platoon keeps room.
    lead_headway = ego.params.headway_s
    ahead_factor = cfg.speed_factor
    beside_factor = cfg.speed_factor
    if want_cut_in:
        # the lanes beside drive a little slower, so that their cars pass through the cut-in window one by one
        beside_factor = tuple(ego.params.speed_factor * f for f in cfg.cut_in_speed_frac)
        world.cut_in_plan = CutIn(target_idx=ego.idx, headway_s=cfg.cut_in_headway_s,
                                  not_before_s=warmup_s + float(rng.uniform(*cfg.cut_in_after_s)),
                                  lane_change_s=float(rng.uniform(*cfg.cut_in_lane_change_s)))
        info.cut_in_planned = True
        lead_headway = float(rng.uniform(*cfg.cut_in_lead_headway_s))
        ahead_factor = (max(cfg.speed_factor[0], ego.params.speed_factor),
                        max(cfg.speed_factor[1], ego.params.speed_factor))
        seg = next((g for g in ego.path.segments if g.fid == cut_lane), None)
        beside = [a for a in m.adjacent_lanes(cut_lane) if a is not None] if cut_lane is not None else []
        if seg is not None and beside:
            side = beside[int(rng.integers(len(beside)))]
            dims = draw_dims()
            ahead_m = (v_p * float(rng.uniform(cfg.cut_in_headway_s[1], cfg.cut_in_headway_s[1] + 0.8))
                       + ego.front_m + 0.5 * dims[0])
            lane, s, choices, _ = walk_lane_graph(m, side, 0.0, ahead_m - seg.s0_m, snap_m=0.5 * dims[0] + 3.0)
            if lane is not None:
                factor = ego.params.speed_factor * float(rng.uniform(*cfg.cut_in_speed_frac))
                veh = placer.place(lane, s, dims, float(rng.uniform(*cfg.headway_s)),
                                   float(rng.uniform(*cfg.min_gap_m)), factor, forced=choices)
                info.cut_in_candidate = None if veh is None else veh.idx

    # 2. the ego's lane: a platoon ahead (on the ego's route) and one behind (entering it)
    info.ahead = placer.chain(start.lane_fid, start.s_m + ego.front_m, True, (lead_headway, ego.params.min_gap_m),
                              start.s_m, route, speed_factor=ahead_factor)
    info.behind = placer.chain(start.lane_fid, start.s_m - ego.rear_m, False, None, start.s_m, route)

    # 3. platoons in the lanes beside the ego, shifted by a random part of a gap
    if cfg.adjacent_platoons:
        for side in (a for a in m.adjacent_lanes(start.lane_fid) if a is not None):
            shift = float(rng.uniform(0.0, v_p * cfg.headway_s[1]))
            info.beside += placer.chain(side, start.s_m + shift, True, None, start.s_m, None,
                                        speed_factor=beside_factor)
            info.beside += placer.chain(side, start.s_m + shift - 7.0, False, None, start.s_m, None,
                                        speed_factor=beside_factor)

    # 4. speed events: the ego's lead brakes; the head of its platoon stops and goes
    if info.ahead and rng.random() < cfg.braking_lead_prob:
        info.braking_lead = info.ahead[0]
        world.vehicles[info.braking_lead].speed_events = braking_events(rng, cfg, window)
    if len(info.ahead) >= 2 and rng.random() < cfg.stop_and_go_prob:
        info.stop_and_go = info.ahead[-1]
        world.vehicles[info.stop_and_go].speed_events = stop_and_go_events(rng, cfg, window, v_p)
    info.lanes = sorted(placer.occupied)
    return info
