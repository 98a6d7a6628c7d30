"""Collision-avoidance constraint on the ego plan: delay along the plan's own path until it clears what is ahead.

The paper lets the diffusion process be "guided by kinematic and collision-avoidance constraints" (Sec. I and
VI). This module is that constraint, as a projection rather than a gradient step (no step size to tune):

1. **Obstacles.** Every box is approximated by ``circles_per_box`` circles of radius ``width / 2`` on its long axis
   (``length / 2`` for a box shorter than wide), the end ones touching its front and rear edges. They are
   inscribed: a corner sticks out by up to ``(sqrt(2) - 1) width / 2`` (0.48 m for nuPlan's ego), which
   ``margin_m`` is there to cover. The ego box is placed from the rear-axle plan pose
   (``ego_rear_axle_to_center_m``). Obstacles are the decoded neighbours' predicted futures (the network's own
   joint prediction), the other neighbours moving at their current velocity (``constant_velocity_others``; with
   ``constant_velocity_decoded`` the decoded ones too, as a second, constant-velocity copy) and the static objects
   (``static_objects``).
2. **Where the ego may be.** For an ego circle ``c`` (heading ``h``) of a path pose ``m`` and an obstacle circle
   ``n`` at time ``k``, with ``R = r_ego + r_obstacle + margin`` (``margin = margin_m + headway_s * v``, ``v`` the
   ego's current speed): write ``a = (c - n) . h`` (negative when the
   obstacle is ahead) and ``b^2 = |c - n|^2 - a^2`` (lateral offset). If the obstacle is ahead (``a < 0``) and
   ``b < R`` it blocks pose ``m``, and moving back from it by ``a + sqrt(R^2 - b^2)`` along ``h`` clears it: at
   time ``k`` the ego may be at most at ``s_m - (a + sqrt(R^2 - b^2))`` (``s_m`` = arc length of pose ``m``),
   minimised over blocked poses and circle pairs. This bound is enforced only for obstacles the plan runs into
   (its own frame ``k`` is blocked at time ``k``), so a vehicle that crosses the path before or after the ego
   passes is left alone. Beyond ``horizon_s`` the bound of the last checked time holds. Obstacles whose centre is
   behind the ego's centre now (followers, vehicles overtaking; ``skip_behind="rear"``: only those entirely
   behind the ego's rear) cannot be cleared by delaying and are left alone,
   as are pose pairs where the obstacle is behind or beside the ego circle; an obstacle already overlapping the ego box
   at the current frame (no margin) is skipped entirely, since no delay clears it and honouring it would stop
   the car for good. The delay needed at frame ``k`` is ``D_k = max(0, s_k - bound_k)``.
3. **Delay profile.** A delay ``D_j`` at time ``t_j`` becomes ``D_j min(1, (t_k / t_j)^p)`` at every frame ``k``
   (``p = delay_exponent``; 2: a constant deceleration from now until ``t_j``, 3: a constant jerk, braking that
   starts from zero deceleration) and the same lag after it. The profile is the largest of these.
4. **Re-timing.** The frame's new arc length is ``min_{j >= k}(s_j - delta_j)``, clamped at 0 (never backwards,
   never ahead of the network's own timing), and the pose is read off the plan's own path there (headings too).
   A re-timed plan that moves less than ``standstill_m`` over its whole horizon becomes an exact standstill at
   the current pose: the network's stop plans carry a few decimetres of position noise, on which the devkit's
   LQR tracker estimates a small forward speed and creeps toward the obstacle it was stopping for (seen in a
   step-by-step trace; with the shipped settings it changed no score on the val split, README "Results").

Steps 2-4 run ``iterations`` times. With ``max_accel_mps2`` the same re-timing then caps every frame's arc
length at ``v0 t + a_max t^2 / 2`` (``v0`` the current speed), whether or not anything is in the way: the
network's starts from standstill reach 3 m/s^2, above nuPlan's comfort bound of 2.4 m/s^2 (measured). Frame 0
(the current state) never moves. Everything is in the current ego frame, physical units; no devkit types.

Crowds: only obstacles the plan runs into bound it, so each pass first finds them at the same time (frame k
against time k: a bounding-circle test, then the exact one, :func:`_near_path`, :func:`_runs_into`) and pairs only
those with every path pose (:func:`path_bounds`); the obstacles that depend on the scene alone (constant-velocity
agents, static objects) are built once per scene. 300 agents in range cost about what 30 do (``pidimt bench model
--collision --agents N``); the plans are those of pairing every obstacle.
Glossary: B batch, T future frames, J obstacles, C circles per box.
"""
from __future__ import annotations

import dataclasses
from typing import Any, List, Mapping, Optional, Tuple

import torch
from torch import Tensor

