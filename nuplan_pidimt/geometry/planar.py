"""Planar geometry in numpy: angles, rotations and frame transforms, polylines parametrised by arc length.

The one home of these helpers for the features, the refiner, the map and traffic generator and the devkit adapters
(torch path helpers are in :mod:`nuplan_pidimt.geometry.path`).

Conventions: a pose is ``(x [m], y [m], heading [rad])``, headings counter-clockwise from +x; the *local* frame of
a pose has its origin at the pose and x along its heading (nuPlan's rear-axle frame when the pose is the ego's rear
axle). A polyline is an ``[N, 2]`` float64 array in metres; ``s`` is arc length [m] from its first vertex.

Three angle wraps are kept apart because their last bits differ and callers depend on them:
:func:`wrap_angle` (numpy, to [-pi, pi)), :func:`wrap_angle_float` (the same modulo on Python floats, returning
Python floats: the generator's file bytes depend on it) and :func:`wrap_angle_atan2` (``atan2(sin, cos)``, to
(-pi, pi]).

Shape glossary: N polyline vertices, M query points or stations.
"""
from __future__ import annotations

import math
from typing import Callable, Optional, Tuple

import numpy as np

AngleWrap = Callable[[np.ndarray], np.ndarray]


# --- angles ----------------------------------------------------------------------------------------------------
def wrap_angle(angle: np.ndarray) -> np.ndarray:
    """Angles [rad] wrapped to [-pi, pi), as float64: ``(a + pi) mod 2 pi - pi``."""
    return (np.asarray(angle, dtype=np.float64) + np.pi) % (2.0 * np.pi) - np.pi


def wrap_angle_float(angle_rad: float) -> float:
    """One angle [rad] wrapped to [-pi, pi) with Python float arithmetic (same formula as :func:`wrap_angle`; a
    Python float in gives a Python float out)."""
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


def wrap_angle_atan2(angle: np.ndarray) -> np.ndarray:
    """Angles [rad] wrapped to (-pi, pi] as ``atan2(sin a, cos a)``."""
    return np.arctan2(np.sin(angle), np.cos(angle))


# --- rotations and frames --------------------------------------------------------------------------------------
def rotation(heading: float) -> np.ndarray:
    """2x2 rotation matrix of ``heading`` [rad] (columns = the frame's x and y axes in the parent frame)."""
    c, s = np.cos(heading), np.sin(heading)
    return np.array([[c, -s], [s, c]], dtype=np.float64)


def vectors_to_local(vectors: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """Free vectors [..., 2] (velocities, offsets) rotated into a frame of the given heading [rad]; ``heading``
    broadcasts against ``vectors[..., 0]`` (one heading, or one per vector)."""
    v = np.asarray(vectors, dtype=np.float64)
    c, s = np.cos(heading), np.sin(heading)
    return np.stack([c * v[..., 0] + s * v[..., 1], -s * v[..., 0] + c * v[..., 1]], axis=-1)


def vectors_to_global(vectors: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """Inverse of :func:`vectors_to_local`; ``heading`` broadcasts against ``vectors[..., 0]``."""
    v = np.asarray(vectors, dtype=np.float64)
    c, s = np.cos(heading), np.sin(heading)
    return np.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]], axis=-1)


def points_to_local(points: np.ndarray, origin: Tuple[float, float, float]) -> np.ndarray:
    """Global points [..., 2] -> the local frame of ``origin`` = (x, y, heading)."""
    d = np.asarray(points, dtype=np.float64) - np.array(origin[:2], dtype=np.float64)
    return vectors_to_local(d, origin[2])


def poses_to_local(poses: np.ndarray, origin: Tuple[float, float, float],
                   wrap: Optional[AngleWrap] = wrap_angle) -> np.ndarray:
    """Global poses [..., 3] -> local poses in the frame of ``origin``.

    :param wrap: applied to the relative headings (:func:`wrap_angle` by default; None leaves them unwrapped).
    """
    p = np.asarray(poses, dtype=np.float64)
    xy = points_to_local(p[..., :2], origin)
    heading = p[..., 2:3] - origin[2]
    return np.concatenate([xy, wrap(heading) if wrap is not None else heading], axis=-1)


def poses_to_global(poses: np.ndarray, origin: Tuple[float, float, float],
                    wrap: Optional[AngleWrap] = wrap_angle) -> np.ndarray:
    """Local poses [..., 3] in the frame of ``origin`` -> global poses.

    :param wrap: applied to the global headings (:func:`wrap_angle` by default; None leaves them unwrapped).
    """
    p = np.asarray(poses, dtype=np.float64)
    c, s = np.cos(origin[2]), np.sin(origin[2])
    x = origin[0] + c * p[..., 0] - s * p[..., 1]
    y = origin[1] + s * p[..., 0] + c * p[..., 1]
    heading = p[..., 2] + origin[2]
    return np.stack([x, y, wrap(heading) if wrap is not None else heading], axis=-1)


# --- polylines -------------------------------------------------------------------------------------------------
def arc_lengths(points: np.ndarray) -> np.ndarray:
    """Cumulative arc length [N] [m] of a polyline [N, 2], starting at 0."""
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])


