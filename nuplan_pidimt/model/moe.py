"""Hybrid mixture of experts (paper Sec. IV-A): top-k routed shallow experts + always-on deep experts.

Per token x (width d)::

    logits = W_g x + noise,  noise ~ N(0, (gate_noise_std * (1 - progress))^2)  in training, 0 in eval
    (w_1..w_k, e_1..e_k) = softmax over the top-k logits (renormalised among the k selected)
    routed = sum_j w_j * Shallow_{e_j}(x)                     shallow = 1 hidden layer (GELU)
    always = mean_i Deep_i(x)                                 deep = ``deep_layers`` hidden layers (GELU)
    out    = routed + always

Reading of the paper: "top-k routed shallow experts with always-on deeper experts whose outputs are averaged"
is taken as *the deep experts' outputs are averaged among themselves* and added to the routed mixture (the
routed part is already a convex combination). No auxiliary balancing loss; the annealed gate noise gives early
exploration. The per-expert load (fraction of valid tokens routed to each shallow expert; sums to k) of the last
forward is kept in :attr:`HybridMoE.last_expert_load` for logging.

Expert weights are stacked, one parameter tensor per layer over experts. Two dispatch paths give the same
result (tested forward and backward): ``index`` gathers each expert's tokens (cheap on CPU) and ``dense``
computes every expert on every token and combines with the sparse top-k weights (static shapes, good on GPU).
``auto`` = dense on CUDA; on CPU index, except for small workloads (tokens x d x hidden x experts <=
:data:`DENSE_CPU_MAX_MACS`, e.g. batch-1 planning: 11 tokens), where the per-expert gather overhead exceeds
the saved FLOPs. Measured on the 2-core CPU (``torch.set_num_threads(2)``, inference, ms): base (d=192)
11 tokens index 0.56 / dense 0.39, 704 tokens index 4.9 / dense 8.4; small (d=64) 704 tokens index 1.18 /
dense 1.01.

Glossary: T tokens (flattened), E shallow experts, G deep experts, H hidden width.
"""
from __future__ import annotations

import math
from typing import Optional, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from nuplan_pidimt.config import MoEConfig

DENSE_CPU_MAX_MACS = 32e6  # tokens * d * shallow hidden * experts below which ``auto`` uses dense on CPU


def _init_stacked(weight: Tensor, fan_in: int) -> None:
    bound = 1.0 / math.sqrt(fan_in)  # as nn.Linear's default (kaiming-uniform a=sqrt(5) gives this bound)
    nn.init.uniform_(weight, -bound, bound)


