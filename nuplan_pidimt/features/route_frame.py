"""The route frame: a curvilinear (Frenet) frame along the route's reference line, devkit-free.

With ``FeatureConfig.frame = "route"`` every position of the scene (agents, static objects, lanes, targets) is
expressed as ``(s, d)``: arc length ``s`` [m] along a reference line that follows the route, ``s = 0`` at the
ego's projection, and signed lateral offset ``d`` [m] (left positive); headings and velocities are taken relative
to the reference line's direction at their projection. A road of any shape - an S-curve, a skewed junction, a
300 m bend - then looks like the straight road it is to a driver: keeping the lane is ``d = const`` whatever the
geometry, so lane keeping no longer depends on the road shapes seen in training. The network's plan comes out in
the same frame and :meth:`RouteFrame.poses_to_ego` maps it back to the ego frame (exact for any plan).

The reference line, in numbered steps (:func:`reference_line`):

1. **Start lane.** Of the lanes on route roadblocks, the one nearest the ego (distance + ``5 m/rad`` heading
   error) picks the start roadblock; each lane of that roadblock is a candidate start.
2. **Forward chain.** From each candidate, follow route lanes whose start is within ``_JOIN_M`` of the current
   end, later on the route; the chain that reaches the furthest route roadblock wins (ties: the nearest start),
   so on an approach to a turn the line runs in the lane the route turns from.
3. **Backward chain.** From the start lane's first point, follow any lane that ends there (smallest heading
   change) for ``back_m``, so the ego's history maps onto the road it drove.
4. **Straight extensions** at both ends up to ``back_m`` behind and ``forward_m`` ahead of the ego, then
   resampling every ``step_m``. Without a route lane near the ego the line is the straight line along the ego's
   heading: the route frame is then the ego frame.

Projections extrapolate along the end segments, so every point has coordinates and the map back is exact.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from nuplan_pidimt.features.raw import MapLane, RawScene
from nuplan_pidimt.geometry.planar import arc_lengths, distinct_mask, points_to_local, polyline_length_m, \
    resample_by_step, segment_headings, vectors_to_local, wrap_angle
from nuplan_pidimt.schema import AgentChannel, LaneChannel, StaticChannel

_JOIN_M = 1.5  # [m] a lane continues another when its first point lies this close to the other's last point
_JOIN_HEADING_RAD = np.deg2rad(45.0)  # ... and their directions there differ by less than this
_START_RADIUS_M = 10.0  # [m] route lanes farther from the ego than this cannot start the line
_HEADING_WEIGHT_M_PER_RAD = 5.0


@dataclass(frozen=True)
class RouteFrameConfig:
    """Extent and resolution of the reference line."""

    back_m: float = 60.0  # [m] behind the ego (covers the 2 s history at 30 m/s)
    forward_m: float = 300.0  # [m] ahead of the ego (covers 8 s at 37 m/s)
    step_m: float = 1.0  # [m] station spacing (chord error < 0.01 m on a 15 m radius)

    def __post_init__(self) -> None:
        for name in ("back_m", "forward_m", "step_m"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"RouteFrameConfig.{name} must be a finite number > 0, got {v}")


def _clean(xy: np.ndarray) -> np.ndarray:
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    return xy[distinct_mask(xy, 1e-6)]


def _lane_cost(pts: np.ndarray, pose: Tuple[float, float, float]) -> Tuple[float, float]:
    """(distance [m] of the ego to a cleaned centreline ``pts``, heading error [rad] there)."""
    if pts.shape[0] < 2:
        return float("inf"), float("inf")
    a, b = pts[:-1], pts[1:]
    ab = b - a
    p = np.array(pose[:2])
    t = np.clip(np.einsum("ij,ij->i", p - a, ab) / np.einsum("ij,ij->i", ab, ab), 0.0, 1.0)
    dist = np.linalg.norm(a + t[:, None] * ab - p, axis=1)
    j = int(np.argmin(dist))
    err = abs(float(wrap_angle(np.arctan2(ab[j, 1], ab[j, 0]) - pose[2])))
    return float(dist[j]), err


def _joins(prev_xy: np.ndarray, next_xy: np.ndarray) -> Optional[float]:
    """Gap [m] when ``next`` continues ``prev`` (first point near the last, directions agree), else None."""
    gap = float(np.linalg.norm(next_xy[0] - prev_xy[-1]))
    if gap > _JOIN_M:
        return None
    turn = abs(float(wrap_angle(segment_headings(next_xy)[0] - segment_headings(prev_xy)[-1])))
    return gap if turn < _JOIN_HEADING_RAD else None


def _forward_chain(start: MapLane, lanes: Sequence[MapLane], lines: Dict[int, np.ndarray],
                   route_index: Dict[str, int], length_m: float) -> Tuple[List[np.ndarray], int]:
    """Centrelines of the route lanes chained from ``start`` (at most ``length_m`` beyond its start), and the
    route index of the last one. ``lines`` maps ``id(lane)`` to its cleaned centreline."""
    cur = lines[id(start)]
    parts, idx, total = [cur], route_index[start.roadblock_id], 0.0
    used = {start.lane_id}
    while total < length_m:
        best: Optional[Tuple[int, float, MapLane]] = None
        for lane in lanes:
            if lane.lane_id in used or route_index[lane.roadblock_id] <= idx:
                continue
            xy = lines[id(lane)]
            if xy.shape[0] < 2:
                continue
            gap = _joins(cur, xy)
            if gap is not None and (best is None or (route_index[lane.roadblock_id], gap) < best[:2]):
                best = (route_index[lane.roadblock_id], gap, lane)
        if best is None:
            break
        idx, lane = best[0], best[2]
        used.add(lane.lane_id)
        cur = lines[id(lane)]
        total += polyline_length_m(cur)
        parts.append(cur)
    return parts, idx


def _backward_chain(first: np.ndarray, lanes: Sequence[MapLane], lines: Dict[int, np.ndarray], length_m: float
                    ) -> List[np.ndarray]:
    """Centrelines of lanes ending where ``first`` starts, newest last, for about ``length_m``."""
    parts: List[np.ndarray] = []
    cur, total, used = first, 0.0, set()
    while total < length_m:
        best: Optional[Tuple[float, MapLane, np.ndarray]] = None
        for lane in lanes:
            if lane.lane_id in used:
                continue
            xy = lines[id(lane)]
            if xy.shape[0] < 2:
                continue
            gap = _joins(xy, cur)
            if gap is None:
                continue
            turn = abs(float(wrap_angle(segment_headings(cur)[0] - segment_headings(xy)[-1])))
            if best is None or turn < best[0]:
                best = (turn, lane, xy)
        if best is None:
            break
        used.add(best[1].lane_id)
        cur = best[2]
        total += polyline_length_m(cur)
        parts.insert(0, cur)
    return parts


def reference_line(raw: RawScene, cfg: RouteFrameConfig = RouteFrameConfig()) -> np.ndarray:
    """[P, 2] global reference line through the ego's route (module docstring, steps 1-4), ``step_m`` apart."""
    pose = raw.ego.current_pose
    route_index: Dict[str, int] = {}
    for i, rb in enumerate(raw.route_roadblock_ids):
        route_index.setdefault(rb, i)
    lines = {id(ln): _clean(ln.centerline) for ln in raw.lanes}  # each lane cleaned once per call
    on_route = [ln for ln in raw.lanes if ln.roadblock_id in route_index and lines[id(ln)].shape[0] >= 2]
    heading_vec = np.array([np.cos(pose[2]), np.sin(pose[2])])
    here = np.array(pose[:2])
    parts: List[np.ndarray] = []
    if on_route:
        costs = []
        for lane in on_route:
            dist, err = _lane_cost(lines[id(lane)], pose)
            costs.append(dist + _HEADING_WEIGHT_M_PER_RAD * err if dist <= _START_RADIUS_M else np.inf)
        best = int(np.argmin(costs))
        if np.isfinite(costs[best]):
            start_rb = on_route[best].roadblock_id
            starts = sorted((i for i, ln in enumerate(on_route) if ln.roadblock_id == start_rb),
                            key=lambda i: (costs[i], on_route[i].lane_id))
            chosen: Optional[Tuple[Tuple[int, float], List[np.ndarray]]] = None
            for i in starts:
                if not np.isfinite(costs[i]):
                    continue
                chain, last = _forward_chain(on_route[i], on_route, lines, route_index, cfg.forward_m + cfg.back_m)
                key = (-last, costs[i])
                if chosen is None or key < chosen[0]:
                    chosen = (key, chain)
            assert chosen is not None
            parts = _backward_chain(chosen[1][0], raw.lanes, lines, cfg.back_m) + chosen[1]
    if parts:
        xy = _clean(np.concatenate(parts))
    else:
        xy = np.stack([here, here + heading_vec])
    if xy.shape[0] < 2:
        xy = np.stack([xy[0], xy[0] + heading_vec])
    # 4. straight extensions: behind the ego's projection by back_m, ahead by forward_m
    s = arc_lengths(xy)
    s_ego = float(_project(xy, s, here[None])[0][0])
    headings = segment_headings(xy)
    h0, h1 = headings[0], headings[-1]
    behind = s_ego - cfg.back_m
    ahead = s_ego + cfg.forward_m - s[-1]
    if behind < 0:
        xy = np.vstack([xy[0] + behind * np.array([np.cos(h0), np.sin(h0)]), xy])
    if ahead > 0:
        xy = np.vstack([xy, xy[-1] + ahead * np.array([np.cos(h1), np.sin(h1)])])
    return resample_by_step(xy, cfg.step_m)  # the ends are the line's own (its points are distinct)


