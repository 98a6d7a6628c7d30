"""Geometry specific to the feature builder: point-to-polyline distance and timestamp matching.

Angles, frame transforms and polyline resampling are in :mod:`nuplan_pidimt.geometry.planar`.
"""
from __future__ import annotations

import numpy as np


def point_polyline_distance(points_xy: np.ndarray, polyline: np.ndarray) -> float:
    """Minimum Euclidean distance [m] from one point [2] to a polyline [n, 2] (segments, not just vertices)."""
    p = np.asarray(points_xy, dtype=np.float64).reshape(2)
    line = np.asarray(polyline, dtype=np.float64).reshape(-1, 2)
    if line.shape[0] == 1:
        return float(np.linalg.norm(line[0] - p))
    a, b = line[:-1], line[1:]
    ab = b - a
    denom = np.einsum("ij,ij->i", ab, ab)
    t = np.where(denom > 0, np.einsum("ij,ij->i", p - a, ab) / np.where(denom > 0, denom, 1.0), 0.0)
    t = np.clip(t, 0.0, 1.0)
    closest = a + t[:, None] * ab
    return float(np.min(np.linalg.norm(closest - p, axis=1)))


def match_timestamps(available_s: np.ndarray, targets_s: np.ndarray, tolerance_s: float) -> np.ndarray:
    """Index of the nearest available timestamp for every target, or -1 when none is within ``tolerance_s``.

    Used to pick the 0.1 s history frames out of 20 Hz / 10 Hz devkit buffers by time, never by position.
    """
    avail = np.asarray(available_s, dtype=np.float64).reshape(-1)
    tgt = np.asarray(targets_s, dtype=np.float64).reshape(-1)
    if avail.size == 0:
        return np.full(tgt.shape, -1, dtype=np.int64)
    diff = np.abs(tgt[:, None] - avail[None, :])  # [n_targets, n_available]
    idx = np.argmin(diff, axis=1)
    ok = diff[np.arange(tgt.size), idx] < tolerance_s
    return np.where(ok, idx, -1).astype(np.int64)
