"""The one feature function: :class:`~nuplan_pidimt.features.raw.RawScene` -> the model's batch schema.

:func:`build_features` serves simulation (``PlannerInput``) and training (scenario at an iteration) alike; the
two thin devkit adapters in :mod:`nuplan_pidimt.nuplan.feature_builder` only fill a ``RawScene``. Every count
and horizon comes from the :class:`~nuplan_pidimt.config.FeatureConfig` (``model_cfg.features``).

Frame: the ego rear axle at the current step (x forward, y left). Steps of :func:`build_features`:

1. **History grid.** Frame ``v`` of ``V`` is the time ``t_now - (V - 1 - v) * past_dt_s``; ego entries and object
   frames are matched to it by timestamp (nearest within half a step, :func:`match_timestamps`), so 20 Hz and
   10 Hz devkit buffers give the same features. A grid time with no entry is **masked, not back-filled**.
2. **Ego.** Agent 0 = ego (rear axle pose, velocity in the current frame, vehicle size, vehicle one-hot);
   ``ego_current`` holds the real body-frame velocity, acceleration, steering angle and yaw rate.
3. **Neighbours.** Agents present in the current frame within ``agent_radius_m`` (box centre), nearest first;
   pedestrians + bicycles take at most ``max_vulnerable_agents`` of the ``K`` slots unless slots remain free
   (:func:`select_agents`). Their past frames are found by track token; absent frames are masked.
4. **Static objects.** The ``S`` nearest within ``agent_radius_m``.
5. **Lanes.** Lanes and lane connectors whose centreline passes within ``map_radius_m`` (segment distance),
   nearest first; centreline and both boundaries are resampled to ``lane_points`` points by arc length
   (:func:`~nuplan_pidimt.geometry.planar.resample_by_count`); ``dx, dy`` is the vector to the next point (the
   last point repeats the last segment's vector); boundaries are stored as offsets from the centre point of the
   same index; traffic light one-hot from the connector's status (lanes and connectors without data: unknown).
6. **Route lanes.** Of all lanes within the radius, those whose roadblock is on the (corrected) route, nearest
   first, up to ``num_route_lanes``. With ``lane_segment_m`` set, lanes longer than that are first cut into pieces
   of equal length (:func:`lane_pieces`) and steps 5-6 work on the pieces.
7. **Frame.** With ``frame = "route"`` every position, heading and velocity is rewritten in the route frame
   (:mod:`nuplan_pidimt.features.route_frame`); ``ego_current`` keeps its body-frame values.

Padding is zero and masked (:mod:`nuplan_pidimt.schema`).
"""
from __future__ import annotations

from typing import Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np
import torch

from nuplan_pidimt.config import FeatureConfig
from nuplan_pidimt.features.geometry import match_timestamps
from nuplan_pidimt.features.raw import AgentKind, MapLane, ObjectFrame, RawFuture, RawScene, TrafficLight
from nuplan_pidimt.features.route_frame import RouteFrame, RouteFrameConfig, features_to_route, targets_to_route
from nuplan_pidimt.geometry.planar import arc_lengths, points_at_arc_lengths, points_to_local, polyline_length_m, \
    poses_to_local, vectors_to_global, vectors_to_local
from nuplan_pidimt.schema import AGENT_DIM, EGO_DIM, FUTURE_DIM, LANE_DIM, STATIC_DIM, AgentChannel, \
    EgoChannel, LaneChannel, StaticChannel

Features = Dict[str, torch.Tensor]
_VULNERABLE = (int(AgentKind.PEDESTRIAN), int(AgentKind.BICYCLE))


def history_grid_s(t_now_s: float, cfg: FeatureConfig) -> np.ndarray:
    """[V] target times [s] of the history frames, oldest first, the last = ``t_now_s``."""
    return t_now_s - cfg.past_dt_s * np.arange(cfg.past_frames - 1, -1, -1, dtype=np.float64)


