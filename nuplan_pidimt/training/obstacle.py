"""Counterfactual stopped obstacle (training augmentation), on batch tensors.

A probe of the trained networks (docs/design.md, "The lead conditioning") found their speed plans ignore a car
standing in the ego's lane where the logged expert never had one: the plans follow the ego's own motion. This
augmentation gives the network samples in which the same history meets such a car. For an ego (the caller picks
them by speed; a stopped one too) whose logged future is known:

1. draw a deceleration ``a`` (uniform in ``[decel_min_mps2, decel_max_mps2]``) and a standstill gap ``g``; the
   braking ramps from 0 to ``a`` over ``ramp_s`` (jerk ``a / ramp_s``; 0 = ``a`` from the first frame, a jerk
   step) and the ego stops after ``D`` metres of its logged path (:func:`braking_arclength`; ``D = v0^2 / (2 a)``
   without the ramp, 0 for a stopped ego, which then holds its pose); samples whose logged path is shorter than
   ``D`` (the expert stopped sooner anyway), with ``D < min_stop_m``, or with a neighbour or static object in the
   ego's corridor (:func:`nuplan_pidimt.model.lead.corridor_lead`) nearer than the inserted car's far end plus
   ``CLEAR_AHEAD_M`` (a car would stand inside or behind the one the expert followed) are left alone;
2. the ego's future is re-timed along its own logged path by the arc length of that braking; positions and
   headings are interpolated along the path by arc length (beyond its end along its last heading), so the
   lateral path stays the expert's and only the speed changes;
3. the last neighbour slot becomes a stopped car (``length_m`` x ``width_m``, vehicle) on the path, its rear
   ``g`` ahead of the ego's front at the stop (the front taken ``length - REAR_OVERHANG_M`` ahead of the rear
   axle), heading along the path, in every history frame, velocity 0; if that slot is one of the decoded
   neighbours, its future stands still too;
4. with ``logged_lead``, where the corridor's nearest logged object is standing (slower than
   ``LEAD_STANDING_MPS``) it is the obstacle instead: the deceleration (same ramp, at most ``max_decel_mps2``;
   :func:`decel_for_stop`) is the one that stops the ego ``g`` behind its near face along the logged path (at
   most the path's length; at once if already nearer, an ego slower than ``HOLD_SPEED_MPS`` holding its pose),
   and that object, where decoded, stands still in the future; samples that cannot stop in time are left alone.
   This is the standstill the closed-loop rollouts get wrong: a stopped ego behind a stopped car whose logged
   future moves on when the queue does (the expert's average is a crawl into the car).

Everything else (history, ego state, other agents, map) is the logged sample. Positions are in the batch's frame
(ego or route). Plain torch, no devkit types.
"""
from __future__ import annotations

from typing import Dict, Tuple

import torch
from torch import Tensor

from nuplan_pidimt.geometry.path import interpolate_path, path_arclength
from nuplan_pidimt.model.lead import corridor_lead
from nuplan_pidimt.schema import AgentChannel, FutureChannel

REAR_OVERHANG_M = 1.13  # [m] rear bumper to rear axle (nuPlan's ego: 5.18 m long, rear axle 1.13 m from its rear)
MIN_STOP_DISTANCE_M = 1.0  # [m] default: shorter stops are left alone
CLEAR_AHEAD_M = 2.0  # [m] room wanted beyond the inserted car's far end before the nearest logged object
LEAD_STANDING_MPS = 0.5  # [m/s] a logged lead slower than this stands (step 4)
HOLD_SPEED_MPS = 0.3  # [m/s] an ego slower than this behind a standing lead holds its pose (step 4)