from nuplan_pidimt.config import CollisionGuidanceConfig, FeatureConfig
from nuplan_pidimt.geometry.path import path_arclength, place_on_path, unit_vector
from nuplan_pidimt.schema import AgentChannel, StaticChannel


def _circle_offsets(heading: Tensor, width: Tensor, length: Tensor, num: int) -> Tuple[Tensor, Tensor]:
    """The circles of :func:`box_circles` relative to the box centre: (offsets [..., C, 2], radii [...])."""
    radius = 0.5 * torch.maximum(width, length)
    radius = torch.where(length > width, 0.5 * width, radius)
    half_span = (0.5 * length - radius).clamp_min(0.0)  # [...]
    if num == 1:
        steps = torch.zeros((1,), dtype=heading.dtype, device=heading.device)
    else:
        steps = torch.linspace(-1.0, 1.0, num, dtype=heading.dtype, device=heading.device)
    along = half_span.unsqueeze(-1) * steps  # [..., C]
    return along.unsqueeze(-1) * heading.unsqueeze(-2), radius


def box_circles(center: Tensor, heading: Tensor, width: Tensor, length: Tensor,
                num: int) -> Tuple[Tensor, Tensor]:
    """Circles along boxes' long axes (inscribed: see the module docstring, step 1).

    :param center: [..., 2] box centres [m]. :param heading: [..., 2] unit (cos, sin) of the long axis.
    :param width: [...] [m]. :param length: [...] [m] (both broadcast against ``center[..., 0]``).
    :returns: (centres [..., C, 2], radii [...]) with radius = width / 2 (or length / 2 for a box shorter than
        wide); the end circles are tangent to the box's front and rear edges (one circle: at the centre).
    """
    offsets, radius = _circle_offsets(heading, width, length, num)
    return center.unsqueeze(-2) + offsets, radius


_PRUNE_MIN_PAIRS = 100_000  # circle pairs below which path_bounds pairs them all even with prune (fewer ops)


def path_bounds(ego_c: Tensor, ego_r: Tensor, ego_h: Tensor, arc_s: Tensor, obs_c: Tensor, obs_r: Tensor,
                obs_valid: Tensor, margin_m: Tensor, prune: bool = True) -> Tuple[Tensor, Tensor]:
    """How far along its path the ego may be at each time, per obstacle (step 2).

    Pairs every obstacle position at time k with every ego pose m of the path (m = 0..F-1, any time). With
    ``prune`` (default) only the (time, pose, obstacle) triples that a conservative box-level test cannot rule
    out are paired circle by circle (:func:`_blocking_triples`; a few per cent of them in a crowd): the same
    bounds, to float rounding, as ``prune=False``, which pairs them all (and which
    ``prune`` also does below :data:`_PRUNE_MIN_PAIRS` circle pairs, where fewer operations cost less). The ego
    circles of a pose lie on its heading axis and share one lateral offset from an obstacle circle
    (:func:`_ego_axis`, :func:`_allowed_arc`), so the work is per obstacle circle, not per circle pair.

    :param ego_c: [B, F, Ce, 2] ego circle centres of the path frames. :param ego_r: [B] ego circle radius.
    :param ego_h: [B, F, 2] unit ego heading. :param arc_s: [B, F] arc length of the path frames [m].
    :param obs_c: [B, K, J, Co, 2] obstacle circles at times 1..K (K <= F - 1: frame k of the path is time k).
    :param obs_r: [B, J] radii. :param obs_valid: [B, K, J]. :param margin_m: [B] longitudinal clearance [m].
    :returns: (bound [B, K, J]: the largest arc length at which the ego clears obstacle j at time k, from the
        first pose of the path that the obstacle blocks there (+inf where it blocks none), conflict [B, J]: the
        plan itself runs into obstacle j, i.e. at some time k its frame k is blocked by the obstacle ahead).
    """
    k = obs_c.shape[1]
    pairs = obs_c.shape[0] * k * ego_c.shape[1] * ego_c.shape[2] * obs_c.shape[2] * obs_c.shape[3]
    if prune and pairs > _PRUNE_MIN_PAIRS:
        allowed = _pruned_allowed(ego_c, ego_r, ego_h, arc_s, obs_c, obs_r, obs_valid, margin_m)  # [B, K, F, J]
        bound = allowed.amin(dim=2)  # [B, K, J] over path poses
        frames = torch.arange(1, k + 1, device=obs_c.device)
        own = allowed[:, torch.arange(k, device=obs_c.device), frames]  # [B, K, J]: obstacle at k vs frame k
        return bound, (own < arc_s[:, 1:k + 1, None]).any(dim=1)
    bsz, _, j, co, _ = obs_c.shape
    f = ego_c.shape[1]
    mid, offs = _ego_axis(ego_c, ego_h)  # [B, F, 2], [B, F, Ce]
    mh, mc = _axis_terms(mid, ego_h)  # [B, F]
    # obstacle circles projected on every pose's heading and its normal: one [K J Co, 2] x [2, F] product each
    flat = obs_c.reshape(bsz, k * j * co, 2)
    along = torch.bmm(flat, ego_h.transpose(1, 2)).view(bsz, k, j, co, f)  # n . h_m
    normal = torch.stack([ego_h[..., 1], -ego_h[..., 0]], dim=1)  # [B, 2, F]: n x h_m = n . (hy, -hx)
    across = torch.bmm(flat, normal).view(bsz, k, j, co, f)
    touch = ego_r[:, None, None, None, None] + obs_r[:, None, :, None, None]  # [B, 1, J, 1, 1] radii sum
    allowed = _allowed_arc(  # [B, K, J, Co, F] -> [B, K, J, F] over circle pairs
        mh[:, None, None, None] - along, mc[:, None, None, None] - across, offs[:, None, None, None],
        arc_s[:, None, None, None], touch, touch + margin_m[:, None, None, None, None],
        obs_valid[:, :, :, None, None]).amin(dim=3).transpose(2, 3)  # [B, K, F, J]
    bound = allowed.amin(dim=2)  # [B, K, J] over path poses
    frames = torch.arange(1, k + 1, device=obs_c.device)
    own = allowed[:, torch.arange(k, device=obs_c.device), frames]  # [B, K, J]: obstacle at k vs frame k
    conflict = (own < arc_s[:, 1:k + 1, None]).any(dim=1)  # [B, J]
    return bound, conflict


