"""Planning call of Pi-DiMT: encode once, DPM-Solver++ with the current-state clamp, then the post-processing.

:func:`sample_plans` runs, as numbered steps (paper Sec. IV-B/IV-C):

1. encode the scene ONCE (``model.encode``); every solver step reuses the :class:`SceneContext`;
2. initial latent ``x_T`` [B, N, 1 + T, 4]: frame 0 = the exact normalised current state, future frames =
   ``temperature * N(0, I)`` (default ``SamplerConfig.temperature`` = 0.5);
3. DPM-Solver++ (``SamplerConfig.order``, ``steps`` per call, log-SNR spacing) with a correction hook that
   writes the current state back into frame 0 after every step, and the post-processing's hook on every data
   prediction (the in-solver collision constraint, when it has one);
4. denormalise to physical units;
5. the post-processing (:class:`~nuplan_pidimt.postprocess.pipeline.PostProcessing`, its stages listed there):
   the PHNN guidance of the ego plan (when the model has one and ``use_phnn`` is not False), the speed smoothing
   and the collision acceptance;
6. headings from (cos, sin) by atan2; invalid agents' rows are zeroed (padding is zero *and* masked).

Gradients: the whole call runs under ``torch.no_grad()``; the PHNN switches gradients on itself where it needs
them (autograd grad H), so callers may wrap it in ``torch.no_grad()``. Under ``torch.inference_mode()`` the PHNN
leaves inference mode locally for its autograd step (see :mod:`nuplan_pidimt.physics.phnn`), so that works too.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping, Optional, Tuple

import torch
from torch import Tensor, nn

from nuplan_pidimt.diffusion.sde import VPSDE
from nuplan_pidimt.diffusion.solver import DPMSolverPP
from nuplan_pidimt.physics.phnn import REST_SPEED_MPS
from nuplan_pidimt.postprocess.pipeline import PostProcessing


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


def _sampler_settings(cfg: Any, steps: Optional[int], temperature: Optional[float],
                      order: Optional[int]) -> Tuple[int, float, int]:
    """(steps, temperature, order): the arguments given, else the model's ``SamplerConfig``; checked."""
    steps = cfg.sampler.steps if steps is None else int(steps)
    temperature = cfg.sampler.temperature if temperature is None else float(temperature)
    order = cfg.sampler.order if order is None else int(order)
    if steps < 1:
        raise ValueError(f"sample_plans: steps must be >= 1, got {steps}")
    if temperature < 0:
        raise ValueError(f"sample_plans: temperature must be >= 0, got {temperature}")
    return steps, temperature, order


def _phnn_stage(model: nn.Module, use_phnn: Optional[bool]) -> Optional[nn.Module]:
    """The model's PHNN when it is to guide the plan (``use_phnn`` None: when the model has an enabled one)."""
    phnn = getattr(model, "phnn", None)
    available = phnn is not None and model.cfg.phnn.enabled
    if use_phnn is None:
        use_phnn = available
    elif use_phnn and not available:
        raise ValueError("sample_plans(use_phnn=True) but the model has no enabled PHNN module")
    return phnn if use_phnn else None


def phnn_guides(model: nn.Module, use_phnn: Optional[bool] = None) -> bool:
    """Whether :func:`sample_plans` with this ``use_phnn`` applies the model's PHNN (a ValueError for
    ``use_phnn=True`` without an enabled PHNN, as there)."""
    return _phnn_stage(model, use_phnn) is not None


def configure_phnn(model: nn.Module, steps: Optional[int] = None, rest_steps: Optional[int] = None,
                   rest_speed_mps: float = REST_SPEED_MPS, rest_max_travel_m: Optional[float] = None,
                   plan_brake_max_travel_m: Optional[float] = None,
                   path_min_turn_radius_m: Optional[float] = None) -> None:
    """Run-time settings of the model's PHNN: ``steps`` future frames refined (None: the checkpoint's S) and, from
    rest (speed below ``rest_speed_mps``; with ``rest_max_travel_m``, a backbone plan staying that near),
    ``rest_steps`` (None: S as well); with ``plan_brake_max_travel_m``, a backbone plan staying that near bounds the
    port force by its own braking (``PortHamiltonianGuidance.set_plan_brake``); with ``path_min_turn_radius_m``, the
    refined frames are placed on the plan's path projected onto a forward curve of that radius (None: the
    checkpoint's ``PHNNConfig.path_min_turn_radius_m``). A ValueError when a setting is given but the model has no
    enabled PHNN, or a value is out of range."""
    given = {"phnn_steps": steps, "phnn_rest_steps": rest_steps, "phnn_plan_brake_max_travel_m":
             plan_brake_max_travel_m, "phnn_path_min_turn_radius_m": path_min_turn_radius_m}
    if all(v is None for v in given.values()):
        return
    if _phnn_stage(model, None) is None:
        named = ", ".join(f"{k}={v}" for k, v in given.items() if v is not None)
        raise ValueError(f"{named} but the model has no enabled PHNN module")
    if steps is not None:
        model.phnn.set_num_steps(steps)
    model.phnn.set_rest_steps(rest_steps, rest_speed_mps, rest_max_travel_m)
    model.phnn.set_plan_brake(plan_brake_max_travel_m)
    if path_min_turn_radius_m is not None:
        model.phnn.set_path_min_turn_radius(path_min_turn_radius_m)


