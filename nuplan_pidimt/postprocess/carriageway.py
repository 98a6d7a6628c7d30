"""Keep the final ego plan on the route's carriageway: a lateral projection in the route frame (devkit-free).

A learned plan can keep a lateral offset that no lane has: it hugs the outer edge of a four-lane arterial, or
comes out of a skewed right turn at the road's edge, and the devkit's tracker, which swings wider still, takes
the ego off the drivable area. The collision constraint and the speed smoothing only re-time a plan along its
own path, so they cannot correct this. This module bounds the path sideways, in numbered steps:

1. **Bounds.** Every lane of a route roadblock near the ego is mapped into the route frame (arc length ``s``
   along the reference line, lateral offset ``d``, :mod:`nuplan_pidimt.features.route_frame`). At stations
   ``station_step_m`` apart, ``lo(s)`` is the outermost right boundary and ``hi(s)`` the outermost left
   boundary of the route lanes covering that station; the rear axle must stay half the ego's
   width plus ``edge_margin_m`` inside them. Every lane of the route counts, so changing lanes across the route's
   lanes is never restricted; stations no route lane covers have no bound.
2. **Re-entry.** An ego already beyond a bound (by ``e``) is not moved sideways at once: the bound is relaxed by
   ``e * (1 - s / L)`` over ``L = max(reentry_m, reentry_s * speed)``. An ego more than ``max_excess_m`` beyond
   the bounds is not on the route's lanes (a car park, a pick-up bay): the plan is left alone.
3. **Projection.** Each frame's ``d`` is clipped into its station's bounds; its heading turns by the change of
   the path's slope ``atan(dd/ds)`` there, so the path stays a path. Frames within the bounds keep their pose,
   and clipping acts on ``d`` as a function of ``s``, so it commutes with any re-timing along the path.

Plans of an ego-frame network go through the same route frame (:meth:`RouteFrame.from_scene`).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import List, Optional, Sequence, Tuple

import numpy as np

from nuplan_pidimt.config import CarriagewayConfig, FeatureConfig
from nuplan_pidimt.features.builder import lanes_in_range
from nuplan_pidimt.features.raw import MapLane, RawScene
from nuplan_pidimt.features.route_frame import RouteFrame, RouteFrameConfig
from nuplan_pidimt.geometry.planar import points_to_local, wrap_angle

_MIN_DS_M = 0.05  # [m] slope differences over shorter station gaps are taken as zero (a standing plan)


@dataclass(frozen=True)
class Bounds:
    """Lateral bounds of the rear axle at stations ``s`` (NaN where no route lane covers a station)."""

    s: np.ndarray  # [S] [m]
    lo: np.ndarray  # [S] [m] lowest allowed d (right)
    hi: np.ndarray  # [S] [m] highest allowed d (left)

    def at(self, s: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """(lo, hi) at arbitrary stations: those of the nearest station; NaN outside the covered range."""
        if self.s.shape[0] == 0:
            nan = np.full(np.shape(s), np.nan)
            return nan, nan.copy()
        step = self.s[1] - self.s[0] if self.s.shape[0] > 1 else 1.0
        idx = np.rint((np.asarray(s) - self.s[0]) / step).astype(np.int64)
        outside = (idx < 0) | (idx >= self.s.shape[0])
        idx = np.clip(idx, 0, self.s.shape[0] - 1)
        lo, hi = self.lo[idx].copy(), self.hi[idx].copy()
        lo[outside], hi[outside] = np.nan, np.nan
        return lo, hi


def lane_bounds(boundaries: Sequence[Tuple[np.ndarray, np.ndarray]],
                s_grid: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Outermost route-lane boundaries at each station: ``(lo [S], hi [S])`` [m] from the (left, right) boundaries
    of each lane in the route frame ([n, 2] (s, d) each); NaN where no lane covers a station (a lane covers the
    stations within both its boundaries' s-ranges)."""
    lo = np.full(s_grid.shape, np.nan)
    hi = np.full(s_grid.shape, np.nan)
    for left, right in boundaries:
        lines = []
        for line in (left, right):
            order = np.argsort(line[:, 0], kind="stable")
            lines.append((line[order, 0], line[order, 1]))
        (sl, dl), (sr, dr) = lines
        start, end = max(sl[0], sr[0]), min(sl[-1], sr[-1])
        if end - start < 1e-6:
            continue
        inside = (s_grid >= start) & (s_grid <= end)
        if not inside.any():
            continue
        q = s_grid[inside]
        hi[inside] = np.fmax(hi[inside], np.interp(q, sl, dl))
        lo[inside] = np.fmin(lo[inside], np.interp(q, sr, dr))
    return lo, hi


def route_lanes(raw: RawScene, cfg: FeatureConfig) -> List[MapLane]:
    """The lanes (and connectors) of the route's roadblocks whose centreline comes within ``map_radius_m``."""
    route = set(raw.route_roadblock_ids)
    return [lane for _, lane in lanes_in_range(raw, cfg) if lane.roadblock_id in route]


