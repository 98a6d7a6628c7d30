"""Training objective: exact-target zero, masking, frame 0 excluded, neighbours + alpha * ego, eps mode, PHNN terms,
MoE progress and load logs on the real (tiny) network."""
from __future__ import annotations

import dataclasses
from typing import Callable, List

import pytest
import torch
from torch import nn

from nuplan_pidimt.config import DiffusionConfig, FeatureConfig, PHNNConfig, get_preset
from nuplan_pidimt.diffusion.loss import build_target_state, diffusion_loss
from nuplan_pidimt.diffusion.sde import VPSDE
from nuplan_pidimt.model.normalizer import StateNormalizer
from nuplan_pidimt.model.pidimt import PiDiMT, SceneContext
from nuplan_pidimt.schema import agent_valid_now, random_batch

FEAT = FeatureConfig(past_frames=6, future_steps=12, num_neighbors=3, num_predicted_neighbors=2, num_static_objects=1,
                     num_lanes=2, lane_points=2, num_route_lanes=1)
D = 8


def tiny_cfg(objective: str = "x0", alpha: float = 1.0, phnn: bool = False):
    return dataclasses.replace(get_preset("small"), features=FEAT, d_model=16, num_heads=2, encoder_depth=1,
                               mixer_depth=1, decoder_depth=1,
                               diffusion=DiffusionConfig(objective=objective, ego_loss_weight=alpha),
                               phnn=PHNNConfig(enabled=phnn, num_steps=4, hidden_dim=8))


class StandIn(nn.Module):
    """Minimal model with PiDiMT's interface; ``fn(x_t, t) -> output`` decides the prediction."""

    def __init__(self, cfg, fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor]) -> None:
        super().__init__()
        self.cfg = cfg
        self.normalizer = StateNormalizer()
        self.phnn = None
        self.fn = fn
        self.inputs: List[torch.Tensor] = []

    def encode(self, batch) -> SceneContext:
        b = batch["agents_past"].shape[0]
        return SceneContext(memory=torch.zeros(b, 1, D), memory_mask=torch.ones(b, 1, dtype=torch.bool),
                            route=torch.zeros(b, D), pooled=torch.zeros(b, D),
                            agent_valid=agent_valid_now(batch)[:, :self.cfg.features.num_decoded_agents])

    def denoise(self, x_t, t, ctx):
        self.inputs.append(x_t.detach().clone())
        return self.fn(x_t, t)


def make_batch(seed: int = 0, b: int = 4):
    batch = random_batch(FEAT, b, generator=torch.Generator().manual_seed(seed))
    # one neighbour invalid now in sample 0, some future frames unobserved
    batch["agents_past_mask"][0, 1, -1] = False
    batch["agents_future_mask"][1, 0, 3:6] = False
    batch["agents_future_mask"][:, 1:, 0] = True
    return batch


def _masks(batch):
    n = FEAT.num_decoded_agents
    return batch["agents_future_mask"] & agent_valid_now(batch)[:, :n, None]  # [B, N, T]


def test_zero_for_the_exact_target_and_masked_entries_do_not_count() -> None:
    cfg = tiny_cfg()
    batch = make_batch()
    holder = {}

    def fn(x_t, t):
        out = holder["x0"].clone()
        valid = _masks(batch)
        out[:, :, 1:][~valid] += 7.0  # garbage on every masked future entry
        out[:, :, 0] -= 3.0  # and on frame 0
        return out

    model = StandIn(cfg, fn)
    holder["x0"], _ = build_target_state(model, batch)
    loss, logs = diffusion_loss(model, batch, progress=0.0)
    assert float(loss) == 0.0 and logs["loss"] == 0.0
    assert (~_masks(batch)).any()  # the test did mask something


def test_hand_computed_value_neighbours_plus_alpha_ego() -> None:
    alpha, d_ego, d_nb = 2.5, 0.3, -0.8
    cfg = tiny_cfg(alpha=alpha)
    batch = make_batch(1)
    valid = _masks(batch)
    holder = {}

    def fn(x_t, t):
        out = holder["x0"].clone()
        out[2, 0, 1 + 4, 0] += d_ego  # one valid ego entry (sample 2, frame 4, channel x)
        out[3, 2, 1 + 7, 3] += d_nb  # one valid neighbour entry
        return out

    assert bool(valid[2, 0, 4]) and bool(valid[3, 2, 7])
    model = StandIn(cfg, fn)
    holder["x0"], _ = build_target_state(model, batch)
    loss, logs = diffusion_loss(model, batch, progress=0.5)
    n_ego, n_nb = int(valid[:, 0].sum()), int(valid[:, 1:].sum())
    ego = d_ego ** 2 / 4 / n_ego  # mean over channels, then over valid entries
    nb = d_nb ** 2 / 4 / n_nb
    assert float(loss) == pytest.approx(nb + alpha * ego, rel=1e-5)
    assert logs["diffusion_ego"] == pytest.approx(ego, rel=1e-5)
    assert logs["diffusion_neighbours"] == pytest.approx(nb, rel=1e-5)


