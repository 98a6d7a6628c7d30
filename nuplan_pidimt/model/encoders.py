"""Scene encoders (paper Sec. IV-A, after Diffusion Planner): modality Mixer encoders + self-attention fusion.

Pipeline (inputs already normalised by :class:`~nuplan_pidimt.model.normalizer.StateNormalizer`)::

    agents  [B, A, V, 11] --Mixer over frames--> [B, A, d] (+ type emb; ego token += ego-dynamics emb)
    static  [B, S, 10]    --MLP---------------> [B, S, d] (+ type emb)
    lanes   [B, L, P, 12] --Mixer over points--> [B, L, d] (+ traffic-light emb + speed-limit / unknown token)
    each token += Linear(7-d positional-semantic vector: x, y, cos, sin, one-hot(agent, static, lane))
    fusion: encoder_depth pre-LN self-attention blocks over the A + S + L tokens (key padding mask)
    route   [B, R, P, 12] --Mixer over points--> [B, R, d] route tokens (+ lane pos-emb); masked mean -> [B, d]
    lead    (ModelConfig.lead_conditioning) the nearest object in the ego's corridor -> [B, d], added to the
            route vector (nuplan_pidimt.model.lead)

Masking: inside a Mixer encoder the unobserved frames / points are zeroed before every token-mixing step and
after it, and pooling is a masked mean, so a valid token's encoding depends only on its own valid rows. A token
whose element is padded (agent invalid at the current frame, static / lane slot empty) is masked as attention
key and its output is zeroed. The ego's own history is agent 0 (Diffusion Planner dropped it; PHNN needs it).

Ego-state dropout (``ModelConfig.ego_state_dropout``, training only): for a random subset of the batch the ego
token is built without the ego's kinematic state: its past frames are masked as unobserved, its current
velocity channels are set to the normalised neutral value 0 and the ego-dynamics embedding is dropped. The
current pose (the frame origin), size and type stay. The decoder must then read the plan from the scene, not
only extrapolate the ego's own motion. With ``ModelConfig.ego_kinematics = False`` every sample, in training and
in planning, is built so (Diffusion Planner's network sees the ego's current pose only).

Glossary: B batch, A = 1 + K agents, V past frames, S static objects, L lanes, R route lanes, P lane points,
d width.
"""
from __future__ import annotations

from typing import Dict, Optional, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from nuplan_pidimt.config import ModelConfig
from nuplan_pidimt.model.layers import MLP, Attention, masked_mean
from nuplan_pidimt.model.lead import LeadEmbedding
from nuplan_pidimt.schema import AgentChannel, EgoChannel, LaneChannel, StaticChannel

AGENT_KINEMATIC = slice(AgentChannel.X, AgentChannel.LENGTH + 1)  # 8 kinematic channels
AGENT_TYPE = slice(AgentChannel.VEHICLE, AgentChannel.BICYCLE + 1)  # 3-way one-hot
STATIC_GEOMETRY = slice(StaticChannel.X, StaticChannel.LENGTH + 1)  # 6
STATIC_TYPE = slice(StaticChannel.CZONE_SIGN, StaticChannel.GENERIC + 1)  # 4-way one-hot
LANE_GEOMETRY = slice(LaneChannel.X, LaneChannel.RIGHT_DY + 1)  # 8
LANE_LIGHT = slice(LaneChannel.TL_GREEN, LaneChannel.TL_UNKNOWN + 1)  # 4-way one-hot
EGO_DYNAMICS = slice(EgoChannel.VX, EgoChannel.YAW_RATE + 1)  # vx, vy, ax, ay, steering, yaw rate
MODALITY_AGENT, MODALITY_STATIC, MODALITY_LANE = 0, 1, 2
# Mixer widths relative to d, as Diffusion Planner's encoders (channels MLP 128 and tokens MLP 64 at d = 192):
# lean enough that the encoder costs a fraction of a 10-step planning call on a 2-core CPU.
MIXER_CHANNEL_RATIO = 2.0 / 3.0
MIXER_TOKEN_HIDDEN = 64
# Inference fast path: a Mixer encoder of many elements (a crowd of agents) runs in chunks of about this many
# rows (elements x frames / points), so that its [rows, d] and [elements, d, token hidden] intermediates stay in
# cache; the elements are independent, so the encodings are the same (bit for bit, measured). Measured on the
# loaded 2-core CPU (1 thread), base, 301 agents: 187 ms whole, 112 ms in chunks of 64 agents (1,344 rows).
MIXER_CHUNK_ROWS = 1344