def future_grid_s(t_now_s: float, cfg: FeatureConfig) -> np.ndarray:
    """[T] target times [s] of the future poses (``t_now + k * future_dt_s``, k = 1..T)."""
    return t_now_s + cfg.future_dt_s * np.arange(1, cfg.future_steps + 1, dtype=np.float64)


def current_agent_frame(raw: RawScene, cfg: FeatureConfig) -> Optional[ObjectFrame]:
    """The agent frame at the current time (within half a history step), or None."""
    times = np.array([f.timestamp_s for f in raw.agent_frames], dtype=np.float64)
    idx = match_timestamps(times, np.array([raw.ego.current_time_s]), 0.5 * cfg.past_dt_s)[0]
    return raw.agent_frames[int(idx)] if idx >= 0 else None


def select_nearest_with_cap(distances_m: np.ndarray, vulnerable: np.ndarray, k: int, max_vulnerable: int,
                            radius_m: float) -> np.ndarray:
    """Indices of the ``k`` nearest candidates within ``radius_m``, at most ``max_vulnerable`` of them vulnerable
    unless free slots remain (then the nearest skipped vulnerable ones fill them). Output nearest first.

    Ties in distance keep the input order (stable sort).
    """
    d = np.asarray(distances_m, dtype=np.float64)
    vul = np.asarray(vulnerable, dtype=bool)
    order = [int(i) for i in np.argsort(d, kind="stable") if d[i] <= radius_m]
    chosen: List[int] = []
    skipped: List[int] = []
    n_vul = 0
    for i in order:
        if len(chosen) >= k:
            break
        if vul[i]:
            if n_vul >= max_vulnerable:
                skipped.append(i)
                continue
            n_vul += 1
        chosen.append(i)
    chosen += skipped[:max(0, k - len(chosen))]
    return np.array(sorted(chosen, key=lambda i: (d[i], i)), dtype=np.int64)


def select_agents(raw: RawScene, cfg: FeatureConfig) -> Tuple[str, ...]:
    """Track tokens of the ``K`` neighbour slots, nearest first (see module docstring, step 3)."""
    frame = current_agent_frame(raw, cfg)
    if frame is None or len(frame.tokens) == 0:
        return ()
    local = points_to_local(frame.poses[:, :2], raw.ego.current_pose)
    dist = np.linalg.norm(local, axis=1)
    vulnerable = np.isin(frame.kinds, _VULNERABLE)
    idx = select_nearest_with_cap(dist, vulnerable, cfg.num_neighbors, cfg.max_vulnerable_agents,
                                  cfg.agent_radius_m)
    return tuple(frame.tokens[int(i)] for i in idx)


def _one_hot(index: int, size: int) -> np.ndarray:
    v = np.zeros(size, dtype=np.float64)
    v[index] = 1.0
    return v


