"""Torch path helpers of the plan post-processing: arc length, interpolation and placement along a plan's own path.

A *path* is a batch of polylines ``xy`` [B, K, 2] in metres (a plan's positions, frame 0 = the current one), with
headings ``cs`` [B, K, 2] (cos, sin, any scale) at its points. Re-timing a plan keeps its path and moves its frames
along it: :func:`path_arclength` gives the frames' arc lengths, :func:`interpolate_path` the points and headings at
any arc lengths (linear between points, extrapolated along the end segments), :func:`place_on_path` a re-timed
plan. Used by the PHNN guidance (:mod:`nuplan_pidimt.physics.phnn`), the collision constraint and the speed
smoothing (:mod:`nuplan_pidimt.postprocess`). Differentiable (zero-safe norms); no devkit types.

Glossary: B batch, K path points, M query arc lengths, T future frames.
"""
from __future__ import annotations

from typing import Optional, Tuple

import torch
from torch import Tensor

_EPS_LEN_M = 1e-4  # [m] polyline segments shorter than this use the plan heading as their direction


def _norm2(v: Tensor) -> Tensor:
    """Euclidean norm over the last dim with a zero-safe gradient."""
    return v.pow(2).sum(-1).clamp_min(1e-12).sqrt()


def unit_vector(v: Tensor) -> Tensor:
    """``v`` scaled to unit length over the last dim (zero-safe: a zero vector stays zero)."""
    return v / _norm2(v).unsqueeze(-1)


def path_arclength(xy: Tensor) -> Tuple[Tensor, Tensor]:
    """Cumulative arc length of polylines.

    :param xy: [B, K, 2] points.
    :returns: (c [B, K] with c[:, 0] = 0, seg_len [B, K - 1]).
    """
    seg = _norm2(xy[:, 1:] - xy[:, :-1])  # [B, K-1]
    seg = torch.where(seg < 1e-6, torch.zeros_like(seg), seg)  # exactly zero for repeated points
    c = torch.cat([torch.zeros_like(seg[:, :1]), torch.cumsum(seg, dim=1)], dim=1)
    return c, seg


def interpolate_path(xy: Tensor, cs: Tensor, s: Tensor) -> Tuple[Tensor, Tensor]:
    """Points and headings at arc lengths ``s`` along polylines, linear between points, extrapolated at the ends.

    :param xy: [B, K, 2] path points. :param cs: [B, K, 2] (cos, sin) at the points (any scale).
    :param s: [B, M] arc lengths [m] (may be < 0 or beyond the end).
    :returns: (points [B, M, 2], unit headings [B, M, 2]).
    """
    c, seg = path_arclength(xy)  # [B, K], [B, K-1]
    k = xy.shape[1]
    heading = unit_vector(cs)  # [B, K, 2]
    d = xy[:, 1:] - xy[:, :-1]  # [B, K-1, 2]
    long_enough = (seg > _EPS_LEN_M).unsqueeze(-1)
    u = torch.where(long_enough, d / seg.clamp_min(_EPS_LEN_M).unsqueeze(-1), heading[:, :-1])  # [B, K-1, 2]
    idx = torch.searchsorted(c.contiguous(), s.contiguous().to(c.dtype), right=True) - 1  # last c_i <= s
    idx = idx.clamp(0, k - 2)  # [B, M]
    gather2 = idx.unsqueeze(-1).expand(-1, -1, 2)
    p_i = torch.gather(xy, 1, gather2)  # [B, M, 2]
    u_i = torch.gather(u, 1, gather2)
    c_i = torch.gather(c, 1, idx)  # [B, M]
    len_i = torch.gather(seg, 1, idx)
    ds = (s - c_i).unsqueeze(-1)  # [B, M, 1]
    points = p_i + ds * u_i
    f = ((s - c_i) / len_i.clamp_min(_EPS_LEN_M)).clamp(0.0, 1.0).unsqueeze(-1)
    h0 = torch.gather(heading, 1, gather2)
    h1 = torch.gather(heading, 1, gather2 + 1)
    return points, unit_vector((1.0 - f) * h0 + f * h1)


def place_on_path(plan: Tensor, arc_s: Tensor) -> Tensor:
    """[B, 1 + T, 4] plan (x, y, cos, sin) whose future frames sit at arc lengths ``arc_s`` [B, T] of its own path
    (:func:`interpolate_path`; frame 0 kept): the same path, re-timed."""
    pts, hdg = interpolate_path(plan[..., 0:2], plan[..., 2:4], arc_s)
    return torch.cat([plan[:, :1], torch.cat([pts, hdg], dim=-1)], dim=1)


def kinematic_path(xy: Tensor, min_turn_radius_m: float, heading_cs: Optional[Tensor] = None) -> Tensor:
    """Project the initial part of paths onto what a forward-driving car can follow from point 0.

    :param xy: [B, K, 2] path points; point 0 is the car's position.
    :param min_turn_radius_m: R [m]. In the car's frame (origin at point 0, +x along its heading), on the prefix
        before the first point with x >= R, x becomes its running maximum (clamped at >= 0: no backward steps) and
        |y| is clamped to R - sqrt(R^2 - x^2), the lateral offset of a circle of radius R tangent to the heading at
        the origin. Points from there on are unchanged.
    :param heading_cs: [B, 2] the car's heading (cos, sin) in the frame of ``xy``; None: +x (``xy`` in the car's
        own frame, point 0 at the origin). A route-frame plan passes its frame 0's heading.
    :returns: [B, K, 2] projected points, in the frame of ``xy``.
    """
    r = float(min_turn_radius_m)
    origin = xy[:, :1]  # [B, 1, 2]
    if heading_cs is None:
        c, s = torch.ones_like(xy[:, :1, 0]), torch.zeros_like(xy[:, :1, 0])  # [B, 1]
    else:
        h = unit_vector(heading_cs)
        c, s = h[:, None, 0], h[:, None, 1]
    d = xy - origin
    x, y = d[..., 0] * c + d[..., 1] * s, -d[..., 0] * s + d[..., 1] * c  # [B, K] in the car's frame
    reached = torch.cummax((x >= r).to(torch.int64), dim=-1).values.bool()  # at or after the first x >= R
    x_fwd = torch.cummax(x.clamp_min(0.0), dim=-1).values.clamp_max(r)
    bound = r - torch.sqrt((r * r - x_fwd * x_fwd).clamp_min(0.0))
    y_fwd = torch.maximum(torch.minimum(y, bound), -bound)
    back = torch.stack([origin[..., 0] + x_fwd * c - y_fwd * s, origin[..., 1] + x_fwd * s + y_fwd * c], dim=-1)
    return torch.where(reached.unsqueeze(-1), xy, back)


__all__ = ["unit_vector", "path_arclength", "interpolate_path", "place_on_path", "kinematic_path"]
