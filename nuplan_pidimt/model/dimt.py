"""The Diffusion Mamba Transformer (DiMT) block and the decoder's final layer (paper Sec. IV-A, Fig. 2).

A block runs its sub-paths in ``cfg.block_order`` (paper order: mamba -> self_attn -> gated_mlp -> cross_attn
-> moe). Every sub-path i is pre-LayerNorm, modulated and gated, and residual::

    h = LN(x) * (1 + scale_i(y)) + shift_i(y)
    x = x + r * gate_i(y) * SubPath_i(h)          r = 1, or 1 / sqrt(layer + 1) if residual_scale_depth

ONE adaLN modulation head per block, ``SiLU -> Linear(d, 3 d n_subpaths)``, turns the conditioning vector y
into (shift, scale, gate) for all its sub-paths (the paper's "single adaptive LayerNorm-style modulation
head"). Sub-path kinds:

* ``mamba``      selective SSM over the agent-token axis (ego first, neighbours nearest first), masked
* ``self_attn``  multi-head self-attention among decoder tokens, invalid agents masked as keys
* ``gated_mlp``  SwiGLU-style MLP
* ``cross_attn`` queries = trajectory tokens, keys/values = scene memory + route tokens (key padding masked)
* ``moe``        hybrid mixture of experts (:mod:`nuplan_pidimt.model.moe`), invalid agents not routed
* ``mlp``        dense GELU MLP (the MoE-off ablation)

Glossary: B batch, N decoded agent tokens, M memory tokens, d width.
"""
from __future__ import annotations

import math
from typing import Optional

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from nuplan_pidimt.config import ModelConfig
from nuplan_pidimt.model.layers import MLP, Attention, GatedMLP
from nuplan_pidimt.model.mamba import Mamba
from nuplan_pidimt.model.moe import HybridMoE


def _modulate(x: Tensor, shift: Tensor, scale: Tensor) -> Tensor:
    """adaLN: x [B, N, d] with per-sample shift / scale [B, d]."""
    return x * (1.0 + scale.unsqueeze(1)) + shift.unsqueeze(1)