def polyline_length_m(points: np.ndarray) -> float:
    """Total length [m] of a polyline [N, 2] (the sum of its segment lengths)."""
    return float(np.sum(np.linalg.norm(np.diff(points, axis=0), axis=1)))


def distinct_mask(points: np.ndarray, tol_m: float) -> np.ndarray:
    """[N] mask of the vertices farther than ``tol_m`` [m] from their predecessor in ``points`` (the first vertex
    is always kept); ``points[mask]`` drops consecutive repeats."""
    return np.concatenate([[True], np.linalg.norm(np.diff(points, axis=0), axis=1) > tol_m])


def _distinct_with_lengths(points: np.ndarray, tol_m: float) -> Tuple[np.ndarray, np.ndarray]:
    """(kept vertices, arc length [m] at each of them): consecutive repeats (segments up to ``tol_m``) dropped; the
    stations sum the original segment lengths of the kept vertices."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    keep = np.concatenate([[True], seg > tol_m])
    return points[keep], np.concatenate([[0.0], np.cumsum(seg[seg > tol_m])])


def points_at_arc_lengths(points: np.ndarray, s: np.ndarray, s_query: np.ndarray) -> np.ndarray:
    """Positions [..., 2] at arc lengths ``s_query`` along a polyline [N, 2] with stations ``s`` [N] (linear
    between vertices, clamped to the ends)."""
    return np.stack([np.interp(s_query, s, points[:, 0]), np.interp(s_query, s, points[:, 1])], axis=-1)


def step_stations(length_m: float, step_m: float) -> np.ndarray:
    """Arc lengths from 0 to ``length_m`` at (nearly) uniform spacing of at most ``step_m``, both ends included
    (at least 2)."""
    return np.linspace(0.0, length_m, max(2, int(math.ceil(length_m / step_m)) + 1))


def resample_by_count(points: np.ndarray, num_points: int) -> np.ndarray:
    """A polyline [n, 2] resampled to ``num_points`` points equally spaced in arc length (ends kept).

    Consecutive repeated points (within 1e-9 m) are ignored; a polyline of zero length (or one point) gives
    ``num_points`` copies of its first point.

    :raises ValueError: on an empty polyline or ``num_points < 2``.
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    if pts.shape[0] == 0:
        raise ValueError("resample_by_count got an empty polyline")
    if num_points < 2:
        raise ValueError(f"resample_by_count needs num_points >= 2, got {num_points}")
    pts, s = _distinct_with_lengths(pts, 1e-9)
    if pts.shape[0] == 1:
        return np.repeat(pts, num_points, axis=0)
    return points_at_arc_lengths(pts, s, np.linspace(0.0, s[-1], num_points))


def resample_by_step(points: np.ndarray, step_m: float) -> np.ndarray:
    """A polyline [N, 2] resampled at (nearly) uniform arc length of at most ``step_m`` [m] (:func:`step_stations`),
    every vertex counted; both end points are copied exactly; >= 2 points."""
    s = arc_lengths(points)
    out = points_at_arc_lengths(points, s, step_stations(s[-1], step_m))
    out[0], out[-1] = points[0], points[-1]
    return out


def resample_distinct_by_step(points: np.ndarray, step_m: float) -> np.ndarray:
    """A polyline [N, 2] resampled every ``step_m`` [m] of arc length (:func:`step_stations`, end point included)
    after dropping consecutive repeated points (within 1e-9 m).

    :raises ValueError: when fewer than two distinct points remain.
    """
    pts, s = _distinct_with_lengths(np.asarray(points, dtype=np.float64), 1e-9)
    if pts.shape[0] < 2:
        raise ValueError("resample_distinct_by_step: polyline needs two distinct points")
    return points_at_arc_lengths(pts, s, step_stations(s[-1], step_m))


def point_at_arc_length(points: np.ndarray, s_m: float) -> Tuple[np.ndarray, float]:
    """Position [2] and heading [rad] of the segment there, at arc length ``s_m`` [m] (clamped to the polyline)."""
    s = arc_lengths(points)
    s_m = float(np.clip(s_m, 0.0, s[-1]))
    i = int(np.clip(np.searchsorted(s, s_m, side="right") - 1, 0, len(points) - 2))
    seg = points[i + 1] - points[i]
    frac = (s_m - s[i]) / max(s[i + 1] - s[i], 1e-12)
    return points[i] + frac * seg, math.atan2(seg[1], seg[0])


def vertex_headings(points: np.ndarray) -> np.ndarray:
    """Heading [N] [rad] at every vertex: forward difference at the start, backward at the end, central inside."""
    d = np.empty_like(points)
    d[0] = points[1] - points[0]
    d[-1] = points[-1] - points[-2]
    if len(points) > 2:
        d[1:-1] = points[2:] - points[:-2]
    return np.arctan2(d[:, 1], d[:, 0])


def segment_headings(points: np.ndarray) -> np.ndarray:
    """Heading [N] [rad] of the segment leaving every vertex; the last vertex repeats the last segment's."""
    d = np.diff(points, axis=0)
    h = np.arctan2(d[:, 1], d[:, 0])
    return np.concatenate([h, h[-1:]])
