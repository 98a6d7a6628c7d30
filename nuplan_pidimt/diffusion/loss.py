"""Training objective of Pi-DiMT: continuous-time VP-SDE denoising loss (+ PHNN losses when enabled).

Per batch (paper Sec. IV-C; the layout of Diffusion Planner, Zheng et al., ICLR 2025):

1. target state ``x0`` [B, N, 1 + T, 4] (normalised x, y, cos, sin): frame 0 = the exact current state
   (:func:`nuplan_pidimt.model.pidimt.current_state`), frames 1..T = ``agents_future`` (heading -> cos, sin);
2. t ~ the configured schedule on [t_min, 1]; ``x_t = alpha_t x0 + sigma_t eps`` on the **future frames only**,
   frame 0 stays the exact current state (as the sampler's clamp keeps it);
3. the network predicts x0 (``objective="x0"``) or eps (``"eps"``: the unit-variance noise, i.e. the score scaled
   by -sigma_t);
4. squared error over the 4 channels, on future frames only, masked by ``agents_future_mask`` and the decoded
   agents' current-state validity; each of ego and neighbours is the mean over its valid entries and
   ``loss = neighbours + alpha * ego`` (alpha = ``DiffusionConfig.ego_loss_weight``; 0 for a term with no valid
   entry);
5. PHNN (when the model has one): the data prediction's ego plan is refined by the guidance module; losses are
   ``accel_loss_weight * (a_est - a_gt)^2`` (a_gt from :func:`~nuplan_pidimt.physics.phnn.future_accel_target`)
   (a_gt clipped to the PHNN's ``max_accel_mps2``) plus ``recon_loss_weight *`` the normalised squared error of
   the refined first S future frames against the
   ground truth. Gradients reach a_est's MLP and, through the scene embedding, the encoder; they reach the
   backbone through the plan's path only with ``PHNNConfig.path_gradient`` (off by default: the path is
   detached, see the config's comment for what the gradient did to the first frame). With ``eps`` the data
   prediction ``(x_t - sigma eps)/alpha`` explodes at large t, so the reconstruction term is weighted per sample
   by alpha_t^2 there.

Logs: every term, the mean t, and the MoE per-expert load (mean over MoE layers of the fraction of tokens routed
to each shallow expert; sums to top_k).
"""
from __future__ import annotations

from typing import Dict, Mapping, Optional, Tuple

import torch
from torch import Tensor, nn

from nuplan_pidimt.diffusion.sde import VPSDE
from nuplan_pidimt.diffusion.solver import to_data_prediction
from nuplan_pidimt.schema import FutureChannel


def _current_state(batch: Mapping[str, Tensor], model: nn.Module) -> Tensor:
    """[B, N, 4] physical current state of the decoded agents (the model package's definition)."""
    from nuplan_pidimt.model.pidimt import current_state
    return current_state(batch, model.cfg)


def build_target_state(model: nn.Module, batch: Mapping[str, Tensor]) -> Tuple[Tensor, Tensor]:
    """Normalised target ``x0`` [B, N, 1 + T, 4] and its future-frame mask [B, N, T] (agents_future_mask only).

    Masked future frames hold the normalised padding (their loss is masked out).
    """
    if "agents_future" not in batch or "agents_future_mask" not in batch:
        raise ValueError("diffusion_loss needs the training targets 'agents_future' and 'agents_future_mask'")
    fut = batch["agents_future"]  # [B, N, T, 3] physical
    heading = fut[..., FutureChannel.HEADING]
    future = torch.stack([fut[..., FutureChannel.X], fut[..., FutureChannel.Y], torch.cos(heading),
                          torch.sin(heading)], dim=-1)  # [B, N, T, 4]
    current = _current_state(batch, model)  # [B, N, 4]
    if current.shape[:2] != future.shape[:2]:
        raise ValueError(f"agents_future has {future.shape[1]} agents, the model decodes {current.shape[1]}")
    full = torch.cat([current.unsqueeze(2), future], dim=2)  # [B, N, 1 + T, 4]
    return model.normalizer.normalize_state(full), batch["agents_future_mask"]