def _mask_rows(x: Tensor, mask: Tensor) -> Tensor:
    return x * mask.to(x.dtype).unsqueeze(-1)


def _token_mix(mlp: MLP, h: Tensor, fast: bool) -> Tensor:
    """The token-mixing MLP across the P rows of h [B', P, C] -> [B', P, C]: ``mlp`` on ``h`` transposed, or
    (``fast``, inference) the same two layers as batched matmuls from the left, with no transposed copies."""
    if not fast:
        return mlp(h.transpose(1, 2)).transpose(1, 2)
    n = h.shape[0]
    g = F.gelu(torch.baddbmm(mlp.fc1.bias[:, None], mlp.fc1.weight.expand(n, -1, -1), h))  # [B', hidden, C]
    return torch.baddbmm(mlp.fc2.bias[:, None], mlp.fc2.weight.expand(n, -1, -1), g)  # [B', P, C]


class MixerBlock(nn.Module):
    """Token-mixing MLP (across the P rows) + channel-mixing MLP, each pre-LN and residual, rows masked."""

    def __init__(self, num_tokens: int, dim: int, token_hidden: int, channel_hidden: int, dropout: float) -> None:
        super().__init__()
        self.norm_token = nn.LayerNorm(dim)
        self.token_mlp = MLP(num_tokens, token_hidden, num_tokens, dropout)
        self.norm_channel = nn.LayerNorm(dim)
        self.channel_mlp = MLP(dim, channel_hidden, dim, dropout)

    def forward(self, x: Tensor, mask: Tensor, fast: bool = False) -> Tensor:
        """:param x: [B', P, C]. :param mask: [B', P] bool. :param fast: token mixing without transposes
        (inference, the same function). :returns: [B', P, C], masked rows zero."""
        h = _mask_rows(self.norm_token(x), mask)  # padded rows enter no token mix
        x = x + _mask_rows(_token_mix(self.token_mlp, h, fast), mask)  # [B', P, C]
        x = x + _mask_rows(self.channel_mlp(self.norm_channel(x)), mask)
        return x