def _initial_latent(cur_n: Tensor, future_steps: int, temperature: float,
                    generator: Optional[torch.Generator]) -> Tensor:
    """[B, N, 1 + T, 4]: the normalised current state ``cur_n`` [B, N, 4], then ``temperature * N(0, I)``."""
    b, n = cur_n.shape[:2]
    gen_device = generator.device if generator is not None else cur_n.device
    noise = torch.randn((b, n, future_steps, 4), generator=generator, device=gen_device, dtype=cur_n.dtype)
    return torch.cat([cur_n.unsqueeze(2), temperature * noise.to(cur_n.device)], dim=2)


def sample_plans(model: nn.Module, batch: Mapping[str, Tensor], steps: Optional[int] = None,
                 temperature: Optional[float] = None, generator: Optional[torch.Generator] = None,
                 use_phnn: Optional[bool] = None, order: Optional[int] = None,
                 denoise_to_zero: bool = True, post: Optional[PostProcessing] = None,
                 fast: bool = True) -> PlanOutput:
    """Sample one plan per scene (see the module docstring).

    :param model: a PiDiMT (``cfg``, ``normalizer``, ``phnn``, ``encode``, ``denoise``); put it in eval mode.
    :param batch: physical-unit scene batch (:mod:`nuplan_pidimt.schema`), targets not needed.
    :param steps: solver steps (default ``cfg.sampler.steps``; any value >= 1, no retraining).
    :param temperature: std multiplier of the initial future-frame noise (default ``cfg.sampler.temperature``).
    :param generator: seeds the initial latent; the solver itself is deterministic.
    :param use_phnn: apply PHNN guidance (default: when the model has an enabled PHNN).
    :param order: DPM-Solver++ order (default ``cfg.sampler.order``).
    :param denoise_to_zero: return the data prediction at t_min (one extra network call).
    :param post: the plan post-processing (collision constraint, speed smoothing; built once by the planner);
        None: the PHNN guidance alone.
    :param fast: the inference fast path (default): with a model that has ``prepare_steps`` (PiDiMT), a fast
        context whose conditioning is computed once for all solver times (:mod:`nuplan_pidimt.model.pidimt`),
        and the collision constraint's scene work shared by all its passes. Same plans as ``fast=False`` (the
        reference path) to float rounding (``tests/model/test_fast_path.py``).
    """
    cfg = model.cfg
    steps, temperature, order = _sampler_settings(cfg, steps, temperature, order)
    phnn = _phnn_stage(model, use_phnn)
    post = PostProcessing() if post is None else post
    from nuplan_pidimt.model.pidimt import current_state

    with torch.no_grad():
        # 1. encode once (the fast path also prepares every solver time's conditioning, below)
        prepare = getattr(model, "prepare_steps", None) if fast else None
        ctx = model.encode(batch, fast=True) if prepare is not None else model.encode(batch)
        current = current_state(batch, cfg)  # [B, N, 4] physical
        cur_n = model.normalizer.normalize_state(current)  # [B, N, 4]
        # 2. initial latent: exact current state + temperature * N(0, I) on the future frames
        x_t = _initial_latent(cur_n, cfg.features.future_steps, temperature, generator)  # [B, N, 1 + T, 4]

        def model_fn(x: Tensor, t: Tensor) -> Tensor:
            return model.denoise(x, t, ctx)

        def clamp_current(x: Tensor) -> Tensor:  # initial_state_constraint: frame 0 := current state
            return torch.cat([cur_n.unsqueeze(2), x[:, :, 1:]], dim=2)

        # 3. DPM-Solver++, the current-state clamp after every step, the post-processing's in-solver hook
        solver = DPMSolverPP(VPSDE.from_config(cfg.diffusion), objective=cfg.diffusion.objective, order=order,
                             spacing=cfg.sampler.spacing)
        if prepare is not None:
            prepare(ctx, solver.times(steps).tolist())
        x0 = solver.sample(model_fn, x_t, steps=steps, correction_fn=clamp_current, denoise_to_zero=denoise_to_zero,
                           data_fn=post.solver_hook(batch, ctx.agent_valid, model.normalizer, clamp_current, fast))
        # 4. physical units
        plans = model.normalizer.denormalize_state(x0)  # [B, N, 1 + T, 4]
        plans = torch.cat([current.unsqueeze(2), plans[:, :, 1:]], dim=2)  # frame 0 bit-exact in physical units
        # 5. post-processing: PHNN guidance, speed smoothing, collision acceptance
        done = post(plans, batch, ctx.agent_valid, ctx.pooled, phnn=phnn, fast=fast)
        # 6. poses, invalid rows zeroed
        valid = ctx.agent_valid  # [B, N]
        vf = valid.to(plans.dtype)[..., None, None]
        traj = _to_pose(done.plans[:, :, 1:]) * vf  # [B, N, T, 3]
        raw_traj = _to_pose(plans[:, :, 1:]) * vf
    return PlanOutput(trajectories=traj, ego=traj[:, 0], raw_trajectories=raw_traj, a_est=done.a_est,
                      agent_valid=valid, collision_delay=done.collision_delay)


__all__ = ["PlanOutput", "sample_plans", "configure_phnn", "phnn_guides"]