def _ego_rows(raw: RawScene, cfg: FeatureConfig) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(agents_past row 0 [V, 11], its mask [V], ego_current [10])."""
    ego = raw.ego
    origin = ego.current_pose
    v_frames = cfg.past_frames
    idx = match_timestamps(ego.timestamps_s, history_grid_s(ego.current_time_s, cfg), 0.5 * cfg.past_dt_s)
    idx[-1] = ego.timestamps_s.shape[0] - 1  # the current state is the last entry by definition
    rows = np.zeros((v_frames, AGENT_DIM))
    mask = idx >= 0
    sel = idx[mask]
    local = poses_to_local(ego.poses[sel], origin)
    vel_global = vectors_to_global(ego.velocities[sel], ego.poses[sel, 2])
    rows[mask, AgentChannel.X] = local[:, 0]
    rows[mask, AgentChannel.Y] = local[:, 1]
    rows[mask, AgentChannel.COS] = np.cos(local[:, 2])
    rows[mask, AgentChannel.SIN] = np.sin(local[:, 2])
    rows[mask, AgentChannel.VX:AgentChannel.VY + 1] = vectors_to_local(vel_global, origin[2])
    rows[mask, AgentChannel.WIDTH] = ego.width_m
    rows[mask, AgentChannel.LENGTH] = ego.length_m
    rows[mask, AgentChannel.VEHICLE] = 1.0

    current = np.zeros(EGO_DIM)
    current[EgoChannel.COS] = 1.0
    current[EgoChannel.VX], current[EgoChannel.VY] = ego.velocities[-1]
    current[EgoChannel.AX], current[EgoChannel.AY] = ego.accelerations[-1]
    current[EgoChannel.STEERING] = ego.steering_rad[-1]
    current[EgoChannel.YAW_RATE] = ego.yaw_rate_radps[-1]
    return rows, mask, current


def _object_rows(frame: ObjectFrame, rows_idx: np.ndarray, origin: Tuple[float, float, float]
                 ) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Local (x, y, heading) [n, 3], local velocity [n, 2], size [n, 2], kind [n] of the given rows of a frame."""
    local = poses_to_local(frame.poses[rows_idx], origin)
    vel = vectors_to_local(frame.velocities[rows_idx], origin[2])
    return local, vel, frame.sizes[rows_idx], frame.kinds[rows_idx]


def _neighbour_rows(raw: RawScene, tokens: Sequence[str], cfg: FeatureConfig) -> Tuple[np.ndarray, np.ndarray]:
    """agents_past rows 1..K [K, V, 11] and mask [K, V]."""
    k, v_frames = cfg.num_neighbors, cfg.past_frames
    rows = np.zeros((k, v_frames, AGENT_DIM))
    mask = np.zeros((k, v_frames), dtype=bool)
    if not tokens:
        return rows, mask
    origin = raw.ego.current_pose
    times = np.array([f.timestamp_s for f in raw.agent_frames], dtype=np.float64)
    frame_idx = match_timestamps(times, history_grid_s(raw.ego.current_time_s, cfg), 0.5 * cfg.past_dt_s)
    slot_of = {tok: s for s, tok in enumerate(tokens)}
    for v, fi in enumerate(frame_idx):
        if fi < 0:
            continue
        frame = raw.agent_frames[int(fi)]
        pairs = [(slot_of[tok], r) for r, tok in enumerate(frame.tokens) if tok in slot_of]
        if not pairs:
            continue
        slots = np.array([p[0] for p in pairs], dtype=np.int64)
        local, vel, size, kind = _object_rows(frame, np.array([p[1] for p in pairs], dtype=np.int64), origin)
        rows[slots, v, AgentChannel.X] = local[:, 0]
        rows[slots, v, AgentChannel.Y] = local[:, 1]
        rows[slots, v, AgentChannel.COS] = np.cos(local[:, 2])
        rows[slots, v, AgentChannel.SIN] = np.sin(local[:, 2])
        rows[slots, v, AgentChannel.VX] = vel[:, 0]
        rows[slots, v, AgentChannel.VY] = vel[:, 1]
        rows[slots, v, AgentChannel.WIDTH] = size[:, 0]
        rows[slots, v, AgentChannel.LENGTH] = size[:, 1]
        rows[slots, v, AgentChannel.VEHICLE + np.clip(kind, 0, 2)] = 1.0
        mask[slots, v] = True
    return rows, mask