class MixerEncoder(nn.Module):
    """Channel MLP + token MLP pre-projections, ``depth`` Mixer blocks, LayerNorm, masked mean pool.

    ``[B', P, C_in]`` (rows masked by ``[B', P]``) -> ``[B', d]``.
    """

    def __init__(self, in_channels: int, num_tokens: int, d_model: int, depth: int, dropout: float) -> None:
        super().__init__()
        hidden = max(8, int(round(d_model * MIXER_CHANNEL_RATIO)))
        self.channel_pre = MLP(in_channels, hidden, d_model, dropout)
        self.token_pre = MLP(num_tokens, MIXER_TOKEN_HIDDEN, num_tokens, dropout)
        self.blocks = nn.ModuleList(MixerBlock(num_tokens, d_model, MIXER_TOKEN_HIDDEN, hidden, dropout)
                                    for _ in range(depth))
        self.norm = nn.LayerNorm(d_model)
        self.out = MLP(d_model, hidden, d_model, dropout)

    def forward(self, x: Tensor, mask: Tensor, element_mask: Optional[Tensor] = None, fast: bool = False) -> Tensor:
        """:param x: [B', P, C_in]. :param mask: [B', P] valid rows. :param element_mask: [B'] elements to
        encode (on CPU the others get 0 without being computed, so padding costs nothing; on CUDA all rows are
        computed for static shapes and the caller masks padded elements). :param fast: the inference path
        (no autograd): elements in chunks of about :data:`MIXER_CHUNK_ROWS` rows on CPU, token mixing without
        transposes (:func:`_token_mix`); the same encodings to float rounding. :returns: [B', d]."""
        if element_mask is not None and not x.is_cuda:  # CUDA keeps static shapes: compute all, pool masks them
            idx = element_mask.nonzero(as_tuple=True)[0]
            out = x.new_zeros(x.shape[0], self.norm.normalized_shape[0])
            if idx.numel() == 0:
                return out
            return out.index_copy(0, idx, self.forward(x.index_select(0, idx), mask.index_select(0, idx),
                                                       fast=fast))
        step = max(1, MIXER_CHUNK_ROWS // max(1, x.shape[1]))
        if fast and not x.is_cuda and x.shape[0] > step:
            return torch.cat([self.forward(x[i:i + step], mask[i:i + step], fast=True)
                              for i in range(0, x.shape[0], step)])
        h = _mask_rows(self.channel_pre(x), mask)  # [B', P, d]
        h = _mask_rows(_token_mix(self.token_pre, h, fast), mask)  # [B', P, d]
        for block in self.blocks:
            h = block(h, mask, fast)
        pooled = masked_mean(self.norm(h), mask, dim=1)  # [B', d]
        return self.out(pooled)


class LaneEncoder(nn.Module):
    """Polylines ``[B, L, P, 12]`` -> ``[B, L, d]``: Mixer over points + traffic-light (+ speed-limit) embeddings.

    The speed limit (normalised [m/s]) is embedded linearly where the lane has one; lanes without a limit get a
    learned "unknown limit" token instead.
    """

    def __init__(self, cfg: ModelConfig, use_speed_limit: bool) -> None:
        super().__init__()
        d = cfg.d_model
        self.mixer = MixerEncoder(LANE_GEOMETRY.stop - LANE_GEOMETRY.start, cfg.features.lane_points, d,
                                  cfg.mixer_depth, cfg.dropout)
        self.light_emb = nn.Linear(LANE_LIGHT.stop - LANE_LIGHT.start, d, bias=False)
        self.use_speed_limit = use_speed_limit
        if use_speed_limit:
            self.speed_emb = nn.Linear(1, d)
            self.unknown_speed_token = nn.Parameter(torch.zeros(d))
            nn.init.normal_(self.unknown_speed_token, std=0.02)

    def forward(self, lanes: Tensor, lane_mask: Tensor, speed_limit: Optional[Tensor] = None,
                has_speed_limit: Optional[Tensor] = None, fast: bool = False) -> Tensor:
        b, n, p, _ = lanes.shape
        point_mask = lane_mask.unsqueeze(-1).expand(b, n, p).reshape(b * n, p)  # every point of a real lane
        h = self.mixer(lanes[..., LANE_GEOMETRY].reshape(b * n, p, -1), point_mask,
                       element_mask=lane_mask.reshape(b * n), fast=fast).view(b, n, -1)  # [B, L, d]
        h = h + self.light_emb(lanes[..., LANE_LIGHT].mean(dim=2))  # mean one-hot over points -> [B, L, d]
        if self.use_speed_limit:
            known = self.speed_emb(speed_limit.unsqueeze(-1))  # [B, L, d]
            has = has_speed_limit.unsqueeze(-1)
            h = h + torch.where(has, known, self.unknown_speed_token.expand_as(known))
        return _mask_rows(h, lane_mask)


class FusionBlock(nn.Module):
    """Pre-LN self-attention + MLP, both residual, with a key padding mask."""

    def __init__(self, d_model: int, num_heads: int, mlp_ratio: float, dropout: float) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(d_model)
        self.attn = Attention(d_model, num_heads, dropout=dropout)
        self.norm2 = nn.LayerNorm(d_model)
        self.mlp = MLP(d_model, int(d_model * mlp_ratio), d_model, dropout)

    def forward(self, x: Tensor, mask: Tensor) -> Tensor:
        x = x + self.attn(self.norm1(x), key_mask=mask)  # [B, M, d]
        return x + self.mlp(self.norm2(x))


def _lane_pose(lanes_phys: Tensor, lanes_norm: Tensor) -> Tensor:
    """Representative pose of each lane: (x, y) of its middle point (normalised), unit direction there."""
    mid = lanes_phys.shape[2] // 2
    direction = lanes_phys[:, :, mid, LaneChannel.DX:LaneChannel.DY + 1]  # [B, L, 2] physical dx, dy
    norm = direction.norm(dim=-1, keepdim=True)
    unit = torch.where(norm > 1e-6, direction / norm.clamp_min(1e-6),
                       torch.tensor([1.0, 0.0], dtype=direction.dtype, device=direction.device))
    return torch.cat([lanes_norm[:, :, mid, LaneChannel.X:LaneChannel.Y + 1], unit], dim=-1)  # [B, L, 4]


def _pos_semantic(pose: Tensor, modality: int) -> Tensor:
    """7-d positional-semantic vector: pose (x, y, cos, sin) + one-hot modality (agent, static, lane)."""
    one_hot = torch.zeros(pose.shape[:-1] + (3,), dtype=pose.dtype, device=pose.device)
    one_hot[..., modality] = 1.0
    return torch.cat([pose, one_hot], dim=-1)


class SceneEncoder(nn.Module):
    """All modality encoders + the fusion encoder; see the module docstring."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        d, f = cfg.d_model, cfg.features
        hidden = int(d * cfg.mlp_ratio)
        self.agent_mixer = MixerEncoder(AGENT_KINEMATIC.stop - AGENT_KINEMATIC.start, f.past_frames, d,
                                        cfg.mixer_depth, cfg.dropout)
        self.agent_type_emb = nn.Linear(AGENT_TYPE.stop - AGENT_TYPE.start, d, bias=False)
        self.ego_dynamics = MLP(EGO_DYNAMICS.stop - EGO_DYNAMICS.start, hidden, d, cfg.dropout)
        self.static_mlp = MLP(STATIC_GEOMETRY.stop - STATIC_GEOMETRY.start, hidden, d, cfg.dropout)
        self.static_type_emb = nn.Linear(STATIC_TYPE.stop - STATIC_TYPE.start, d, bias=False)
        self.lane_encoder = LaneEncoder(cfg, use_speed_limit=True)
        self.route_encoder = LaneEncoder(cfg, use_speed_limit=False)
        self.route_out = MLP(d, hidden, d, cfg.dropout)
        self.lead = LeadEmbedding(d, hidden, cfg.dropout) if cfg.lead_conditioning else None
        self.pos_emb = nn.Linear(7, d)
        self.fusion = nn.ModuleList(FusionBlock(d, cfg.num_heads, cfg.mlp_ratio, cfg.dropout)
                                    for _ in range(cfg.encoder_depth))
        self.fusion_norm = nn.LayerNorm(d)
        self.ego_state_dropout = cfg.ego_state_dropout
        self.ego_kinematics = cfg.ego_kinematics

    def _drop_ego_state(self, agents: Tensor, frame_mask: Tensor, every_sample: bool = False
                        ) -> Tuple[Tensor, Tensor, Tensor]:
        """Ego-state dropout (see the module docstring) on normalised agents [B, A, V, 11] and masks [B, A, V];
        ``every_sample``: for all of them (``ModelConfig.ego_kinematics = False``), no random draw.

        :returns: agents, frame_mask (copies where changed) and keep [B] (1.0 = ego state kept, 0.0 = dropped).
        """
        if every_sample:
            drop = torch.ones(agents.shape[0], dtype=torch.bool, device=agents.device)  # [B]
        else:
            drop = torch.rand(agents.shape[0], device=agents.device) < self.ego_state_dropout  # [B]
        agents, frame_mask = agents.clone(), frame_mask.clone()
        frame_mask[:, 0, :-1] &= ~drop[:, None]  # ego past frames -> unobserved
        vel = agents[:, 0, -1, AgentChannel.VX:AgentChannel.VY + 1]
        agents[:, 0, -1, AgentChannel.VX:AgentChannel.VY + 1] = torch.where(drop[:, None], torch.zeros_like(vel), vel)
        return agents, frame_mask, (~drop).to(agents.dtype)

    def forward(self, raw: Dict[str, Tensor], norm: Dict[str, Tensor], fast: bool = False
                ) -> Tuple[Tensor, Tensor, Tensor, Tensor]:
        """:param raw: the physical batch (used only for lane directions). :param norm: normalised batch.
        :param fast: the inference path of the Mixer encoders (:meth:`MixerEncoder.forward`; the same encodings).

        :returns: memory [B, M, d] (fused A + S + L tokens then R route tokens), memory_mask [B, M],
            route [B, d], agent_valid [B, A].
        """
        agents, frame_mask = norm["agents_past"], norm["agents_past_mask"]  # [B, A, V, 11], [B, A, V]
        b, a, v, _ = agents.shape
        keep_ego_state = None
        if not self.ego_kinematics:
            agents, frame_mask, keep_ego_state = self._drop_ego_state(agents, frame_mask, every_sample=True)
        elif self.training and self.ego_state_dropout > 0:
            agents, frame_mask, keep_ego_state = self._drop_ego_state(agents, frame_mask)
        agent_valid = frame_mask[:, :, -1]  # [B, A] current-state validity
        # 1. agents: Mixer over the observed frames, type embedding of the current frame
        h_agent = self.agent_mixer(agents[..., AGENT_KINEMATIC].reshape(b * a, v, -1), frame_mask.reshape(b * a, v),
                                   element_mask=agent_valid.reshape(b * a), fast=fast).view(b, a, -1)  # [B, A, d]
        h_agent = h_agent + self.agent_type_emb(agents[:, :, -1, AGENT_TYPE])
        ego_dyn = self.ego_dynamics(norm["ego_current"][:, EGO_DYNAMICS])  # [B, d] real ego dynamics input
        if keep_ego_state is not None:
            ego_dyn = ego_dyn * keep_ego_state[:, None]
        h_agent = torch.cat([h_agent[:, :1] + ego_dyn[:, None], h_agent[:, 1:]], dim=1)
        h_agent = h_agent + self.pos_emb(_pos_semantic(agents[:, :, -1, 0:4], MODALITY_AGENT))
        # 2. static objects
        static, static_mask = norm["static_objects"], norm["static_objects_mask"]  # [B, S, 10], [B, S]
        h_static = self.static_mlp(static[..., STATIC_GEOMETRY]) + self.static_type_emb(static[..., STATIC_TYPE])
        h_static = h_static + self.pos_emb(_pos_semantic(static[..., 0:4], MODALITY_STATIC))
        # 3. lanes
        lane_mask = norm["lanes_mask"]
        h_lane = self.lane_encoder(norm["lanes"], lane_mask, norm["lanes_speed_limit"],
                                   norm["lanes_has_speed_limit"] & lane_mask, fast=fast)  # [B, L, d]
        h_lane = h_lane + self.pos_emb(_pos_semantic(_lane_pose(raw["lanes"], norm["lanes"]), MODALITY_LANE))
        # 4. fusion over all scene tokens (padded tokens masked as keys, zeroed as outputs)
        tokens = torch.cat([h_agent, h_static, h_lane], dim=1)  # [B, A + S + L, d]
        mask = torch.cat([agent_valid, static_mask, lane_mask], dim=1)  # [B, A + S + L]
        tokens = _mask_rows(tokens, mask)
        for block in self.fusion:
            tokens = _mask_rows(block(tokens, mask), mask)
        tokens = _mask_rows(self.fusion_norm(tokens), mask)
        # 5. route lanes: tokens for cross-attention and one pooled route vector for the condition y
        route_mask = norm["route_lanes_mask"]
        h_route = self.route_encoder(norm["route_lanes"], route_mask, fast=fast)  # [B, R, d]
        h_route = _mask_rows(h_route + self.pos_emb(_pos_semantic(
            _lane_pose(raw["route_lanes"], norm["route_lanes"]), MODALITY_LANE)), route_mask)
        route = self.route_out(masked_mean(h_route, route_mask, dim=1))  # [B, d]
        if self.lead is not None:  # 6. the lead in the ego's corridor, from the physical batch
            route = route + self.lead(raw)
        memory = torch.cat([tokens, h_route], dim=1)  # [B, M, d]
        memory_mask = torch.cat([mask, route_mask], dim=1)  # [B, M]
        return memory, memory_mask, route, agent_valid
