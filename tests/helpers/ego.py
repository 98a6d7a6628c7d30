"""A ``sample_plans`` test batch with the ego alone (nuPlan's Pacifica box) and a cone put ahead of it."""
from __future__ import annotations

import torch

from nuplan_pidimt.schema import AgentChannel, StaticChannel

EGO_W, EGO_L, OFFSET = 2.297, 5.176, 1.461  # nuPlan's Pacifica; rear axle -> centre [m]


def lone_ego(batch, speed_mps=None):
    """A sample_plans test batch with the ego alone (heading +x, nuPlan's Pacifica box; its speed if given)."""
    batch["agents_past"][:, 0, -1, AgentChannel.COS:AgentChannel.SIN + 1] = torch.tensor([1.0, 0.0])
    batch["agents_past"][:, 0, -1, AgentChannel.WIDTH] = EGO_W
    batch["agents_past"][:, 0, -1, AgentChannel.LENGTH] = EGO_L
    if speed_mps is not None:
        batch["agents_past"][:, 0, -1, AgentChannel.VX] = speed_mps
        batch["agents_past"][:, 0, -1, AgentChannel.VY] = 0.0
    batch["agents_past"][:, 1:] = 0.0
    batch["agents_past_mask"][:, 1:] = False
    batch["static_objects_mask"][:] = False
    return batch


def put_cone(batch, x_m: float) -> None:
    """Static object 0 of every sample: a 0.5 m cone at (x_m, 0)."""
    batch["static_objects"][:, 0, :] = 0.0
    batch["static_objects"][:, 0, StaticChannel.X] = x_m
    batch["static_objects"][:, 0, StaticChannel.COS] = 1.0
    batch["static_objects"][:, 0, StaticChannel.WIDTH] = 0.5
    batch["static_objects"][:, 0, StaticChannel.LENGTH] = 0.5
    batch["static_objects_mask"][:, 0] = True