class HybridMoE(nn.Module):
    """Hybrid MoE feed-forward ``[..., d] -> [..., d]``; see the module docstring.

    :param d_model: token width d.
    :param cfg: expert counts, k, hidden ratios, gate noise, dispatch mode.
    """

    def __init__(self, d_model: int, cfg: MoEConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.d_model = d_model
        self.num_experts = cfg.num_shallow_experts
        self.num_deep = cfg.num_deep_experts
        self.top_k = cfg.top_k
        hs = max(1, int(round(cfg.shallow_hidden_ratio * d_model)))
        hd = max(1, int(round(cfg.deep_hidden_ratio * d_model)))
        e, g, nl = self.num_experts, self.num_deep, cfg.deep_layers
        self.gate = nn.Linear(d_model, e)
        # Stacked weights. Layout: first layers [E, hidden, d] (nn.Linear's out x in), last layers [E, hidden, d]
        # (in x out), so that flattening the expert axis into the hidden axis is a free view and the dense path
        # runs as plain GEMMs without copying weights.
        # shallow experts: d -> hs -> d
        self.shallow_w1 = nn.Parameter(torch.empty(e, hs, d_model))
        self.shallow_b1 = nn.Parameter(torch.zeros(e, hs))
        self.shallow_w2 = nn.Parameter(torch.empty(e, hs, d_model))
        self.shallow_b2 = nn.Parameter(torch.zeros(e, d_model))
        _init_stacked(self.shallow_w1, d_model)
        _init_stacked(self.shallow_w2, hs)
        # deep experts: d -> hd -> (hd -> hd) x (deep_layers - 1) -> d; hidden layers [G, n, hd_in, hd_out]
        self.deep_w_in = nn.Parameter(torch.empty(g, hd, d_model))
        self.deep_b_in = nn.Parameter(torch.zeros(g, hd))
        self.deep_w_hidden = nn.Parameter(torch.empty(g, max(nl - 1, 0), hd, hd))
        self.deep_b_hidden = nn.Parameter(torch.zeros(g, max(nl - 1, 0), hd))
        self.deep_w_out = nn.Parameter(torch.empty(g, hd, d_model))
        self.deep_b_out = nn.Parameter(torch.zeros(g, d_model))
        _init_stacked(self.deep_w_in, d_model)
        _init_stacked(self.deep_w_hidden, hd)
        _init_stacked(self.deep_w_out, hd)
        self.progress = 0.0  # training progress in [0, 1]; anneals the gate noise
        self.register_buffer("last_expert_load", torch.zeros(e), persistent=False)

    # --- control -----------------------------------------------------------------------------------------------
    def set_progress(self, p: float) -> None:
        """Set training progress p in [0, 1]; gate-noise std = gate_noise_std * (1 - p)."""
        p = float(p)
        if not 0.0 <= p <= 1.0:
            raise ValueError(f"training progress must be in [0, 1], got {p}")
        self.progress = p

    @property
    def gate_noise_scale(self) -> float:
        """Current std of the gate-logit noise (0 in eval mode)."""
        if not self.training:
            return 0.0
        return self.cfg.gate_noise_std * (1.0 - self.progress)

    def _dispatch_mode(self, x: Tensor, num_tokens: int) -> str:
        mode = self.cfg.dispatch
        if mode == "auto":
            if x.is_cuda:
                return "dense"
            macs = num_tokens * self.d_model * self.shallow_w1.shape[1] * self.num_experts
            return "dense" if macs <= DENSE_CPU_MAX_MACS else "index"
        return mode

    # --- routing -----------------------------------------------------------------------------------------------
    def route(self, x: Tensor) -> Tuple[Tensor, Tensor]:
        """Top-k routing of flattened tokens x [T, d] -> (indices [T, k] long, weights [T, k])."""
        logits = self.gate(x)  # [T, E]
        std = self.gate_noise_scale
        if std > 0:
            logits = logits + torch.randn_like(logits) * std  # annealed exploration noise
        top_logits, top_idx = logits.topk(self.top_k, dim=-1)  # [T, k]
        return top_idx, torch.softmax(top_logits, dim=-1)

    # --- experts -----------------------------------------------------------------------------------------------
    def _shallow_one(self, e: int, x: Tensor) -> Tensor:
        h = F.gelu(F.linear(x, self.shallow_w1[e], self.shallow_b1[e]))  # [t, hs]
        return h @ self.shallow_w2[e] + self.shallow_b2[e]  # [t, d]

    def _shallow_dense(self, x: Tensor, dense_w: Tensor) -> Tensor:
        """sum_e dense_w[t, e] * Shallow_e(x_t) for all experts at once: two GEMMs over the stacked weights."""
        e, hs, d = self.shallow_w1.shape
        h = F.gelu(F.linear(x, self.shallow_w1.view(e * hs, d), self.shallow_b1.view(-1)))  # [T, E hs]
        h = (h.view(-1, e, hs) * dense_w.unsqueeze(-1)).reshape(-1, e * hs)  # weight each expert's hidden units
        return h @ self.shallow_w2.reshape(e * hs, d) + dense_w @ self.shallow_b2  # [T, d]

    def _deep_mean(self, x: Tensor, batched: bool = True) -> Tensor:
        """mean_i Deep_i(x): first and last layers as single GEMMs over the stacked experts; ``batched=False``
        (one deep expert only) runs the hidden layers as plain GEMMs instead of a batched matmul."""
        if self.num_deep == 0:
            return torch.zeros_like(x)
        g, hd, d = self.deep_w_in.shape
        h = F.gelu(F.linear(x, self.deep_w_in.view(g * hd, d), self.deep_b_in.view(-1)))  # [T, G hd]
        if not batched and g == 1:
            for layer in range(self.deep_w_hidden.shape[1]):
                h = F.gelu(torch.addmm(self.deep_b_hidden[0, layer], h, self.deep_w_hidden[0, layer]))  # [T, hd]
        elif self.deep_w_hidden.shape[1] > 0:
            h = h.view(-1, g, hd).transpose(0, 1)  # [G, T, hd]
            for layer in range(self.deep_w_hidden.shape[1]):
                h = F.gelu(torch.baddbmm(self.deep_b_hidden[:, layer, None], h, self.deep_w_hidden[:, layer]))
            h = h.transpose(0, 1).reshape(-1, g * hd)  # [T, G hd]
        return (h @ self.deep_w_out.view(g * hd, d)) / g + self.deep_b_out.mean(0)  # averaged deep experts

    # --- forward -----------------------------------------------------------------------------------------------
    def forward(self, x: Tensor, mask: Optional[Tensor] = None) -> Tensor:
        """:param x: [..., d] tokens. :param mask: [...] bool, True = valid token (None = all valid).

        :returns: [..., d]; padded tokens get zero output and are excluded from routing and load statistics.
        """
        lead = x.shape[:-1]
        flat = x.reshape(-1, self.d_model)  # [T, d]
        if mask is not None and mask.shape != lead:
            raise ValueError(f"HybridMoE mask must have shape {tuple(lead)}, got {tuple(mask.shape)}")
        if self._dispatch_mode(x, flat.shape[0]) == "dense":
            return self._forward_dense(flat, mask).reshape(x.shape)
        return self._forward_index(flat, mask).reshape(x.shape)

    def forward_inference(self, x: Tensor, mask: Optional[Tensor] = None) -> Tensor:
        """:meth:`forward` for inference (eval mode, no autograd graph): the same output, without the load
        statistics (:attr:`last_expert_load` is left as it was) and, with one deep expert, its hidden layers as
        plain GEMMs. The index dispatch (large token counts on CPU) runs as in :meth:`forward`."""
        lead = x.shape[:-1]
        flat = x.reshape(-1, self.d_model)  # [T, d]
        if mask is not None and mask.shape != lead:
            raise ValueError(f"HybridMoE mask must have shape {tuple(lead)}, got {tuple(mask.shape)}")
        if self.training or self._dispatch_mode(x, flat.shape[0]) != "dense":
            return self.forward(x, mask)
        top_idx, top_w = self.route(flat)  # [T, k]
        dense_w = flat.new_zeros(flat.shape[0], self.num_experts).scatter_(1, top_idx, top_w)  # [T, E]
        out = self._shallow_dense(flat, dense_w) + self._deep_mean(flat, batched=self.num_deep != 1)  # [T, d]
        if mask is not None:
            out = out * mask.reshape(-1, 1).to(out.dtype)  # padded tokens: zero output
        return out.reshape(x.shape)

    def _forward_dense(self, flat: Tensor, mask: Optional[Tensor]) -> Tensor:
        """Static shapes: every expert on every token; padded tokens get zero weight and zero output."""
        valid = flat.new_ones(flat.shape[0]) if mask is None else mask.reshape(-1).to(flat.dtype)  # [T]
        top_idx, top_w = self.route(flat)  # [T, k]
        dense_w = torch.zeros(flat.shape[0], self.num_experts, dtype=top_w.dtype, device=flat.device)
        dense_w = dense_w.scatter(1, top_idx, top_w) * valid[:, None]  # [T, E], zero for unselected experts
        out = (self._shallow_dense(flat, dense_w) + self._deep_mean(flat)) * valid[:, None]  # [T, d]
        with torch.no_grad():
            counts = torch.zeros(self.num_experts, dtype=flat.dtype, device=flat.device)
            counts = counts.index_add(0, top_idx.reshape(-1), valid.repeat_interleave(self.top_k))
            self.last_expert_load = (counts / valid.sum().clamp_min(1.0)).to(self.last_expert_load)
        return out

    def _forward_index(self, flat: Tensor, mask: Optional[Tensor]) -> Tensor:
        """Gather the valid tokens, then each shallow expert's tokens; scatter-add the weighted results."""
        valid_idx = None
        tokens = flat
        if mask is not None:
            valid_idx = mask.reshape(-1).nonzero(as_tuple=True)[0]
            tokens = flat.index_select(0, valid_idx)  # [Tv, d]
        top_idx, top_w = self.route(tokens)  # [Tv, k]
        routed = torch.zeros_like(tokens)
        flat_e = top_idx.reshape(-1)  # [Tv * k]
        flat_tok = torch.arange(tokens.shape[0], device=flat.device).repeat_interleave(self.top_k)
        flat_w = top_w.reshape(-1)
        for e in range(self.num_experts):
            sel = (flat_e == e).nonzero(as_tuple=True)[0]
            if sel.numel() == 0:
                continue
            tok = flat_tok.index_select(0, sel)
            y = self._shallow_one(e, tokens.index_select(0, tok)) * flat_w.index_select(0, sel)[:, None]
            routed = routed.index_add(0, tok, y)
        out_tokens = routed + self._deep_mean(tokens)  # [Tv, d]
        with torch.no_grad():
            counts = torch.bincount(flat_e, minlength=self.num_experts).to(self.last_expert_load)
            self.last_expert_load = counts / max(tokens.shape[0], 1)
        if valid_idx is None:
            return out_tokens
        return torch.zeros_like(flat).index_copy(0, valid_idx, out_tokens)


def set_training_progress(model: nn.Module, p: float) -> int:
    """Set training progress p in [0, 1] on every module with ``set_progress`` (the MoE layers).

    :returns: the number of modules updated.
    """
    n = 0
    for module in model.modules():  # includes ``model`` itself
        if isinstance(module, HybridMoE):
            module.set_progress(p)
            n += 1
    return n