def _ego_axis(ego_c: Tensor, ego_h: Tensor) -> Tuple[Tensor, Tensor]:
    """The ego circles of each pose as a midpoint and offsets along the heading: (mid [B, F, 2], offsets
    [B, F, Ce], ascending). :func:`box_circles` puts them on the box's long axis, so circle ``i`` is
    ``mid + o_i h`` and its lateral offset from any point equals the midpoint's."""
    mid = 0.5 * (ego_c[..., 0, :] + ego_c[..., -1, :])  # [B, F, 2]
    rel = ego_c - mid.unsqueeze(-2)  # [B, F, Ce, 2]
    return mid, rel[..., 0] * ego_h[..., None, 0] + rel[..., 1] * ego_h[..., None, 1]


def _axis_terms(mid: Tensor, ego_h: Tensor) -> Tuple[Tensor, Tensor]:
    """(mid . h, mid x h) [...] of axis midpoints [..., 2] and unit headings [..., 2]: with an obstacle circle's
    projections ``n . h`` and ``n x h`` they give :func:`_allowed_arc`'s ``a0 = mid . h - n . h`` and
    ``lat = mid x h - n x h``."""
    return ((mid[..., 0] * ego_h[..., 0] + mid[..., 1] * ego_h[..., 1]),
            (mid[..., 0] * ego_h[..., 1] - mid[..., 1] * ego_h[..., 0]))


def _allowed_arc(a0: Tensor, lat: Tensor, offs: Tensor, arc_s: Tensor, touch: Tensor, reach: Tensor,
                 valid: Tensor) -> Tensor:
    """Step 2 for pose-obstacle circle pairs, elementwise (all arguments broadcast; ``offs`` has a last axis Ce).

    With ``a0 = (mid - n) . h`` (along the heading, from the obstacle circle to the ego axis midpoint) and the
    lateral offset ``lat = (mid - n) x h`` (the same for every ego circle on the axis), ego circle ``i`` is
    blocked when ``a0 + o_i < 0`` and ``lat^2 < touch^2``; it allows the arc length
    ``s - (a0 + o_i + sqrt(reach^2 - lat^2))``, smallest for the largest blocked ``o_i``.

    :returns: the allowed arc length over the ego circles, +inf where none is blocked.
    """
    lat2 = lat * lat
    off = offs[..., 0]
    blocked = (a0 < -off) & (lat2 < touch * touch) & valid
    for i in range(1, offs.shape[-1]):  # ascending: the largest blocked offset wins
        o_i = offs[..., i]
        off = torch.where(a0 < -o_i, o_i, off)
    val = arc_s - (a0 + off + torch.sqrt((reach * reach - lat2).clamp_min(0.0)))
    return torch.where(blocked, val, float("inf"))