def _masked_mean(err: Tensor, mask: Tensor) -> Tensor:
    """Mean of ``err`` over entries where ``mask``; 0 (with a graph) when there are none."""
    m = mask.to(err.dtype)
    return (err * m).sum() / m.sum().clamp_min(1.0)


def _moe_load_logs(model: nn.Module) -> Dict[str, float]:
    loads = [m.last_expert_load for m in model.modules() if hasattr(m, "last_expert_load")]
    if not loads:
        return {}
    mean = torch.stack([x.detach().float().cpu() for x in loads]).mean(0)
    logs = {f"moe_load/e{j}": float(v) for j, v in enumerate(mean)}
    logs["moe_load/max"] = float(mean.max())
    return logs


def phnn_losses(model: nn.Module, batch: Mapping[str, Tensor], x0_pred: Tensor, pooled: Tensor,
                sample_weight: Optional[Tensor] = None) -> Tuple[Tensor, Dict[str, float]]:
    """PHNN training terms on the data prediction.

    :param x0_pred: [B, N, 1 + T, 4] normalised data prediction (frame 0 = current state).
    :param pooled: [B, D] scene embedding.
    :param sample_weight: optional [B] weight of the reconstruction term.
    :returns: (weighted sum of the PHNN losses, logs).
    """
    from nuplan_pidimt.physics.phnn import future_accel_target, longitudinal_speed_history

    phnn = model.phnn
    pcfg = phnn.cfg
    s_steps = phnn.num_steps
    plan = model.normalizer.denormalize_state(x0_pred[:, 0])  # [B, 1 + T, 4] physical ego plan
    if not pcfg.path_gradient:
        plan = plan.detach()  # the path is the backbone's, trained by the diffusion loss alone
    out = phnn(plan, batch, pooled)
    ego_fut = batch["agents_future"][:, 0]  # [B, T, 3]
    ego_mask = batch["agents_future_mask"][:, 0]  # [B, T]
    cur = _current_state(batch, model)[:, 0]  # [B, 4]
    v0 = longitudinal_speed_history(batch["agents_past"])[:, -1]
    a_gt, a_ok = future_accel_target(ego_fut, ego_mask, cur[:, 0:2], v0, s_steps, phnn.dt_s)
    a_gt = a_gt.clamp(-phnn.max_accel_mps2, phnn.max_accel_mps2)  # a_est's range; log noise spikes are clipped
    accel = _masked_mean((out.a_est - a_gt) ** 2, a_ok)
    # reconstruction of the refined segment (frames 1..S) in normalised units
    heading = ego_fut[:, :s_steps, FutureChannel.HEADING]
    gt = torch.stack([ego_fut[:, :s_steps, 0], ego_fut[:, :s_steps, 1], torch.cos(heading), torch.sin(heading)], -1)
    err = (model.normalizer.normalize_state(out.trajectory[:, 1:s_steps + 1])
           - model.normalizer.normalize_state(gt)).pow(2).mean(-1)  # [B, S]
    mask = ego_mask[:, :s_steps]
    if sample_weight is not None:
        recon = (err * mask * sample_weight[:, None]).sum() / mask.to(err.dtype).sum().clamp_min(1.0)
    else:
        recon = _masked_mean(err, mask)
    total = pcfg.accel_loss_weight * accel + pcfg.recon_loss_weight * recon
    logs = {"phnn_accel": float(accel.detach()), "phnn_recon": float(recon.detach()),
            "phnn_a_est_mean": float(out.a_est.detach().mean())}
    return total, logs