def braking_arclength(v0_mps: Tensor, decel_mps2: Tensor, ramp_s: float, times_s: Tensor) -> Tuple[Tensor, Tensor]:
    """Distance travelled from speed ``v0`` [S] braking to a stop, the deceleration ramping linearly from 0 to
    ``a`` [S] over ``ramp_s`` and constant after (``ramp_s = 0``: constant from the start).

    :param times_s: [T] times after now. :returns: (arc lengths [S, T], stop distance D [S]).
    With the ramp, ``v(t) = v0 - a t^2 / (2 r)`` and ``s(t) = v0 t - a t^3 / (6 r)`` while ``t < r``; if the ego
    stops within the ramp (``v0 <= a r / 2``) it does so at ``t_s = sqrt(2 v0 r / a)`` after ``D = 2 v0 t_s / 3``;
    otherwise from ``v1 = v0 - a r / 2`` at ``s1 = v0 r - a r^2 / 6`` it brakes at ``a`` to ``D = s1 + v1^2 / (2 a)``.
    """
    v0, a = v0_mps[:, None], decel_mps2[:, None]  # [S, 1]
    t = times_s[None, :]  # [1, T]
    if ramp_s <= 0.0:
        stop = (v0 / a)
        dist = (v0 * v0 / (2.0 * a))
        s = v0 * t - 0.5 * a * t * t
    else:
        r = ramp_s
        v1 = v0 - 0.5 * a * r
        s1 = v0 * r - a * r * r / 6.0
        in_ramp = v1 <= 0.0  # [S, 1]: stops before the ramp ends
        t_in = torch.sqrt(2.0 * v0.clamp(min=0.0) * r / a)
        v1c = v1.clamp(min=0.0)
        stop = torch.where(in_ramp, t_in, r + v1c / a)
        dist = torch.where(in_ramp, 2.0 * v0 * t_in / 3.0, s1 + v1c * v1c / (2.0 * a))
        tr = t - r
        s = torch.where(t < r, v0 * t - a * t ** 3 / (6.0 * r), s1 + v1c * tr - 0.5 * a * tr * tr)
    s = torch.where(t < stop, s, dist).clamp(min=0.0)
    return torch.minimum(s, dist), dist[:, 0]


def decel_for_stop(v0_mps: Tensor, stop_m: Tensor, ramp_s: float, max_decel_mps2: float,
                   iterations: int = 40) -> Tensor:
    """The deceleration [S] whose braking (:func:`braking_arclength`, same ramp) stops after ``stop_m`` [S] from
    ``v0`` [S]: bisection on the stop distance, which falls as the deceleration grows; ``max_decel_mps2`` where even
    that stops later (the caller leaves those alone)."""
    lo = torch.full_like(v0_mps, 1e-3)
    hi = torch.full_like(v0_mps, max_decel_mps2)
    none = v0_mps.new_zeros(1)
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        _, dist = braking_arclength(v0_mps, mid, ramp_s, none)
        longer = dist > stop_m
        lo, hi = torch.where(longer, mid, lo), torch.where(longer, hi, mid)
    return hi


