"""The ``sample_plans`` tests' tiny configuration, stand-in network (PiDiMT's interface with a chosen denoiser) and
batch."""
from __future__ import annotations

import dataclasses
from typing import Callable, List

import torch
from torch import nn

from nuplan_pidimt.config import FeatureConfig, PHNNConfig, get_preset
from nuplan_pidimt.model.normalizer import StateNormalizer
from nuplan_pidimt.model.pidimt import SceneContext
from nuplan_pidimt.physics.phnn import PortHamiltonianGuidance
from nuplan_pidimt.schema import agent_valid_now, random_batch

FEAT = FeatureConfig(past_frames=6, future_steps=12, num_neighbors=3, num_predicted_neighbors=2, num_static_objects=1,
                     num_lanes=2, lane_points=2, num_route_lanes=1)
D = 8


def tiny_cfg(phnn: bool = True, learned: bool = False):
    return dataclasses.replace(get_preset("small"), features=FEAT, d_model=16, num_heads=2, encoder_depth=1,
                               mixer_depth=1, decoder_depth=1,
                               phnn=PHNNConfig(enabled=phnn, num_steps=4, hidden_dim=8, learned_hamiltonian=learned))


class StandIn(nn.Module):
    """PiDiMT's interface with a chosen denoiser ``fn(x_t, t)``; counts encoder and denoiser calls."""

    def __init__(self, cfg, fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor]) -> None:
        super().__init__()
        self.cfg = cfg
        self.normalizer = StateNormalizer()
        self.phnn = PortHamiltonianGuidance(cfg.phnn, cfg.features, D) if cfg.phnn.enabled else None
        self.fn = fn
        self.encode_calls = 0
        self.inputs: List[torch.Tensor] = []

    def encode(self, batch) -> SceneContext:
        self.encode_calls += 1
        b = batch["agents_past"].shape[0]
        return SceneContext(memory=torch.zeros(b, 1, D), memory_mask=torch.ones(b, 1, dtype=torch.bool),
                            route=torch.zeros(b, D), pooled=torch.ones(b, D) * 0.1,
                            agent_valid=agent_valid_now(batch)[:, :self.cfg.features.num_decoded_agents])

    def denoise(self, x_t, t, ctx):
        self.inputs.append(x_t.clone())
        return self.fn(x_t, t)


def make_batch(seed: int = 0, b: int = 3):
    batch = random_batch(FEAT, b, generator=torch.Generator().manual_seed(seed), with_targets=False)
    batch["agents_past_mask"][:, 1, -1] = True
    batch["agents_past_mask"][0, 2, -1] = False  # neighbour 2 of sample 0 invalid now
    batch["agents_past"][0, 2, -1] = 0.0
    return batch