def _static_rows(raw: RawScene, cfg: FeatureConfig) -> Tuple[np.ndarray, np.ndarray]:
    """static_objects [S, 10] and mask [S]: the nearest within agent_radius_m."""
    s_slots = cfg.num_static_objects
    rows = np.zeros((s_slots, STATIC_DIM))
    mask = np.zeros(s_slots, dtype=bool)
    frame = raw.static_objects
    if len(frame.tokens) == 0:
        return rows, mask
    local_xy = points_to_local(frame.poses[:, :2], raw.ego.current_pose)
    dist = np.linalg.norm(local_xy, axis=1)
    idx = select_nearest_with_cap(dist, np.zeros(dist.shape, dtype=bool), s_slots, s_slots, cfg.agent_radius_m)
    if idx.size == 0:
        return rows, mask
    local, _, size, kind = _object_rows(frame, idx, raw.ego.current_pose)
    n = idx.size
    rows[:n, StaticChannel.X] = local[:, 0]
    rows[:n, StaticChannel.Y] = local[:, 1]
    rows[:n, StaticChannel.COS] = np.cos(local[:, 2])
    rows[:n, StaticChannel.SIN] = np.sin(local[:, 2])
    rows[:n, StaticChannel.WIDTH] = size[:, 0]
    rows[:n, StaticChannel.LENGTH] = size[:, 1]
    rows[np.arange(n), StaticChannel.CZONE_SIGN + np.clip(kind, 0, 3)] = 1.0
    mask[:n] = True
    return rows, mask


def lanes_in_range(raw: RawScene, cfg: FeatureConfig) -> List[Tuple[float, MapLane]]:
    """``(distance [m], lane)`` of every lane whose centreline passes within ``map_radius_m``, nearest first
    (ties by lane id, so the order never depends on the map API's iteration order). Distances are to the
    centreline's segments, all lanes at once."""
    if not raw.lanes:
        return []
    dist = polylines_distance(np.array(raw.ego.current_pose[:2]), [ln.centerline for ln in raw.lanes])
    out = [(float(d), ln) for d, ln in zip(dist, raw.lanes) if d <= cfg.map_radius_m]
    out.sort(key=lambda dl: (dl[0], dl[1].lane_id))
    return out


def polylines_distance(point_xy: np.ndarray, polylines: Sequence[np.ndarray]) -> np.ndarray:
    """[n] minimum distance [m] from one point to each polyline (segments; a one-point polyline is a point)."""
    starts, ends, owner = [], [], []
    for i, line in enumerate(polylines):
        pts = np.asarray(line, dtype=np.float64).reshape(-1, 2)
        if pts.shape[0] == 1:
            pts = np.concatenate([pts, pts])
        starts.append(pts[:-1])
        ends.append(pts[1:])
        owner.append(np.full(pts.shape[0] - 1, i))
    a, b, idx = np.concatenate(starts), np.concatenate(ends), np.concatenate(owner)
    ab = b - a
    denom = np.einsum("ij,ij->i", ab, ab)
    t = np.einsum("ij,ij->i", point_xy - a, ab) / np.where(denom > 0, denom, 1.0)
    t = np.clip(np.where(denom > 0, t, 0.0), 0.0, 1.0)
    d = np.linalg.norm(a + t[:, None] * ab - point_xy, axis=1)
    out = np.full(len(polylines), np.inf)
    np.minimum.at(out, idx, d)
    return out


def lane_vectors(lanes: Sequence[MapLane], lights: Sequence[TrafficLight], origin: Tuple[float, float, float],
                 num_points: int) -> np.ndarray:
    """[n, P, 12] LaneChannel rows of lanes in the local frame of ``origin`` (module docstring, step 5)."""
    n = len(lanes)
    rows = np.zeros((n, num_points, LANE_DIM))
    if n == 0:
        return rows
    pts = points_to_local(np.stack([ln.resampled(num_points) for ln in lanes]), origin)  # [n, 3, P, 2]
    centre, left, right = pts[:, 0], pts[:, 1], pts[:, 2]
    rows[:, :, LaneChannel.X:LaneChannel.Y + 1] = centre
    d = np.diff(centre, axis=1)  # [n, P - 1, 2]
    rows[:, :-1, LaneChannel.DX:LaneChannel.DY + 1] = d
    rows[:, -1, LaneChannel.DX:LaneChannel.DY + 1] = d[:, -1]
    rows[:, :, LaneChannel.LEFT_DX:LaneChannel.LEFT_DY + 1] = left - centre
    rows[:, :, LaneChannel.RIGHT_DX:LaneChannel.RIGHT_DY + 1] = right - centre
    rows[np.arange(n), :, LaneChannel.TL_GREEN + np.array([int(t) for t in lights])] = 1.0
    return rows