def _blocking_triples(ego_c: Tensor, ego_r: Tensor, ego_h: Tensor, obs_c: Tensor, obs_r: Tensor, obs_valid: Tensor,
                      slack_m: float = 0.05) -> Tensor:
    """[B, K, F, J] False where no circle pair of path pose m and obstacle j at time k can be blocked in
    :func:`path_bounds` (obstacle ahead, ``b < r_ego + r_obstacle``), by a test on the boxes' circle rows.

    Every circle centre of a row lies within its half span ``w`` of the row's midpoint, so with ``g`` = ego
    midpoint - obstacle midpoint and ``W = w_ego + w_obstacle`` a circle pair has ``a >= g . h - W`` and a lateral
    offset ``b >= |g x h| - W``: a pair can be blocked only if ``g . h < W`` and ``|g x h| < R + W``. ``slack_m``
    (plus 1e-6 |g|^2 [m]) covers the rounding of ``b^2 = |d|^2 - a^2``, many times over for obstacles within a
    few hundred metres.
    """
    ego_mid = 0.5 * (ego_c[..., 0, :] + ego_c[..., -1, :])  # [B, F, 2]
    ego_w = 0.5 * (ego_c[..., -1, :] - ego_c[..., 0, :]).norm(dim=-1)  # [B, F]
    obs_mid = 0.5 * (obs_c[..., 0, :] + obs_c[..., -1, :])  # [B, K, J, 2]
    obs_w = 0.5 * (obs_c[..., -1, :] - obs_c[..., 0, :]).norm(dim=-1)  # [B, K, J]
    gx = ego_mid[:, None, :, None, 0] - obs_mid[:, :, None, :, 0]  # [B, K, F, J]
    gy = ego_mid[:, None, :, None, 1] - obs_mid[:, :, None, :, 1]
    hx, hy = ego_h[:, None, :, None, 0], ego_h[:, None, :, None, 1]  # [B, 1, F, 1]
    span = ego_w[:, None, :, None] + obs_w[:, :, None, :]  # [B, K, F, J] W
    slack = slack_m + 1e-6 * (gx * gx + gy * gy)
    reach = (ego_r[:, None, None, None] + obs_r[:, None, None, :]) + span + slack
    return (gx * hx + gy * hy < span + slack) & ((gx * hy - gy * hx).abs() < reach) & obs_valid[:, :, None, :]


def _pruned_allowed(ego_c: Tensor, ego_r: Tensor, ego_h: Tensor, arc_s: Tensor, obs_c: Tensor, obs_r: Tensor,
                    obs_valid: Tensor, margin_m: Tensor) -> Tensor:
    """[B, K, F, J] :func:`path_bounds`' allowed arc length per (time, pose, obstacle), +inf where not blocked,
    computed circle by circle only for the triples :func:`_blocking_triples` keeps (the others have no blocked
    pair: +inf in the full pairing too), with the full pairing's element arithmetic."""
    b, k, j, co, _ = obs_c.shape
    f, ce = ego_c.shape[1], ego_c.shape[2]
    allowed = torch.full((b * k * f * j,), float("inf"), dtype=ego_c.dtype, device=ego_c.device)
    idx = _blocking_triples(ego_c, ego_r, ego_h, obs_c, obs_r, obs_valid).view(-1).nonzero().squeeze(1)  # [P]
    if idx.numel() == 0:
        return allowed.view(b, k, f, j)
    ji, rest = idx % j, idx // j
    mi, rest = rest % f, rest // f
    ki, bi = rest % k, rest // k
    pose, obst = bi * f + mi, (bi * k + ki) * j + ji  # rows of [B F] and [B K J]
    mid, offs = _ego_axis(ego_c, ego_h)
    em = mid.reshape(b * f, 2).index_select(0, pose)  # [P, 2]
    eo = offs.reshape(b * f, ce).index_select(0, pose)[:, None]  # [P, 1, Ce]
    eh = ego_h.reshape(b * f, 2).index_select(0, pose)  # [P, 2]
    oc = obs_c.reshape(b * k * j, co, 2).index_select(0, obst)  # [P, Co, 2]
    along = torch.bmm(oc, eh[:, :, None])[..., 0]  # [P, Co] n . h
    across = torch.bmm(oc, torch.stack([eh[:, 1], -eh[:, 0]], dim=1)[:, :, None])[..., 0]  # n x h
    mh, mc = (v[:, None] for v in _axis_terms(em, eh))  # [P, 1]
    touch = (ego_r.index_select(0, bi) + obs_r.reshape(-1).index_select(0, bi * j + ji))[:, None]  # radii sum
    es = arc_s.reshape(-1).index_select(0, pose)[:, None]  # [P, 1]
    val = _allowed_arc(mh - along, mc - across, eo, es, touch, touch + margin_m.index_select(0, bi)[:, None],
                       obs_valid.reshape(-1).index_select(0, obst)[:, None]).amin(dim=1)  # [P]
    return allowed.index_copy_(0, idx, val).view(b, k, f, j)


def delay_profile(delay: Tensor, times_s: Tensor, exponent: float = 2.0) -> Tensor:
    """Step 3: ``delta_k = max_j D_j min(1, (t_k / t_j)^p)``, ``p = exponent`` (2: constant deceleration from now,
    3: constant jerk, braking that starts at zero deceleration). :param delay: [B, T]. :param times_s: [T] > 0."""
    ratio = (times_s[:, None] / times_s[None, :]).clamp_max(1.0) ** exponent  # [T_k, T_j]
    return (delay[:, None, :] * ratio[None]).amax(-1)  # [B, T]


