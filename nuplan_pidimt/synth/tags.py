"""Scenario tags with nuPlan's scenario-type names, computed from the simulated state of a log.

Each tag is placed on a frame where its criterion holds in the recorded ego / agent states (geometry taken from
the log arrays, not from what the simulator was asked to do). nuPlan's own definitions (its scenario taxonomy,
paraphrased) and the criterion used here, per type:

``starting_left_turn`` / ``starting_right_turn``
    nuPlan: ego starts a left / right turn at an intersection. Here: the frame the ego's front bumper enters a
    lane connector of turn type left / right that belongs to an intersection.
``starting_straight_traffic_light_intersection_traversal``
    nuPlan: ego starts crossing a signalised intersection going straight. Here: the ego's front enters a
    straight connector controlled by a traffic light.
``stopping_with_lead``
    nuPlan: ego decelerating to a stop with a lead vehicle ahead. Here: the ego comes to rest (speed falls
    below 0.3 m/s) with a lead vehicle (same direction, within 1.6 m laterally in the ego frame) less than
    15 m ahead; the tag sits on the first frame of the braking (a < -0.6 m/s^2) in the 5 s before the stop.
``following_lane_with_lead``
    nuPlan: ego follows its lane with a moving lead vehicle. Here: for >= 2 s, ego on a lane (not a
    connector, no lane change), speed > 3.5 m/s, lead vehicle moving > 2 m/s less than 30 m ahead.
``changing_lane``
    nuPlan: ego changes lane. Here: the frame the ego starts its lateral transition to the adjacent lane.
``near_multiple_vehicles``
    nuPlan: ego moving among many (> 6 within ~8 m in nuPlan's mining) vehicles. Here, scaled to the synthetic
    traffic density: ego speed > 3 m/s and >= 3 vehicles with their centres within 20 m, for >= 1 s.
``stationary_in_traffic``
    nuPlan: ego stationary among many vehicles. Here: ego speed < 0.1 m/s for >= 1 s with >= 3 vehicles
    within 20 m.
``waiting_for_pedestrian_to_cross``
    nuPlan: ego waits while a pedestrian crosses in front of it. Here: ego speed < 0.5 m/s, a crosswalk
    within 10 m ahead of the front bumper carries a crossing pedestrian, and the pedestrian is the
    constraint that holds the ego back (the simulator's binding constraint), for >= 0.5 s.
``behind_long_vehicle``
    nuPlan: ego behind a long (> ~8 m) vehicle in its lane. Here: lead vehicle of length >= 8 m, gap 3-20 m,
    for >= 1 s.
``high_lateral_acceleration``
    nuPlan: high lateral acceleration (1.5-3 m/s^2) with a noticeable yaw rate. Here: |a_lat| >= 1.5 m/s^2 and
    |yaw rate| >= 0.1 rad/s for >= 0.5 s.
``low_magnitude_speed``
    nuPlan: ego moving at low speed (0.3-1.2 m/s). Here: 0.3 < v < 1.2 m/s for >= 1 s.
``high_magnitude_speed``
    nuPlan: ego at high speed (> 9 m/s) with low acceleration. Here: v > 9 m/s and |a| < 1 m/s^2 for >= 1 s.
``traversing_pickup_dropoff``
    nuPlan: ego drives through a pick-up/drop-off area. Here (the synthetic maps' car park plays that role):
    ego's rear axle inside a car-park polygon with v > 0.5 m/s for >= 1 s.

Tags are only kept where the devkit can build the scenario (valid scene, >= 2 s history before and >= 8 s
future after the 15 s window), where the ego collides with nothing and where the constant-velocity time to
collision (the devkit's metric, :func:`ego_ttc_violations`) stays above 0.95 s during the window.
"""
from __future__ import annotations

import math
from typing import Dict, List, Tuple

import numpy as np
from shapely.geometry import Point, Polygon
from shapely.prepared import prep

from nuplan_pidimt.synth.log_model import LogConfig, SimRecord
from nuplan_pidimt.synth.logdb import FRAME_DT_S, LogData, TagSpec
from nuplan_pidimt.synth.map_model import TURN_LEFT, TURN_RIGHT, TURN_STRAIGHT, SynthMap
from nuplan_pidimt.synth.traffic.world import EGO_LENGTH_M, EGO_REAR_AXLE_TO_CENTER_M, EGO_WIDTH_M, R_PEDESTRIAN

