"""A small microscopic traffic simulator on a :class:`SynthMap`, run at 20 Hz, that produces nuPlan-like logs.

Every vehicle (the expert ego included) follows a smooth :class:`DrivePath` along its lane-graph route and
chooses its longitudinal acceleration as the minimum of IDM-style terms (Treiber's Intelligent Driver Model):

* free road towards a speed cap ``v_cap(s)`` = min(lane speed limit x desire, sqrt(a_lat_max / |curvature|)),
  pre-braked backwards at ``b_plan`` so that curves and lower limits are approached smoothly;
* the lead vehicle in the same lane (or changing into it);
* a virtual stopped obstacle at a stop line when the vehicle may not enter the next connector: red light or
  yellow it can stop for, stop sign (full stop first, then first come first served), or a conflicting connector
  reserved by another vehicle;
* a virtual obstacle before a crosswalk while a pedestrian crosses it;
* the end of the path (ego) or a pending lane change that has not found a gap yet;
* road works (``World.blocked``) closing a lane: a stopped obstacle where they start, for a path still on that
  lane there (plans change lanes before them);
* scripted speed events (:class:`SpeedEvent`, dense traffic only): a lead that brakes to a lower speed or to a
  stop, holds it, and drives on.

A world with a :class:`CutIn` plan (dense traffic) has one vehicle beside the target (the ego) change into the
target's lane when the gap it leaves in front of the target lies in a time-headway window (smaller than the
ordinary gap acceptance asks for).

The acceleration is jerk-limited, so speed profiles are smooth; headings, yaw rates and lateral accelerations
come from the path's curvature. Connector reservations make crossing movements mutually exclusive, lights of
each signalised intersection cycle through conflict-free phases (green -> yellow -> all-red), pedestrians only
step onto a crosswalk when no vehicle is inside its stopping envelope, and vehicles yield to them.

Each vehicle's per-step "binding constraint" (:data:`REASONS`) is recorded so that the tagger can tell *why*
the ego stopped (pedestrian, light, lead ...), from the simulated state.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence, Set, Tuple

import numpy as np
from shapely.geometry import LineString, Point

from nuplan_pidimt.synth.map_model import LaneConnector, SynthMap
from nuplan_pidimt.synth.traffic.path import DrivePath, PathSegment, lane_change_polyline, route_polyline

LANE_CHANGE_MIN_LANE_M = 70.0  # [m] lanes shorter than this never host a planned lane change
LANE_CHANGE_MAX_CURVATURE = 0.004  # [1/m] nor lanes bent more than this anywhere (the lateral blend stays smooth)

DT_S = 0.1  # [s] simulation step; the log's 20 Hz frames are the step ends and their midpoints
FRAMES_PER_STEP = 2
SOFT_STOP_SPEED_MPS = 1.2  # [m/s] below this, braking to a stop is limited to SOFT_STOP_RATE_HZ * v
SOFT_STOP_RATE_HZ = 1.5  # [1/s]
STOP_DECEL_MPS2 = 1.3  # [m/s^2] planned deceleration towards stop lines
STOP_CREEP_RATE_HZ = 0.8  # [1/s] final approach v = k * d
STOP_TAU_S = 0.6  # [s]
CONFLICT_SHRINK_M = 0.3  # [m]
YELLOW_GO_DECEL_MPS2 = 2.0  # [m/s^2] on yellow, go on when stopping would need more than this
CROSSWALK_STOP_GAP_M = 2.5  # [m] front bumper to crosswalk edge when yielding (room for tracking error)

# binding-constraint codes
R_FREE, R_LEAD, R_LIGHT, R_STOP_SIGN, R_YIELD, R_PEDESTRIAN, R_END, R_LANE_CHANGE = range(8)
REASONS = ("free", "lead", "light", "stop_sign", "yield", "pedestrian", "end", "lane_change")

# Pacifica (the devkit's ego): rear axle -> front bumper / rear bumper [m]
EGO_LENGTH_M = 5.176
EGO_WIDTH_M = 2.297
EGO_HEIGHT_M = 1.777
EGO_REAR_AXLE_TO_CENTER_M = 1.461


@dataclass(frozen=True)
class DriverParams:
    """IDM + comfort parameters of one driver."""

    a_max_mps2: float = 1.4  # [m/s^2] comfortable acceleration
    b_comf_mps2: float = 2.0  # [m/s^2] comfortable deceleration (IDM b)
    b_plan_mps2: float = 1.0  # [m/s^2] deceleration used to pre-brake the speed cap profile
    headway_s: float = 1.5  # [s] IDM T
    min_gap_m: float = 2.5  # [m] IDM s0
    stop_gap_m: float = 1.0  # [m] distance kept to stop lines / crosswalks
    jerk_max_mps3: float = 2.5  # [m/s^3] jerk limit in normal driving
    jerk_emergency_mps3: float = 6.0  # [m/s^3] jerk limit when braking harder than b_comf
    a_min_mps2: float = -4.0  # [m/s^2] hardest braking
    a_lat_max_mps2: float = 2.0  # [m/s^2] curve speed
    speed_factor: float = 0.92  # fraction of the speed limit the driver wants
    lane_change_s: float = 4.5  # [s] duration of a lane change
    # Improved IDM (Treiber & Kesting, Traffic Flow Dynamics, 2013, sec. 11.3.3): in steady following below the
    # desired speed the gap is s0 + v T whatever the speed (plain IDM's grows as v nears v0). Dense traffic only.
    iidm: bool = False

    def __post_init__(self) -> None:
        for name in ("a_max_mps2", "b_comf_mps2", "b_plan_mps2", "headway_s", "jerk_max_mps3",
                     "a_lat_max_mps2", "speed_factor", "lane_change_s"):
            if getattr(self, name) <= 0:
                raise ValueError(f"DriverParams.{name} must be > 0, got {getattr(self, name)}")


EVENT_TAU_S = 0.5  # [s] a speed event tracks its target speed with this time constant


@dataclass
class SpeedEvent:
    """A scripted slow-down of one vehicle (a braking lead; with ``speed_frac=0`` a stop of stop-and-go traffic).

    From ``t0_s`` (simulation time) the vehicle brakes at up to ``decel_mps2`` towards ``speed_frac`` x its speed at
    ``t0_s``, holds that speed for ``hold_s`` once reached, then drives as before. Only ever lowers the acceleration
    the other terms ask for, so a vehicle braking for an event still respects its leader and stop lines.
    """

    t0_s: float
    decel_mps2: float
    speed_frac: float
    hold_s: float
    v_target_mps: Optional[float] = None  # set when the event starts
    t_reached_s: Optional[float] = None  # when the target speed was reached
    done: bool = False

    def __post_init__(self) -> None:
        if self.decel_mps2 <= 0 or not 0.0 <= self.speed_frac < 1.0 or self.hold_s < 0:
            raise ValueError(f"SpeedEvent needs decel_mps2 > 0, 0 <= speed_frac < 1, hold_s >= 0, got "
                             f"{self.decel_mps2}, {self.speed_frac}, {self.hold_s}")


@dataclass(frozen=True)
class CutIn:
    """A planned cut-in in front of vehicle ``target_idx`` (the ego), set on a :class:`World` (``cut_in_plan``).

    From ``not_before_s`` on, whenever the target drives on a lane (not changing lanes), the world looks at the
    vehicles on the lanes beside it (same roadblock): the first one (by index) whose lane is straight and long
    enough for a change, for which the target is the nearest vehicle behind on the target's lane, that would leave
    a bumper gap ``g`` in front of the target with ``headway_s[0] <= g / v_target <= headway_s[1]`` and ``g >=
    min_gap_m``, and that finds at least ``front_gap_m + front_headway_s * v`` free ahead, changes into the
    target's lane (over ``lane_change_s`` seconds; default its own) and follows the target's route from there.
    The cutting vehicle's lane may bend (``max_curvature``), and it must not be much slower than the target
    (``min_speed_frac``). One cut-in per plan.
    """

    target_idx: int
    headway_s: Tuple[float, float]
    not_before_s: float = 0.0
    min_gap_m: float = 5.0
    front_gap_m: float = 4.0
    front_headway_s: float = 0.4
    lane_change_s: Optional[float] = None
    max_curvature: float = 0.01  # [1/m] of the cutting vehicle's lane (lane changes of the plans: 0.004)
    min_speed_frac: float = 0.7  # the cutting vehicle drives at least this fraction of the target's speed

    def __post_init__(self) -> None:
        lo, hi = self.headway_s
        if not 0.0 < lo <= hi:
            raise ValueError(f"CutIn.headway_s must be an increasing positive range, got {self.headway_s}")


@dataclass
class ControlPoint:
    """Where the path enters connector ``fid`` (path arc length ``s_m``), and how entry is controlled."""

    fid: int
    s_m: float
    s_end_m: float
    kind: str  # 'light' | 'stop' | 'yield' | 'free'


@dataclass
class Leg:
    """Graph-connected lane fids; consecutive legs are joined by a lane change to an adjacent lane."""

    fids: List[int]


def lane_max_curvature(m: SynthMap, fid: int) -> float:
    """Largest |curvature| [1/m] of a lane baseline (finite differences on its vertices)."""
    pts = m.lanes[fid].baseline
    if pts.shape[0] < 3:
        return 0.0
    d = np.diff(pts, axis=0)
    h = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    ds = np.linalg.norm(d, axis=1)
    return float(np.max(np.abs(np.diff(h)) / np.maximum(0.5 * (ds[1:] + ds[:-1]), 1e-6)))


def _iidm_accel(v: float, v0: float, z: float, a: float, b: float, delta: float = 4.0) -> float:
    """Improved IDM acceleration [m/s^2] (Treiber & Kesting 2013, eq. 11.26) at speed ``v`` with desired speed
    ``v0`` and ``z = s*(v, dv) / gap``."""
    if v <= v0:
        a_free = a * (1.0 - (v / v0) ** delta)
        if z >= 1.0:
            return a * (1.0 - z * z)
        return a_free * (1.0 - z ** (2.0 * a / a_free)) if a_free > 1e-9 else 0.0
    a_free = -b * (1.0 - (v0 / v) ** (a * delta / b))
    if z >= 1.0:
        return a_free + a * (1.0 - z * z)
    return a_free


class SimVehicle:
    """One vehicle (or bicycle, or the ego) driving a plan of legs."""

    def __init__(self, world: "World", idx: int, category: str, length_m: float, width_m: float,
                 height_m: float, legs: List[Leg], start_s_m: float, v_mps: float, params: DriverParams,
                 is_ego: bool = False, ref_to_center_m: float = 0.0,
                 change_start_lane_s: Optional[Dict[int, float]] = None) -> None:
        self.world = world
        self.idx = idx
        self.category = category
        self.length_m = length_m
        self.width_m = width_m
        self.height_m = height_m
        self.params = params
        self.is_ego = is_ego
        self.ref_to_center_m = ref_to_center_m  # ego: rear axle -> box centre
        self.front_m = ref_to_center_m + 0.5 * length_m
        self.rear_m = 0.5 * length_m - ref_to_center_m
        self.legs = legs
        self.leg_index = 0
        self.v = float(v_mps)
        self.a = 0.0
        self.prev_s, self.prev_v, self.prev_a = 0.0, self.v, 0.0
        self.active = True
        self.reserved: Set[int] = set()
        self.committed: Set[int] = set()
        self.stopped_since: Dict[int, float] = {}
        self.lane_change_events: List[Tuple[float, int, int]] = []  # (time, from fid, to fid)
        self.change_start_lane_s = dict(change_start_lane_s or {})  # leg index -> earliest lane-local s
        self.route_history: List[int] = []  # every lane / connector the vehicle's paths covered, in order
        self.speed_events: List[SpeedEvent] = []  # scripted slow-downs, by start time (dense traffic)
        self._build_path(legs[0].fids, start_s_m)
        self.s = 0.0

    # ------------------------------------------------------------------------------------------ path
    def _build_path(self, fids: Sequence[int], start_s_m: float, change_to: Optional[Sequence[int]] = None,
                    change_length_m: float = 0.0) -> None:
        m = self.world.map
        if change_to is None:
            xy, segs = route_polyline(m, fids, start_s_m)
            path = DrivePath(xy, segs)
            shadow: List[PathSegment] = []
        else:
            xy, segs = lane_change_polyline(m, fids, change_to, start_s_m, 0.5, change_length_m)
            path = DrivePath(xy, segs)
            # during the change the vehicle also occupies the other lane
            shadow = []
            b0 = segs[0]
            mid = 0.5 + 0.5 * change_length_m
            end = 0.5 + change_length_m
            to_seg = next((g for g in segs if g.fid == change_to[0]), None)
            if to_seg is None:
                raise ValueError(f"lane change onto {change_to[0]} does not reach that lane")
            shadow.append(PathSegment(change_to[0], 0.0, mid, to_seg.lane_s0_m - to_seg.s0_m))
            shadow.append(PathSegment(b0.fid, mid, end, b0.lane_s0_m + mid))
        self.path = path
        self.shadow = shadow
        for g in path.segments:
            if not self.route_history or self.route_history[-1] != g.fid:
                if g.fid not in self.route_history[-3:]:
                    self.route_history.append(g.fid)
        self.offsets = path.fid_offsets()
        self.spans: Dict[int, Tuple[float, float]] = {}  # fid -> path arc lengths it covers (strict leaders)
        for g in list(path.segments) + list(shadow):  # a lane change covers both lanes while it lasts
            lo, hi = self.spans.get(g.fid, (g.s0_m, g.s1_m))
            self.spans[g.fid] = (min(lo, g.s0_m), max(hi, g.s1_m))
        self.path_fids = [g.fid for g in path.segments]
        self._build_profile()
        self._build_controls()
        self._build_crosswalks()

    def _build_profile(self) -> None:
        m = self.world.map
        p = self.params
        path = self.path
        limit = np.empty_like(path.s)
        for g in path.segments:
            obj = m.lane_or_connector(g.fid)
            sel = (path.s >= g.s0_m - 1e-6) & (path.s < g.s1_m + 1e-6)
            limit[sel] = obj.speed_limit_mps
        limit[path.s >= path.segments[-1].s1_m] = m.lane_or_connector(path.segments[-1].fid).speed_limit_mps
        cap = limit * p.speed_factor
        curve_cap = np.sqrt(p.a_lat_max_mps2 / np.maximum(np.abs(path.curvature), 1e-4))
        cap = np.minimum(cap, curve_cap)
        cap = np.maximum(cap, 1.5)
        # backward pass: approach every lower cap at b_plan at most, i.e.
        # cap(s)^2 <= min_{s' >= s} cap(s')^2 + 2 b (s' - s)   (a reversed running minimum)
        key = cap ** 2 + 2.0 * p.b_plan_mps2 * path.s
        run_min = np.minimum.accumulate(key[::-1])[::-1]
        self.v_cap = np.sqrt(np.maximum(run_min - 2.0 * p.b_plan_mps2 * path.s, 0.0))

    def _build_controls(self) -> None:
        w = self.world
        self.controls: List[ControlPoint] = []
        for g in self.path.segments:
            if g.fid not in w.map.lane_connectors or g.s0_m < 0.5:
                continue
            if g.fid in w.light_connectors:
                kind = "light"
            elif w.map.lane_connectors[g.fid].stop_sign_fids:
                kind = "stop"
            elif w.conflicts.get(g.fid):
                kind = "yield"
            else:
                continue
            self.controls.append(ControlPoint(g.fid, g.s0_m, g.s1_m, kind))

    def _build_crosswalks(self) -> None:
        """Path arc-length spans of the crosswalks the path crosses (from per-lane spans cached per map)."""
        w = self.world
        self.crosswalk_spans: List[Tuple[int, float, float]] = []
        for g in self.path.segments:
            for cw_fid, l0, l1 in w.lane_crosswalk_spans(g.fid):
                s0 = g.s0_m + (l0 - g.lane_s0_m) * self.path.scale
                s1 = g.s0_m + (l1 - g.lane_s0_m) * self.path.scale
                if s1 < g.s0_m - 0.5 or s0 > g.s1_m + 0.5:
                    continue
                self.crosswalk_spans.append((cw_fid, s0, s1))

    # ------------------------------------------------------------------------------------------ state
    def pose(self) -> Tuple[float, float, float, float]:
        """(x, y, heading, curvature) of the reference point (ego: rear axle; others: box centre)."""
        x, y, h, k = self.path.interp(np.array([self.s]))
        return float(x[0]), float(y[0]), float(h[0]), float(k[0])

    def occupancy(self) -> List[Tuple[int, float]]:
        """(fid, lane-local arc length of the reference point) of every lane the vehicle occupies."""
        out = []
        g = self.path.segment_at(self.s)
        out.append((g.fid, g.lane_s0_m + (self.s - g.s0_m) / self.path.scale))
        for sh in self.shadow:
            if sh.s0_m <= self.s < sh.s1_m:
                out.append((sh.fid, sh.lane_s0_m + (self.s - sh.s0_m)))
        return out

    def current_fid(self) -> int:
        return self.path.segment_at(self.s).fid

    def in_lane_change(self) -> bool:
        return any(sh.s0_m <= self.s < sh.s1_m for sh in self.shadow)

    # ------------------------------------------------------------------------------------------ control
    def _idm(self, gap_m: float, v_lead: float, v0: float, s0: float) -> float:
        p = self.params
        v = self.v
        s_star = s0 + max(0.0, v * p.headway_s + v * (v - v_lead) / (2.0 * math.sqrt(p.a_max_mps2 * p.b_comf_mps2)))
        gap = max(gap_m, 0.05)
        if p.iidm:
            return _iidm_accel(v, max(v0, 0.1), s_star / gap, p.a_max_mps2, p.b_comf_mps2)
        return p.a_max_mps2 * (1.0 - (v / max(v0, 0.1)) ** 4 - (s_star / gap) ** 2)

    def _free(self, v0: float) -> float:
        p = self.params
        return p.a_max_mps2 * (1.0 - (self.v / max(v0, 0.1)) ** 4)

    def _stop_term(self, s_line_front: float, v0: float) -> float:
        """Acceleration to stop the front bumper at path arc length ``s_line_front``.

        Tracks the speed profile v_t(d) = min(sqrt(2 b d), k d) of the remaining distance d with time constant
        tau: braking at ~b from afar, then an exponential creep to rest, so stops end without a jolt.
        """
        gap = s_line_front - (self.s + self.front_m)
        if gap < 0.0:
            return -self.v / STOP_TAU_S  # overshot a line it may not pass: stop where it is
        d = gap
        v_t = min(math.sqrt(2.0 * STOP_DECEL_MPS2 * d), STOP_CREEP_RATE_HZ * d)
        return (v_t - self.v) / STOP_TAU_S

    def decide(self, t_s: float) -> Tuple[float, int]:
        """Desired acceleration [m/s^2] and binding-constraint code for this step: the lowest of the free-road
        term and the terms of every constraint (ties keep the earlier one)."""
        v0 = self.path.value_at(self.v_cap, self.s + 1.0)
        best, reason = self._free(v0), R_FREE
        front = self.s + self.front_m
        # 1. leaders (same lane, or changing into it)
        best, reason = _tighter(best, reason, self._leader_term(v0))
        # 2. controlled connectors ahead
        best, reason = _tighter(best, reason, self._control_term(front, v0, t_s))
        # 3. crosswalks with pedestrians
        for term in self._crosswalk_terms(front, v0):
            best, reason = _tighter(best, reason, term)
        # 4. lane change still pending / end of path
        pending = self.leg_index + 1 < len(self.legs)
        best, reason = _tighter(best, reason, self._path_end_term(front, v0, pending))
        # 5. road works closing a lane ahead (a stopped obstacle where they start)
        if self.world.blocked:
            best, reason = _tighter(best, reason, (self._works_term(v0, front), R_LANE_CHANGE if pending else R_LEAD))
        # 6. scripted slow-downs (dense traffic; the reason stays the one binding before)
        if self.speed_events:
            best, reason = _tighter(best, reason, (self._event_term(t_s), None))
        return best, reason

    def _leader_term(self, v0: float) -> Optional[Tuple[float, int]]:
        """IDM following the nearest vehicle ahead (None when there is none)."""
        lead_gap, lead_v = self.world.leader_of(self)
        if lead_gap is None:
            return None
        return self._idm(lead_gap, lead_v, v0, self.params.min_gap_m), R_LEAD

    def _control_term(self, front: float, v0: float, t_s: float) -> Optional[Tuple[float, int]]:
        """Stop before the first controlled connector ahead it may not enter (with the reason); None when it may
        go on. Releases the connectors passed and commits to those it enters."""
        for cp in self.controls:
            if cp.s_end_m < self.s - self.rear_m:
                self.reserved.discard(cp.fid)
                self.committed.discard(cp.fid)
                continue
            if cp.fid in self.committed:
                continue
            dist = cp.s_m - front
            if dist > 80.0:
                break
            allowed, why = self.world.may_enter(self, cp, dist, t_s)
            if allowed and dist < 0.3:
                self.committed.add(cp.fid)
                continue
            if not allowed:
                # nothing beyond a closed stop line matters
                return self._stop_term(cp.s_m - (1.2 if cp.kind == "stop" else 0.5), v0), why
        return None

    def _crosswalk_terms(self, front: float, v0: float) -> List[Tuple[float, int]]:
        """Stops before the crosswalks ahead (within 60 m, not yet entered) that pedestrians are on."""
        out = []
        for fid, s_in, s_out in self.crosswalk_spans:
            if s_out < self.s - self.rear_m or s_in - front > 60.0:
                continue
            if front > s_in - 0.3:
                continue  # already on it: clear it
            if self.world.crosswalk_busy(fid):
                out.append((self._stop_term(s_in - CROSSWALK_STOP_GAP_M, v0), R_PEDESTRIAN))
        return out

    def _path_end_term(self, front: float, v0: float, pending: bool) -> Optional[Tuple[float, int]]:
        """Stop at the end of the path within 80 m when a lane change is still ``pending`` there (or for the ego,
        whose plan must not run out); None otherwise."""
        if (pending or self.is_ego) and self.path.length_m - front < 80.0:
            s_end = self.path.length_m - (3.0 if pending else 0.5)
            return self._stop_term(s_end, v0), (R_LANE_CHANGE if pending else R_END)
        return None

    def _works_term(self, v0: float, front: float) -> Optional[float]:
        """Stop before road works on a lane the path still runs along where they start (None when none ahead)."""
        for g in self.path.segments:
            works = self.world.blocked.get(g.fid)
            if works is None or g.lane_s0_m > works[0]:
                continue
            s_works = g.s0_m + (works[0] - g.lane_s0_m) * self.path.scale
            if s_works > g.s1_m + 0.1 or s_works < front - 2.0 or s_works - front > 80.0:
                continue  # the path leaves the lane before them, has passed them, or they are far
            return self._stop_term(s_works - 1.0, v0)
        return None

    def _event_term(self, t_s: float) -> Optional[float]:
        """Acceleration asked for by the running :class:`SpeedEvent` (None when none runs)."""
        for ev in self.speed_events:
            if ev.done:
                continue
            if t_s < ev.t0_s:
                return None
            if ev.v_target_mps is None:
                ev.v_target_mps = self.v * ev.speed_frac
            if ev.t_reached_s is None and self.v <= ev.v_target_mps + 0.3:
                ev.t_reached_s = t_s
            if ev.t_reached_s is not None and t_s - ev.t_reached_s >= ev.hold_s:
                ev.done = True
                continue
            return max(-ev.decel_mps2, (ev.v_target_mps - self.v) / EVENT_TAU_S)
        return None

    def step(self, a_des: float) -> None:
        p = self.params
        self.prev_s, self.prev_v, self.prev_a = self.s, self.v, self.a
        if a_des < 0.0 and (a_des > -p.b_comf_mps2 or self.v < 0.6) and self.v < SOFT_STOP_SPEED_MPS:
            # soft stop: deceleration fades out with speed, so the car comes to rest without a jolt
            a_des = max(a_des, -SOFT_STOP_RATE_HZ * self.v)
            if self.v < 0.05:
                a_des = max(a_des, -self.v / DT_S)
        j = p.jerk_emergency_mps3 if a_des < -p.b_comf_mps2 else p.jerk_max_mps3
        a = min(max(a_des, self.a - j * DT_S), self.a + j * DT_S)
        a = min(max(a, p.a_min_mps2), p.a_max_mps2)
        v_new = self.v + a * DT_S
        if v_new < 0.0:
            # come to rest within the step, acceleration released smoothly (creep stop)
            a = -self.v / DT_S if self.v > 0 else 0.0
            a = max(a, p.a_min_mps2)
            v_new = 0.0
            if self.v <= 1e-6:
                a = min(max(0.0, self.a - j * DT_S), 0.0) if self.a < 0 else 0.0
        self.s += max(0.0, self.v * DT_S + 0.5 * a * DT_S * DT_S)
        self.v = v_new
        self.a = a

    def mid_state(self) -> Tuple[float, float, float]:
        """(s, v, a) half-way through the last step (the log's odd 20 Hz frame)."""
        h = 0.5 * DT_S
        if self.prev_v + self.a * h < 0.0 or self.v == 0.0 and self.prev_v == 0.0:
            s_mid = self.prev_s + 0.5 * (self.s - self.prev_s)
            return s_mid, 0.5 * (self.prev_v + self.v), 0.5 * (self.prev_a + self.a)
        s_mid = self.prev_s + self.prev_v * h + 0.5 * self.a * h * h
        return min(max(s_mid, self.prev_s), self.s), self.prev_v + self.a * h, 0.5 * (self.prev_a + self.a)

    # ------------------------------------------------------------------------------------------ lane change
    def _abandon_lane_change(self, lane_fid: int, lane_s: float) -> None:
        """No gap came in time: keep the current lane and re-plan the route from it."""
        legs = self.world.replanner(lane_fid) if self.world.replanner is not None else [Leg([lane_fid])]
        self.legs = legs
        self.leg_index = 0
        self.change_start_lane_s = {}
        self._build_path(legs[0].fids, lane_s)
        self.s = 0.0
        self.reserved.clear()
        self.committed.clear()

    def try_lane_change(self, t_s: float) -> None:
        """If the next leg starts on the lane beside the current one and the gap is safe, start the change."""
        if self.leg_index + 1 >= len(self.legs) or self.in_lane_change():
            return
        m = self.world.map
        g = self.path.segment_at(self.s)
        cur = g.fid
        nxt = self.legs[self.leg_index + 1].fids
        if cur != self.legs[self.leg_index].fids[-1] or cur not in m.lanes:
            return
        lane = m.lanes[cur]
        # exact lane-local position (projection), so that the rebuilt path starts where the vehicle is
        x, y, _, _ = self.pose()
        lane_s = float(LineString(lane.baseline).project(Point(x, y)))
        length = max(25.0, min(60.0, self.v * self.params.lane_change_s))
        lane_end = lane.length_m
        works = self.world.blocked.get(cur) if self.world.blocked else None
        if works is not None and lane_s < works[0]:
            lane_end = works[0]  # the change must be over before the road works
        if lane_end - lane_s < length + 4.0:
            if lane_end - lane_s < 16.0:
                if lane_end == lane.length_m:
                    self._abandon_lane_change(cur, lane_s)
                    return
                length = max(lane_end - lane_s - 2.0, 8.0)  # at the works: squeeze out slowly, never give up
            else:
                length = lane_end - lane_s - 4.0
        if lane_s < self.change_start_lane_s.get(self.leg_index, 0.0):
            return
        if not self.world.lane_change_gap_ok(self, nxt[0], lane_s):
            return
        target = m.lanes.get(nxt[0])
        if target is None or target.length_m < lane_s + length + 3.0:
            self._abandon_lane_change(cur, lane_s)
            return
        self._start_change(cur, lane_s, nxt, length, t_s)

    def _start_change(self, cur: int, lane_s: float, nxt: Sequence[int], length: float, t_s: float) -> bool:
        """Rebuild the path as a change from lane ``cur`` (at ``lane_s``) onto the route ``nxt`` (the next leg)."""
        old = (self.path, self.shadow, self.offsets, self.path_fids, self.v_cap, self.controls,
               self.crosswalk_spans, self.spans)
        try:
            self._build_path([cur], lane_s, change_to=nxt, change_length_m=length)
        except ValueError:
            (self.path, self.shadow, self.offsets, self.path_fids, self.v_cap, self.controls,
             self.crosswalk_spans, self.spans) = old
            self._abandon_lane_change(cur, lane_s)
            return False
        self.lane_change_events.append((t_s, cur, nxt[0]))
        self.leg_index += 1
        self.s = 0.0
        self.reserved.clear()
        self.committed.clear()
        return True

    def try_cut_in(self, ci: CutIn, t_s: float) -> Optional[float]:
        """Cut in as :class:`CutIn` ``ci`` describes, if its conditions hold now; the gap left [m] when started."""
        w = self.world
        m = w.map
        target = w.vehicles[ci.target_idx]
        if self.in_lane_change() or self.leg_index + 1 < len(self.legs) or self.v < ci.min_speed_frac * target.v:
            return None
        g = self.path.segment_at(self.s)
        cur, t_fid = g.fid, target.current_fid()
        if cur not in m.lanes or t_fid not in m.adjacent_lanes(cur):
            return None
        # cheap checks first (lane-local s of the path; the exact projection only when they pass)
        lane = m.lanes[cur]
        cache = map_cache(m)
        lengths = cache.setdefault("lane_length", {})
        for f in (cur, t_fid):
            if f not in lengths:
                lengths[f] = m.lanes[f].length_m
        length = max(25.0, min(60.0, self.v * (ci.lane_change_s or self.params.lane_change_s)))
        approx_s = g.lane_s0_m + (self.s - g.s0_m) / self.path.scale
        if (lengths[cur] - approx_s < length + 4.0 or lengths[t_fid] < approx_s + length + 3.0
                or w.cut_in_gap(self, ci, t_fid, approx_s) is None):
            return None
        curvature = cache.setdefault("lane_max_curvature", {})
        if cur not in curvature:
            curvature[cur] = lane_max_curvature(m, cur)
        if curvature[cur] > ci.max_curvature:
            return None
        x, y, _, _ = self.pose()
        lane_s = float(LineString(lane.baseline).project(Point(x, y)))
        gap = w.cut_in_gap(self, ci, t_fid, lane_s)
        if gap is None or lengths[cur] - lane_s < length + 4.0 or lengths[t_fid] < lane_s + length + 3.0:
            return None
        # from now on: the target's route from its lane on
        fids = target.legs[target.leg_index].fids
        rest = fids[fids.index(t_fid):] if t_fid in fids else [t_fid]
        old = (self.legs, self.leg_index, self.change_start_lane_s)
        self.legs, self.leg_index, self.change_start_lane_s = [Leg([cur]), Leg(list(rest))], 0, {}
        if not self._start_change(cur, lane_s, self.legs[1].fids, length, t_s):
            self.legs, self.leg_index, self.change_start_lane_s = old
            return None
        return gap


def map_cache(m: SynthMap) -> Dict[str, object]:
    """Derived data of a map (conflicts, crosswalk spans, lane union), stored on the map object itself."""
    cache = m.__dict__.get("_synth_cache")
    if cache is None:
        cache = {}
        m.__dict__["_synth_cache"] = cache
    return cache


class World:
    """All vehicles, pedestrians, static objects and lights of one log, stepped together."""

    def __init__(self, m: SynthMap, rng: np.random.Generator, light_states: Dict[int, np.ndarray],
                 warmup_frames: int) -> None:
        self.map = m
        self.rng = rng
        self.vehicles: List[SimVehicle] = []
        self.pedestrians: List["Pedestrian"] = []
        self.light_states = light_states  # connector fid -> (F,) status index over warm-up + log frames
        self.light_connectors = set(light_states)
        cache = map_cache(m)
        if "conflicts" not in cache:
            cache["conflicts"] = connector_conflicts(m)
        self.conflicts = cache["conflicts"]
        self.frame = 0
        self.warmup_frames = warmup_frames
        self.by_fid: Dict[int, List[Tuple[SimVehicle, float]]] = {}
        #: lane fid -> new plan without lane changes (set by the log builder; used when a change is abandoned)
        self.replanner = None
        self.crosswalk_busy_since: Dict[int, float] = {}
        self.cut_in_plan: Optional[CutIn] = None  # dense traffic: a cut-in in front of the ego, once
        #: lane fid -> (start, end) lane-local arc lengths [m] closed by road works (a stopped obstacle at start)
        self.blocked: Dict[int, Tuple[float, float]] = {}
        #: leaders only where a path really runs along their lane (not farther along a lane it has changed out of);
        #: off in the default logs, which were made without it (dense traffic and road works switch it on)
        self.strict_leaders = False
        self.cut_ins: List[Tuple[float, int, float, float]] = []  # (time, vehicle, gap left [m], target speed)

    # --------------------------------------------------------------------------------------- queries
    def lane_crosswalk_spans(self, fid: int) -> List[Tuple[int, float, float]]:
        """(crosswalk fid, lane-local s in, s out) of every crosswalk the baseline of ``fid`` crosses."""
        cache = map_cache(self.map).setdefault("cw_spans", {})
        if fid not in cache:
            line = LineString(self.map.lane_or_connector(fid).baseline)
            spans = []
            for cw in self.map.crosswalks.values():
                if not line.intersects(cw.polygon):
                    continue
                inter = line.intersection(cw.polygon)
                for gm in getattr(inter, "geoms", [inter]):
                    if gm.is_empty:
                        continue
                    ss = [line.project(Point(c)) for c in gm.coords]
                    spans.append((cw.fid, min(ss), max(ss)))
            cache[fid] = spans
        return cache[fid]

    def _index(self) -> None:
        self.by_fid = {}
        for veh in self.vehicles:
            if not veh.active:
                continue
            for fid, ls in veh.occupancy():
                self.by_fid.setdefault(fid, []).append((veh, ls))

    def leader_of(self, veh: SimVehicle) -> Tuple[Optional[float], float]:
        """Gap [m] to and speed of the nearest vehicle ahead on ``veh``'s path (None when none in 100 m)."""
        best_gap = None
        best_v = 0.0
        front = veh.s + veh.front_m
        scale = veh.path.scale
        for fid, off in veh.offsets.items():
            if off - front > 100.0:
                continue
            span = veh.spans[fid] if self.strict_leaders else None
            for other, ls in self.by_fid.get(fid, ()):
                if other is veh:
                    continue
                s_other = off + ls * scale
                gap = s_other - other.rear_m - front
                if s_other <= veh.s or gap > 100.0:
                    continue
                if span is not None and not span[0] - other.front_m <= s_other <= span[1] + other.rear_m:
                    continue  # on that lane, but where the path no longer runs (e.g. past a lane change)
                if best_gap is None or gap < best_gap:
                    best_gap, best_v = gap, other.v
        return best_gap, best_v

    def light(self, fid: int) -> int:
        return int(self.light_states[fid][self.frame])

    def may_enter(self, veh: SimVehicle, cp: ControlPoint, dist_m: float, t_s: float) -> Tuple[bool, int]:
        """Whether ``veh`` may enter connector ``cp`` now, else the reason code of the stop."""
        v = veh.v
        reserve_dist = v * v / (2.0 * veh.params.b_comf_mps2) + 6.0 + v
        if cp.kind == "light" and not self._light_lets_in(veh, cp, dist_m):
            return False, R_LIGHT
        if cp.kind == "stop" and self._must_wait_at_stop(veh, cp, dist_m, t_s):
            return False, R_STOP_SIGN
        if dist_m > reserve_dist:
            return True, R_FREE
        if cp.fid in veh.reserved:
            return True, R_FREE
        return self._reserve(veh, cp)

    def _light_lets_in(self, veh: SimVehicle, cp: ControlPoint, dist_m: float) -> bool:
        """Green, or yellow / red too close to stop comfortably (within 25 m); else the reservation is dropped."""
        status = self.light(cp.fid)  # 0 green, 1 yellow, 2 red
        if status == 0:
            return True
        v = veh.v
        needed = v * v / (2.0 * max(dist_m, 0.05))
        if needed > (YELLOW_GO_DECEL_MPS2 if status == 1 else 4.5) and dist_m < 25.0:
            return True
        veh.reserved.discard(cp.fid)
        return False

    def _must_wait_at_stop(self, veh: SimVehicle, cp: ControlPoint, dist_m: float, t_s: float) -> bool:
        """At a stop sign: not yet stopped there for 1 s, or another vehicle stopped earlier at a conflicting stop
        line and has not gone yet (first come, first served)."""
        if veh.v < 0.3 and dist_m < 4.0:
            veh.stopped_since.setdefault(cp.fid, t_s)
        since = veh.stopped_since.get(cp.fid)
        if since is None or t_s - since < 1.0:
            return True
        # first come, first served among vehicles waiting at conflicting stop lines
        for other in self.vehicles:
            if other is veh or not other.active:
                continue
            for c in self.conflicts.get(cp.fid, ()):
                t_other = other.stopped_since.get(c)
                if t_other is not None and t_other < since and c not in other.committed and \
                        any(q.fid == c and q.s_end_m > other.s for q in other.controls):
                    return True
        return False

    def _reserve(self, veh: SimVehicle, cp: ControlPoint) -> Tuple[bool, int]:
        """Reserve connector ``cp`` for ``veh`` unless another vehicle holds a conflicting one (then yield)."""
        for c in self.conflicts.get(cp.fid, ()):
            for other in self.vehicles:
                if other is not veh and other.active and c in other.reserved:
                    return False, (R_YIELD if cp.kind != "stop" else R_STOP_SIGN)
        veh.reserved.add(cp.fid)
        return True, R_FREE

    def crosswalk_busy(self, fid: int) -> bool:
        return any(p.crosswalk_fid == fid and p.on_crosswalk for p in self.pedestrians)

    def crosswalk_clear_for_pedestrian(self, fid: int, t_s: float) -> bool:
        """No moving vehicle inside the stopping envelope of crosswalk ``fid``, and no vehicle kept waiting.

        Pedestrians join a crossing already under way (within 2 s of its start) even when vehicles wait, but do
        not start a new one while a vehicle waits there: crossings come in groups and traffic then moves on.
        """
        busy_since = self.crosswalk_busy_since.get(fid)
        if busy_since is not None and t_s - busy_since <= 2.0:
            return True
        for veh in self.vehicles:
            if not veh.active:
                continue
            for cfid, s_in, s_out in veh.crosswalk_spans:
                if cfid != fid:
                    continue
                front = veh.s + veh.front_m
                envelope = veh.v * veh.v / (2.0 * 2.0) + veh.v * 1.0 + 4.0
                if veh.s - veh.rear_m > s_out + 0.5:
                    continue
                if front < s_in - envelope:
                    continue
                if veh.v < 0.5 and front < s_in - 0.2:
                    if busy_since is None and front > s_in - 12.0:
                        return False  # a vehicle waits here: let it go first
                    continue  # stopped further back (queue): no conflict
                return False
        return True

    def update_crosswalks(self, t_s: float) -> None:
        busy = {p.crosswalk_fid for p in self.pedestrians if p.on_crosswalk}
        for fid in list(self.crosswalk_busy_since):
            if fid not in busy:
                del self.crosswalk_busy_since[fid]
        for fid in busy:
            self.crosswalk_busy_since.setdefault(fid, t_s)

    def lane_change_gap_ok(self, veh: SimVehicle, target_fid: int, lane_s_m: float) -> bool:
        """Safe gaps ahead of and behind ``veh`` on the parallel lane ``target_fid`` (same lane-local s)."""
        for other, ls in self.by_fid.get(target_fid, ()):
            if other is veh:
                continue
            if ls >= lane_s_m:
                gap = ls - other.rear_m - lane_s_m - veh.front_m
                if gap < 8.0 + 1.0 * veh.v + 2.0 * max(0.0, veh.v - other.v):
                    return False
            else:
                gap = lane_s_m - veh.rear_m - ls - other.front_m
                if gap < 8.0 + 1.2 * other.v + 2.5 * max(0.0, other.v - veh.v):
                    return False
        # vehicles on connectors entering the target lane close behind
        for c in self.map.lanes[target_fid].predecessor_fids:
            for other, ls in self.by_fid.get(c, ()):
                remaining = self.map.lane_connectors[c].length_m - ls
                if remaining + lane_s_m < 15.0 + 2.0 * other.v:
                    return False
        return True

    def cut_in_gap(self, veh: SimVehicle, ci: CutIn, target_fid: int, lane_s_m: float) -> Optional[float]:
        """The bumper gap [m] ``veh`` (at lane-local ``lane_s_m`` beside lane ``target_fid``) would leave in front of
        the target of ``ci`` when it changed into ``target_fid`` now, if the :class:`CutIn` gap conditions hold;
        else None."""
        target = self.vehicles[ci.target_idx]
        gap_target = None
        nearest_behind = math.inf
        for other, ls in self.by_fid.get(target_fid, ()):
            if other is veh:
                continue
            if ls >= lane_s_m:
                gap = ls - other.rear_m - lane_s_m - veh.front_m
                if gap < ci.front_gap_m + ci.front_headway_s * veh.v:
                    return None
            else:
                gap = lane_s_m - veh.rear_m - ls - other.front_m
                nearest_behind = min(nearest_behind, gap)
                if other is target:
                    gap_target = gap
        if gap_target is None or gap_target > nearest_behind or gap_target < ci.min_gap_m:
            return None
        v = max(target.v, 1.0)
        if not ci.headway_s[0] * v <= gap_target <= ci.headway_s[1] * v:
            return None
        return gap_target

    def _plan_cut_in(self, t_s: float) -> None:
        """Carry out ``cut_in_plan`` with the first vehicle beside its target that may (see :class:`CutIn`)."""
        ci = self.cut_in_plan
        target = self.vehicles[ci.target_idx]
        if t_s < ci.not_before_s or not target.active or target.in_lane_change():
            return
        t_fid = target.current_fid()
        if t_fid not in self.map.lanes:
            return
        candidates = sorted({other.idx for side in self.map.adjacent_lanes(t_fid) if side is not None
                             for other, _ in self.by_fid.get(side, ()) if other.category == "vehicle"})
        for idx in candidates:
            veh = self.vehicles[idx]
            if veh is target or not veh.active:
                continue
            gap = veh.try_cut_in(ci, t_s)
            if gap is not None:
                self.cut_ins.append((t_s, idx, gap, target.v))
                self.cut_in_plan = None
                self._index()
                return

    # --------------------------------------------------------------------------------------- stepping
    def step(self, t_s: float) -> List[Tuple[float, int]]:
        self._index()
        if self.cut_in_plan is not None:
            self._plan_cut_in(t_s)
        for veh in self.vehicles:
            if veh.active:
                veh.try_lane_change(t_s)
        self._index()
        decisions = []
        for veh in self.vehicles:
            if veh.active:
                decisions.append(veh.decide(t_s))
            else:
                decisions.append((0.0, R_FREE))
        for veh, (a, _) in zip(self.vehicles, decisions):
            if veh.active:
                veh.step(a)
                if not veh.is_ego and veh.s > veh.path.length_m - 0.5:
                    veh.active = False
                    veh.reserved.clear()
        for ped in self.pedestrians:
            ped.step(self, t_s)
        self.update_crosswalks(t_s)
        self.frame += FRAMES_PER_STEP
        return decisions


def connector_conflicts(m: SynthMap) -> Dict[int, Set[int]]:
    """Connector fid -> connectors it must not share the road with at the same time.

    Two connectors conflict when they leave different lanes and their polygons (shrunk by
    ``CONFLICT_SHRINK_M``) overlap or they enter the same lane (crossing movements in an intersection, or two
    movements merging into one lane).
    """
    out: Dict[int, Set[int]] = {}
    conns = list(m.lane_connectors.values())
    # swept areas: connector polygons shrunk a little so that side-by-side connectors do not touch
    lines = {c.fid: c.polygon.buffer(-CONFLICT_SHRINK_M) for c in conns}
    by_entry: Dict[int, List[int]] = {}
    for c in conns:
        by_entry.setdefault(c.entry_lane_fid, []).append(c.fid)
    groups: Dict[Optional[int], List[LaneConnector]] = {}
    for c in conns:
        groups.setdefault(c.intersection_fid, []).append(c)
    for key, group in groups.items():
        if key is not None:
            _add_crossing_conflicts(group, lines, out)
    for fids in by_entry.values():
        for i, a in enumerate(fids):
            for b in fids[i + 1:]:
                if m.lane_connectors[a].exit_lane_fid != m.lane_connectors[b].exit_lane_fid:
                    out.setdefault(a, set()).add(b)
                    out.setdefault(b, set()).add(a)
    return out


def _add_crossing_conflicts(group: List[LaneConnector], lines: Dict[int, object], out: Dict[int, Set[int]]) -> None:
    """Add to ``out`` the pairs of connectors of one intersection (``group``) that leave different lanes and
    enter the same lane or whose swept areas ``lines`` overlap."""
    for i, a in enumerate(group):
        for b in group[i + 1:]:
            if a.exit_lane_fid == b.exit_lane_fid:
                continue
            if a.entry_lane_fid == b.entry_lane_fid or lines[a.fid].intersects(lines[b.fid]):
                out.setdefault(a.fid, set()).add(b.fid)
                out.setdefault(b.fid, set()).add(a.fid)


def _tighter(best: float, reason: int, term: Optional[Tuple[Optional[float], Optional[int]]]) -> Tuple[float, int]:
    """The binding one of acceleration ``best`` [m/s^2] (reason code ``reason``) and ``term`` (acceleration,
    reason): ``term`` where its acceleration is lower (a reason of None keeps ``reason``), else ``best``."""
    if term is None or term[0] is None or not term[0] < best:
        return best, reason
    return term[0], reason if term[1] is None else term[1]


class Pedestrian:
    """A pedestrian shuttling across one crosswalk: waits at a kerb, crosses when no vehicle is close."""

    WALK_ACCEL_MPS2 = 0.8

    def __init__(self, idx: int, crosswalk_fid: int, a_xy: np.ndarray, b_xy: np.ndarray, speed_mps: float,
                 wait_s: float, rng: np.random.Generator, lateral_m: float) -> None:
        self.idx = idx
        self.crosswalk_fid = crosswalk_fid
        self._set_ends(np.asarray(a_xy, dtype=np.float64), np.asarray(b_xy, dtype=np.float64))
        self.speed = speed_mps
        self.rng = rng
        self.lateral = lateral_m
        self.u = 0.0  # progress along a->b [m]
        self.v = 0.0
        self.waiting = wait_s
        self.on_crosswalk = False
        self.heading = math.atan2(*(self.b - self.a)[::-1])
        self.target_heading = self.heading
        self.prev_xy = self.xy()
        self.prev_heading = self.heading

    @property
    def length_m(self) -> float:
        return self._length

    def _set_ends(self, a_xy: np.ndarray, b_xy: np.ndarray) -> None:
        self.a, self.b = a_xy, b_xy
        self._length = float(math.hypot(*(b_xy - a_xy)))
        d = (b_xy - a_xy) / max(self._length, 1e-6)
        self._dir = d
        self._nrm = np.array([-d[1], d[0]])

    def xy(self) -> np.ndarray:
        return self.a + self._dir * self.u + self._nrm * self.lateral

    TURN_RATE_RPS = 1.2

    def step(self, w: World, t_s: float) -> None:
        self.prev_xy = self.xy()
        self.prev_heading = self.heading
        dh = (self.target_heading - self.heading + math.pi) % (2 * math.pi) - math.pi
        self.heading += max(-self.TURN_RATE_RPS * DT_S, min(self.TURN_RATE_RPS * DT_S, dh))
        if not self.on_crosswalk:
            self.waiting -= DT_S
            self.v = max(0.0, self.v - self.WALK_ACCEL_MPS2 * DT_S)
            if self.waiting <= 0.0 and abs(dh) < 0.05 and w.crosswalk_clear_for_pedestrian(self.crosswalk_fid, t_s):
                self.on_crosswalk = True
            return
        remaining = self.length_m - self.u
        v_target = self.speed if remaining > 1.0 else max(0.3, self.speed * remaining)
        if self.v < v_target:
            self.v = min(v_target, self.v + self.WALK_ACCEL_MPS2 * DT_S)
        else:
            self.v = max(v_target, self.v - self.WALK_ACCEL_MPS2 * DT_S)
        self.u += self.v * DT_S
        if self.u >= self.length_m - 0.05:
            # reached the far kerb: turn round, wait, cross back later
            self.u = 0.0
            self._set_ends(self.b, self.a)
            self.lateral = -self.lateral
            self.target_heading = math.atan2(*(self.b - self.a)[::-1])
            self.on_crosswalk = False
            self.v = 0.0
            self.waiting = float(self.rng.uniform(3.0, 9.0))
