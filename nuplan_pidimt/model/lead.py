"""The lead conditioning: what is ahead of the ego in its own corridor, as a few numbers for the condition y.

The network sees every neighbour and static object through the scene encoder, yet behind a stopped queue its
plans stop a fixed distance ahead of the *ego* rather than behind the *lead*: replanned every 0.1 s, that stop
point moves with the ego, which crawls into the car ahead (docs/design.md, "The lead conditioning"). This module
hands the decoder the anchor directly. From the physical batch (the frame of the features: along the route's
reference line in the route frame, straight ahead in the ego frame) it takes, at the current frame and at a few
look-ahead times (constant velocity), the nearest object whose footprint overlaps the ego's corridor ahead:

* the corridor: lateral offset from the ego's current ``y`` below half the ego's width + the object's half
  extent across the frame + ``CORRIDOR_MARGIN_M``;
* the gap: from the ego's rear axle (the frame's pose of the ego) to the object's near face along x, objects up
  to ``MAX_GAP_M``;
* per look-ahead time: whether there is a lead, its gap / ``GAP_SCALE_M`` (``MAX_GAP_M`` when none) and its
  speed along x / ``SPEED_SCALE_MPS`` (0 when none); then the ego's speed along x.

:class:`LeadEmbedding` maps them into the model width; its output layer starts at zero, so a network fine-tuned
with it starts from the network without it. Plain torch, no devkit types.
"""
from __future__ import annotations

from typing import Mapping, NamedTuple, Sequence

import torch
from torch import Tensor, nn

from nuplan_pidimt.model.layers import MLP
from nuplan_pidimt.schema import AgentChannel, StaticChannel

LOOKAHEAD_S = (0.0, 1.0, 2.0)  # [s] constant-velocity look-ahead times of the corridor test
CORRIDOR_MARGIN_M = 0.3  # [m] added to the half widths in the corridor test
MAX_GAP_M = 80.0  # [m] objects farther ahead are no lead (and the gap of "no lead")
GAP_SCALE_M = 20.0  # [m]
SPEED_SCALE_MPS = 10.0  # [m/s]


def lead_feature_dim(lookahead_s: Sequence[float] = LOOKAHEAD_S) -> int:
    return 3 * len(lookahead_s) + 1


def _half_extents(cos: Tensor, sin: Tensor, length_m: Tensor, width_m: Tensor):
    """Half extents of boxes along the frame's x and across it (the axis-aligned bounding box's halves)."""
    c, s = cos.abs(), sin.abs()
    return 0.5 * (c * length_m + s * width_m), 0.5 * (s * length_m + c * width_m)


class CorridorLead(NamedTuple):
    """The nearest object in the ego's corridor at one look-ahead time, per sample ([B] each)."""

    present: Tensor  # bool
    gap_m: Tensor  # [m] rear axle to the object's near face along x (MAX_GAP_M when none)
    speed_mps: Tensor  # [m/s] its velocity along x (0 when none)
    index: Tensor  # long, into [K neighbours, S static objects]: i < K is agents slot i + 1, else static slot i - K


def corridor_lead(batch: Mapping[str, Tensor], lookahead_s: float = 0.0) -> CorridorLead:
    """The nearest neighbour or static object overlapping the ego's corridor ahead (see the module docstring) of a
    physical batch, neighbours moved ``lookahead_s`` at their current velocity, static objects and the ego
    staying."""
    agents, agents_mask = batch["agents_past"], batch["agents_past_mask"]  # [B, A, V, 11], [B, A, V]
    ego = agents[:, 0, -1]  # [B, 11]
    nb = agents[:, 1:, -1]  # [B, K, 11]
    st, st_mask = batch["static_objects"], batch["static_objects_mask"]  # [B, S, 10], [B, S]
    x = torch.cat([nb[..., AgentChannel.X], st[..., StaticChannel.X]], dim=1)  # [B, K + S]
    y = torch.cat([nb[..., AgentChannel.Y], st[..., StaticChannel.Y]], dim=1)
    vx = torch.cat([nb[..., AgentChannel.VX], torch.zeros_like(st[..., StaticChannel.X])], dim=1)
    vy = torch.cat([nb[..., AgentChannel.VY], torch.zeros_like(st[..., StaticChannel.X])], dim=1)
    along, across = _half_extents(
        torch.cat([nb[..., AgentChannel.COS], st[..., StaticChannel.COS]], dim=1),
        torch.cat([nb[..., AgentChannel.SIN], st[..., StaticChannel.SIN]], dim=1),
        torch.cat([nb[..., AgentChannel.LENGTH], st[..., StaticChannel.LENGTH]], dim=1),
        torch.cat([nb[..., AgentChannel.WIDTH], st[..., StaticChannel.WIDTH]], dim=1))
    valid = torch.cat([agents_mask[:, 1:, -1], st_mask], dim=1)  # [B, K + S]
    dx = x + vx * lookahead_s - ego[:, AgentChannel.X, None]  # [B, K + S]
    dy = y + vy * lookahead_s - ego[:, AgentChannel.Y, None]
    gap = dx - along
    lead = (valid & (dy.abs() < 0.5 * ego[:, AgentChannel.WIDTH, None] + across + CORRIDOR_MARGIN_M) & (dx > 0)
            & (gap < MAX_GAP_M))
    gap = torch.where(lead, gap.clamp(min=0.0), torch.full_like(gap, MAX_GAP_M))
    best_gap, idx = gap.min(dim=1)  # [B]
    present = lead.any(dim=1)
    speed = torch.where(present, vx.gather(1, idx[:, None])[:, 0], torch.zeros_like(best_gap))
    return CorridorLead(present, best_gap, speed, torch.where(present, idx, torch.zeros_like(idx)))


def lead_state(batch: Mapping[str, Tensor], lookahead_s: Sequence[float] = LOOKAHEAD_S) -> Tensor:
    """The lead features [B, 3 H + 1] of a physical batch (:mod:`nuplan_pidimt.schema`; H look-ahead times).

    Neighbours move at their current velocity, static objects stay; the ego stays at its current pose (the gap
    is the room the ego has, now and as the others move)."""
    out = []
    for h in lookahead_s:
        lead = corridor_lead(batch, h)
        out += [lead.present.to(lead.gap_m.dtype), lead.gap_m / GAP_SCALE_M, lead.speed_mps / SPEED_SCALE_MPS]
    out.append(batch["agents_past"][:, 0, -1, AgentChannel.VX] / SPEED_SCALE_MPS)
    return torch.stack(out, dim=1)


class LeadEmbedding(nn.Module):
    """:func:`lead_state` -> [B, d] for the condition y; zero at initialisation (its output layer is zero)."""

    def __init__(self, d_model: int, hidden: int, dropout: float = 0.0,
                 lookahead_s: Sequence[float] = LOOKAHEAD_S) -> None:
        super().__init__()
        self.lookahead_s = tuple(float(h) for h in lookahead_s)
        self.mlp = MLP(lead_feature_dim(self.lookahead_s), hidden, d_model, dropout)
        nn.init.zeros_(self.mlp.fc2.weight)
        nn.init.zeros_(self.mlp.fc2.bias)

    def forward(self, batch: Mapping[str, Tensor]) -> Tensor:
        return self.mlp(lead_state(batch, self.lookahead_s))