#: The 14 scenario types of the nuPlan planning challenge.
CHALLENGE_TYPES = (
    "starting_left_turn",
    "starting_right_turn",
    "starting_straight_traffic_light_intersection_traversal",
    "stopping_with_lead",
    "following_lane_with_lead",
    "changing_lane",
    "near_multiple_vehicles",
    "stationary_in_traffic",
    "waiting_for_pedestrian_to_cross",
    "behind_long_vehicle",
    "high_lateral_acceleration",
    "low_magnitude_speed",
    "high_magnitude_speed",
    "traversing_pickup_dropoff",
)

TTC_FILTER_S = 1.25  # [s] margin over the devkit bound (0.95 s): the simulated ego tracks the log loosely
SCENARIO_START_S = -3.0  # [s] a tagged scenario's window relative to its tag (nuplan_scenario_mapping)
SCENARIO_END_S = 12.0
LEAD_LATERAL_M = 1.6  # [m] |y| in the ego frame for a vehicle to count as in the ego's lane
LEAD_RANGE_M = 40.0  # [m]


def _box(x: float, y: float, yaw: float, length: float, width: float) -> Polygon:
    c, s = math.cos(yaw), math.sin(yaw)
    hl, hw = 0.5 * length, 0.5 * width
    return Polygon([(x + c * dx - s * dy, y + s * dx + c * dy) for dx, dy in ((hl, hw), (-hl, hw), (-hl, -hw),
                                                                             (hl, -hw))])


def ego_centre(log: LogData) -> np.ndarray:
    """(N, 2) ego box centres (rear axle + 1.461 m along the heading)."""
    e = log.ego
    return np.stack([e.x_m + EGO_REAR_AXLE_TO_CENTER_M * np.cos(e.yaw_rad),
                     e.y_m + EGO_REAR_AXLE_TO_CENTER_M * np.sin(e.yaw_rad)], axis=1)


def track_arrays(log: LogData, n: int):
    """Dense (T, N) arrays of all tracks: present, x, y, yaw, speed (NaN-free, zero where absent)."""
    T = len(log.tracks)
    present = np.zeros((T, n), dtype=bool)
    x = np.zeros((T, n))
    y = np.zeros((T, n))
    yaw = np.zeros((T, n))
    sp = np.zeros((T, n))
    for j, t in enumerate(log.tracks):
        present[j, t.frames] = True
        x[j, t.frames] = t.x_m
        y[j, t.frames] = t.y_m
        yaw[j, t.frames] = t.yaw_rad
        sp[j, t.frames] = np.hypot(t.vx_mps, t.vy_mps)
    return present, x, y, yaw, sp


def ego_leads(log: LogData):
    """Per frame: index of the nearest vehicle ahead in the ego's lane corridor (-1), and its bumper gap [m]."""
    n = log.num_frames
    present, x, y, yaw, _ = track_arrays(log, n)
    e = log.ego
    c, s = np.cos(e.yaw_rad), np.sin(e.yaw_rad)
    dx = x - e.x_m[None]
    dy = y - e.y_m[None]
    lon = dx * c[None] + dy * s[None]
    lat = -dx * s[None] + dy * c[None]
    dh = np.abs((yaw - e.yaw_rad[None] + np.pi) % (2 * np.pi) - np.pi)
    is_vehicle = np.array([t.category in ("vehicle", "bicycle") for t in log.tracks], dtype=bool)
    lengths = np.array([t.length_m for t in log.tracks])
    front = EGO_REAR_AXLE_TO_CENTER_M + 0.5 * EGO_LENGTH_M
    gap = lon - 0.5 * lengths[:, None] - front
    ok = present & is_vehicle[:, None] & (lon > front) & (np.abs(lat) < LEAD_LATERAL_M) & (dh < math.pi / 4) & \
        (gap < LEAD_RANGE_M)
    gap_masked = np.where(ok, gap, np.inf)
    if len(log.tracks) == 0:
        return np.full(n, -1), np.full(n, np.inf)
    idx = np.argmin(gap_masked, axis=0)
    best = gap_masked[idx, np.arange(n)]
    idx = np.where(np.isfinite(best), idx, -1)
    return idx, best