def test_only_future_frames_are_perturbed_and_frame0_is_the_exact_current_state() -> None:
    cfg = tiny_cfg()
    batch = make_batch(2)
    model = StandIn(cfg, lambda x, t: torch.zeros_like(x))
    x0, _ = build_target_state(model, batch)
    diffusion_loss(model, batch, progress=0.1, generator=torch.Generator().manual_seed(0))
    x_t = model.inputs[-1]
    assert torch.equal(x_t[:, :, 0], x0[:, :, 0])
    assert float((x_t[:, :, 1:] - x0[:, :, 1:]).abs().min()) > 0  # every future entry got noise
    # reproducible with the same generator
    loss_a, _ = diffusion_loss(model, batch, 0.1, generator=torch.Generator().manual_seed(5))
    loss_b, _ = diffusion_loss(model, batch, 0.1, generator=torch.Generator().manual_seed(5))
    assert torch.equal(loss_a, loss_b)


def test_eps_objective_oracle_gives_zero() -> None:
    cfg = tiny_cfg(objective="eps")
    batch = make_batch(3)
    sde = VPSDE.from_config(cfg.diffusion)
    holder = {}

    def fn(x_t, t):  # recover the noise exactly from x_t and the known x0
        a = sde.alpha(t.double()).float().view(-1, 1, 1, 1)
        s = sde.sigma(t.double()).float().view(-1, 1, 1, 1)
        return (x_t - a * holder["x0"]) / s

    model = StandIn(cfg, fn)
    holder["x0"], _ = build_target_state(model, batch)
    loss, _ = diffusion_loss(model, batch, progress=0.0)
    assert float(loss) < 1e-6


def test_missing_targets_and_bad_progress_raise() -> None:
    cfg = tiny_cfg()
    model = StandIn(cfg, lambda x, t: x)
    batch = make_batch()
    with pytest.raises(ValueError, match="progress"):
        diffusion_loss(model, batch, progress=1.5)
    del batch["agents_future"]
    with pytest.raises(ValueError, match="agents_future"):
        diffusion_loss(model, batch, progress=0.0)


def test_real_network_progress_moe_logs_and_phnn_gradients() -> None:
    torch.manual_seed(0)
    model = PiDiMT(tiny_cfg(phnn=True))
    assert model.phnn is not None
    batch = make_batch(4)
    loss, logs = diffusion_loss(model, batch, progress=0.7, generator=torch.Generator().manual_seed(0))
    moes = [m for m in model.modules() if hasattr(m, "set_progress")]
    assert moes and all(m.progress == pytest.approx(0.7) for m in moes)
    for key in ("loss", "diffusion_ego", "diffusion_neighbours", "phnn_accel", "phnn_recon", "moe_load/e0"):
        assert key in logs, key
    assert sum(logs[f"moe_load/e{j}"] for j in range(4)) == pytest.approx(model.cfg.moe.top_k, rel=1e-5)
    loss.backward()
    assert all(p.grad is not None for p in model.phnn.accel_mlp.parameters())
    assert float(model.phnn.accel_mlp[0].weight.grad.abs().sum()) > 0
    # adaLN-Zero: at init only the final layer of the denoiser receives gradient from the diffusion loss
    assert sum(float(p.grad.abs().sum()) for p in model.final.parameters() if p.grad is not None) > 0
    # without PHNN the PHNN terms are absent
    _, logs_off = diffusion_loss(model, batch, progress=0.7, use_phnn=False)
    assert "phnn_accel" not in logs_off


@pytest.mark.parametrize("path_gradient", [False, True])
def test_phnn_losses_reach_the_backbone_path_only_when_asked(path_gradient: bool) -> None:
    """The PHNN terms' gradient w.r.t. the backbone's data prediction is exactly zero with the detached path (the
    default), nonzero with ``path_gradient``; the acceleration MLP is trained either way."""
    from nuplan_pidimt.diffusion.loss import phnn_losses

    torch.manual_seed(0)
    cfg = tiny_cfg(phnn=True)
    cfg = dataclasses.replace(cfg, phnn=dataclasses.replace(cfg.phnn, path_gradient=path_gradient))
    model = PiDiMT(cfg)
    batch = make_batch(4)
    x0, _ = build_target_state(model, batch)
    x0_pred = (x0 + 0.05 * torch.randn(x0.shape, generator=torch.Generator().manual_seed(1))).requires_grad_(True)
    ctx = model.encode(batch)
    total, _ = phnn_losses(model, batch, x0_pred, ctx.pooled)
    total.backward()
    assert float(model.phnn.accel_mlp[0].weight.grad.abs().sum()) > 0
    path_grad = 0.0 if x0_pred.grad is None else float(x0_pred.grad.abs().sum())
    assert (path_grad > 0) == path_gradient
