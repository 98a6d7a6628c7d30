"""Lane lookup for the scorer: which lanes contain a point, their travel direction there and speed limit."""
from __future__ import annotations

from typing import List, Optional, Sequence, Tuple

import numpy as np
import shapely

from nuplan_pidimt.refine.geometry import Path
from nuplan_pidimt.refine.types import LaneItem

_SIMPLIFY_TOLERANCE_M = 0.02  # [m] baseline simplification for direction look-ups


def _lane_segments(lane: LaneItem) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(starts [K-1, 2], vectors [K-1, 2], squared lengths [K-1]) of a lane's baseline simplified to within
    ``_SIMPLIFY_TOLERANCE_M`` (straight runs collapse to one segment), cached on the item (lanes are static and the
    adapter reuses its items across steps)."""
    cached = getattr(lane, "_segments_cache", None)
    if cached is None:
        b = np.asarray(shapely.simplify(shapely.linestrings(lane.baseline[:, :2]), _SIMPLIFY_TOLERANCE_M).coords)
        vec = np.diff(b, axis=0)
        len2 = np.sum(vec ** 2, axis=-1)
        keep = len2 > 1e-12
        if not keep.any():
            keep[:] = True
        cached = (b[:-1][keep], vec[keep], np.maximum(len2[keep], 1e-12))
        object.__setattr__(lane, "_segments_cache", cached)
    return cached


class LaneIndex:
    """An STRtree over lane / lane-connector polygons, their baselines and speed limits. L lanes."""

    def __init__(self, lanes: Sequence[LaneItem]) -> None:
        self.lanes: List[LaneItem] = list(lanes)
        self.num_lanes = len(self.lanes)
        self.polygons = np.array([l.polygon for l in self.lanes], dtype=object)
        self.tree = shapely.STRtree(self.polygons) if self.num_lanes else None
        self.speed_limits = np.array([l.speed_limit_mps for l in self.lanes], dtype=np.float64)

    def containing(self, x: np.ndarray, y: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """(point index, lane index) pairs of lanes containing each of [M] points."""
        if self.tree is None or len(x) == 0:
            empty = np.empty(0, dtype=np.int64)
            return empty, empty
        pi, li = self.tree.query(shapely.points(x, y), predicate="intersects")
        return pi, li

    def direction(self, lane_idx: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """[pairs, 2] unit travel direction of each lane at the given points (closest baseline segment)."""
        out = np.zeros((len(lane_idx), 2))
        pts = np.stack([x, y], axis=-1)
        for lane in np.unique(lane_idx):
            sel = np.flatnonzero(lane_idx == lane)
            start, vec, len2 = _lane_segments(self.lanes[lane])
            rel = pts[sel][:, None, :] - start[None]  # [m, K-1, 2]
            u = np.clip(np.einsum("mki,ki->mk", rel, vec) / len2, 0.0, 1.0)
            d2 = np.einsum("mki,mki->mk", rel - u[..., None] * vec, rel - u[..., None] * vec)
            v = vec[np.argmin(d2, axis=1)]
            out[sel] = v / np.sqrt(np.sum(v ** 2, axis=-1, keepdims=True))
        return out

    def baseline_path(self, lane_idx: int) -> Optional[Path]:
        """Lane ``lane_idx``'s baseline as a :class:`Path`, cached on the item (lanes are static and the adapter
        reuses its items across steps); None when it has fewer than 2 distinct points."""
        lane = self.lanes[lane_idx]
        if not hasattr(lane, "_path_cache"):
            try:
                path: Optional[Path] = Path(lane.baseline[:, :2])
            except ValueError:
                path = None
            object.__setattr__(lane, "_path_cache", path)
        return lane._path_cache

    def baseline_starts(self) -> Tuple[np.ndarray, np.ndarray]:
        """([L, 2] first baseline point, [L, 2] unit direction of the first segment) of every lane (inf / 0 for a
        lane without a baseline path), computed once per index."""
        if getattr(self, "_starts", None) is None:
            starts = np.full((self.num_lanes, 2), np.inf)
            dirs = np.zeros((self.num_lanes, 2))
            for k in range(self.num_lanes):
                path = self.baseline_path(k)
                if path is not None:
                    starts[k] = path.xy[0]
                    dirs[k] = [np.cos(path.heading[0]), np.sin(path.heading[0])]
            self._starts = (starts, dirs)
        return self._starts