def annotate_geometry(log: LogData, record: SimRecord, m: SynthMap) -> None:
    """Fill ``record``'s lead, crosswalk-ahead and collision arrays from the log geometry."""
    n = log.num_frames
    lead, gap = ego_leads(log)
    record.vehicle_lead[:] = lead
    record.vehicle_lead_gap[:] = gap
    e = log.ego
    front = EGO_REAR_AXLE_TO_CENTER_M + 0.5 * EGO_LENGTH_M
    cws = [(fid, prep(cw.polygon), np.array(cw.polygon.centroid.coords[0])) for fid, cw in
           sorted(m.crosswalks.items())]
    for i in range(n):
        fx = e.x_m[i] + front * math.cos(e.yaw_rad[i])
        fy = e.y_m[i] + front * math.sin(e.yaw_rad[i])
        for fid, pp, cen in cws:
            if (cen[0] - fx) ** 2 + (cen[1] - fy) ** 2 > 40.0 ** 2:
                continue
            hit = False
            for d in np.arange(0.0, 10.01, 1.0):
                if pp.contains(Point(fx + d * math.cos(e.yaw_rad[i]), fy + d * math.sin(e.yaw_rad[i]))):
                    hit = True
                    break
            if hit:
                record.ego_crosswalk_ahead[i] = fid
                break
    record.collisions[:] = ego_collisions(log)


def ego_collisions(log: LogData) -> np.ndarray:
    """(N,) bool: the ego's footprint overlaps some track's footprint."""
    n = log.num_frames
    present, x, y, yaw, _ = track_arrays(log, n)
    cen = ego_centre(log)
    out = np.zeros(n, dtype=bool)
    if len(log.tracks) == 0:
        return out
    lengths = np.array([t.length_m for t in log.tracks])
    widths = np.array([t.width_m for t in log.tracks])
    reach = 0.5 * np.hypot(lengths, widths) + 0.5 * math.hypot(EGO_LENGTH_M, EGO_WIDTH_M)
    d2 = (x - cen[None, :, 0]) ** 2 + (y - cen[None, :, 1]) ** 2
    cand = present & (d2 < reach[:, None] ** 2)
    for j, i in zip(*np.nonzero(cand)):
        ego_box = _box(cen[i, 0], cen[i, 1], log.ego.yaw_rad[i], EGO_LENGTH_M, EGO_WIDTH_M)
        if ego_box.intersects(_box(x[j, i], y[j, i], yaw[j, i], lengths[j], widths[j])):
            out[i] = True
    return out


def obb_overlap(ax: np.ndarray, ay: np.ndarray, ah: np.ndarray, al: np.ndarray, aw: np.ndarray,
                bx: np.ndarray, by: np.ndarray, bh: np.ndarray, bl: np.ndarray, bw: np.ndarray) -> np.ndarray:
    """Element-wise overlap of oriented boxes A and B (centre, heading, length, width) by separating axes."""
    dx = bx - ax
    dy = by - ay
    overlap = np.ones(np.broadcast(ax, bx).shape, dtype=bool)
    for h in (ah, bh):
        for ux, uy in ((np.cos(h), np.sin(h)), (-np.sin(h), np.cos(h))):
            ra = 0.5 * al * np.abs(np.cos(ah) * ux + np.sin(ah) * uy) + 0.5 * aw * np.abs(-np.sin(ah) * ux +
                                                                                         np.cos(ah) * uy)
            rb = 0.5 * bl * np.abs(np.cos(bh) * ux + np.sin(bh) * uy) + 0.5 * bw * np.abs(-np.sin(bh) * ux +
                                                                                         np.cos(bh) * uy)
            overlap &= np.abs(dx * ux + dy * uy) <= ra + rb
    return overlap


def ego_ttc_violations(log: LogData, min_ttc_s: float = 0.95, step_s: float = 0.1) -> np.ndarray:
    """(N,) bool: projecting the ego and every track not behind it at constant velocity (as the devkit's
    ``time_to_collision_within_bound`` does) gives a collision sooner than ``min_ttc_s`` while the ego moves.

    A superset of the devkit's test (it also drops some lateral tracks), used to keep scenario windows clean.
    """
    n = log.num_frames
    out = np.zeros(n, dtype=bool)
    if not log.tracks:
        return out
    present, x, y, yaw, sp = track_arrays(log, n)
    lengths = np.array([t.length_m for t in log.tracks])[:, None] * np.ones((1, n))
    widths = np.array([t.width_m for t in log.tracks])[:, None] * np.ones((1, n))
    cen = ego_centre(log)
    e = log.ego
    v = e.vx_mps
    c, s = np.cos(e.yaw_rad), np.sin(e.yaw_rad)
    lon = (x - e.x_m[None]) * c[None] + (y - e.y_m[None]) * s[None]
    d2 = (x - cen[None, :, 0]) ** 2 + (y - cen[None, :, 1]) ** 2
    reach = (v[None] + sp) * min_ttc_s + 0.5 * np.hypot(lengths, widths) + 0.5 * math.hypot(EGO_LENGTH_M,
                                                                                            EGO_WIDTH_M)
    cand = present & (lon > 0.0) & (d2 < reach ** 2) & (v[None] > 5e-3)
    js, fs = np.nonzero(cand)
    if js.size == 0:
        return out
    for t in np.arange(step_s, min_ttc_s - 1e-9, step_s):
        ex = cen[fs, 0] + c[fs] * v[fs] * t
        ey = cen[fs, 1] + s[fs] * v[fs] * t
        tx = x[js, fs] + np.cos(yaw[js, fs]) * sp[js, fs] * t
        ty = y[js, fs] + np.sin(yaw[js, fs]) * sp[js, fs] * t
        hit = obb_overlap(ex, ey, e.yaw_rad[fs], np.full(fs.size, EGO_LENGTH_M), np.full(fs.size, EGO_WIDTH_M),
                          tx, ty, yaw[js, fs], lengths[js, fs], widths[js, fs])
        out[fs[hit]] = True
    return out


