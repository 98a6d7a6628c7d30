"""Polyline geometry of the map generator: offsets, Bezier connectors, strips between boundaries, polygons.

All points are (N, 2) float64 arrays in metres; headings [rad] counter-clockwise from +x. Arc lengths, resampling,
vertex headings and angle wrapping are in :mod:`nuplan_pidimt.geometry.planar`.
"""
from __future__ import annotations

import math
from typing import Tuple, Union

import numpy as np
from shapely.geometry import Polygon
from shapely.validation import make_valid

from nuplan_pidimt.geometry.planar import arc_lengths, points_at_arc_lengths, resample_by_step, vertex_headings, \
    wrap_angle_float


def unit(heading_rad: float) -> np.ndarray:
    """Unit vector (2,) along a heading."""
    return np.array([math.cos(heading_rad), math.sin(heading_rad)])


def left_normal(heading_rad: float) -> np.ndarray:
    """Unit vector (2,) pointing to the left of a heading."""
    return np.array([-math.sin(heading_rad), math.cos(heading_rad)])


def end_heading(points: np.ndarray) -> float:
    """Heading [rad] of the last segment."""
    d = points[-1] - points[-2]
    return math.atan2(d[1], d[0])


def start_heading(points: np.ndarray) -> float:
    """Heading [rad] of the first segment."""
    d = points[1] - points[0]
    return math.atan2(d[1], d[0])


def offset(points: np.ndarray, lateral_m: Union[float, np.ndarray]) -> np.ndarray:
    """Polyline shifted by ``lateral_m`` [m] to the left (negative: right) along vertex normals; ``lateral_m`` is
    one number or one per vertex (N,).

    Valid while ``|lateral_m|`` is below the radius of curvature (checked by the map tests).
    """
    if np.ndim(lateral_m) == 0:
        if lateral_m == 0.0:
            return points.copy()
    else:
        lateral_m = np.asarray(lateral_m, dtype=np.float64)[:, None]
    h = vertex_headings(points)
    normals = np.stack([-np.sin(h), np.cos(h)], axis=1)
    return points + lateral_m * normals


def slice_by_s(points: np.ndarray, s0_m: float, s1_m: float, step_m: float) -> np.ndarray:
    """The part of a polyline between arc lengths s0 and s1 [m], resampled at about ``step_m``."""
    s = arc_lengths(points)
    n = max(2, int(math.ceil((s1_m - s0_m) / step_m)) + 1)
    return points_at_arc_lengths(points, s, np.linspace(s0_m, s1_m, n))


def _bezier_controls(p0: np.ndarray, h0: float, p1: np.ndarray, h1: float,
                     tangent_scale: float) -> Tuple[np.ndarray, np.ndarray]:
    chord = float(np.linalg.norm(p1 - p0))
    if chord < 1e-6:
        raise ValueError(f"bezier: start and end coincide at {p0}")
    turn = abs(wrap_angle_float(h1 - h0))
    if turn > 1e-3:
        radius = chord / (2.0 * math.sin(min(turn, math.pi - 1e-3) / 2.0))
        arm = 4.0 / 3.0 * math.tan(turn / 4.0) * radius
    else:
        arm = chord / 3.0
    arm = max(arm, chord / 3.0) * tangent_scale
    return p0 + arm * unit(h0), p1 - arm * unit(h1)


def _bezier_eval(p0: np.ndarray, c0: np.ndarray, c1: np.ndarray, p1: np.ndarray, t: np.ndarray) -> np.ndarray:
    t = np.asarray(t, dtype=np.float64)[:, None]
    return (1 - t) ** 3 * p0 + 3 * (1 - t) ** 2 * t * c0 + 3 * (1 - t) * t ** 2 * c1 + t ** 3 * p1


def bezier(p0: np.ndarray, h0: float, p1: np.ndarray, h1: float, step_m: float,
           tangent_scale: float = 1.0) -> np.ndarray:
    """Cubic Bezier from pose (p0, h0) to pose (p1, h1), sampled at about ``step_m``; ends exact.

    The control-arm length is that of a circular arc with the same chord and turn angle
    (a = 4/3 tan(d/4) R, R = chord / (2 sin(d/2))), at least chord/3 (straight / lane-shift limit).
    """
    c0, c1 = _bezier_controls(p0, h0, p1, h1, tangent_scale)
    dense = _bezier_eval(p0, c0, c1, p1, np.linspace(0.0, 1.0, 400))
    out = resample_by_step(dense, step_m)
    out[0], out[-1] = p0, p1
    return out


