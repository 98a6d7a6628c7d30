"""Jerk-penalised re-timing of the ego plan from the ego's current speed and acceleration.

A plan's future frames imply a speed profile along the plan's own path: arc length ``r_k`` at ``t_k = k dt``. The
network's profile need not start at the ego's current acceleration, and successive plans need not agree on
when braking starts; the devkit's LQR tracker turns such a step in the planned speed one second ahead into a
step in the commanded acceleration, i.e. a jerk spike (nuPlan's comfort bound is 4.13 m/s^3). This module
replaces the profile by the closest one that

* starts at the current speed ``v0`` and acceleration ``a0`` (``ego_current`` VX, AX),
* has piecewise-constant jerk ``u_i`` on ``[t_i, t_{i+1})``, penalised by ``lambda_i u_i^2`` with ``lambda_i``
  = ``onset_jerk_weight`` for ``t_i < onset_s`` and ``jerk_weight`` after, and
* stays between bounds on the arc length: at most the end of the plan's own path (a stop stays a stop) and, with
  ``never_slower``, at least the plan's own arc length (braking onsets are eased by braking later, starts are
  never slowed: traced on a val scenario, an eased start from standstill kept the plan at 0.0 m for 2 s, under
  the devkit LQR tracker's 0.2 m/s stopping threshold, and the ego never started). Frames outside a bound are
  pinned to it with a large weight, for ``bound_iterations`` active-set passes, and a final clamp enforces the
  bounds exactly. With
  ``onset_max_jerk_mps3`` the onset jerks are also bounded the same way (a jerk beyond it is pinned to it).

The smoother knows nothing about obstacles: braking later is only safe where nothing is in the way, so the
post-processing (:mod:`nuplan_pidimt.postprocess.pipeline`, stage 3) keeps the eased plan only where the collision
constraint, with ``accept_headway_s`` more headway, finds it clear, and uses the un-eased plan's constrained version
otherwise.

With exact integration of constant jerk, ``s = s_free + M u`` where ``s_free_k = v0 t_k + a0 t_k^2 / 2`` and
``M[k, i] = (tau^3 - max(tau - dt, 0)^3) / 6``, ``tau = t_k - t_i`` (> 0). Minimising
``sum_k w_k (s_k - r_k)^2 + sum_i lambda_i u_i^2`` is the linear solve
``(M^T W M + diag(lambda)) u = M^T W (r - s_free)``: one batched [T, T] solve per pass (float64).
The result is made monotone (never backwards) and non-negative; the pose of each frame is read off the plan's
own path at its new arc length, so the path is unchanged. Plans moving less than ``standstill_m`` in total are
left alone (exact stops stay exact). Everything is in the current ego frame, physical units; no devkit types.
"""
from __future__ import annotations

from typing import Mapping, Optional

import torch
from torch import Tensor

from nuplan_pidimt.config import FeatureConfig, SpeedSmoothingConfig
from nuplan_pidimt.geometry.path import path_arclength, place_on_path
from nuplan_pidimt.postprocess.collision import retime
from nuplan_pidimt.schema import EgoChannel

_PIN_WEIGHT = 1.0e4  # weight of a frame pinned to a bound on its arc length (tracking weight of the others: 1)
_PIN_JERK_WEIGHT = 1.0e6  # weight pulling a pinned jerk interval to its bound


def jerk_response(num_frames: int, dt_s: float, dtype: torch.dtype = torch.float64,
                  device: Optional[torch.device] = None) -> Tensor:
    """[T, T] ``M[k, i]``: arc length at ``t_{k+1}`` from a unit jerk on ``[t_i, t_{i+1})`` (module docstring)."""
    t_k = torch.arange(1, num_frames + 1, dtype=dtype, device=device) * dt_s
    t_i = torch.arange(0, num_frames, dtype=dtype, device=device) * dt_s
    tau = t_k[:, None] - t_i[None, :]
    return (tau.clamp_min(0.0) ** 3 - (tau - dt_s).clamp_min(0.0) ** 3) / 6.0