def _sustained(b: np.ndarray, min_frames: int) -> List[int]:
    """Frames where ``b`` has just held for ``min_frames`` consecutive frames (one per run)."""
    out = []
    run = 0
    for i, v in enumerate(b):
        run = run + 1 if v else 0
        if run == min_frames:
            out.append(i)
    return out


def vehicles_within(log: LogData, radius_m: float) -> np.ndarray:
    """(N,) number of vehicle tracks (moving or not) with centres within ``radius_m`` of the ego's centre."""
    n = log.num_frames
    present, x, y, _, _ = track_arrays(log, n)
    is_vehicle = np.array([t.category == "vehicle" for t in log.tracks], dtype=bool)
    if len(log.tracks) == 0:
        return np.zeros(n, dtype=np.int64)
    cen = ego_centre(log)
    d2 = (x - cen[None, :, 0]) ** 2 + (y - cen[None, :, 1]) ** 2
    return np.sum(present & is_vehicle[:, None] & (d2 < radius_m ** 2), axis=0)


def _junction_entries(log: LogData, record: SimRecord, m: SynthMap, out: Dict[str, List[int]]) -> None:
    """Add the frames where the ego's front enters a left / right / signalised straight connector of an
    intersection to ``out``."""
    light_conns = set(log.lights)
    for frame, fid in record.ego_connector_entries:
        conn = m.lane_connectors.get(fid)
        if conn is None or conn.intersection_fid is None:
            continue
        if conn.turn_type == TURN_LEFT:
            out["starting_left_turn"].append(frame)
        elif conn.turn_type == TURN_RIGHT:
            out["starting_right_turn"].append(frame)
        elif conn.turn_type == TURN_STRAIGHT and fid in light_conns:
            out["starting_straight_traffic_light_intersection_traversal"].append(frame)