def retime(arc_s: Tensor, delay: Tensor) -> Tensor:
    """Step 4: ``s'_k = max(0, min_{j >= k}(s_j - delta_j))``. :param arc_s: [B, T]. :param delay: [B, T]."""
    target = arc_s - delay
    return torch.flip(torch.cummin(torch.flip(target, dims=[1]), dim=1).values, dims=[1]).clamp_min(0.0)


class CollisionGuidance:
    """Applies :class:`~nuplan_pidimt.config.CollisionGuidanceConfig` to ego plans (see the module docstring).

    :param cfg: the constraint's settings. :param features: the feature config (future time step, agent counts).
    """

    def __init__(self, cfg: CollisionGuidanceConfig, features: FeatureConfig) -> None:
        if not isinstance(cfg, CollisionGuidanceConfig):
            raise ValueError(f"CollisionGuidance needs a CollisionGuidanceConfig, got {type(cfg).__name__}")
        self.cfg = cfg
        self.features = features
        dt = features.future_dt_s
        self.num_frames = max(1, min(features.future_steps, int(round(cfg.horizon_s / dt))))
        self._scene_cache: Optional[Tuple[Any, List[Tuple[Tensor, ...]]]] = None  # see _scene_obstacles

    def variant(self, **changes: object) -> "CollisionGuidance":
        """The same constraint with some :class:`CollisionGuidanceConfig` fields changed (itself when none is)."""
        if all(getattr(self.cfg, k) == v for k, v in changes.items()):
            return self
        return CollisionGuidance(dataclasses.replace(self.cfg, **changes), self.features)

    def obstacles(self, batch: Mapping[str, Tensor], neighbours: Optional[Tensor], neighbours_valid: Optional[Tensor]
                  ) -> Tuple[Tensor, Tensor, Tensor, Tensor]:
        """Obstacle circles over the checked frames.

        :param batch: the physical scene batch (:mod:`nuplan_pidimt.schema`).
        :param neighbours: [B, N - 1, 1 + T, 4] predicted neighbour states (x, y, cos, sin; frame 0 = current) or
            None (then every neighbour moves at constant velocity when ``constant_velocity_others``).
        :param neighbours_valid: [B, N - 1] bool.
        :returns: (centres [B, Tc, J, C, 2], radii [B, J], valid [B, Tc, J], current box centres [B, J, 2]) with
            Tc the checked frames.
        """
        cfg = self.cfg
        tc, nc = self.num_frames, cfg.circles_per_box
        past = batch["agents_past"]  # [B, A, V, 11]
        b, dtype = past.shape[0], past.dtype
        # per group: circles [B, Tc, Jg, C, 2], radii [B, Jg], valid [B, Tc, Jg], current centres [B, Jg, 2]
        groups: List[Tuple[Tensor, ...]] = []
        n_pred = 0 if neighbours is None else neighbours.shape[1]
        if n_pred:  # the network's predicted futures: headings change over time
            fut = neighbours[:, :, 1:tc + 1].transpose(1, 2)  # [B, Tc, Np, 4]
            w, ln = past[:, 1:1 + n_pred, -1, AgentChannel.WIDTH], past[:, 1:1 + n_pred, -1, AgentChannel.LENGTH]
            circles, radius = box_circles(fut[..., 0:2], unit_vector(fut[..., 2:4]), w[:, None], ln[:, None], nc)
            valid = (neighbours_valid & _sized(w, ln))[:, None] & torch.isfinite(circles).all(-1).all(-1)
            groups.append((circles, radius[:, 0], valid, neighbours[:, :, 0, 0:2]))
        groups += self._scene_obstacles(batch, 1 if cfg.constant_velocity_decoded else 1 + n_pred)
        if not groups:
            empty = torch.zeros((b, tc, 0, nc, 2), dtype=dtype, device=past.device)
            none = torch.zeros((b, 0), dtype=dtype, device=past.device)
            return (empty, none, torch.zeros((b, tc, 0), dtype=torch.bool, device=past.device),
                    torch.zeros((b, 0, 2), dtype=dtype, device=past.device))
        return (torch.cat([g[0] for g in groups], dim=2), torch.cat([g[1] for g in groups], dim=1),
                torch.cat([g[2] for g in groups], dim=2), torch.cat([g[3] for g in groups], dim=1))

    def _scene_obstacles(self, batch: Mapping[str, Tensor], first_cv: int) -> List[Tuple[Tensor, ...]]:
        """The obstacle groups that depend on the scene only (agents from ``first_cv`` on at constant velocity,
        static objects), as :meth:`obstacles` builds them; kept for the next call on the same, unmodified
        tensors (the sampler constrains every solver step of one scene)."""
        cfg, f = self.cfg, self.features
        tc, nc = self.num_frames, cfg.circles_per_box
        past, past_mask = batch["agents_past"], batch["agents_past_mask"]  # [B, A, V, 11], [B, A, V]
        inputs = [past, past_mask] + ([batch["static_objects"], batch["static_objects_mask"]]
                                      if cfg.static_objects and "static_objects" in batch else [])
        key = (first_cv, [(x, x._version) for x in inputs])
        cached = self._scene_cache
        if cached is not None and cached[0][0] == key[0] and len(cached[0][1]) == len(key[1]) and all(
                a is x and va == vx for (a, va), (x, vx) in zip(cached[0][1], key[1])):
            return cached[1]
        groups: List[Tuple[Tensor, ...]] = []
        if cfg.constant_velocity_others and past.shape[1] > first_cv:
            # constant velocity along a fixed heading: the circles' offsets from the box centre are computed once
            # and added to the centre of every checked time
            cur = past[:, first_cv:, -1]  # [B, Jo, 11]
            w, ln = cur[..., AgentChannel.WIDTH], cur[..., AgentChannel.LENGTH]
            t = torch.arange(1, tc + 1, dtype=past.dtype, device=past.device) * f.future_dt_s  # [Tc]
            xy = cur[:, None, :, 0:2] + t[None, :, None, None] * cur[:, None, :, AgentChannel.VX:AgentChannel.VY + 1]
            offsets, radius = _circle_offsets(unit_vector(cur[..., AgentChannel.COS:AgentChannel.SIN + 1]), w, ln, nc)
            circles = xy.unsqueeze(-2) + offsets[:, None]  # [B, Tc, Jo, C, 2]
            now_ok = past_mask[:, first_cv:, -1] & _sized(w, ln) & torch.isfinite(offsets).all(-1).all(-1)
            groups.append((circles, radius, now_ok[:, None] & torch.isfinite(xy).all(-1), cur[..., 0:2]))
        if cfg.static_objects and "static_objects" in batch:
            st, st_mask = batch["static_objects"], batch["static_objects_mask"]  # [B, S, 10], [B, S]
            w, ln = st[..., StaticChannel.WIDTH], st[..., StaticChannel.LENGTH]
            circles, radius = box_circles(st[..., 0:2], unit_vector(st[..., StaticChannel.COS:StaticChannel.SIN + 1]),
                                          w, ln, nc)  # [B, S, C, 2]: the same at every time
            valid = (st_mask & _sized(w, ln) & torch.isfinite(circles).all(-1).all(-1))[:, None].expand(-1, tc, -1)
            groups.append((circles[:, None].expand(-1, tc, -1, -1, -1), radius, valid, st[..., 0:2]))
        self._scene_cache = (key, groups)
        return groups

    def ego_circles(self, plan: Tensor, batch: Mapping[str, Tensor]) -> Tuple[Tensor, Tensor, Tensor]:
        """Ego circles of plan frames: (centres [B, F, C, 2], radius [B], unit heading [B, F, 2])."""
        ego = batch["agents_past"][:, 0, -1]  # [B, 11]
        head = unit_vector(plan[..., 2:4])
        centre = plan[..., 0:2] + self.cfg.ego_rear_axle_to_center_m * head
        width, length = ego[:, AgentChannel.WIDTH], ego[:, AgentChannel.LENGTH]  # [B]
        circles, radius = box_circles(centre, head, width[:, None], length[:, None], self.cfg.circles_per_box)
        return circles, radius[:, 0], head

    def apply(self, ego_plan: Tensor, batch: Mapping[str, Tensor], neighbours: Optional[Tensor] = None,
              neighbours_valid: Optional[Tensor] = None, fast: bool = True) -> Tuple[Tensor, Tensor]:
        """Delay the ego plan until it clears the obstacles (module docstring, steps 1-4).

        :param ego_plan: [B, 1 + T, 4] physical ego plan (x, y, cos, sin; rear axle), frame 0 = current.
        :param batch: the physical scene batch. :param neighbours: [B, N - 1, 1 + T, 4] predicted neighbours
            (physical, centres) or None. :param neighbours_valid: [B, N - 1] bool. :param fast: pair poses and
            obstacles circle by circle only where a box-level test cannot rule a block out (:func:`path_bounds`
            ``prune``; the same plans as ``fast=False``).
        :returns: (plan [B, 1 + T, 4], delay [B, T] applied [m], >= 0).
        """
        tc = self.num_frames
        obs_c, obs_r, obs_valid, obs_now = self.obstacles(batch, neighbours, neighbours_valid)
        now_c, ego_r, _ = self.ego_circles(ego_plan[:, :1], batch)  # current frame
        if obs_c.shape[2]:
            # drop obstacles already overlapping the ego now and those whose centre is behind the ego's centre now
            # (followers, vehicles overtaking): delaying clears neither
            overlap = _overlaps_now(now_c[:, 0], ego_r, obs_c[:, 0], obs_r)  # [B, J]
            head0 = unit_vector(ego_plan[:, 0, 2:4])  # [B, 2]
            centre0 = ego_plan[:, 0, 0:2] + self.cfg.ego_rear_axle_to_center_m * head0
            along = ((obs_now - centre0[:, None]) * head0[:, None]).sum(-1)  # [B, J] obstacle centre ahead of ours
            if self.cfg.skip_behind == "rear":  # only obstacles entirely behind the ego's rear
                ego_half = 0.5 * batch["agents_past"][:, 0, -1, AgentChannel.LENGTH]  # [B]
                obs_half = 0.5 * (obs_c[:, 0, :, -1] - obs_c[:, 0, :, 0]).norm(dim=-1) + obs_r  # [B, J] half length
                ahead = along + obs_half > -ego_half[:, None]
            else:
                ahead = along > 0
            obs_valid = obs_valid & (ahead & ~overlap)[:, None, :]
        speed = batch["agents_past"][:, 0, -1, AgentChannel.VX].clamp_min(0.0)  # [B] current ego speed [m/s]
        margin = self.cfg.margin_m + self.cfg.headway_s * speed  # [B] longitudinal clearance [m]
        times = torch.arange(1, ego_plan.shape[1], dtype=ego_plan.dtype, device=ego_plan.device)
        times = times * self.features.future_dt_s  # [T]
        plan = ego_plan
        total = torch.zeros(ego_plan.shape[0], ego_plan.shape[1] - 1, dtype=ego_plan.dtype, device=ego_plan.device)
        ego_c, _, ego_h = self.ego_circles(plan[:, :tc + 1], batch)
        extent = _extent(obs_c, obs_r[:, None]) if obs_c.shape[2] else None
        for i in range(self.cfg.iterations if obs_c.shape[2] else 0):
            if i:  # the circles of the plan the previous pass re-timed
                ego_c, _, ego_h = self.ego_circles(plan[:, :tc + 1], batch)
            arc, _ = path_arclength(plan[..., 0:2])  # [B, 1 + T]
            # only obstacles the plan runs into bound it (path_bounds' conflict): a cheap conservative test at the
            # same time, then the exact one on those left, then the full pose x time pairing on the conflicting
            # ones only (a crowd costs its few conflicting obstacles, not all of them; same bounds)
            near = _near_path(ego_c, ego_r, obs_c, obs_r, obs_valid, float(margin.max()), obs_extent=extent)  # [J]
            idx = near.nonzero()[:, 0]
            if idx.numel():
                hit = _runs_into(ego_c, ego_r, ego_h, arc[:, :tc + 1], obs_c[:, :, idx], obs_r[:, idx],
                                 obs_valid[:, :, idx], margin)  # [B, J'] path_bounds' conflict (to rounding)
                idx = idx[hit.any(0)]
            if idx.numel() == 0:
                break
            bound, conflict = path_bounds(ego_c, ego_r, ego_h, arc[:, :tc + 1], obs_c[:, :, idx], obs_r[:, idx],
                                          obs_valid[:, :, idx], margin, fast)
            if not bool(conflict.any()):
                break
            bound = torch.where(conflict[:, None, :], bound, torch.full_like(bound, float("inf"))).amin(-1)
            # beyond the checked horizon the obstacles are held where they were at its last frame
            bound = torch.cat([bound, bound[:, -1:].expand(-1, plan.shape[1] - 1 - tc)], dim=1)  # [B, T]
            need = (arc[:, 1:] - bound).clamp_min(0.0)  # [B, T] delay at each frame
            new_s = retime(arc[:, 1:], delay_profile(need, times, self.cfg.delay_exponent))  # [B, T]
            # [B, 1] a constrained plan that hardly moves stops exactly where it is
            standstill = (new_s[:, -1:] < self.cfg.standstill_m) & conflict.any(-1, keepdim=True)
            new_s = torch.where(standstill, torch.zeros_like(new_s), new_s)
            total = total + (arc[:, 1:] - new_s)
            plan = place_on_path(plan, new_s)
        if self.cfg.max_accel_mps2 is not None:  # acceleration envelope from the current speed
            arc, _ = path_arclength(plan[..., 0:2])
            cap = speed[:, None] * times + 0.5 * self.cfg.max_accel_mps2 * times * times  # [B, T]
            if bool((arc[:, 1:] > cap).any()):
                new_s = retime(arc[:, 1:], (arc[:, 1:] - cap).clamp_min(0.0))
                total = total + (arc[:, 1:] - new_s)
                plan = place_on_path(plan, new_s)
        return plan, total


