"""Ego-state perturbation augmentation (as Diffusion Planner's), on batch tensors.

For each sample, with probability ``p`` and when the ego moves (``|vx| >= min_speed_mps``):

1. draw a perturbation of the current ego state, uniform in ``[-range, +range]`` per component:
   position x, y [m], yaw [rad], body velocity vx, vy [m/s], body acceleration ax, ay [m/s^2];
2. refit the first ``refit_horizon_s`` of the ego future with a quintic per axis that starts at the perturbed
   pose / velocity / acceleration and meets the logged future's position, velocity and acceleration at the
   horizon (C2-smooth join); headings follow the quintic's tangent;
3. re-centre the whole scene into the perturbed ego frame (every position, heading and vector of agents,
   static objects, lanes, route lanes and futures), set the ego's current frame and ``ego_current`` to the
   perturbed state, and re-zero padded rows. In the route frame (``AugmentConfig.frame = "route"``) the
   perturbation is drawn in the ego's own frame at its current route-frame pose, and the scene is not moved: only
   the ego's current frame, ``ego_current`` and the refitted future change.

**Approach perturbation** (``approach_probability > 0``; off by default): a slow or stopped ego
(``|vx| < min_speed_mps``), which step 1 never perturbs, is with that probability placed
``d = v_add * refit_horizon_s / 2`` behind its logged pose along its heading and given ``v_add`` more forward speed
(``v_add`` uniform in ``[approach_speed_min_mps, approach_speed_max_mps]``); steps 2-3 then refit the first
``refit_horizon_s`` from that state to the logged future, so the target brakes (about ``v_add / refit_horizon_s``)
into the logged stop or crawl. These are the states a closed-loop rollout reaches when it comes to a queue or a
stop line a little too fast: without them the network only ever sees a stopped ego already where the expert
stopped, and in closed loop creeps through the last metres.

**Stopped obstacle** (``obstacle_probability > 0``; off by default): an ego at ``obstacle_min_speed_mps`` or more
that step 1 did not perturb meets, with that probability, a car standing on its logged path, and its future is
re-timed to stop behind it, the braking ramped up over ``obstacle_brake_ramp_s``; with ``obstacle_logged_lead`` a
standing logged lead is the obstacle where there is one (:mod:`nuplan_pidimt.training.obstacle`).

Samples that are not augmented are returned bit-identical. All random draws come from ``generator`` and their
number does not depend on the data, so a run is reproducible and resumable.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, Optional, Tuple

import torch
from torch import Tensor

from nuplan_pidimt.config import check_number
from nuplan_pidimt.training.obstacle import insert_stopped_obstacle
from nuplan_pidimt.schema import (
    AgentChannel,
    Batch,
    EgoChannel,
    FutureChannel,
    LaneChannel,
    StaticChannel,
    zero_invalid,
)


@dataclass(frozen=True)
class AugmentConfig:
    """Perturbation ranges (half-widths of uniform draws) and switches."""

    enabled: bool = True
    probability: float = 0.5
    min_speed_mps: float = 2.0  # [m/s] only samples with |ego vx| >= this are perturbed
    x_range_m: float = 0.0
    y_range_m: float = 0.75
    yaw_range_rad: float = 0.35
    vx_range_mps: float = 1.0
    vy_range_mps: float = 0.5
    ax_range_mps2: float = 0.2
    ay_range_mps2: float = 0.1
    refit_horizon_s: float = 2.0  # [s] part of the ego future replaced by the quintic
    future_dt_s: float = 0.1  # [s] spacing of agents_future frames (FeatureConfig.future_dt_s)
    # FeatureConfig.frame of the batches: "ego" re-centres the scene into the perturbed ego frame (step 3);
    # "route" keeps the route frame and moves only the ego's current state (perturbation in its own frame).
    frame: str = "ego"
    # approach perturbation of slow / stopped egos (module docstring); 0 = off (and no extra random draws)
    approach_probability: float = 0.0
    approach_speed_min_mps: float = 0.5  # [m/s] extra forward speed, uniform in [min, max]
    approach_speed_max_mps: float = 2.5  # [m/s]
    # counterfactual stopped obstacle (nuplan_pidimt.training.obstacle) for moving egos not perturbed; 0 = off
    obstacle_probability: float = 0.0
    obstacle_decel_min_mps2: float = 1.0  # [m/s^2] the re-timed future's braking, uniform in [min, max]
    obstacle_decel_max_mps2: float = 3.5  # [m/s^2]
    obstacle_gap_min_m: float = 1.5  # [m] ego front to the car's rear at standstill, uniform in [min, max]
    obstacle_gap_max_m: float = 3.0  # [m]
    obstacle_length_m: float = 4.8  # [m]
    obstacle_width_m: float = 2.0  # [m]
    obstacle_brake_ramp_s: float = 0.0  # [s] the braking ramps up over this time (jerk = decel / ramp); 0 = a step
    obstacle_min_speed_mps: float = 2.0  # [m/s] egos from this speed meet the car (0: stopped egos too, which hold)
    obstacle_min_stop_m: float = 1.0  # [m] samples whose stop distance is shorter are left alone
    obstacle_logged_lead: bool = False  # a standing logged lead in the corridor is the obstacle (obstacle.py step 4)

    def __post_init__(self) -> None:
        check_number("AugmentConfig", "probability", self.probability, 0, 1)
        check_number("AugmentConfig", "approach_probability", self.approach_probability, 0, 1)
        for name in ("min_speed_mps", "x_range_m", "y_range_m", "yaw_range_rad", "vx_range_mps", "vy_range_mps",
                     "ax_range_mps2", "ay_range_mps2", "approach_speed_min_mps"):
            check_number("AugmentConfig", name, getattr(self, name), 0)
        check_number("AugmentConfig", "approach_speed_max_mps", self.approach_speed_max_mps,
                     self.approach_speed_min_mps)
        check_number("AugmentConfig", "refit_horizon_s", self.refit_horizon_s, 0, low_open=True)
        check_number("AugmentConfig", "obstacle_probability", self.obstacle_probability, 0, 1)
        check_number("AugmentConfig", "obstacle_decel_min_mps2", self.obstacle_decel_min_mps2, 0, low_open=True)
        check_number("AugmentConfig", "obstacle_decel_max_mps2", self.obstacle_decel_max_mps2,
                     self.obstacle_decel_min_mps2)
        check_number("AugmentConfig", "obstacle_gap_min_m", self.obstacle_gap_min_m, 0)
        check_number("AugmentConfig", "obstacle_gap_max_m", self.obstacle_gap_max_m, self.obstacle_gap_min_m)
        check_number("AugmentConfig", "obstacle_brake_ramp_s", self.obstacle_brake_ramp_s, 0)
        check_number("AugmentConfig", "obstacle_min_speed_mps", self.obstacle_min_speed_mps, 0)
        check_number("AugmentConfig", "obstacle_min_stop_m", self.obstacle_min_stop_m, 0)
        for name in ("obstacle_length_m", "obstacle_width_m"):
            check_number("AugmentConfig", name, getattr(self, name), 0, low_open=True)
        check_number("AugmentConfig", "future_dt_s", self.future_dt_s, 0, low_open=True)
        if self.frame not in ("ego", "route"):
            raise ValueError(f"AugmentConfig.frame must be 'ego' or 'route', got {self.frame!r}")
        if self.refit_horizon_s < 2 * self.future_dt_s:  # both > 0: checked above
            raise ValueError(f"AugmentConfig needs refit_horizon_s >= 2 * future_dt_s > 0, got "
                             f"{self.refit_horizon_s}, {self.future_dt_s}")

    @property
    def refit_steps(self) -> int:
        return int(round(self.refit_horizon_s / self.future_dt_s))


def _rotate(v: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
    """Rotate 2-vectors ``v`` [S, ..., 2] by the angle (cos, sin) [S] (broadcast over the middle dims)."""
    shape = (-1,) + (1,) * (v.dim() - 2)
    c, s = cos.view(shape), sin.view(shape)
    x, y = v[..., 0], v[..., 1]
    return torch.stack([c * x - s * y, s * x + c * y], dim=-1)


def _to_frame(xy: Tensor, origin: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
    """Points [S, ..., 2] of the old frame -> the frame at ``origin`` [S, 2] with heading (cos, sin): R^T (p - o)."""
    shape = (-1,) + (1,) * (xy.dim() - 2) + (2,)
    return _rotate(xy - origin.view(shape), cos, -sin)


def _heading_to_frame(cs: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
    """(cos h, sin h) [S, ..., 2] -> (cos(h - yaw), sin(h - yaw))."""
    return _rotate(cs, cos, -sin)


def quintic_coefficients(p0: Tensor, v0: Tensor, a0: Tensor, p1: Tensor, v1: Tensor, a1: Tensor,
                         horizon_s: float) -> Tensor:
    """Coefficients c0..c5 [..., 6] of p(t) = sum c_k t^k with p, p', p'' given at t = 0 and t = horizon_s."""
    t = float(horizon_s)
    d0 = p1 - (p0 + v0 * t + 0.5 * a0 * t * t)
    d1 = v1 - (v0 + a0 * t)
    d2 = a1 - a0
    m = torch.tensor([[t ** 3, t ** 4, t ** 5],  # p(T), p'(T), p''(T) rows of the c3..c5 terms
                      [3 * t ** 2, 4 * t ** 3, 5 * t ** 4],
                      [6 * t, 12 * t ** 2, 20 * t ** 3]], dtype=torch.float64)
    rhs = torch.stack([d0, d1, d2], dim=-1).to(torch.float64)  # [..., 3]
    high = torch.linalg.solve(m, rhs.unsqueeze(-1)).squeeze(-1)  # [..., 3] c3, c4, c5
    low = torch.stack([p0, v0, 0.5 * a0], dim=-1).to(torch.float64)
    return torch.cat([low, high], dim=-1)


