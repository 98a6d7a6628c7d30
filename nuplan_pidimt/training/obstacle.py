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

from nuplan_pidimt.geometry.path import interpolate_path, path_arclength
from nuplan_pidimt.schema import AgentChannel, FutureChannel

REAR_OVERHANG_M = 1.13  # [m] rear bumper to rear axle (nuPlan's ego: 5.18 m long, rear axle 1.13 m from its rear)
MIN_STOP_DISTANCE_M = 1.0  # [m] shorter stops are left alone


def insert_stopped_obstacle(s: Dict[str, Tensor], decel_mps2: Tensor, gap_m: Tensor, future_dt_s: float,
                            length_m: float, width_m: float) -> Tensor:
    """Apply steps 1-3 of the module docstring in place to the samples of ``s`` (every one eligible: moving ego,
    known future). :param decel_mps2: [S]. :param gap_m: [S]. :returns: [S] bool, True where it was applied."""
    ap, ap_mask = s["agents_past"], s["agents_past_mask"]  # [S, A, V, 11], [S, A, V]
    fut, fut_mask = s["agents_future"], s["agents_future_mask"]  # [S, N, T, 3], [S, N, T]
    t_len = fut.shape[2]
    slot = ap.shape[1] - 1
    if slot < 1:
        return torch.zeros(fut.shape[0], dtype=torch.bool, device=ap.device)
    f64 = torch.float64
    now = ap[:, 0, -1].to(f64)  # [S, 11]
    v0 = torch.hypot(now[:, AgentChannel.VX], now[:, AgentChannel.VY])  # [S]
    a = decel_mps2.to(device=ap.device, dtype=f64)
    stop_m = v0 * v0 / (2.0 * a)  # [S]
    # the ego's path: its current pose, then its logged future
    head = fut[:, 0, :, FutureChannel.HEADING].to(f64)  # [S, T]
    xy = torch.cat([now[:, None, AgentChannel.X:AgentChannel.Y + 1], fut[:, 0, :, 0:2].to(f64)], dim=1)
    cs = torch.cat([now[:, None, AgentChannel.COS:AgentChannel.SIN + 1],
                    torch.stack([torch.cos(head), torch.sin(head)], dim=-1)], dim=1)  # [S, T + 1, 2]
    ok = (stop_m >= MIN_STOP_DISTANCE_M) & (path_arclength(xy)[0][:, -1] >= stop_m)  # 1. left alone otherwise
    # 2. re-time the ego along its own path
    times = torch.arange(1, t_len + 1, dtype=f64, device=ap.device) * future_dt_s  # [T]
    brake = v0[:, None] * times - 0.5 * a[:, None] * times * times  # [S, T]
    s_new = torch.where(times < (v0 / a)[:, None], brake, stop_m[:, None]).clamp(max=stop_m[:, None])
    pos, hdg = interpolate_path(xy, cs, s_new)  # [S, T, 2] each
    # 3. the stopped car: rear g ahead of the ego's front at its stop
    front_m = ap[:, 0, -1, AgentChannel.LENGTH].to(f64) - REAR_OVERHANG_M
    at = stop_m + front_m + gap_m.to(device=ap.device, dtype=f64) + 0.5 * length_m  # [S]
    opos, ohdg = (v[:, 0] for v in interpolate_path(xy, cs, at[:, None]))  # [S, 2] each
    idx = torch.nonzero(ok, as_tuple=False).flatten()
    if idx.numel() == 0:
        return ok
    fut[idx, 0, :, 0:2] = pos[idx].to(fut.dtype)
    fut[idx, 0, :, FutureChannel.HEADING] = torch.atan2(hdg[idx, :, 1], hdg[idx, :, 0]).to(fut.dtype)
    row = torch.zeros(idx.numel(), ap.shape[-1], dtype=ap.dtype, device=ap.device)
    row[:, AgentChannel.X:AgentChannel.Y + 1] = opos[idx].to(ap.dtype)
    row[:, AgentChannel.COS:AgentChannel.SIN + 1] = ohdg[idx].to(ap.dtype)
    row[:, AgentChannel.WIDTH], row[:, AgentChannel.LENGTH] = width_m, length_m
    row[:, AgentChannel.VEHICLE] = 1.0
    ap[idx, slot] = row[:, None].expand(-1, ap.shape[2], -1)  # every history frame, velocity 0
    ap_mask[idx, slot] = True
    if slot < fut.shape[1]:  # a decoded neighbour: it stands still
        fut[idx, slot, :, 0:2] = row[:, None, AgentChannel.X:AgentChannel.Y + 1]
        fut[idx, slot, :, FutureChannel.HEADING] = torch.atan2(ohdg[idx, 1], ohdg[idx, 0]).to(fut.dtype)[:, None]
        fut_mask[idx, slot] = True
    return ok


__all__ = ["insert_stopped_obstacle", "REAR_OVERHANG_M"]
