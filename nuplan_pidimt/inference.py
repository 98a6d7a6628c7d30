"""Planning call of Pi-DiMT: encode once, DPM-Solver++ with the current-state clamp, PHNN guidance.

:func:`sample_plans` runs, as numbered steps (paper Sec. IV-B/IV-C):

1. encode the scene ONCE (``model.encode``); every solver step reuses the :class:`SceneContext`;
2. initial latent ``x_T`` [B, N, 1 + T, 4]: frame 0 = the exact normalised current state, future frames =
   ``temperature * N(0, I)`` (default ``SamplerConfig.temperature`` = 0.5);
3. DPM-Solver++ (``SamplerConfig.order``, ``steps`` per call, log-SNR spacing) with a correction hook that
   writes the current state back into frame 0 after every step;
4. denormalise to physical units;
5. PHNN guidance of the ego plan (when the model has one and ``use_phnn`` is not False);
   with a ``collision`` constraint (:class:`~nuplan_pidimt.physics.collision.CollisionGuidance`), the ego row of
   every data prediction in step 3 (``in_solver``) and the final plan after step 5 (``after_phnn``) are delayed
   along their own path until they clear the predicted neighbours and static objects; a ``smoother``
   (:class:`~nuplan_pidimt.physics.speed_profile.SpeedSmoother`) re-times the ego plan along its path from the
   current speed and acceleration (braking onsets eased, never slower than the plan), and that eased plan is
   kept where the final collision pass finds nothing in its way (otherwise the un-eased plan's pass is used);
6. headings from (cos, sin) by atan2; invalid agents' rows are zeroed (padding is zero *and* masked).

Gradients: the whole call runs under ``torch.no_grad()``; the PHNN switches gradients on itself where it needs
them (autograd grad H), so callers may wrap it in ``torch.no_grad()``. Under ``torch.inference_mode()`` the PHNN
leaves inference mode locally for its autograd step (see :mod:`nuplan_pidimt.physics.phnn`), so that works too.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Optional

import torch
from torch import Tensor, nn

from nuplan_pidimt.diffusion.sde import VPSDE
from nuplan_pidimt.diffusion.solver import DPMSolverPP
from nuplan_pidimt.physics.collision import CollisionGuidance
from nuplan_pidimt.physics.speed_profile import SpeedSmoother


@dataclass
class PlanOutput:
    """Plans in physical units, ego rear-axle frame at the current step."""

    trajectories: Tensor  # [B, N, T, 3] x [m], y [m], heading [rad] of ego + predicted neighbours (after PHNN)
    ego: Tensor  # [B, T, 3] = trajectories[:, 0]
    raw_trajectories: Tensor  # [B, N, T, 3] before PHNN guidance
    a_est: Optional[Tensor]  # [B] PHNN acceleration estimate [m/s^2] (None without PHNN)
    agent_valid: Tensor  # [B, N] bool current-state validity (invalid rows are zero)
    collision_delay: Optional[Tensor] = None  # [B, T] delay [m] the final collision pass put on the ego plan


def _to_pose(state: Tensor) -> Tensor:
    """[..., 4] (x, y, cos, sin) -> [..., 3] (x, y, heading)."""
    return torch.cat([state[..., 0:2], torch.atan2(state[..., 3], state[..., 2]).unsqueeze(-1)], dim=-1)


def sample_plans(model: nn.Module, batch: Mapping[str, Tensor], steps: Optional[int] = None,
                 temperature: Optional[float] = None, generator: Optional[torch.Generator] = None,
                 use_phnn: Optional[bool] = None, order: Optional[int] = None,
                 denoise_to_zero: bool = True, collision: Optional[CollisionGuidance] = None,
                 smoother: Optional[SpeedSmoother] = None, fast: bool = True) -> PlanOutput:
    """Sample one plan per scene (see the module docstring).

    :param model: a PiDiMT (``cfg``, ``normalizer``, ``phnn``, ``encode``, ``denoise``); put it in eval mode.
    :param batch: physical-unit scene batch (:mod:`nuplan_pidimt.schema`), targets not needed.
    :param steps: solver steps (default ``cfg.sampler.steps``; any value >= 1, no retraining).
    :param temperature: std multiplier of the initial future-frame noise (default ``cfg.sampler.temperature``).
    :param generator: seeds the initial latent; the solver itself is deterministic.
    :param use_phnn: apply PHNN guidance (default: when the model has an enabled PHNN).
    :param order: DPM-Solver++ order (default ``cfg.sampler.order``).
    :param denoise_to_zero: return the data prediction at t_min (one extra network call).
    :param collision: collision constraint on the ego plan (None: off); its config says where it applies.
    :param smoother: jerk-penalised re-timing of the ego plan from the current speed and acceleration after the
        PHNN (None: off); with a ``collision`` constraint, kept only for samples it finds clear (with the
        smoother's ``accept_headway_s`` added to its headway), the others keep the un-eased plan.
    :param fast: the inference fast path (default): with a model that has ``prepare_steps`` (PiDiMT), a fast
        context whose conditioning is computed once for all solver times (:mod:`nuplan_pidimt.model.pidimt`),
        and the collision constraint's scene work shared by all its passes. Same plans as ``fast=False`` (the
        reference path) to float rounding (``tests/test_fast_path.py``).
    """
    cfg = model.cfg
    steps = cfg.sampler.steps if steps is None else int(steps)
    temperature = cfg.sampler.temperature if temperature is None else float(temperature)
    order = cfg.sampler.order if order is None else int(order)
    if steps < 1:
        raise ValueError(f"sample_plans: steps must be >= 1, got {steps}")
    if temperature < 0:
        raise ValueError(f"sample_plans: temperature must be >= 0, got {temperature}")
    phnn = getattr(model, "phnn", None)
    phnn_available = phnn is not None and cfg.phnn.enabled
    if use_phnn is None:
        use_phnn = phnn_available
    elif use_phnn and not phnn_available:
        raise ValueError("sample_plans(use_phnn=True) but the model has no enabled PHNN module")
    from nuplan_pidimt.model.pidimt import current_state

    with torch.no_grad():
        # 1. encode once (the fast path also prepares every solver time's conditioning, below)
        prepare = getattr(model, "prepare_steps", None) if fast else None
        ctx = model.encode(batch, fast=True) if prepare is not None else model.encode(batch)
        current = current_state(batch, cfg)  # [B, N, 4] physical
        cur_n = model.normalizer.normalize_state(current)  # [B, N, 4]
        b, n = cur_n.shape[:2]
        t_frames = cfg.features.future_steps
        # 2. initial latent: exact current state + temperature * N(0, I) on the future frames
        gen_device = generator.device if generator is not None else cur_n.device
        noise = torch.randn((b, n, t_frames, 4), generator=generator, device=gen_device, dtype=cur_n.dtype)
        x_t = torch.cat([cur_n.unsqueeze(2), temperature * noise.to(cur_n.device)], dim=2)  # [B, N, 1 + T, 4]

        def model_fn(x: Tensor, t: Tensor) -> Tensor:
            return model.denoise(x, t, ctx)

        def clamp_current(x: Tensor) -> Tensor:  # initial_state_constraint: frame 0 := current state
            return torch.cat([cur_n.unsqueeze(2), x[:, :, 1:]], dim=2)

        def constrain(x0: Tensor, t: Tensor) -> Tensor:  # collision constraint on the ego row, physical units
            phys = model.normalizer.denormalize_state(clamp_current(x0))
            ego, _ = collision.apply(phys[:, 0], batch, phys[:, 1:], ctx.agent_valid[:, 1:], fast=fast)
            return torch.cat([model.normalizer.normalize_state(ego).unsqueeze(1), x0[:, 1:]], dim=1)

        constrained = collision is not None and collision.cfg.enabled

        # 3. DPM-Solver++
        solver = DPMSolverPP(VPSDE.from_config(cfg.diffusion), objective=cfg.diffusion.objective, order=order,
                             spacing=cfg.sampler.spacing)
        if prepare is not None:
            prepare(ctx, solver.times(steps).tolist())
        x0 = solver.sample(model_fn, x_t, steps=steps, correction_fn=clamp_current, denoise_to_zero=denoise_to_zero,
                           data_fn=constrain if constrained and collision.cfg.in_solver else None)
        # 4. physical units
        plans = model.normalizer.denormalize_state(x0)  # [B, N, 1 + T, 4]
        plans = torch.cat([current.unsqueeze(2), plans[:, :, 1:]], dim=2)  # frame 0 bit-exact in physical units
        raw = plans
        a_est = None
        # 5. PHNN guidance of the ego (switches grad on itself where needed)
        if use_phnn:
            out = phnn(plans[:, 0], batch, ctx.pooled)
            plans = torch.cat([out.trajectory.unsqueeze(1), plans[:, 1:]], dim=1)
            a_est = out.a_est
        ego, delay = plans[:, 0], None
        eased = clear = None  # the smoothed ego plan, and [B] the samples that keep it
        if smoother is not None and smoother.cfg.enabled:
            eased = smoother.apply(ego, batch)
            clear = torch.ones(ego.shape[0], dtype=torch.bool, device=ego.device)
            if constrained:  # the eased plan only where it runs into nothing: braking for an obstacle stays
                check = collision.variant(headway_s=collision.cfg.headway_s + smoother.cfg.accept_headway_s)
                _, eased_delay = check.apply(eased, batch, plans[:, 1:], ctx.agent_valid[:, 1:], fast=fast)
                clear = eased_delay.amax(-1) <= 0.0  # clear with more headway => clear with the constraint's
        if constrained and collision.cfg.after_phnn:
            if clear is None or not bool(clear.all()):  # the un-eased plan's pass, unless no sample needs it
                ego, delay = collision.apply(ego, batch, plans[:, 1:], ctx.agent_valid[:, 1:], fast=fast)
            else:
                delay = torch.zeros_like(ego[:, 1:, 0])
        if eased is not None:
            ego = torch.where(clear[:, None, None], eased, ego)
            delay = None if delay is None else torch.where(clear[:, None], torch.zeros_like(delay), delay)
        plans = torch.cat([ego.unsqueeze(1), plans[:, 1:]], dim=1)
        # 6. poses, invalid rows zeroed
        valid = ctx.agent_valid  # [B, N]
        vf = valid.to(plans.dtype)[..., None, None]
        traj = _to_pose(plans[:, :, 1:]) * vf  # [B, N, T, 3]
        raw_traj = _to_pose(raw[:, :, 1:]) * vf
    return PlanOutput(trajectories=traj, ego=traj[:, 0], raw_trajectories=raw_traj, a_est=a_est, agent_valid=valid,
                      collision_delay=delay)


__all__ = ["PlanOutput", "sample_plans"]