class DiMTBlock(nn.Module):
    """One DiMT block; ``forward(x [B, N, d], y [B, d], memory [B, M, d], memory_mask [B, M], token_mask [B, N])``.

    :param cfg: the model config (width, heads, block order, Mamba / MoE settings).
    :param layer_idx: 0-based depth, used by ``residual_scale_depth``.
    """

    def __init__(self, cfg: ModelConfig, layer_idx: int = 0) -> None:
        super().__init__()
        d = cfg.d_model
        hidden = int(d * cfg.mlp_ratio)
        self.kinds = tuple(cfg.block_order)
        self.norms = nn.ModuleList(nn.LayerNorm(d, elementwise_affine=False, eps=1e-6) for _ in self.kinds)
        paths = []
        for kind in self.kinds:
            if kind == "mamba":
                m = cfg.mamba
                paths.append(Mamba(d, d_state=m.d_state, d_conv=m.d_conv, expand=m.expand,
                                   dt_rank=m.dt_rank if m.dt_rank > 0 else "auto",
                                   backend=m.scan_backend))
            elif kind in ("self_attn", "cross_attn"):
                paths.append(Attention(d, cfg.num_heads, dropout=cfg.dropout))
            elif kind == "gated_mlp":
                # SwiGLU hidden width 2/3 of the dense MLP's keeps the parameter count comparable
                paths.append(GatedMLP(d, max(1, int(round(hidden * 2 / 3))), cfg.dropout))
            elif kind == "moe":
                paths.append(HybridMoE(d, cfg.moe))
            elif kind == "mlp":
                paths.append(MLP(d, hidden, d, cfg.dropout))
            else:  # config validation makes this unreachable
                raise ValueError(f"unknown DiMT sub-path kind {kind!r}")
        self.paths = nn.ModuleList(paths)
        self.adaLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(d, 3 * d * len(self.kinds)))
        # adaLN-Zero: the modulation head starts at exactly zero, so shift = scale = gate = 0 for every
        # sub-path and the block is the identity at initialisation (DiT, Peebles & Xie 2023); gates then grow.
        nn.init.zeros_(self.adaLN_modulation[-1].weight)
        nn.init.zeros_(self.adaLN_modulation[-1].bias)
        self.residual_scale = 1.0 / math.sqrt(layer_idx + 1) if cfg.residual_scale_depth else 1.0
        # constant added to the head's output: 1 on every "scale" slot (so the chunks are shift, 1 + scale,
        # r * gate ... with one add), r = residual_scale folded into the gates
        offset = torch.zeros(3, len(self.kinds), d)
        offset[1] = 1.0
        factor = torch.ones(3, len(self.kinds), d)
        factor[2] = self.residual_scale
        self.register_buffer("_mod_offset", offset.transpose(0, 1).reshape(-1), persistent=False)
        self.register_buffer("_mod_factor", factor.transpose(0, 1).reshape(-1), persistent=False)

    def precompute_memory(self, memory: Tensor) -> Optional[Tensor]:
        """Cross-attention keys / values of the scene memory [B, M, d] -> [2, B, H, M, hd] (None if no
        cross-attention). The memory is fixed during a sample call, so the sampler's steps can share this."""
        for kind, path in zip(self.kinds, self.paths):
            if kind == "cross_attn":
                return path.project_kv(memory)
        return None

    def forward(self, x: Tensor, y: Tensor, memory: Tensor, memory_mask: Tensor,
                token_mask: Optional[Tensor] = None, memory_kv: Optional[Tensor] = None,
                token_bias: Optional[Tensor] = None, memory_bias: Optional[Tensor] = None) -> Tensor:
        """:param memory_kv: optional :meth:`precompute_memory` of ``memory`` (same result, cheaper).
        :param token_bias: / :param memory_bias: optional :func:`~nuplan_pidimt.model.layers.attention_bias`
        of ``token_mask`` / ``memory_mask``, shared by all blocks of a call (same result, cheaper)."""
        mods = self.modulation(y).unsqueeze(1).chunk(3 * len(self.kinds), dim=-1)  # 3 n x [B, 1, d]
        for i, (kind, norm, path) in enumerate(zip(self.kinds, self.norms, self.paths)):
            shift, one_plus_scale, gate = mods[3 * i], mods[3 * i + 1], mods[3 * i + 2]
            h = torch.addcmul(shift, norm(x), one_plus_scale)  # adaLN: LN(x) * (1 + scale) + shift, [B, N, d]
            if kind == "mamba":
                out = path(h, mask=token_mask)
            elif kind == "self_attn":
                out = path(h, key_mask=token_mask, attn_bias=token_bias)
            elif kind == "cross_attn":
                out = path(h, context=memory, key_mask=memory_mask, kv=memory_kv, attn_bias=memory_bias)
            elif kind == "moe":
                out = path(h, mask=token_mask)
            else:
                out = path(h)
            x = torch.addcmul(x, gate, out)  # x + r * gate * SubPath(h), [B, N, d]
        return x


    def modulation(self, y: Tensor) -> Tensor:
        """(shift, 1 + scale, r * gate) of every sub-path from the conditioning vector y [..., d] -> [..., 3 n d]
        (one GEMM; :meth:`forward` computes it per call, the sampler's fast path once for all its steps)."""
        return torch.addcmul(self._mod_offset, self.adaLN_modulation(y), self._mod_factor)

    def forward_inference(self, x: Tensor, mods: Tensor, memory_kv: Tensor, token_mask: Optional[Tensor],
                          token_bias: Optional[Tensor], memory_bias: Optional[Tensor]) -> Tensor:
        """:meth:`forward` for inference (no autograd graph) with the modulation precomputed (:meth:`modulation`
        of y, [B, 3 n d]) and the cross-attention keys / values cached (:meth:`precompute_memory`); Mamba and
        the MoE run their inference paths. Same function as :meth:`forward`, to float rounding."""
        chunks = mods.unsqueeze(1).chunk(3 * len(self.kinds), dim=-1)  # 3 n x [B, 1, d]
        d = x.shape[-1]
        for i, (kind, path) in enumerate(zip(self.kinds, self.paths)):
            h = torch.addcmul(chunks[3 * i], F.layer_norm(x, (d,), eps=1e-6), chunks[3 * i + 1])  # adaLN
            if kind == "mamba":
                out = path.forward_inference(h, mask=token_mask)
            elif kind == "self_attn":
                out = path(h, key_mask=token_mask, attn_bias=token_bias)
            elif kind == "cross_attn":
                out = path(h, kv=memory_kv, attn_bias=memory_bias)
            elif kind == "moe":
                out = path.forward_inference(h, mask=token_mask)
            else:
                out = path(h)
            x = torch.addcmul(x, chunks[3 * i + 2], out)  # x + r * gate * SubPath(h)
        return x


class FinalLayer(nn.Module):
    """adaLN-modulated LayerNorm + Linear back to the per-token trajectory; zero-initialised."""

    def __init__(self, d_model: int, d_out: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(d_model, elementwise_affine=False, eps=1e-6)
        self.adaLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(d_model, 2 * d_model))
        self.linear = nn.Linear(d_model, d_out)
        # adaLN-Zero for the output: zero modulation and a zero projection, so the untrained network
        # outputs exactly 0 (a neutral prediction in normalised units) instead of noise.
        for layer in (self.adaLN_modulation[-1], self.linear):
            nn.init.zeros_(layer.weight)
            nn.init.zeros_(layer.bias)

    def forward(self, x: Tensor, y: Tensor) -> Tensor:
        return self.forward_modulated(x, self.adaLN_modulation(y))

    def forward_modulated(self, x: Tensor, mods: Tensor) -> Tensor:
        """:meth:`forward` with the modulation ``adaLN_modulation(y)`` [B, 2 d] given (precomputed)."""
        shift, scale = mods.chunk(2, dim=-1)  # [B, d] each
        return self.linear(_modulate(self.norm(x), shift, scale))  # [B, N, d_out]
