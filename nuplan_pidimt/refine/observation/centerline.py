"""Route centerline: shortest path over the lane graph restricted to the route roadblocks (PDM-Closed).

Devkit-free: the graph is plain data (lane id -> successors, length, roadblock id, baseline); the adapter builds it
from the devkit map API.
"""
from __future__ import annotations

import heapq
from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from nuplan_pidimt.geometry.planar import distinct_mask, wrap_angle_atan2
from nuplan_pidimt.refine.geometry import Path


@dataclass
class LaneNode:
    """One lane or lane connector.

    :ivar successors: ids of the lanes it leads to.
    :ivar length_m: baseline length [m] (the search cost of entering this lane).
    :ivar baseline: [K, 2] or [K, 3] points in travel direction (needed by :func:`build_centerline`).
    :ivar speed_limit_mps: NaN when unknown.
    :ivar polygon: optional lane polygon (used to find the lanes that contain the ego).
    """

    lane_id: str
    roadblock_id: str
    successors: Tuple[str, ...] = ()
    length_m: float = 0.0
    baseline: Optional[np.ndarray] = None
    speed_limit_mps: float = float("nan")
    polygon: Optional[Any] = None


@dataclass
class LaneGraph:
    lanes: Dict[str, LaneNode] = field(default_factory=dict)

    def add(self, node: LaneNode) -> None:
        self.lanes[node.lane_id] = node


def route_lane_search(graph: LaneGraph, start_lane_ids: Sequence[str], route_roadblock_ids: Sequence[str],
                      max_roadblocks: int = 30) -> List[str]:
    """Lane sequence from one of the start lanes to the deepest reachable route roadblock, shortest first.

    Dijkstra over lanes whose roadblock is on the route, never moving back along the route, at most
    ``max_roadblocks`` roadblocks past the start's. The goal is the lane in the deepest reachable roadblock with the
    lowest cost (sum of entered lane lengths).

    :raises ValueError: when no start lane is in the graph on the route.
    """
    rb_index: Dict[str, int] = {}
    for i, rb in enumerate(route_roadblock_ids):
        rb_index.setdefault(rb, i)
    starts = [lid for lid in start_lane_ids if lid in graph.lanes and graph.lanes[lid].roadblock_id in rb_index]
    if not starts:
        raise ValueError(f"route_lane_search: none of the start lanes {list(start_lane_ids)} is in the graph on the "
                         f"route {list(route_roadblock_ids)[:5]}...")
    start_idx = min(rb_index[graph.lanes[lid].roadblock_id] for lid in starts)
    max_idx = start_idx + max_roadblocks
    dist: Dict[str, float] = {}
    parent: Dict[str, Optional[str]] = {}
    heap: List[Tuple[float, str]] = []
    for lid in starts:
        dist[lid] = 0.0
        parent[lid] = None
        heapq.heappush(heap, (0.0, lid))
    best = (-1, 0.0, starts[0])  # (roadblock index, -cost, lane id) maximised
    done = set()
    while heap:
        cost, lid = heapq.heappop(heap)
        if lid in done:
            continue
        done.add(lid)
        idx = rb_index[graph.lanes[lid].roadblock_id]
        if (idx, -cost) > best[:2]:
            best = (idx, -cost, lid)
        for nxt in graph.lanes[lid].successors:
            node = graph.lanes.get(nxt)
            if node is None or node.roadblock_id not in rb_index:
                continue
            nidx = rb_index[node.roadblock_id]
            if nidx < idx or nidx > max_idx:
                continue
            ncost = cost + max(node.length_m, 0.0)
            if ncost < dist.get(nxt, np.inf):
                dist[nxt] = ncost
                parent[nxt] = lid
                heapq.heappush(heap, (ncost, nxt))
    lanes = [best[2]]
    while parent[lanes[-1]] is not None:
        lanes.append(parent[lanes[-1]])
    return lanes[::-1]


def build_centerline(graph: LaneGraph, lane_ids: Sequence[str], resolution_m: float = 0.5,
                     unknown_speed_limit_mps: float = float("nan")) -> Tuple[np.ndarray, np.ndarray]:
    """Concatenate the lanes' baselines into one discretised path.

    :return: poses [P, 3] (x, y, heading) every ``resolution_m`` and speed limits [P] (of the lane each station is on;
        ``unknown_speed_limit_mps`` where NaN).
    """
    xy_parts, limit_parts = [], []
    for lid in lane_ids:
        node = graph.lanes[lid]
        if node.baseline is None or len(node.baseline) < 2:
            raise ValueError(f"build_centerline: lane {lid!r} has no baseline")
        pts = np.asarray(node.baseline, dtype=np.float64)[:, :2]
        if xy_parts and np.linalg.norm(pts[0] - xy_parts[-1][-1]) < 1e-6:
            pts = pts[1:]
        xy_parts.append(pts)
        limit = node.speed_limit_mps if np.isfinite(node.speed_limit_mps) else unknown_speed_limit_mps
        limit_parts.append(np.full(len(pts), limit))
    xy = np.concatenate(xy_parts)
    limits = np.concatenate(limit_parts)
    raw = Path(xy)
    keep = distinct_mask(xy, 1e-6)  # the points Path keeps
    raw_s = raw.s  # stations of the kept raw points
    limits = limits[keep]
    path = raw.resampled(resolution_m)
    # segment i (raw point i -> i + 1) belongs to the lane that contributed point i + 1
    idx = np.clip(np.searchsorted(raw_s, path.s, side="right"), 0, len(limits) - 1)
    poses = np.column_stack([path.xy, wrap_angle_atan2(path.heading)])
    return poses, limits[idx]


def lanes_containing(graph: LaneGraph, x: float, y: float) -> List[str]:
    """Ids of the lanes whose polygon contains (x, y) (lanes without a polygon are skipped)."""
    from shapely.geometry import Point

    pt = Point(x, y)
    return [lid for lid, node in graph.lanes.items() if node.polygon is not None and node.polygon.covers(pt)]


def start_lane(graph: LaneGraph, x: float, y: float, heading: float, candidates: Optional[Sequence[str]] = None,
               heading_weight_m_per_rad: float = 5.0) -> str:
    """The lane to start the centerline search from: smallest baseline distance + weighted heading error.

    :param candidates: lane ids to consider (default: all lanes with a baseline).
    :raises ValueError: when no candidate has a baseline.
    """
    ids = [lid for lid in (candidates if candidates is not None else graph.lanes)
           if lid in graph.lanes and graph.lanes[lid].baseline is not None]
    if not ids:
        raise ValueError("start_lane: no candidate lane with a baseline")
    best_id, best_cost = ids[0], np.inf
    for lid in ids:
        path = Path(np.asarray(graph.lanes[lid].baseline, dtype=np.float64)[:, :2])
        s = path.project(np.array([[x, y]]))
        st = path.interpolate(s)[0]
        dist = float(np.hypot(st[0] - x, st[1] - y))
        err = abs(float(wrap_angle_atan2(st[2] - heading)))
        cost = dist + heading_weight_m_per_rad * err
        if cost < best_cost:
            best_id, best_cost = lid, cost
    return best_id