def _extent(circles: Tensor, radius: Tensor) -> Tuple[Tensor, Tensor]:
    """Bounding circles of boxes' circle rows: (centres [..., 2], radii [...]).

    :func:`box_circles` puts a box's circles on a segment, symmetric about its centre: every circle centre is
    within half the end circles' distance of their midpoint. :param circles: [..., C, 2]. :param radius: [...]
    (broadcast).
    """
    mid = 0.5 * (circles[..., 0, :] + circles[..., -1, :])
    return mid, 0.5 * (circles[..., -1, :] - circles[..., 0, :]).norm(dim=-1) + radius


def _near_path(ego_c: Tensor, ego_r: Tensor, obs_c: Tensor, obs_r: Tensor, obs_valid: Tensor, margin_m: float,
               slack_m: float = 1e-3, obs_extent: Optional[Tuple[Tensor, Tensor]] = None) -> Tensor:
    """[J] True for obstacles that may come within reach of the ego at the same checked time: a cheap,
    conservative pre-filter of :func:`path_bounds`' conflict (an obstacle it drops is run into at no time, so it
    bounds nothing).

    The plan runs into obstacle j only if at some time k an ego circle of frame k is within
    ``r_ego + r_obstacle + margin`` of one of j's circles at time k; the bounding circles of the two boxes
    (:func:`_extent`) are compared at the same time (plus ``slack_m`` against rounding). Cost: B K J distances,
    against path_bounds' B K F Ce J Co pairs.

    :param ego_c: [B, F, Ce, 2] (frame f = time f). :param obs_c: [B, K, J, Co, 2] at times 1..K.
    :param obs_valid: [B, K, J]. :param obs_extent: ``_extent(obs_c, obs_r[:, None])`` when already computed.
    """
    k = obs_c.shape[1]
    ego_mid, ego_span = _extent(ego_c[:, 1:k + 1], ego_r[:, None])  # [B, K, 2], [B, K]
    obs_mid, obs_span = obs_extent if obs_extent is not None else _extent(obs_c, obs_r[:, None])  # [B, K, J(, 2)]
    d = (ego_mid[:, :, None] - obs_mid).norm(dim=-1)  # [B, K, J]
    reach = ego_span[:, :, None] + obs_span + (margin_m + slack_m)
    return ((d < reach) & obs_valid).any(1).any(0)