_COARSE = 10  # vertices per coarse vertex of the nearest-vertex search


def _nearest_vertex(xy: np.ndarray, points: np.ndarray) -> np.ndarray:
    """[M] index of (about) the nearest vertex of ``xy`` to each point: the nearest of every ``_COARSE``-th vertex,
    then the nearest within ``_COARSE`` vertices of it."""
    coarse = xy[::_COARSE]
    jc = np.argmin(np.sum(coarse * coarse, axis=1)[None] - 2.0 * points @ coarse.T, axis=1) * _COARSE  # [M]
    window = np.clip(jc[:, None] + np.arange(-_COARSE, _COARSE + 1)[None], 0, xy.shape[0] - 1)  # [M, W]
    d2 = np.sum((xy[window] - points[:, None]) ** 2, axis=-1)
    return window[np.arange(points.shape[0]), np.argmin(d2, axis=1)]


def _project(xy: np.ndarray, s: np.ndarray, points: np.ndarray) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(s [M], d [M], segment index [M]) of [M, 2] points on the polyline ``xy`` with stations ``s``: the nearer
    of the two segments at the nearest vertex; the first and last segments extend to infinity (extrapolation)."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    if points.shape[0] == 0:
        return np.zeros(0), np.zeros(0), np.zeros(0, dtype=np.int64)
    a, ab = xy[:-1], np.diff(xy, axis=0)
    len2 = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12)
    n_seg = a.shape[0]
    near = _nearest_vertex(xy, points)
    best_d2 = np.full(points.shape[0], np.inf)
    best_j = np.zeros(points.shape[0], dtype=np.int64)
    best_u = np.zeros(points.shape[0])
    lower = np.zeros(n_seg)
    upper = np.ones(n_seg)
    lower[0], upper[-1] = -np.inf, np.inf
    for j in (np.clip(near - 1, 0, n_seg - 1), np.clip(near, 0, n_seg - 1)):
        rel = points - a[j]
        u = np.clip(np.einsum("mi,mi->m", rel, ab[j]) / len2[j], lower[j], upper[j])
        d2 = np.sum((rel - u[:, None] * ab[j]) ** 2, axis=1)
        better = d2 < best_d2
        best_d2 = np.where(better, d2, best_d2)
        best_j = np.where(better, j, best_j)
        best_u = np.where(better, u, best_u)
    seg_len = np.sqrt(len2[best_j])
    rel = points - a[best_j]
    cross = ab[best_j, 0] * rel[:, 1] - ab[best_j, 1] * rel[:, 0]
    return s[best_j] + best_u * seg_len, cross / seg_len, best_j