def lane_vector(lane: MapLane, traffic_light: TrafficLight, origin: Tuple[float, float, float],
                num_points: int) -> np.ndarray:
    """[P, 12] LaneChannel rows of one lane (see :func:`lane_vectors`)."""
    return lane_vectors([lane], [traffic_light], origin, num_points)[0]


def lane_traffic_light(lane: MapLane, traffic_lights: Mapping[str, TrafficLight]) -> TrafficLight:
    """A connector's status from the traffic-light data; lanes (and connectors without data): unknown."""
    if not lane.is_connector:
        return TrafficLight.UNKNOWN
    return traffic_lights.get(lane.lane_id, TrafficLight.UNKNOWN)


def split_polyline(points: np.ndarray, pieces: int) -> List[np.ndarray]:
    """A polyline [n, 2] cut into ``pieces`` parts of equal arc length (each keeps the original vertices inside
    it and gets interpolated end points; consecutive parts share their end point)."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    if pieces <= 1 or pts.shape[0] < 2:
        return [pts]
    s = arc_lengths(pts)
    cuts = np.linspace(0.0, s[-1], pieces + 1)
    out = []
    for a, b in zip(cuts[:-1], cuts[1:]):
        inner = (s > a) & (s < b)
        ends = points_at_arc_lengths(pts, s, [a, b])
        out.append(np.concatenate([ends[:1], pts[inner], ends[1:]]))
    return out


def lane_pieces(lane: MapLane, segment_m: Optional[float]) -> List[MapLane]:
    """``lane`` itself, or (longer than ``segment_m``) its pieces of equal length, ids ``<id>#<k>`` (same roadblock,
    speed limit and kind). Centreline and boundaries are cut at the same fractions of their own lengths."""
    if segment_m is None:
        return [lane]
    cached = lane._pieces.get(segment_m)  # the planner keeps MapLanes across steps: cut (and resample) once
    if cached is not None:
        return cached
    length = polyline_length_m(lane.centerline)
    n = int(np.ceil(length / segment_m - 1e-9))
    out = [lane]
    if n > 1:
        parts = [split_polyline(line, n) for line in (lane.centerline, lane.left_boundary, lane.right_boundary)]
        out = [MapLane(f"{lane.lane_id}#{k}", lane.roadblock_id, parts[0][k], parts[1][k], parts[2][k],
                       lane.speed_limit_mps, lane.is_connector) for k in range(n)]
    lane._pieces[segment_m] = out
    return out


def _lane_rows(raw: RawScene, cfg: FeatureConfig) -> Dict[str, np.ndarray]:
    l_slots, r_slots, p = cfg.num_lanes, cfg.num_route_lanes, cfg.lane_points
    out = {
        "lanes": np.zeros((l_slots, p, LANE_DIM)),
        "lanes_speed_limit": np.zeros(l_slots),
        "lanes_has_speed_limit": np.zeros(l_slots, dtype=bool),
        "lanes_mask": np.zeros(l_slots, dtype=bool),
        "route_lanes": np.zeros((r_slots, p, LANE_DIM)),
        "route_lanes_mask": np.zeros(r_slots, dtype=bool),
    }
    origin = raw.ego.current_pose
    in_range = lanes_in_range(raw, cfg)
    light = {id(lane): lane_traffic_light(lane, raw.traffic_lights) for _, lane in in_range}
    if cfg.lane_segment_m is not None:  # pieces nearest first, each with its parent's traffic light
        pieces = [(piece, id(lane)) for _, lane in in_range for piece in lane_pieces(lane, cfg.lane_segment_m)]
        dist = polylines_distance(np.array(origin[:2]), [pc.centerline for pc, _ in pieces]) if pieces else []
        order = sorted(range(len(pieces)), key=lambda i: (dist[i], pieces[i][0].lane_id))
        in_range = [(float(dist[i]), pieces[i][0]) for i in order if dist[i] <= cfg.map_radius_m]
        light.update({id(pieces[i][0]): light[pieces[i][1]] for i in order})
    route = set(raw.route_roadblock_ids)
    near = [lane for _, lane in in_range[:l_slots]]
    route_lanes = [lane for _, lane in in_range if lane.roadblock_id in route][:r_slots]
    # vectorise each distinct lane once
    unique: Dict[str, MapLane] = {}
    for lane in near + route_lanes:
        unique.setdefault(lane.lane_id + ("c" if lane.is_connector else "l"), lane)
    keys = list(unique)
    vecs = lane_vectors([unique[k] for k in keys], [light[id(unique[k])] for k in keys], origin, p)
    row_of = {k: i for i, k in enumerate(keys)}

    def key(lane: MapLane) -> str:
        return lane.lane_id + ("c" if lane.is_connector else "l")

    for slot, lane in enumerate(near):
        out["lanes"][slot] = vecs[row_of[key(lane)]]
        out["lanes_mask"][slot] = True
        if lane.speed_limit_mps is not None:
            out["lanes_speed_limit"][slot] = lane.speed_limit_mps
            out["lanes_has_speed_limit"][slot] = True
    for slot, lane in enumerate(route_lanes):
        out["route_lanes"][slot] = vecs[row_of[key(lane)]]
        out["route_lanes_mask"][slot] = True
    return out


def _to_tensors(arrays: Mapping[str, np.ndarray]) -> Features:
    out: Features = {}
    for key, a in arrays.items():
        if a.dtype == bool:
            out[key] = torch.from_numpy(np.ascontiguousarray(a))
        else:
            if not np.all(np.isfinite(a)):
                raise ValueError(f"feature {key!r} has non-finite values (bad raw input)")
            out[key] = torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))
    return out


def scene_frame(raw: RawScene, cfg: FeatureConfig) -> Optional[RouteFrame]:
    """The route frame of the scene when ``cfg.frame == "route"`` (its reference line from ``raw``), else None
    (the ego frame). Plans of a model with a route frame map back with :meth:`RouteFrame.poses_to_ego`."""
    if cfg.frame != "route":
        return None
    return RouteFrame.from_scene(raw, RouteFrameConfig(cfg.route_back_m, cfg.route_forward_m, cfg.route_step_m))


def build_features(raw: RawScene, cfg: FeatureConfig, frame: Optional[RouteFrame] = None) -> Features:
    """The model inputs of one sample (no batch dim), exactly the input keys of :mod:`nuplan_pidimt.schema`.

    Built in the ego frame (steps 1-6), then, with ``cfg.frame == "route"``, rewritten in the route frame
    (step 7; ``frame`` when given, else :func:`scene_frame`).

    :raises ValueError: when the raw scene yields non-finite values (naming the feature).
    """
    ego_row, ego_mask, ego_current = _ego_rows(raw, cfg)
    tokens = select_agents(raw, cfg)
    nb_rows, nb_mask = _neighbour_rows(raw, tokens, cfg)
    static_rows, static_mask = _static_rows(raw, cfg)
    arrays: Dict[str, np.ndarray] = {
        "agents_past": np.concatenate([ego_row[None], nb_rows], axis=0),
        "agents_past_mask": np.concatenate([ego_mask[None], nb_mask], axis=0),
        "ego_current": ego_current,
        "static_objects": static_rows,
        "static_objects_mask": static_mask,
    }
    arrays.update(_lane_rows(raw, cfg))
    if cfg.frame == "route":  # 7. the route frame
        features_to_route(arrays, frame if frame is not None else scene_frame(raw, cfg))
    return _to_tensors(arrays)


def build_targets(raw: RawScene, future: RawFuture, cfg: FeatureConfig,
                  route: Optional[RouteFrame] = None) -> Features:
    """Training targets of one sample: ``agents_future`` [N, T, 3] (x, y, heading) of the ego and the first N-1
    neighbour slots of :func:`build_features`, in the current ego frame (or the route frame, as the features),
    with ``agents_future_mask`` [N, T] (future times matched by timestamp within half a future step; unmatched
    frames masked)."""
    n, t = cfg.num_decoded_agents, cfg.future_steps
    poses = np.zeros((n, t, FUTURE_DIM))
    mask = np.zeros((n, t), dtype=bool)
    origin = raw.ego.current_pose
    grid = future_grid_s(raw.ego.current_time_s, cfg)
    tol = 0.5 * cfg.future_dt_s
    idx = match_timestamps(future.ego_timestamps_s, grid, tol)
    ok = idx >= 0
    poses[0, ok] = poses_to_local(future.ego_poses[idx[ok]], origin)
    mask[0, ok] = True
    tokens = select_agents(raw, cfg)[: n - 1]
    if tokens:
        slot_of = {tok: s + 1 for s, tok in enumerate(tokens)}
        times = np.array([f.timestamp_s for f in future.agent_frames], dtype=np.float64)
        for step, fi in enumerate(match_timestamps(times, grid, tol)):
            if fi < 0:
                continue
            frame = future.agent_frames[int(fi)]
            pairs = [(slot_of[tok], r) for r, tok in enumerate(frame.tokens) if tok in slot_of]
            if not pairs:
                continue
            slots = np.array([p[0] for p in pairs], dtype=np.int64)
            rows = np.array([p[1] for p in pairs], dtype=np.int64)
            poses[slots, step] = poses_to_local(frame.poses[rows], origin)
            mask[slots, step] = True
    arrays = {"agents_future": poses, "agents_future_mask": mask}
    if cfg.frame == "route":
        targets_to_route(arrays, route if route is not None else scene_frame(raw, cfg))
    return _to_tensors(arrays)


def collate(samples: Sequence[Mapping[str, torch.Tensor]], same_keys: bool = True) -> Features:
    """Stack per-sample feature dicts into a batch with a leading B dim, keys (and their order) those of sample 0.

    :param same_keys: every sample must have exactly sample 0's keys in the same order; False: the others must
        hold sample 0's keys and may have more, which are left out (the training loader's rule).
    :raises ValueError: on no samples or a sample whose keys do not fit.
    """
    if not samples:
        raise ValueError("collate got no samples")
    keys = list(samples[0].keys())
    for i, s in enumerate(samples):
        fits = list(s.keys()) == keys if same_keys else all(k in s for k in keys)
        if not fits:
            raise ValueError(f"collate: sample {i} has keys {sorted(s)}, sample 0 has {sorted(keys)}")
    return {k: torch.stack([s[k] for s in samples], dim=0) for k in keys}


def nearest_lane(raw: RawScene, cfg: FeatureConfig, max_distance_m: float = 5.0) -> Optional[MapLane]:
    """The current lane for the planner's fallback: the nearest lane within ``max_distance_m`` whose direction
    at its closest point agrees with the ego heading (else the nearest lane in range), or None without lanes."""
    in_range = lanes_in_range(raw, cfg)
    origin = raw.ego.current_pose
    for dist, lane in in_range:
        if dist > max_distance_m:
            break
        local = points_to_local(lane.centerline, origin)
        if local.shape[0] < 2:
            continue
        j = int(np.clip(np.argmin(np.linalg.norm(local, axis=1)), 0, local.shape[0] - 2))
        direction = local[j + 1] - local[j]
        if direction[0] > 0.0:  # points forward in the ego frame: cos(heading error) > 0
            return lane
    return in_range[0][1] if in_range else None