def insert_stopped_obstacle(s: Dict[str, Tensor], decel_mps2: Tensor, gap_m: Tensor, future_dt_s: float,
                            length_m: float, width_m: float, ramp_s: float = 0.0,
                            min_stop_m: float = MIN_STOP_DISTANCE_M, logged_lead: bool = False,
                            max_decel_mps2: float = 3.5) -> Tensor:
    """Apply steps 1-3 of the module docstring in place to the samples of ``s`` (every one eligible by speed, with
    a known future). :param decel_mps2: [S]. :param gap_m: [S]. :param ramp_s: [s] the braking ramp.
    :param min_stop_m: [m] shorter stops are left alone. :param logged_lead: where the corridor's nearest logged
    object stands (below ``LEAD_STANDING_MPS``), it is the obstacle (step 4). :param max_decel_mps2: the most
    braking step 4 may ask. :returns: [S] bool, True where it was applied."""
    ap, ap_mask = s["agents_past"], s["agents_past_mask"]  # [S, A, V, 11], [S, A, V]
    fut = s["agents_future"]  # [S, N, T, 3]
    t_len = fut.shape[2]
    slot = ap.shape[1] - 1
    if slot < 1:
        return torch.zeros(fut.shape[0], dtype=torch.bool, device=ap.device)
    f64 = torch.float64
    now = ap[:, 0, -1].to(f64)  # [S, 11]
    v0 = torch.hypot(now[:, AgentChannel.VX], now[:, AgentChannel.VY])  # [S]
    gap = gap_m.to(device=ap.device, dtype=f64)
    # the ego's path: its current pose, then its logged future
    head = fut[:, 0, :, FutureChannel.HEADING].to(f64)  # [S, T]
    xy = torch.cat([now[:, None, AgentChannel.X:AgentChannel.Y + 1], fut[:, 0, :, 0:2].to(f64)], dim=1)
    cs = torch.cat([now[:, None, AgentChannel.COS:AgentChannel.SIN + 1],
                    torch.stack([torch.cos(head), torch.sin(head)], dim=-1)], dim=1)  # [S, T + 1, 2]
    path_m = path_arclength(xy)[0][:, -1]  # [S]
    front_m = ap[:, 0, -1, AgentChannel.LENGTH].to(f64) - REAR_OVERHANG_M
    lead = corridor_lead(s)
    lead_gap = lead.gap_m.to(f64)
    # 4. the logged lead stands: stop g behind its near face (at once if already nearer), along the logged path
    standing = logged_lead & lead.present & (lead.speed_mps.abs() < LEAD_STANDING_MPS)
    target_m = torch.minimum((lead_gap - front_m - gap).clamp(min=0.0), path_m)
    a_lead = decel_for_stop(v0, target_m, ramp_s, max_decel_mps2)
    hold = v0 < HOLD_SPEED_MPS
    _, reach = braking_arclength(v0, a_lead, ramp_s, v0.new_zeros(1))
    standing = standing & (hold | (reach <= target_m + 0.05))
    a = torch.where(standing, a_lead, decel_mps2.to(device=ap.device, dtype=f64))
    times = torch.arange(1, t_len + 1, dtype=f64, device=ap.device) * future_dt_s  # [T]
    s_new, stop_m = braking_arclength(v0, a, ramp_s, times)  # [S, T], [S]
    s_new = torch.where(hold[:, None] & standing[:, None], torch.zeros_like(s_new), s_new)
    at = stop_m + front_m + gap + 0.5 * length_m  # [S] the inserted car's centre
    clear = ~lead.present | (lead_gap >= at + 0.5 * length_m + CLEAR_AHEAD_M)
    insert = (stop_m >= min_stop_m) & (path_m >= stop_m) & clear & ~standing  # 1. left alone otherwise
    # 2. re-time the ego along its own path
    pos, hdg = interpolate_path(xy, cs, s_new)  # [S, T, 2] each
    done = insert | standing
    idx = torch.nonzero(done, as_tuple=False).flatten()
    if idx.numel() == 0:
        return done
    fut[idx, 0, :, 0:2] = pos[idx].to(fut.dtype)
    fut[idx, 0, :, FutureChannel.HEADING] = torch.atan2(hdg[idx, :, 1], hdg[idx, :, 0]).to(fut.dtype)
    # 3. the stopped car: rear g ahead of the ego's front at its stop
    idx = torch.nonzero(insert, as_tuple=False).flatten()
    if idx.numel() > 0:
        opos, ohdg = (v[idx, 0] for v in interpolate_path(xy, cs, at[:, None]))  # [I, 2] each
        row = torch.zeros(idx.numel(), ap.shape[-1], dtype=ap.dtype, device=ap.device)
        row[:, AgentChannel.X:AgentChannel.Y + 1] = opos.to(ap.dtype)
        row[:, AgentChannel.COS:AgentChannel.SIN + 1] = ohdg.to(ap.dtype)
        row[:, AgentChannel.WIDTH], row[:, AgentChannel.LENGTH] = width_m, length_m
        row[:, AgentChannel.VEHICLE] = 1.0
        ap[idx, slot] = row[:, None].expand(-1, ap.shape[2], -1)  # every history frame, velocity 0
        ap_mask[idx, slot] = True
        _stand_still(s, idx, torch.full_like(idx, slot))
    # 4. (continued) a standing logged neighbour that is decoded keeps standing
    k = ap.shape[1] - 1
    idx = torch.nonzero(standing & (lead.index < k), as_tuple=False).flatten()
    if idx.numel() > 0:
        _stand_still(s, idx, lead.index[idx] + 1)
    return done


def _stand_still(s: Dict[str, Tensor], idx: Tensor, slots: Tensor) -> None:
    """The future of agents ``slots`` [I] of samples ``idx`` [I], where decoded, stands at their current pose."""
    ap, fut, fut_mask = s["agents_past"], s["agents_future"], s["agents_future_mask"]
    keep = slots < fut.shape[1]
    idx, slots = idx[keep], slots[keep]
    if idx.numel() == 0:
        return
    cur = ap[idx, slots, -1]  # [I, 11]
    fut[idx, slots, :, 0] = cur[:, AgentChannel.X, None]
    fut[idx, slots, :, 1] = cur[:, AgentChannel.Y, None]
    fut[idx, slots, :, FutureChannel.HEADING] = torch.atan2(cur[:, AgentChannel.SIN], cur[:, AgentChannel.COS])[:, None]
    fut_mask[idx, slots] = True


__all__ = ["braking_arclength", "decel_for_stop", "insert_stopped_obstacle", "REAR_OVERHANG_M"]