def carriageway_bounds(raw: RawScene, frame: RouteFrame, cfg: FeatureConfig, cc: CarriagewayConfig,
                       s_max_m: float) -> Bounds:
    """Step 1: the rear axle's lateral bounds in ``frame`` at stations from the ego (``s = 0``) to ``s_max_m``."""
    s_grid = np.arange(0.0, max(s_max_m, 0.0) + cc.station_step_m, cc.station_step_m)
    pose = raw.ego.current_pose
    boundaries = []
    for lane in route_lanes(raw, cfg):
        left = frame.points_to_route(points_to_local(lane.left_boundary, pose))[0]
        right = frame.points_to_route(points_to_local(lane.right_boundary, pose))[0]
        if left.shape[0] >= 2 and right.shape[0] >= 2:
            boundaries.append((left, right))
    lo, hi = lane_bounds(boundaries, s_grid)
    inset = 0.5 * raw.ego.width_m + cc.edge_margin_m
    lo, hi = lo + inset, hi - inset
    narrow = lo > hi  # a lane narrower than the ego plus margins: its middle
    mid = 0.5 * (lo + hi)
    lo[narrow], hi[narrow] = mid[narrow], mid[narrow]
    return Bounds(s_grid, lo, hi)


def project_path(plan: np.ndarray, d0: float, speed_mps: float, bounds: Bounds,
                 cc: CarriagewayConfig) -> Optional[np.ndarray]:
    """Steps 2-3: ``plan`` [T, 3] route-frame poses (s, d, relative heading) with ``d`` clipped into ``bounds``
    (relaxed for an ego at ``d0`` beyond them), or None when nothing changes or the ego is off the route's lanes."""
    lo0, hi0 = bounds.at(np.zeros(1))
    if not (np.isfinite(lo0[0]) and np.isfinite(hi0[0])):
        return None
    excess_lo, excess_hi = max(0.0, lo0[0] - d0), max(0.0, d0 - hi0[0])
    if max(excess_lo, excess_hi) > cc.max_excess_m:
        return None
    s, d = plan[:, 0], plan[:, 1]
    lo, hi = bounds.at(s)
    relax = np.clip(1.0 - s / max(cc.reentry_m, cc.reentry_s * speed_mps), 0.0, 1.0)
    lo, hi = lo - excess_lo * relax, hi + excess_hi * relax
    lo, hi = np.where(np.isfinite(lo), lo, -np.inf), np.where(np.isfinite(hi), hi, np.inf)
    d_new = np.clip(d, lo, hi)
    if np.array_equal(d_new, d):
        return None
    out = plan.copy()
    out[:, 1] = d_new
    out[:, 2] = wrap_angle(plan[:, 2] + _slope_angle(s, d_new, d0) - _slope_angle(s, d, d0))
    return out


def _slope_angle(s: np.ndarray, d: np.ndarray, d0: float) -> np.ndarray:
    """[T] ``atan(dd/ds)`` of the path (0, d0), (s_1, d_1), ... at each frame: central differences (one-sided at
    the end), 0 where the frames are closer than ``_MIN_DS_M`` in s."""
    ss, dd = np.concatenate([[0.0], s]), np.concatenate([[d0], d])
    ds = np.concatenate([ss[2:], ss[-1:]]) - ss[:-1]
    dl = np.concatenate([dd[2:], dd[-1:]]) - dd[:-1]
    ok = np.abs(ds) > _MIN_DS_M
    return np.where(ok, np.arctan(np.divide(dl, ds, out=np.zeros_like(dl), where=ok)), 0.0)


class CarriagewayProjection:
    """:func:`project_path` with the bounds of each scene; ``steps_projected`` counts the plans it changed."""

    def __init__(self, cfg: CarriagewayConfig, features: FeatureConfig) -> None:
        self.cfg, self.features = cfg, features
        self.steps_projected = 0

    def __call__(self, plan: np.ndarray, raw: RawScene, frame: Optional[RouteFrame]) -> np.ndarray:
        """``plan`` [T, 3] in ``frame`` (route-frame poses), or in the ego frame when ``frame`` is None (then the
        scene's route frame is built here); the same frame comes back."""
        ego_frame = frame is None
        if ego_frame:
            f = self.features
            frame = RouteFrame.from_scene(raw, RouteFrameConfig(f.route_back_m, f.route_forward_m, f.route_step_m))
            plan_route = frame.poses_to_route(plan)
        else:
            plan_route = plan
        ego = frame.poses_to_route(np.zeros((1, 3)))[0]
        s_max = float(np.max(plan_route[:, 0])) if plan_route.shape[0] else 0.0
        bounds = carriageway_bounds(raw, frame, self.features, self.cfg, s_max)
        speed = float(np.linalg.norm(raw.ego.velocities[-1]))
        out = project_path(plan_route, float(ego[1]), speed, bounds, self.cfg)
        if out is None:
            return plan
        self.steps_projected += 1
        return frame.poses_to_ego(out) if ego_frame else out