def diffusion_loss(model: nn.Module, batch: Mapping[str, Tensor], progress: float,
                   generator: Optional[torch.Generator] = None, use_phnn: Optional[bool] = None
                   ) -> Tuple[Tensor, Dict[str, float]]:
    """One training loss evaluation (see the module docstring).

    :param model: a :class:`~nuplan_pidimt.model.pidimt.PiDiMT` (``cfg``, ``normalizer``, ``phnn``, ``encode``,
        ``denoise``).
    :param batch: physical-unit batch with targets (:mod:`nuplan_pidimt.schema`).
    :param progress: training progress in [0, 1] (anneals the MoE gate noise).
    :param generator: RNG for t and the noise (reproducible losses).
    :param use_phnn: add the PHNN losses (default: when the model has a PHNN and it is enabled).
    :returns: (scalar loss with graph, logs of floats).
    """
    if not 0.0 <= float(progress) <= 1.0:
        raise ValueError(f"diffusion_loss: progress must be in [0, 1], got {progress}")
    try:
        from nuplan_pidimt.model import set_training_progress
    except ImportError:  # pragma: no cover - a model package without MoE
        set_training_progress = None
    if set_training_progress is not None:
        set_training_progress(model, float(progress))
    dcfg = model.cfg.diffusion
    sde = VPSDE.from_config(dcfg)

    # 1. target
    x0, fut_mask = build_target_state(model, batch)  # [B, N, 1 + T, 4], [B, N, T]
    ctx = model.encode(batch)
    b = x0.shape[0]
    # 2. perturb the future frames only
    device = x0.device
    t = sde.sample_t(b, generator=generator, device=device).to(x0.dtype)  # [B]
    gen_device = generator.device if generator is not None else device
    noise = torch.randn(x0.shape, generator=generator, device=gen_device, dtype=x0.dtype).to(device)
    noise = torch.cat([torch.zeros_like(noise[:, :, :1]), noise[:, :, 1:]], dim=2)  # no noise on frame 0
    x_t = sde.perturb(x0, t, noise)
    x_t = torch.cat([x0[:, :, :1], x_t[:, :, 1:]], dim=2)  # frame 0 = exact current state
    # 3. predict
    out = model.denoise(x_t, t, ctx)  # [B, N, 1 + T, 4]
    target = x0 if dcfg.objective == "x0" else noise
    # 4. masked loss on future frames: neighbours + alpha * ego
    err = (out[:, :, 1:] - target[:, :, 1:]).pow(2).mean(-1)  # [B, N, T]
    mask = fut_mask & ctx.agent_valid.unsqueeze(-1)  # [B, N, T]
    ego = _masked_mean(err[:, 0], mask[:, 0])
    neighbours = _masked_mean(err[:, 1:], mask[:, 1:]) if err.shape[1] > 1 else err.sum() * 0.0
    loss = neighbours + dcfg.ego_loss_weight * ego
    logs: Dict[str, float] = {"diffusion_ego": float(ego.detach()), "diffusion_neighbours": float(neighbours.detach()),
                              "t_mean": float(t.mean())}
    # 5. PHNN guidance losses
    phnn_on = getattr(model, "phnn", None) is not None and model.cfg.phnn.enabled
    if use_phnn is None:
        use_phnn = phnn_on
    if use_phnn:
        if not phnn_on:
            raise ValueError("diffusion_loss(use_phnn=True) but the model has no enabled PHNN")
        x0_pred = to_data_prediction(sde, dcfg.objective, x_t, t, out)
        x0_pred = torch.cat([x0[:, :, :1], x0_pred[:, :, 1:]], dim=2)  # anchored current state
        weight = None if dcfg.objective == "x0" else sde.alpha(t.double()).to(x0.dtype) ** 2
        phnn_total, phnn_logs = phnn_losses(model, batch, x0_pred, ctx.pooled, weight)
        loss = loss + phnn_total
        logs.update(phnn_logs)
    logs["loss"] = float(loss.detach())
    logs.update(_moe_load_logs(model))
    return loss, logs


__all__ = ["diffusion_loss", "build_target_state", "phnn_losses"]