def smooth_arclength(ref_s: Tensor, v0: Tensor, a0: Tensor, jerk_weight: Tensor, dt_s: float,
                     upper_s: Optional[Tensor] = None, iterations: int = 4,
                     lower_s: Optional[Tensor] = None, max_jerk: Optional[Tensor] = None) -> Tensor:
    """The jerk-penalised arc-length profile closest to ``ref_s`` (module docstring).

    :param ref_s: [B, T] reference arc length [m] at t = dt .. T dt. :param v0: [B] current speed [m/s].
    :param a0: [B] current acceleration [m/s^2]. :param jerk_weight: [T] ``lambda_i`` [s^6].
    :param upper_s: [B, T] largest allowed arc length (+inf: none) or None.
    :param lower_s: [B, T] smallest allowed arc length, non-decreasing and <= ``upper_s``, or None.
    :param max_jerk: [T] bound on ``|u_i|`` [m/s^3] (+inf: none) or None; a violated bound pins ``u_i`` to it.
    :returns: [B, T] arc length, non-decreasing, >= 0, within the bounds.
    """
    b, t = ref_s.shape
    dtype = torch.float64  # the normal equations of a [80, 80] cubic response are ill-conditioned in float32
    m = jerk_response(t, dt_s, dtype=dtype, device=ref_s.device)  # [T, T]
    times = torch.arange(1, t + 1, dtype=dtype, device=ref_s.device) * dt_s
    free = v0.to(dtype)[:, None] * times + 0.5 * a0.to(dtype)[:, None] * times * times  # [B, T]
    target = ref_s.to(dtype)
    upper = None if upper_s is None else upper_s.to(dtype)
    lower = None if lower_s is None else lower_s.to(dtype)
    weight = torch.ones((b, t), dtype=dtype, device=ref_s.device)
    lam = jerk_weight.to(dtype).expand(b, t)  # [B, T]
    jerk_bound = None if max_jerk is None else max_jerk.to(dtype).expand(b, t)  # [B, T]
    jerk_pin = torch.zeros_like(weight)  # weight pulling u_i to jerk_at (pinned jerks)
    jerk_at = torch.zeros_like(weight)
    s = ref_s.to(dtype)
    for _ in range(iterations):
        lhs = m.T @ (weight[:, :, None] * m) + torch.diag_embed(lam + jerk_pin)  # [B, T, T]
        rhs = (m.T @ (weight * (target - free))[:, :, None]) + (jerk_pin * jerk_at)[:, :, None]  # [B, T, 1]
        u = torch.linalg.solve(lhs, rhs)[..., 0]
        s = free + u @ m.T
        steep = torch.zeros_like(s, dtype=torch.bool)  # newly pinned jerks
        if jerk_bound is not None:
            steep = (u.abs() > jerk_bound + 1e-6) & (jerk_pin == 0)
            jerk_at = torch.where(steep, torch.sign(u) * jerk_bound, jerk_at)
            jerk_pin = torch.where(steep, torch.full_like(jerk_pin, _PIN_JERK_WEIGHT), jerk_pin)
        pin = torch.zeros_like(steep)  # frames outside an arc-length bound
        if upper is not None:
            pin = s > upper + 1e-6
            target = torch.where(pin, upper, target)
        if lower is not None:
            below = s < lower - 1e-6
            target = torch.where(below, lower, target)
            pin = pin | below
        if not bool((steep | pin).any()):
            break
        weight = torch.where(pin, torch.full_like(weight, _PIN_WEIGHT), weight)  # pinned frames stay pinned
    s = torch.cummax(s.clamp_min(0.0), dim=1).values  # never backwards
    if lower is not None:
        s = torch.maximum(s, lower)
    if upper is not None:  # exactly behind the bound: s'_k = max(0, min_{j >= k} min(s_j, upper_j))
        s = retime(s, (s - upper).clamp_min(0.0))
    return s.to(ref_s.dtype)


class SpeedSmoother:
    """Applies :class:`~nuplan_pidimt.config.SpeedSmoothingConfig` to ego plans (see the module docstring).

    :param cfg: the smoother's settings. :param features: the feature config (future time step).
    """

    def __init__(self, cfg: SpeedSmoothingConfig, features: FeatureConfig) -> None:
        if not isinstance(cfg, SpeedSmoothingConfig):
            raise ValueError(f"SpeedSmoother needs a SpeedSmoothingConfig, got {type(cfg).__name__}")
        self.cfg = cfg
        self.dt_s = features.future_dt_s

    def _per_interval(self, num_frames: int, onset_value: float, later_value: float, dtype: torch.dtype,
                      device: torch.device) -> Tensor:
        """[T] ``onset_value`` for the jerk intervals starting before ``onset_s`` (``t_i = i dt``), else
        ``later_value``."""
        t_i = torch.arange(0, num_frames, dtype=dtype, device=device) * self.dt_s
        return torch.where(t_i < self.cfg.onset_s - 1e-9, torch.full_like(t_i, onset_value),
                           torch.full_like(t_i, later_value))

    def jerk_weights(self, num_frames: int, dtype: torch.dtype, device: torch.device) -> Tensor:
        """[T] ``lambda_i`` of the jerk intervals starting at ``t_i = i dt``."""
        return self._per_interval(num_frames, self.cfg.onset_jerk_weight, self.cfg.jerk_weight, dtype, device)

    def max_jerk(self, num_frames: int, dtype: torch.dtype, device: torch.device) -> Optional[Tensor]:
        """[T] bound on ``|u_i|``: ``onset_max_jerk_mps3`` for ``t_i < onset_s``, +inf after (None: no bound)."""
        if self.cfg.onset_max_jerk_mps3 is None:
            return None
        return self._per_interval(num_frames, self.cfg.onset_max_jerk_mps3, float("inf"), dtype, device)

    def apply(self, ego_plan: Tensor, batch: Mapping[str, Tensor]) -> Tensor:
        """Re-time the ego plan along its own path.

        :param ego_plan: [B, 1 + T, 4] physical ego plan (x, y, cos, sin; rear axle), frame 0 = current.
        :param batch: the physical scene batch (``ego_current`` gives v0 and a0).
        :returns: [B, 1 + T, 4] re-timed plan (frame 0 unchanged).
        """
        ego = batch["ego_current"]
        v0 = torch.nan_to_num(ego[:, EgoChannel.VX], nan=0.0).clamp_min(0.0)
        a0 = torch.nan_to_num(ego[:, EgoChannel.AX], nan=0.0)
        arc, _ = path_arclength(ego_plan[..., 0:2])  # [B, 1 + T]
        ref = arc[:, 1:]
        t = ref.shape[1]
        end = ref[:, -1:].expand(-1, t)  # never beyond the end of the plan's own path (a stop stays a stop)
        new_s = smooth_arclength(ref, v0, a0, self.jerk_weights(t, ref.dtype, ref.device), self.dt_s, end,
                                 self.cfg.bound_iterations, lower_s=ref if self.cfg.never_slower else None,
                                 max_jerk=self.max_jerk(t, ref.dtype, ref.device))
        out = place_on_path(ego_plan, new_s)
        moving = ref[:, -1] >= self.cfg.standstill_m  # [B]
        return torch.where(moving[:, None, None], out, ego_plan)


__all__ = ["SpeedSmoother", "jerk_response", "smooth_arclength"]
