"""Geometry helpers of the refiner: oriented boxes and an arc-length parametrised path (built on
:mod:`nuplan_pidimt.geometry.planar`, which holds the angle wrapping and polyline helpers).

Shape glossary: P path points, M query points.
"""
from __future__ import annotations

from typing import Tuple

import numpy as np
import shapely

from nuplan_pidimt.geometry.planar import arc_lengths, distinct_mask, segment_headings, step_stations, wrap_angle


def box_corners(x: np.ndarray, y: np.ndarray, heading: np.ndarray, length: np.ndarray,
                width: np.ndarray) -> np.ndarray:
    """Corners of oriented boxes centred at (x, y), any broadcastable shapes ``S``.

    :return: [*S, 4, 2] in the devkit's order front-left, rear-left, rear-right, front-right
        (so corners 0 and 3 are the front bumper).
    """
    x, y, heading, length, width = np.broadcast_arrays(*(np.asarray(v, dtype=np.float64)
                                                         for v in (x, y, heading, length, width)))
    c, s = np.cos(heading), np.sin(heading)
    hl, hw = length / 2.0, width / 2.0
    local = np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])  # [4, 2] (lon, lat) signs
    lon = local[:, 0] * hl[..., None]  # [*S, 4]
    lat = local[:, 1] * hw[..., None]
    cx = x[..., None] + lon * c[..., None] - lat * s[..., None]
    cy = y[..., None] + lon * s[..., None] + lat * c[..., None]
    return np.stack([cx, cy], axis=-1)


def box_polygons(corners: np.ndarray) -> np.ndarray:
    """Shapely polygons from [..., 4, 2] corners -> object array of shape [...]."""
    return shapely.polygons(corners)


def rear_axle_to_center(x: np.ndarray, y: np.ndarray, heading: np.ndarray,
                        offset_m: float) -> Tuple[np.ndarray, np.ndarray]:
    """Shift rear-axle positions forward by ``offset_m`` along the heading (box centre)."""
    return x + offset_m * np.cos(heading), y + offset_m * np.sin(heading)


class Path:
    """A polyline parametrised by arc length with interpolation and projection.

    :param xy: [P, 2] points (consecutive duplicates are dropped).
    :param heading: optional [P] headings; derived from the polyline when omitted.
    """

    def __init__(self, xy: np.ndarray, heading: np.ndarray = None) -> None:
        xy = np.asarray(xy, dtype=np.float64)
        if xy.ndim != 2 or xy.shape[1] != 2 or len(xy) < 2:
            raise ValueError(f"Path needs [P>=2, 2] points, got {xy.shape}")
        keep = distinct_mask(xy, 1e-6)
        if heading is not None:
            heading = np.asarray(heading, dtype=np.float64)[keep]
        xy = xy[keep]
        if len(xy) < 2:
            raise ValueError("Path has fewer than 2 distinct points")
        if heading is None:
            heading = segment_headings(xy)
        self.xy = xy
        self.heading = np.unwrap(heading)  # unwrapped for interpolation
        self.s = arc_lengths(xy)  # [P]

    @property
    def length_m(self) -> float:
        return float(self.s[-1])

    def interpolate(self, s: np.ndarray) -> np.ndarray:
        """States at arc lengths ``s`` (any shape, clamped to [0, length]) -> [*S, 3] x, y, heading (wrapped)."""
        s = np.clip(np.asarray(s, dtype=np.float64), 0.0, self.s[-1])
        x = np.interp(s, self.s, self.xy[:, 0])
        y = np.interp(s, self.s, self.xy[:, 1])
        h = wrap_angle(np.interp(s, self.s, self.heading))
        return np.stack([x, y, h], axis=-1)

    def project(self, points: np.ndarray) -> np.ndarray:
        """Arc length of the closest point on the path for each of [M, 2] points -> [M]."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        a = self.xy[:-1]  # [P-1, 2]
        d = np.diff(self.xy, axis=0)
        seg_len2 = np.maximum(np.einsum("ij,ij->i", d, d), 1e-12)
        rel = points[:, None, :] - a[None]  # [M, P-1, 2]
        u = np.clip(np.einsum("mpi,pi->mp", rel, d) / seg_len2, 0.0, 1.0)
        closest = a[None] + u[..., None] * d[None]
        dist2 = np.sum((points[:, None, :] - closest) ** 2, axis=-1)
        best = np.argmin(dist2, axis=1)
        rows = np.arange(len(points))
        return self.s[best] + u[rows, best] * np.sqrt(seg_len2[best])

    def resampled(self, resolution_m: float) -> "Path":
        """Path with stations every ``resolution_m`` (the end point kept)."""
        s = step_stations(self.length_m, resolution_m)
        st = self.interpolate(s)
        return Path(st[:, :2], np.interp(s, self.s, self.heading))

    def extended(self, min_length_m: float) -> "Path":
        """Path continued straight along its final heading until it is at least ``min_length_m`` long."""
        missing = min_length_m - self.length_m
        if missing <= 0:
            return self
        h = self.heading[-1]
        end = self.xy[-1] + missing * np.array([np.cos(h), np.sin(h)])
        return Path(np.vstack([self.xy, end]), np.concatenate([self.heading, [h]]))

    def truncated(self, length_m: float) -> "Path":
        """Path cut at arc length ``length_m`` (unchanged when shorter)."""
        if length_m >= self.length_m:
            return self
        keep = self.s < length_m - 1e-6
        end = self.interpolate(np.array([length_m]))[0]
        xy = np.vstack([self.xy[keep], end[:2]])
        heading = np.concatenate([self.heading[keep], [np.interp(length_m, self.s, self.heading)]])
        return Path(xy, heading)

    def trimmed_from(self, s0_m: float) -> "Path":
        """Path starting at arc length ``s0_m``."""
        s0_m = float(np.clip(s0_m, 0.0, self.length_m - 1e-3))
        start = self.interpolate(np.array([s0_m]))[0]
        keep = self.s > s0_m + 1e-6
        xy = np.vstack([start[:2], self.xy[keep]])
        heading = np.concatenate([[np.interp(s0_m, self.s, self.heading)], self.heading[keep]])
        return Path(xy, heading)

    def offset(self, lateral_m: float) -> "Path":
        """Path shifted sideways by ``lateral_m`` (left positive)."""
        if lateral_m == 0.0:
            return self
        normal = np.stack([-np.sin(self.heading), np.cos(self.heading)], axis=-1)
        return Path(self.xy + lateral_m * normal, self.heading)