def _runs_into(ego_c: Tensor, ego_r: Tensor, ego_h: Tensor, arc_s: Tensor, obs_c: Tensor, obs_r: Tensor,
               obs_valid: Tensor, margin_m: Tensor) -> Tensor:
    """[B, J] :func:`path_bounds`' ``conflict`` alone, on the same-time pairs only (frame k against the obstacle at
    time k), K pairs per obstacle instead of K x F: the same test, its projections per element instead of
    path_bounds' batched products, so equal to float rounding. Arguments as :func:`path_bounds`."""
    k = obs_c.shape[1]
    h = ego_h[:, 1:k + 1]  # [B, K, 2]
    mid, offs = _ego_axis(ego_c[:, 1:k + 1], h)  # [B, K, 2], [B, K, Ce]
    mh, mc = _axis_terms(mid, h)  # [B, K]
    s = arc_s[:, 1:k + 1]  # [B, K]
    touch = ego_r[:, None, None, None] + obs_r[:, None, :, None]  # [B, 1, J, 1]
    hx, hy = h[:, :, None, None, 0], h[:, :, None, None, 1]  # [B, K, 1, 1]
    nx, ny = obs_c[..., 0], obs_c[..., 1]  # [B, K, J, Co]
    own = _allowed_arc(mh[:, :, None, None] - (nx * hx + ny * hy), mc[:, :, None, None] - (nx * hy - ny * hx),
                       offs[:, :, None, None, :], s[:, :, None, None], touch, touch + margin_m[:, None, None, None],
                       obs_valid[..., None])
    return (own.amin(dim=-1) < s[:, :, None]).any(dim=1)  # [B, K, J] -> [B, J]


def _sized(width: Tensor, length: Tensor) -> Tensor:
    """True for a real box (both sides > 0)."""
    return (width > 0) & (length > 0)


def _overlaps_now(ego_c: Tensor, ego_r: Tensor, obs_c: Tensor, obs_r: Tensor) -> Tensor:
    """[B, J] True where an obstacle's circles overlap the ego's at the current frame (no margin).

    :param ego_c: [B, C, 2]. :param ego_r: [B]. :param obs_c: [B, J, C, 2]. :param obs_r: [B, J].
    """
    d = (ego_c[:, None, :, None, :] - obs_c[:, :, None, :, :]).norm(dim=-1)  # [B, J, Ce, Co]
    reach = ego_r[:, None, None, None] + obs_r[:, :, None, None]
    return (d < reach).flatten(2).any(-1)


__all__ = ["CollisionGuidance", "box_circles", "path_bounds", "delay_profile", "retime"]