def with_end_tangents(points: np.ndarray, h0: float, h1: float, gap_m: float = 0.02) -> np.ndarray:
    """The polyline with one extra vertex ``gap_m`` [m] from each end along the end headings, so that the first /
    last segment heading equals the end tangent (the devkit takes headings from segments). For baselines only:
    offsetting such a polyline would amplify the kink (compute boundaries from the plain one)."""
    if len(points) < 3 or np.linalg.norm(points[1] - points[0]) < 3 * gap_m:
        return points
    first = points[0] + gap_m * unit(h0)
    last = points[-1] - gap_m * unit(h1)
    return np.concatenate([points[:1], first[None], points[1:-1], last[None], points[-1:]], axis=0)


def straight(p0: np.ndarray, heading_rad: float, length_m: float, step_m: float) -> np.ndarray:
    """A straight polyline from p0 along a heading."""
    return resample_by_step(np.stack([p0, p0 + length_m * unit(heading_rad)]), step_m)


def min_radius_m(points: np.ndarray) -> float:
    """Smallest radius of curvature [m] along a polyline (from three consecutive vertices); inf when straight."""
    if len(points) < 3:
        return math.inf
    a = points[:-2]
    b = points[1:-1]
    c = points[2:]
    ab = np.linalg.norm(b - a, axis=1)
    bc = np.linalg.norm(c - b, axis=1)
    ca = np.linalg.norm(a - c, axis=1)
    cross = np.abs((b - a)[:, 0] * (c - a)[:, 1] - (b - a)[:, 1] * (c - a)[:, 0])
    with np.errstate(divide="ignore", invalid="ignore"):
        radius = ab * bc * ca / (2.0 * cross)
    radius = np.where(cross < 1e-9, np.inf, radius)
    return float(np.min(radius))


def strip_polygon(left: np.ndarray, right: np.ndarray) -> Polygon:
    """Polygon between two polylines running the same way (left edge forward, right edge backward).

    :raises ValueError: when the result is not a valid, non-empty polygon.
    """
    ring = np.concatenate([left, right[::-1]], axis=0)
    poly = Polygon(ring)
    if not poly.is_valid:
        fixed = make_valid(poly)
        if fixed.geom_type != "Polygon":
            fixed = fixed.buffer(0)
        if fixed.geom_type != "Polygon" or fixed.is_empty:
            raise ValueError(f"strip_polygon: edges give an invalid polygon ({fixed.geom_type})")
        poly = fixed
    if poly.is_empty or poly.area <= 0.0:
        raise ValueError("strip_polygon: empty polygon")
    return poly


def rectangle(center: np.ndarray, heading_rad: float, length_m: float, width_m: float) -> Polygon:
    """Oriented rectangle: ``length_m`` along the heading, ``width_m`` across."""
    u = unit(heading_rad) * (length_m / 2.0)
    v = left_normal(heading_rad) * (width_m / 2.0)
    corners = [center + u + v, center - u + v, center - u - v, center + u - v]
    return Polygon([tuple(c) for c in corners])


def as_polygon(geometry, what: str) -> Polygon:
    """Reduce a (possibly Multi) polygon to one valid Polygon: the largest part, or the hull when parts are
    separate by more than a few cm (closed with a tiny buffer first)."""
    if geometry.geom_type == "Polygon" and geometry.is_valid and not geometry.is_empty:
        return geometry
    closed = geometry.buffer(0.05, join_style=2).buffer(-0.05, join_style=2)
    if closed.geom_type == "Polygon" and closed.is_valid and not closed.is_empty:
        return closed
    hull = geometry.convex_hull
    if hull.geom_type != "Polygon" or hull.is_empty:
        raise ValueError(f"{what}: cannot make a polygon from {geometry.geom_type}")
    return hull


def round_points(points: np.ndarray, decimals: int = 4) -> np.ndarray:
    """Coordinates rounded to 0.1 mm so the written file does not depend on last-bit float noise."""
    return np.round(points, decimals)
