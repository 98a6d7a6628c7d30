"""Smooth arc-length-parameterised paths built from lane-graph routes, with lane changes spliced in.

A :class:`DrivePath` is a polyline resampled every :data:`PATH_STEP_M` metres and smoothed, so that heading
and curvature are continuous (the devkit's comfort metrics differentiate them twice). It remembers which
lane / connector each stretch of arc length belongs to (:class:`PathSegment`), which the traffic simulator
uses to find leaders and lane-level conflicts.

Glossary: K path samples; s arc length [m] along the path.
"""
from __future__ import annotations

import bisect
from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from nuplan_pidimt.geometry.planar import arc_lengths, points_at_arc_lengths, polyline_length_m, \
    resample_distinct_by_step
from nuplan_pidimt.synth.map_model import SynthMap

PATH_STEP_M = 0.5  # [m] spacing of path samples
ROUTE_STEP_M = 0.5  # [m] baseline resampling when concatenating a route
SMOOTH_SIGMA_M = 1.5  # [m] Gaussian smoothing of the route centre line (corner cut ~ sigma^2 / 2R)


@dataclass
class PathSegment:
    """Arc length ``[s0_m, s1_m)`` of the path lies on ``fid``; lane-local arc length = s - s0_m + lane_s0_m."""

    fid: int
    s0_m: float
    s1_m: float
    lane_s0_m: float = 0.0


def gaussian_smooth(points: np.ndarray, sigma_samples: float) -> np.ndarray:
    """Smooth a (K, 2) polyline with a Gaussian kernel; ends are extrapolated linearly so they stay in place."""
    if sigma_samples <= 0 or points.shape[0] < 3:
        return points.copy()
    r = int(np.ceil(3 * sigma_samples))
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma_samples) ** 2)
    k /= k.sum()
    head = points[0] - (points[1] - points[0]) * np.arange(r, 0, -1)[:, None]
    tail = points[-1] + (points[-1] - points[-2]) * np.arange(1, r + 1)[:, None]
    ext = np.concatenate([head, points, tail], axis=0)
    out = np.stack([np.convolve(ext[:, 0], k, mode="valid"), np.convolve(ext[:, 1], k, mode="valid")], axis=1)
    return out


def smoothstep5(u: np.ndarray) -> np.ndarray:
    """Quintic blend 0 -> 1 with zero first and second derivatives at both ends."""
    u = np.clip(u, 0.0, 1.0)
    return u ** 3 * (10.0 - 15.0 * u + 6.0 * u ** 2)


class DrivePath:
    """A smooth path: samples ``xy`` (K, 2), arc length ``s`` (K,), heading (K,) [rad], curvature (K,) [1/m]."""

    def __init__(self, xy: np.ndarray, segments: List[PathSegment], smooth: bool = True) -> None:
        pts = resample_distinct_by_step(xy, PATH_STEP_M)
        if smooth:
            pts = gaussian_smooth(pts, SMOOTH_SIGMA_M / PATH_STEP_M)
            pts = resample_distinct_by_step(pts, PATH_STEP_M)
        self.xy = pts
        self.s = arc_lengths(pts)
        # rescale segment boundaries to the resampled length (smoothing shortens corners slightly)
        raw_len = segments[-1].s1_m if segments else self.s[-1]
        scale = self.s[-1] / raw_len if raw_len > 0 else 1.0
        self.segments = [PathSegment(g.fid, g.s0_m * scale, g.s1_m * scale, g.lane_s0_m) for g in segments]
        self.scale = scale
        tangent = np.gradient(pts, self.s, axis=0)
        heading = np.unwrap(np.arctan2(tangent[:, 1], tangent[:, 0]))
        self.heading = heading
        curv = np.gradient(heading, self.s)
        self.curvature = gaussian_smooth(np.stack([curv, curv], axis=1), 1.0)[:, 0]
        self._s_list = self.s.tolist()

    def index(self, s_m: float) -> Tuple[int, float]:
        """(i, w): ``s_m`` lies between samples i and i+1 at fraction w (clamped to the path)."""
        sl = self._s_list
        if s_m <= 0.0:
            return 0, 0.0
        if s_m >= sl[-1]:
            return len(sl) - 2, 1.0
        i = bisect.bisect_right(sl, s_m) - 1
        return i, (s_m - sl[i]) / (sl[i + 1] - sl[i])

    def value_at(self, values: np.ndarray, s_m: float) -> float:
        """Linear interpolation of per-sample ``values`` at arc length ``s_m`` (scalar, clamped)."""
        i, w = self.index(s_m)
        return float(values[i] * (1.0 - w) + values[i + 1] * w)

    @property
    def length_m(self) -> float:
        return float(self.s[-1])

    def interp(self, s_m: np.ndarray) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(x, y, heading, curvature) at arc lengths ``s_m``; beyond the ends the path extends straight."""
        s_m = np.asarray(s_m, dtype=np.float64)
        sc = np.clip(s_m, 0.0, self.s[-1])
        x = np.interp(sc, self.s, self.xy[:, 0])
        y = np.interp(sc, self.s, self.xy[:, 1])
        h = np.interp(sc, self.s, self.heading)
        k = np.interp(sc, self.s, self.curvature)
        extra = s_m - sc
        x = x + extra * np.cos(h)
        y = y + extra * np.sin(h)
        k = np.where(extra != 0.0, 0.0, k)
        return x, y, h, k

    def segment_at(self, s_m: float) -> PathSegment:
        """The lane segment containing arc length ``s_m`` (the last one beyond the end)."""
        for g in self.segments:
            if s_m < g.s1_m:
                return g
        return self.segments[-1]

    def fid_offsets(self) -> Dict[int, float]:
        """fid -> path arc length where that lane's local arc length 0 would lie (for projecting others)."""
        out: Dict[int, float] = {}
        for g in self.segments:
            if g.fid not in out:
                out[g.fid] = g.s0_m - g.lane_s0_m * self.scale
        return out

    def project(self, xy: np.ndarray, s_hint: Optional[float] = None, window_m: float = 30.0) -> float:
        """Arc length of the path sample nearest to ``xy`` (searched near ``s_hint`` when given)."""
        if s_hint is None:
            i0, i1 = 0, len(self.s)
        else:
            i0 = max(0, int((s_hint - window_m) / PATH_STEP_M))
            i1 = min(len(self.s), int((s_hint + window_m) / PATH_STEP_M) + 1)
        d = np.sum((self.xy[i0:i1] - xy) ** 2, axis=1)
        return float(self.s[i0 + int(np.argmin(d))])