class RouteFrame:
    """A reference line in the ego frame, with ``s = 0`` at the ego's projection, and the maps between frames.

    :param line_local: [P, 2] reference line in the current ego frame (>= 2 distinct points).
    """

    def __init__(self, line_local: np.ndarray) -> None:
        xy = _clean(line_local)
        if xy.shape[0] < 2:
            raise ValueError(f"RouteFrame needs a line of >= 2 distinct points, got {xy.shape[0]}")
        s = arc_lengths(xy)
        s_ego = _project(xy, s, np.zeros((1, 2)))[0][0]
        self.xy = xy
        self.s = s - s_ego
        seg = np.diff(xy, axis=0)
        self.seg_heading = np.arctan2(seg[:, 1], seg[:, 0])  # [P-1]

    @staticmethod
    def from_scene(raw: RawScene, cfg: RouteFrameConfig = RouteFrameConfig()) -> "RouteFrame":
        return RouteFrame(points_to_local(reference_line(raw, cfg), raw.ego.current_pose))

    # ---------------------------------------------------------------- ego frame -> route frame
    def points_to_route(self, points: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """Ego-frame points [..., 2] -> (route-frame points [..., 2] = (s, d), reference heading there [...])."""
        pts = np.asarray(points, dtype=np.float64)
        flat = pts.reshape(-1, 2)
        s, d, j = _project(self.xy, self.s, flat)
        out = np.stack([s, d], axis=-1).reshape(pts.shape)
        return out, self.seg_heading[j].reshape(pts.shape[:-1])

    def poses_to_route(self, poses: np.ndarray) -> np.ndarray:
        """Ego-frame poses [..., 3] -> route-frame poses (s, d, heading - reference heading)."""
        p = np.asarray(poses, dtype=np.float64)
        sd, ref = self.points_to_route(p[..., :2])
        return np.concatenate([sd, wrap_angle(p[..., 2] - ref)[..., None]], axis=-1)

    # ---------------------------------------------------------------- route frame -> ego frame
    def poses_to_ego(self, poses: np.ndarray) -> np.ndarray:
        """Route-frame poses [..., 3] (s, d, relative heading) -> ego-frame poses (x, y, heading)."""
        p = np.asarray(poses, dtype=np.float64)
        s = p[..., 0]
        j = np.clip(np.searchsorted(self.s, s, side="right") - 1, 0, len(self.seg_heading) - 1)
        h = self.seg_heading[j]
        t = np.stack([np.cos(h), np.sin(h)], axis=-1)
        n = np.stack([-np.sin(h), np.cos(h)], axis=-1)
        base = self.xy[j] + (s - self.s[j])[..., None] * t
        xy = base + p[..., 1:2] * n
        return np.concatenate([xy, wrap_angle(p[..., 2] + h)[..., None]], axis=-1)


def _poses_rows(frame: RouteFrame, rows: np.ndarray, mask: np.ndarray, x: int, cos: int,
                vx: Optional[int] = None) -> None:
    """Rows [..., C] with x, y at ``x``, ``x + 1``, cos, sin at ``cos``, ``cos + 1`` and optionally a velocity at
    ``vx``, ``vx + 1``: the rows where ``mask`` is True are rewritten in the route frame, in place."""
    sel = rows[mask]
    if sel.shape[0] == 0:
        return
    sd, ref = frame.points_to_route(sel[:, x:x + 2])
    heading = np.arctan2(sel[:, cos + 1], sel[:, cos]) - ref
    sel[:, x:x + 2] = sd
    sel[:, cos], sel[:, cos + 1] = np.cos(heading), np.sin(heading)
    if vx is not None:
        sel[:, vx:vx + 2] = vectors_to_local(sel[:, vx:vx + 2], ref)
    rows[mask] = sel


def features_to_route(arrays: Dict[str, np.ndarray], frame: RouteFrame) -> None:
    """Rewrite ego-frame feature arrays (:mod:`nuplan_pidimt.schema` keys, no batch dim) in the route frame, in
    place. ``ego_current`` keeps its body-frame values; lane ``dx, dy`` are the differences of the mapped centre
    points and the boundary offsets those of the mapped boundary points."""
    _poses_rows(frame, arrays["agents_past"], arrays["agents_past_mask"], AgentChannel.X, AgentChannel.COS,
                AgentChannel.VX)
    _poses_rows(frame, arrays["static_objects"], arrays["static_objects_mask"], StaticChannel.X, StaticChannel.COS)
    for key in ("lanes", "route_lanes"):
        rows, mask = arrays[key], arrays[key + "_mask"]
        sel = rows[mask]  # [n, P, 12]
        if sel.shape[0] == 0:
            continue
        centre = sel[..., LaneChannel.X:LaneChannel.Y + 1]
        left = centre + sel[..., LaneChannel.LEFT_DX:LaneChannel.LEFT_DY + 1]
        right = centre + sel[..., LaneChannel.RIGHT_DX:LaneChannel.RIGHT_DY + 1]
        mapped = frame.points_to_route(np.stack([centre, left, right]))[0]
        c = mapped[0]
        sel[..., LaneChannel.X:LaneChannel.Y + 1] = c
        d = np.diff(c, axis=1)
        sel[:, :-1, LaneChannel.DX:LaneChannel.DY + 1] = d
        sel[:, -1, LaneChannel.DX:LaneChannel.DY + 1] = d[:, -1]
        sel[..., LaneChannel.LEFT_DX:LaneChannel.LEFT_DY + 1] = mapped[1] - c
        sel[..., LaneChannel.RIGHT_DX:LaneChannel.RIGHT_DY + 1] = mapped[2] - c
        rows[mask] = sel


def targets_to_route(arrays: Dict[str, np.ndarray], frame: RouteFrame) -> None:
    """Rewrite ego-frame ``agents_future`` poses (x, y, heading) in the route frame, in place."""
    poses, mask = arrays["agents_future"], arrays["agents_future_mask"]
    if mask.any():
        poses[mask] = frame.poses_to_route(poses[mask])


__all__ = ["RouteFrame", "RouteFrameConfig", "features_to_route", "reference_line", "targets_to_route"]
