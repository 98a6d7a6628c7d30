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

from typing import Tuple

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


def kinematic_path(xy: Tensor, min_turn_radius_m: float) -> Tensor:
    """Project the initial part of ego-frame paths onto what a forward-driving car can follow.

    :param xy: [B, K, 2] path points in the current ego frame (point 0 = the origin, heading +x).
    :param min_turn_radius_m: R [m]. On the prefix before the first point with x >= R, x becomes its running
        maximum (clamped at >= 0: no backward steps) and |y| is clamped to R - sqrt(R^2 - x^2), the lateral offset
        of a circle of radius R tangent to the heading at the origin. Points from there on are unchanged.
    :returns: [B, K, 2] projected points.
    """
    r = float(min_turn_radius_m)
    x, y = xy[..., 0], xy[..., 1]  # [B, K]
    reached = torch.cummax((x >= r).to(torch.int64), dim=-1).values.bool()  # at or after the first x >= R
    x_fwd = torch.cummax(x.clamp_min(0.0), dim=-1).values.clamp_max(r)
    bound = r - torch.sqrt((r * r - x_fwd * x_fwd).clamp_min(0.0))
    y_fwd = torch.maximum(torch.minimum(y, bound), -bound)
    return torch.where(reached.unsqueeze(-1), xy, torch.stack([x_fwd, y_fwd], dim=-1))


__all__ = ["unit_vector", "path_arclength", "interpolate_path", "place_on_path", "kinematic_path"]