def eval_quintic(coef: Tensor, t: Tensor) -> Tuple[Tensor, Tensor]:
    """Value and first derivative of quintics ``coef`` [..., 6] at times ``t`` [n] -> ([..., n], [..., n])."""
    powers = torch.stack([t ** k for k in range(6)], dim=-1).to(coef.dtype)  # [n, 6]
    dpowers = torch.stack([k * t ** (k - 1) if k > 0 else torch.zeros_like(t) for k in range(6)],
                          dim=-1).to(coef.dtype)
    return coef @ powers.T, coef @ dpowers.T


class EgoPerturbation:
    """Callable augmentation ``batch -> batch`` (see the module docstring). The input batch is not modified."""

    def __init__(self, cfg: AugmentConfig) -> None:
        self.cfg = cfg
        c = cfg
        self._half = torch.tensor([c.x_range_m, c.y_range_m, c.yaw_range_rad, c.vx_range_mps, c.vy_range_mps,
                                   c.ax_range_mps2, c.ay_range_mps2], dtype=torch.float32)

    def draw(self, batch_size: int, generator: Optional[torch.Generator]) -> Tuple[Tensor, Tensor]:
        """(uniform [B] for the coin flip, perturbation [B, 7]) — always the same number of draws."""
        u = torch.rand(batch_size, generator=generator)
        noise = (torch.rand(batch_size, 7, generator=generator) * 2.0 - 1.0) * self._half
        return u, noise

    def draw_approach(self, batch_size: int, generator: Optional[torch.Generator]) -> Tuple[Tensor, Tensor]:
        """(uniform [B] coin flip, perturbation [B, 7] of the approach: x = -d, vx = +v_add, the rest 0); two
        draws per sample whatever the data."""
        c = self.cfg
        u = torch.rand(batch_size, generator=generator)
        v_add = c.approach_speed_min_mps + torch.rand(batch_size, generator=generator) * (
            c.approach_speed_max_mps - c.approach_speed_min_mps)
        noise = torch.zeros(batch_size, 7)
        noise[:, 0] = -0.5 * v_add * c.refit_steps * c.future_dt_s
        noise[:, 3] = v_add
        return u, noise

    def __call__(self, batch: Batch, generator: Optional[torch.Generator] = None) -> Batch:
        if not self.cfg.enabled:
            return batch
        ego = batch["ego_current"]
        b = ego.shape[0]
        u, noise = self.draw(b, generator)
        n = self.cfg.refit_steps
        fut_mask = batch["agents_future_mask"][:, 0]  # [B, T]
        t_len = fut_mask.shape[-1]
        if n > t_len:  # the future is shorter than the refit horizon: nothing to refit
            return batch
        need = min(n + 1, t_len)
        moving = ego[:, EgoChannel.VX].abs() >= self.cfg.min_speed_mps
        known = fut_mask[:, :need].all(dim=-1)
        eligible = (u.to(ego.device) < self.cfg.probability) & moving & known
        noise = noise.to(ego.device)
        if self.cfg.approach_probability > 0:
            ua, approach_noise = self.draw_approach(b, generator)
            approach = (ua.to(ego.device) < self.cfg.approach_probability) & ~moving & known
            noise = torch.where(approach[:, None], approach_noise.to(ego.device), noise)
            eligible = eligible | approach
        obstacle = None
        if self.cfg.obstacle_probability > 0:
            uo, decel, gap = self.draw_obstacle(b, generator)
            fast_enough = ego[:, EgoChannel.VX].abs() >= self.cfg.obstacle_min_speed_mps
            obstacle = ((uo.to(ego.device) < self.cfg.obstacle_probability) & fast_enough & ~eligible
                        & fut_mask.all(dim=-1))
        idx = torch.nonzero(eligible, as_tuple=False).flatten()
        out = batch
        if idx.numel() > 0:
            sub = {k: v[idx] for k, v in batch.items()}
            sub = self._perturb(sub, noise[idx])
            out = {k: v.clone() for k, v in batch.items()}
            for k, v in sub.items():
                out[k][idx] = v
        if obstacle is not None and bool(obstacle.any()):
            oidx = torch.nonzero(obstacle, as_tuple=False).flatten()
            sub = {k: v[oidx] for k, v in out.items()}  # indexing copies
            insert_stopped_obstacle(sub, decel[oidx.cpu()], gap[oidx.cpu()], self.cfg.future_dt_s,
                                    self.cfg.obstacle_length_m, self.cfg.obstacle_width_m,
                                    self.cfg.obstacle_brake_ramp_s, self.cfg.obstacle_min_stop_m,
                                    self.cfg.obstacle_logged_lead, self.cfg.obstacle_decel_max_mps2)
            sub = zero_invalid(sub)
            out = {k: v.clone() for k, v in out.items()} if out is batch else out
            for k, v in sub.items():
                out[k][oidx] = v
        return out

    def draw_obstacle(self, batch_size: int, generator: Optional[torch.Generator]) -> Tuple[Tensor, Tensor, Tensor]:
        """(uniform [B] coin flip, deceleration [B], standstill gap [B]) of the stopped obstacle; three draws per
        sample whatever the data."""
        c = self.cfg
        u = torch.rand(batch_size, generator=generator)
        decel = c.obstacle_decel_min_mps2 + torch.rand(batch_size, generator=generator) * (
            c.obstacle_decel_max_mps2 - c.obstacle_decel_min_mps2)
        gap = c.obstacle_gap_min_m + torch.rand(batch_size, generator=generator) * (
            c.obstacle_gap_max_m - c.obstacle_gap_min_m)
        return u, decel, gap

    # -------------------------------------------------------------------------------------------------------------
    def _perturb(self, s: Dict[str, Tensor], noise: Tensor) -> Dict[str, Tensor]:
        cfg = self.cfg
        dt = cfg.future_dt_s
        n = cfg.refit_steps
        s = {k: v.clone() for k, v in s.items()}
        ego = s["ego_current"]
        dtype = ego.dtype
        origin = noise[:, 0:2].to(dtype)  # [S, 2] perturbed position in the old frame
        yaw = noise[:, 2].to(dtype)  # [S]
        if cfg.frame == "route":  # the ego's current pose is not the origin: perturb it in its own frame
            now = s["agents_past"][:, 0, -1]
            yaw0 = torch.atan2(now[:, AgentChannel.SIN], now[:, AgentChannel.COS])
            origin = now[:, AgentChannel.X:AgentChannel.Y + 1] + _rotate(origin, torch.cos(yaw0), torch.sin(yaw0))
            yaw = yaw0 + yaw
        cos, sin = torch.cos(yaw), torch.sin(yaw)
        vel_body = ego[:, EgoChannel.VX:EgoChannel.VY + 1] + noise[:, 3:5].to(dtype)  # [S, 2]
        acc_body = ego[:, EgoChannel.AX:EgoChannel.AY + 1] + noise[:, 5:7].to(dtype)

        # --- 2. quintic refit of the first n future frames (old frame) ---------------------------------------------
        fut = s["agents_future"]  # [S, N, T, 3]
        ego_xy = fut[:, 0, :, 0:2].to(torch.float64)  # [S, T, 2]
        t_len = ego_xy.shape[1]
        p1 = ego_xy[:, n - 1]
        if n < t_len:
            v1 = (ego_xy[:, n] - ego_xy[:, n - 2]) / (2 * dt)
            a1 = (ego_xy[:, n] - 2 * ego_xy[:, n - 1] + ego_xy[:, n - 2]) / (dt * dt)
        else:
            v1 = (ego_xy[:, n - 1] - ego_xy[:, n - 2]) / dt
            a1 = torch.zeros_like(v1)
        p0 = origin.to(torch.float64)
        v0 = _rotate(vel_body.to(torch.float64), cos.double(), sin.double())
        a0 = _rotate(acc_body.to(torch.float64), cos.double(), sin.double())
        coef = quintic_coefficients(p0, v0, a0, p1, v1, a1, n * dt)  # [S, 2, 6]
        times = torch.arange(1, n + 1, dtype=torch.float64) * dt  # [n]
        pos, der = eval_quintic(coef, times)  # [S, 2, n]
        heading_fit = torch.atan2(der[:, 1], der[:, 0])  # [S, n]
        # where the tangent is ill-defined (near standstill) interpolate the heading linearly instead
        h_end = fut[:, 0, n - 1, FutureChannel.HEADING].to(torch.float64)
        frac = times / (n * dt)
        delta = torch.atan2(torch.sin(h_end - yaw.double()), torch.cos(h_end - yaw.double()))
        heading_lin = yaw.double().unsqueeze(-1) + frac * delta.unsqueeze(-1)
        slow = der.norm(dim=1) < 0.2
        heading = torch.where(slow, heading_lin, heading_fit)
        fut[:, 0, :n, 0] = pos[:, 0].to(fut.dtype)
        fut[:, 0, :n, 1] = pos[:, 1].to(fut.dtype)
        fut[:, 0, :n, FutureChannel.HEADING] = heading.to(fut.dtype)

        if cfg.frame == "route":  # 3'. the scene stays in the route frame; the ego's current frame moves
            ap = s["agents_past"]
            ap[:, 0, -1, AgentChannel.X:AgentChannel.Y + 1] = origin
            ap[:, 0, -1, AgentChannel.COS] = cos
            ap[:, 0, -1, AgentChannel.SIN] = sin
            ap[:, 0, -1, AgentChannel.VX:AgentChannel.VY + 1] = _rotate(vel_body, cos, sin)
            ego[:, EgoChannel.VX:EgoChannel.VY + 1] = vel_body
            ego[:, EgoChannel.AX:EgoChannel.AY + 1] = acc_body
            return zero_invalid(s)

        # --- 3. re-centre everything into the perturbed ego frame -------------------------------------------------
        fut[..., 0:2] = _to_frame(fut[..., 0:2], origin, cos, sin)
        h = fut[..., FutureChannel.HEADING] - yaw.view(-1, 1, 1)
        fut[..., FutureChannel.HEADING] = torch.atan2(torch.sin(h), torch.cos(h))

        ap = s["agents_past"]  # [S, A, V, 11]
        ap[..., AgentChannel.X:AgentChannel.Y + 1] = _to_frame(ap[..., AgentChannel.X:AgentChannel.Y + 1], origin,
                                                               cos, sin)
        ap[..., AgentChannel.COS:AgentChannel.SIN + 1] = _heading_to_frame(
            ap[..., AgentChannel.COS:AgentChannel.SIN + 1], cos, sin)
        ap[..., AgentChannel.VX:AgentChannel.VY + 1] = _rotate(ap[..., AgentChannel.VX:AgentChannel.VY + 1], cos, -sin)
        # the ego's current frame is the perturbed state itself (origin of the new frame, body velocity)
        ap[:, 0, -1, AgentChannel.X:AgentChannel.SIN + 1] = torch.tensor([0.0, 0.0, 1.0, 0.0], dtype=ap.dtype,
                                                                         device=ap.device)
        ap[:, 0, -1, AgentChannel.VX:AgentChannel.VY + 1] = vel_body

        so = s["static_objects"]  # [S, O, 10]
        so[..., StaticChannel.X:StaticChannel.Y + 1] = _to_frame(so[..., StaticChannel.X:StaticChannel.Y + 1], origin,
                                                                 cos, sin)
        so[..., StaticChannel.COS:StaticChannel.SIN + 1] = _heading_to_frame(
            so[..., StaticChannel.COS:StaticChannel.SIN + 1], cos, sin)

        for key in ("lanes", "route_lanes"):
            ln = s[key]  # [S, L, P, 12]
            ln[..., LaneChannel.X:LaneChannel.Y + 1] = _to_frame(ln[..., LaneChannel.X:LaneChannel.Y + 1], origin,
                                                                 cos, sin)
            for a in (LaneChannel.DX, LaneChannel.LEFT_DX, LaneChannel.RIGHT_DX):
                ln[..., a:a + 2] = _rotate(ln[..., a:a + 2], cos, -sin)

        ego[:, EgoChannel.X:EgoChannel.SIN + 1] = torch.tensor([0.0, 0.0, 1.0, 0.0], dtype=dtype, device=ego.device)
        ego[:, EgoChannel.VX:EgoChannel.VY + 1] = vel_body
        ego[:, EgoChannel.AX:EgoChannel.AY + 1] = acc_body
        return zero_invalid(s)


def angle_diff(a: Tensor, b: Tensor) -> Tensor:
    """Wrapped a - b in (-pi, pi]."""
    d = a - b
    return torch.atan2(torch.sin(d), torch.cos(d))


