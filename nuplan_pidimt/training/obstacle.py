"""Counterfactual stopped obstacle (training augmentation), on batch tensors.

A probe of the trained networks (docs/design.md, "The lead conditioning") found their speed plans ignore a car
standing in the ego's lane where the logged expert never had one: the plans follow the ego's own motion. This
augmentation gives the network samples in which the same history meets such a car. For a moving ego
(``|vx| >= min_speed_mps``) whose logged future is known:

1. draw a deceleration ``a`` (uniform in ``[decel_min_mps2, decel_max_mps2]``) and a standstill gap ``g``; the ego
   stops after ``D = v0^2 / (2 a)`` metres of its logged path (``v0`` its current speed); samples whose logged path
   is shorter than ``D`` (the expert stopped sooner anyway) or with ``D < 1 m`` are left alone;
2. the ego's future is re-timed along its own logged path: arc length ``v0 t - a t^2 / 2`` until ``v0 / a``, then
   ``D``; positions and headings are interpolated along the path by arc length, so the lateral path stays the
   expert's and only the speed changes;
3. the last neighbour slot becomes a stopped car (``length_m`` x ``width_m``, vehicle) on the path, its rear
   ``g`` ahead of the ego's front at the stop (the front taken ``length - REAR_OVERHANG_M`` ahead of the rear
   axle), heading along the path, in every history frame, velocity 0; if that slot is one of the decoded
   neighbours, its future stands still too.

Everything else (history, ego state, other agents, map) is the logged sample. Positions are in the batch's frame
(ego or route). Plain torch, no devkit types.
"""
from __future__ import annotations

from typing import Dict

import torch
from torch import Tensor

from nuplan_pidimt.schema import AgentChannel, FutureChannel

REAR_OVERHANG_M = 1.13  # [m] rear bumper to rear axle (nuPlan's ego: 5.18 m long, rear axle 1.13 m from its rear)
MIN_STOP_DISTANCE_M = 1.0  # [m] shorter stops are left alone


def _interp_path(s_path: Tensor, xy: Tensor, heading: Tensor, s_query: Tensor):
    """Positions [n, 2] and headings [n] at arc lengths ``s_query`` [n] along a path (``s_path`` [P]
    non-decreasing, ``xy`` [P, 2], ``heading`` [P]); beyond its end, straight on along the last heading."""
    end = s_path[-1]
    sq = s_query.clamp(min=0.0)
    idx = torch.searchsorted(s_path, sq.clamp(max=end), right=True).clamp(1, s_path.shape[0] - 1)
    s0, s1 = s_path[idx - 1], s_path[idx]
    w = ((sq.clamp(max=end) - s0) / (s1 - s0).clamp(min=1e-6)).clamp(0.0, 1.0)
    pos = xy[idx - 1] + w[:, None] * (xy[idx] - xy[idx - 1])
    dh = torch.atan2(torch.sin(heading[idx] - heading[idx - 1]), torch.cos(heading[idx] - heading[idx - 1]))
    head = heading[idx - 1] + w * dh
    beyond = (sq - end).clamp(min=0.0)
    pos = pos + beyond[:, None] * torch.stack([torch.cos(heading[-1]), torch.sin(heading[-1])]).expand_as(pos)
    return pos, head


def insert_stopped_obstacle(s: Dict[str, Tensor], decel_mps2: Tensor, gap_m: Tensor, future_dt_s: float,
                            length_m: float, width_m: float) -> Tensor:
    """Apply steps 1-3 of the module docstring in place to the samples of ``s`` (every one eligible: moving ego,
    known future). :param decel_mps2: [S]. :param gap_m: [S]. :returns: [S] bool, True where it was applied."""
    ap, ap_mask = s["agents_past"], s["agents_past_mask"]  # [S, A, V, 11], [S, A, V]
    fut, fut_mask = s["agents_future"], s["agents_future_mask"]  # [S, N, T, 3], [S, N, T]
    n_samples, t_len = fut.shape[0], fut.shape[2]
    slot = ap.shape[1] - 1
    applied = torch.zeros(n_samples, dtype=torch.bool)
    if slot < 1:
        return applied
    times = torch.arange(1, t_len + 1, dtype=torch.float64) * future_dt_s  # [T]
    for i in range(n_samples):
        now = ap[i, 0, -1].to(torch.float64)
        v0 = float(torch.hypot(now[AgentChannel.VX], now[AgentChannel.VY]))
        a = float(decel_mps2[i])
        stop_m = v0 * v0 / (2.0 * a)
        xy = torch.cat([now[None, AgentChannel.X:AgentChannel.Y + 1], fut[i, 0, :, 0:2].to(torch.float64)])
        heading = torch.cat([torch.atan2(now[AgentChannel.SIN], now[AgentChannel.COS])[None],
                             fut[i, 0, :, FutureChannel.HEADING].to(torch.float64)])
        s_path = torch.cat([torch.zeros(1, dtype=torch.float64),
                            torch.cumsum((xy[1:] - xy[:-1]).norm(dim=-1), dim=0)])  # [T + 1]
        if stop_m < MIN_STOP_DISTANCE_M or float(s_path[-1]) < stop_m:
            continue
        # 2. re-time the ego along its own path
        t_stop = v0 / a
        s_new = torch.where(times < t_stop, v0 * times - 0.5 * a * times * times,
                            torch.full_like(times, stop_m)).clamp(max=stop_m)
        pos, head = _interp_path(s_path, xy, heading, s_new)
        fut[i, 0, :, 0:2] = pos.to(fut.dtype)
        fut[i, 0, :, FutureChannel.HEADING] = head.to(fut.dtype)
        # 3. the stopped car: rear g ahead of the ego's front at its stop
        front_m = float(ap[i, 0, -1, AgentChannel.LENGTH]) - REAR_OVERHANG_M
        at = torch.tensor([stop_m + front_m + float(gap_m[i]) + 0.5 * length_m], dtype=torch.float64)
        opos, ohead = _interp_path(s_path, xy, heading, at)
        row = torch.zeros(ap.shape[-1], dtype=ap.dtype)
        row[AgentChannel.X], row[AgentChannel.Y] = float(opos[0, 0]), float(opos[0, 1])
        row[AgentChannel.COS], row[AgentChannel.SIN] = float(torch.cos(ohead[0])), float(torch.sin(ohead[0]))
        row[AgentChannel.WIDTH], row[AgentChannel.LENGTH] = width_m, length_m
        row[AgentChannel.VEHICLE] = 1.0
        ap[i, slot] = row
        ap_mask[i, slot] = True
        if slot < fut.shape[1]:  # a decoded neighbour: it stands still
            fut[i, slot, :, 0] = row[AgentChannel.X]
            fut[i, slot, :, 1] = row[AgentChannel.Y]
            fut[i, slot, :, FutureChannel.HEADING] = float(ohead[0])
            fut_mask[i, slot] = True
        applied[i] = True
    return applied


__all__ = ["insert_stopped_obstacle", "REAR_OVERHANG_M"]