def _lane_local_s(baseline: np.ndarray, xy: np.ndarray) -> float:
    """Arc length along ``baseline`` of the point nearest to ``xy`` (vertex resolution after resampling)."""
    pts = resample_distinct_by_step(baseline, 0.25)
    i = int(np.argmin(np.sum((pts - xy) ** 2, axis=1)))
    return 0.25 * i


def route_polyline(m: SynthMap, fids: Sequence[int], start_s_m: float = 0.0) -> Tuple[np.ndarray, List[PathSegment]]:
    """Concatenate baselines of a connected route, starting ``start_s_m`` metres into the first element."""
    parts: List[np.ndarray] = []
    segments: List[PathSegment] = []
    s_acc = 0.0
    for k, fid in enumerate(fids):
        pts = resample_distinct_by_step(m.lane_or_connector(fid).baseline, ROUTE_STEP_M)
        lane_s0 = 0.0
        if k == 0 and start_s_m > 0:
            cs = arc_lengths(pts)
            s0 = min(float(start_s_m), cs[-1] - 0.3)
            i0 = int(np.searchsorted(cs, s0, side="right"))
            p0 = points_at_arc_lengths(pts, cs, s0)
            pts = np.concatenate([p0[None], pts[i0:]], axis=0)
            lane_s0 = s0
        if parts and np.linalg.norm(pts[0] - parts[-1][-1]) < 1e-3:
            pts = pts[1:]
        seg_len = polyline_length_m(pts)
        if parts:
            seg_len += float(np.linalg.norm(pts[0] - parts[-1][-1]))
        segments.append(PathSegment(int(fid), s_acc, s_acc + seg_len, lane_s0))
        s_acc += seg_len
        parts.append(pts)
    return np.concatenate(parts, axis=0), segments


def lane_change_polyline(m: SynthMap, from_fids: Sequence[int], to_fids: Sequence[int], start_s_m: float,
                         change_start_m: float, change_length_m: float
                         ) -> Tuple[np.ndarray, List[PathSegment]]:
    """Polyline that follows ``from_fids`` then blends (quintic) onto the parallel route ``to_fids``.

    :param start_s_m: arc length into ``from_fids[0]`` where the polyline starts.
    :param change_start_m: polyline arc length where the lateral transition begins.
    :param change_length_m: length of the transition [m].
    """
    a_xy, a_seg = route_polyline(m, from_fids, start_s_m)
    b_xy, b_seg = route_polyline(m, to_fids, 0.0)
    a = resample_distinct_by_step(a_xy, 0.25)
    sa = 0.25 * np.arange(a.shape[0])
    # correspondence: nearest point of b for every point of a (b is parallel to a near the change)
    b = resample_distinct_by_step(b_xy, 0.25)
    s_end = change_start_m + change_length_m
    i_start = int(change_start_m / 0.25)
    i_end = min(int(np.ceil(s_end / 0.25)), a.shape[0] - 1)
    out = [a[:i_start]]
    j_hint = None
    blend = []
    for i in range(i_start, i_end + 1):
        if j_hint is None:
            j = int(np.argmin(np.sum((b - a[i]) ** 2, axis=1)))
        else:
            lo, hi = max(0, j_hint - 8), min(b.shape[0], j_hint + 12)
            j = lo + int(np.argmin(np.sum((b[lo:hi] - a[i]) ** 2, axis=1)))
        j_hint = j
        w = float(smoothstep5(np.array([(sa[i] - change_start_m) / change_length_m]))[0])
        blend.append((1.0 - w) * a[i] + w * b[j])
    out.append(np.asarray(blend))
    j_end = j_hint if j_hint is not None else 0
    out.append(b[j_end + 1:])
    xy = np.concatenate([o for o in out if len(o)], axis=0)
    # segments: from-lane pieces until the middle of the change, then to-lane pieces (lane-local s preserved)
    s_mid = change_start_m + 0.5 * change_length_m
    segments: List[PathSegment] = []
    for g in a_seg:
        if g.s0_m >= s_mid:
            break
        segments.append(PathSegment(g.fid, g.s0_m, min(g.s1_m, s_mid), g.lane_s0_m))
    # to-lane arc length at the middle of the change
    i_mid = min(int(s_mid / 0.25), a.shape[0] - 1)
    j_mid = int(np.argmin(np.sum((b - a[i_mid]) ** 2, axis=1)))
    sb_mid = 0.25 * j_mid
    offset = s_mid - sb_mid  # polyline s = b-route s + offset after the change
    for g in b_seg:
        if g.s1_m + offset <= s_mid:
            continue
        s0 = max(g.s0_m + offset, s_mid)
        segments.append(PathSegment(g.fid, s0, g.s1_m + offset, g.lane_s0_m + (s0 - (g.s0_m + offset))))
    return xy, segments