def _lead_speed_and_length(log: LogData, lead: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """(N,) speed [m/s] and length [m] of the ego's lead per frame (0 where there is none)."""
    n = log.num_frames
    track_speed = np.zeros(n)
    track_len = np.zeros(n)
    for i in range(n):
        if lead[i] >= 0:
            t = log.tracks[int(lead[i])]
            k = int(np.searchsorted(t.frames, i))
            track_speed[i] = float(np.hypot(t.vx_mps[k], t.vy_mps[k]))
            track_len[i] = t.length_m
    return track_speed, track_len


def _stopping_with_lead(log: LogData, record: SimRecord, hz: int) -> List[int]:
    """First braking frame (a < -0.6 m/s^2) in the 5 s before each stop with a lead less than 15 m ahead."""
    v = log.ego.vx_mps
    a = log.ego.ax_mps2
    lead = record.vehicle_lead
    gap = record.vehicle_lead_gap
    out = []
    for j in range(1, log.num_frames):
        if v[j] < 0.3 <= v[j - 1] and lead[j] >= 0 and gap[j] < 15.0:
            i0 = max(0, j - 5 * hz)
            braking = np.nonzero(a[i0:j] < -0.6)[0]
            if braking.size:
                out.append(i0 + int(braking[0]))
    return out


def candidate_frames(log: LogData, record: SimRecord, m: SynthMap) -> Dict[str, List[int]]:
    """Scenario type -> frames where its criterion (module docstring) holds, before window checks."""
    e = log.ego
    n = log.num_frames
    v = e.vx_mps
    a = e.ax_mps2
    hz = int(round(1.0 / FRAME_DT_S))
    out: Dict[str, List[int]] = {t: [] for t in CHALLENGE_TYPES}
    _junction_entries(log, record, m, out)
    lead = record.vehicle_lead
    gap = record.vehicle_lead_gap
    track_speed, track_len = _lead_speed_and_length(log, lead)
    out["stopping_with_lead"].extend(_stopping_with_lead(log, record, hz))
    on_lane = np.array([int(f) in m.lanes for f in record.ego_fid])
    lane_changing = np.zeros(n, dtype=bool)
    for f in record.ego_lane_change_frames:
        lane_changing[f:f + int(6 * hz)] = True
    out["following_lane_with_lead"] = _sustained(on_lane & ~lane_changing & (v > 3.5) & (lead >= 0) & (gap < 30.0)
                                                 & (track_speed > 2.0), 2 * hz)
    out["changing_lane"] = list(record.ego_lane_change_frames)
    near = vehicles_within(log, 20.0)
    out["near_multiple_vehicles"] = _sustained((v > 3.0) & (near >= 3), hz)
    out["stationary_in_traffic"] = _sustained((v < 0.1) & (near >= 3), hz)
    ped_on_cw = np.zeros(n, dtype=bool)
    for p, cw in enumerate(record.ped_crosswalk):
        ped_on_cw |= record.ped_on_crosswalk[p] & (record.ego_crosswalk_ahead == cw)
    out["waiting_for_pedestrian_to_cross"] = _sustained((v < 0.5) & ped_on_cw & (record.ego_reason == R_PEDESTRIAN),
                                                        hz // 2)
    out["behind_long_vehicle"] = _sustained((lead >= 0) & (track_len >= 8.0) & (gap > 3.0) & (gap < 20.0), hz)
    out["high_lateral_acceleration"] = _sustained((np.abs(e.ay_mps2) >= 1.5) & (np.abs(e.yaw_rate_rps) >= 0.1),
                                                  hz // 2)
    out["low_magnitude_speed"] = _sustained((v > 0.3) & (v < 1.2), hz)
    out["high_magnitude_speed"] = _sustained((v > 9.0) & (np.abs(a) < 1.0), hz)
    in_carpark = np.zeros(n, dtype=bool)
    for cp in m.carpark_areas.values():
        pp = prep(cp.polygon)
        in_carpark |= np.array([pp.contains(Point(px, py)) for px, py in zip(e.x_m, e.y_m)])
    out["traversing_pickup_dropoff"] = _sustained(in_carpark & (v > 0.5), hz)
    return out


def valid_tag_frames(log: LogData, num_scenes: int) -> np.ndarray:
    """(N,) bool: a 15 s scenario tagged here can be built by the devkit with its history / future margins."""
    n = log.num_frames
    hz = int(round(1.0 / FRAME_DT_S))
    ok = np.zeros(n, dtype=bool)
    lo = int((3.0 + 2.0) * hz)
    hi = n - int((12.0 + 8.0) * hz) - 1
    if hi > lo:
        ok[lo:hi] = True
    scenes = sorted(log.scenes, key=lambda s: s.name)
    valid_scene = np.zeros(n, dtype=bool)
    for rank, sc in enumerate(scenes, start=1):
        if rank >= 3 and rank < len(scenes) - 1:
            valid_scene[sc.start_frame:sc.end_frame] = True
    return ok & valid_scene


def find_tags(log: LogData, record: SimRecord, m: SynthMap, config: LogConfig) -> List[TagSpec]:
    """Tags of one log: criteria frames that pass the window checks, ``tag_spacing_s`` apart per type."""
    hz = int(round(1.0 / FRAME_DT_S))
    valid = valid_tag_frames(log, config.num_scenes)
    coll = record.collisions
    ttc_bad = ego_ttc_violations(log, TTC_FILTER_S)
    record.ttc_violations = ttc_bad
    spacing = int(config.tag_spacing_s * hz)
    tags: List[TagSpec] = []
    used_frames = set()  # one tag per frame: the devkit reports one type per scenario token
    for t, frames in candidate_frames(log, record, m).items():
        last = -10 ** 9
        for f in sorted(set(frames)):
            if not valid[f] or f - last < spacing or f in used_frames:
                continue
            w0 = max(0, f - 5 * hz)
            w1 = min(log.num_frames, f + 20 * hz)
            if coll[w0:w1].any() or ttc_bad[f + int(SCENARIO_START_S * hz):f + int(SCENARIO_END_S * hz)].any():
                continue
            agent = int(record.vehicle_lead[f]) if t in ("stopping_with_lead", "following_lane_with_lead",
                                                         "behind_long_vehicle") else -1
            tags.append(TagSpec(frame=int(f), type=t, agent_track=agent))
            used_frames.add(f)
            last = f
    tags.sort(key=lambda g: (g.frame, g.type))
    return tags
