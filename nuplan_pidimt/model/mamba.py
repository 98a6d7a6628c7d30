"""Selective state-space (Mamba) block with checkpoint-compatible parameters and pluggable scan back-ends.

:class:`Mamba` has the parameter names, shapes and initialisation of ``mamba_ssm.modules.mamba_simple.Mamba``
(``in_proj``, ``conv1d``, ``x_proj``, ``dt_proj``, ``A_log``, ``D``, ``out_proj``; no bias on the in/out
projections), so a ``state_dict`` moves between this module and mamba_ssm unchanged.

All scans run behind :func:`selective_scan`, which has ``mamba_ssm.ops.selective_scan_interface.
selective_scan_fn``'s signature and layout. Back-ends:

* ``sequential`` - pure PyTorch, one step per sequence element (loop with ``unbind``; the default on CPU;
  with ~11 agent tokens on a 2-core CPU it is the fastest and its backward is linear in L).
* ``parallel`` - pure PyTorch closed form of the same recurrence via cumulative sums of ``delta * A`` (an
  ``L x L`` decay matrix per channel and state, exact up to float rounding; O(L^2) work and memory). It has
  no sequential dependency but is much slower on CPU (measured, 1 thread, d_inner 384, N 16, L 11, batch 1:
  forward 4.1 ms vs 0.23 ms sequential); it is kept as an independent cross-check of the sequential scan.
* ``cuda`` - mamba_ssm's fused kernel, used by ``auto`` when ``mamba_ssm`` imports and the tensors are on CUDA
  (mamba-ssm never runs on CPU and is an optional extra).

Recurrence (Mamba, Gu & Dao 2023, Alg. 2 with ZOH for A and Euler for B), per channel d and state n::

    delta_t = softplus(delta_t + delta_bias)              (if delta_softplus)
    h_t     = exp(delta_t * A) * h_{t-1} + delta_t * B_t * u_t
    y_t     = <C_t, h_t> + D * u_t;   out_t = y_t * silu(z_t)

Inference fast path. :meth:`Mamba.forward_inference` computes the same function without autograd support,
in the ``[B, L, D]`` layout (no transposes), with the delta bias folded into the ``dt_proj`` GEMM, the causal
conv as one unfolded multiply-sum and the sequential recurrence accumulated in place into one ``[B, L, D, N]``
buffer (``C_t h_t`` for all ``t`` as one batched matmul). It is what the planner's sampler runs (``fast=True``);
``forward`` stays the reference (tested equal to float rounding).

Padding. In the decoder the sequence is the agent-token axis (ego first, neighbours nearest first). With a
token mask, :class:`Mamba` (1) zeroes padded tokens before the depthwise causal conv, so they add nothing to
any later token's conv window, and (2) sets their ``delta`` to exactly 0 (pre-softplus value -1e4, whose
softplus underflows to 0 in float32), so ``exp(0 * A) = 1`` and ``0 * B * u = 0``: the state passes through a
padded step unchanged. Valid tokens' outputs therefore do not depend on padded tokens' inputs, for any mask
(not only trailing padding). Padded tokens' own outputs are zeroed.

Glossary: B batch, L sequence length, D = d_inner channels, N = d_state.
"""
from __future__ import annotations

import math
from typing import Optional, Tuple, Union

import torch
import torch.nn.functional as F
from torch import Tensor, nn

try:  # optional fused CUDA kernel (pip extra "fast"); never available on CPU-only machines
    from mamba_ssm.ops.selective_scan_interface import selective_scan_fn as _cuda_selective_scan_fn
except Exception:  # noqa: BLE001 - any import failure (missing package, missing CUDA libs) means "not available"
    _cuda_selective_scan_fn = None

SCAN_BACKENDS = ("auto", "sequential", "parallel", "cuda")
_PAD_DELTA = -1.0e4  # pre-softplus delta of padded steps: softplus(-1e4 + bias) == 0 exactly in float32

ScanOut = Union[Tensor, Tuple[Tensor, Tensor]]


def cuda_scan_available() -> bool:
    """True when mamba_ssm's fused selective-scan kernel imported (it still needs CUDA tensors)."""
    return _cuda_selective_scan_fn is not None


def _prepare(u: Tensor, delta: Tensor, delta_bias: Optional[Tensor], delta_softplus: bool) -> Tuple[Tensor, Tensor]:
    u = u.float()
    delta = delta.float()
    if delta_bias is not None:
        delta = delta + delta_bias.float()[..., None]
    if delta_softplus:
        delta = F.softplus(delta)
    return u, delta


def _finish(y: Tensor, u: Tensor, D: Optional[Tensor], z: Optional[Tensor], dtype: torch.dtype) -> Tensor:
    if D is not None:
        y = y + u * D.float()[:, None]  # skip term D * u_t
    if z is not None:
        y = y * F.silu(z.float())  # SiLU gating
    return y.to(dtype)


def selective_scan_sequential(u: Tensor, delta: Tensor, A: Tensor, B: Tensor, C: Tensor, D: Optional[Tensor] = None,
                              z: Optional[Tensor] = None, delta_bias: Optional[Tensor] = None,
                              delta_softplus: bool = False, return_last_state: bool = False) -> ScanOut:
    """Reference scan: one recurrence step per element (``unbind`` over L, linear-time backward)."""
    dtype_in = u.dtype
    u, delta = _prepare(u, delta, delta_bias, delta_softplus)  # [B, D, L]
    A, B, C = A.float(), B.float(), C.float()  # [D, N], [B, N, L], [B, N, L]
    batch, dim, _ = u.shape
    # discretise once for all steps, with L leading so unbind yields contiguous per-step slices
    delta_l = delta.permute(2, 0, 1)  # [L, B, D]
    dA = torch.exp(delta_l.unsqueeze(-1) * A)  # [L, B, D, N]  A_bar = exp(delta A)
    dBu = (delta_l * u.permute(2, 0, 1)).unsqueeze(-1) * B.permute(2, 0, 1).unsqueeze(2)  # [L, B, D, N]
    c_l = C.permute(2, 0, 1).unsqueeze(2)  # [L, B, 1, N]
    h = u.new_zeros(batch, dim, A.shape[1])  # [B, D, N]
    hs = []
    for dA_t, dBu_t in zip(dA.unbind(0), dBu.unbind(0)):
        h = torch.addcmul(dBu_t, dA_t, h)  # h_t = A_bar_t h_{t-1} + B_bar_t u_t
        hs.append(h)
    if hs:
        y = (torch.stack(hs, dim=0) * c_l).sum(-1).permute(1, 2, 0)  # y_t = C_t h_t for all t -> [B, D, L]
    else:
        y = u.new_zeros(batch, dim, 0)
    out = _finish(y, u, D, z, dtype_in)
    return (out, h) if return_last_state else out


def selective_scan_parallel(u: Tensor, delta: Tensor, A: Tensor, B: Tensor, C: Tensor, D: Optional[Tensor] = None,
                            z: Optional[Tensor] = None, delta_bias: Optional[Tensor] = None,
                            delta_softplus: bool = False, return_last_state: bool = False) -> ScanOut:
    """Closed-form scan: ``h_t = sum_{s<=t} exp(S_t - S_s) * delta_s B_s u_s`` with ``S_t = sum_{r<=t} delta_r A``.

    Exact up to rounding because ``S_t - S_s <= 0`` for ``s <= t`` (``A < 0``, ``delta >= 0``); masked entries
    (``s > t``) are set to ``-inf`` before ``exp``. Memory O(B D N L^2); slower than the sequential scan on CPU.
    """
    dtype_in = u.dtype
    u, delta = _prepare(u, delta, delta_bias, delta_softplus)  # [B, D, L]
    A, B, C = A.float(), B.float(), C.float()
    length = u.shape[-1]
    s_cum = torch.cumsum(delta.unsqueeze(-1) * A[:, None, :], dim=2)  # [B, D, L, N]
    diff = s_cum.unsqueeze(3) - s_cum.unsqueeze(2)  # [B, D, t, s, N] = S_t - S_s
    causal = torch.ones(length, length, dtype=torch.bool, device=u.device).tril()  # s <= t
    decay = torch.exp(diff.masked_fill(~causal[:, :, None], float("-inf")))  # [B, D, t, s, N]
    dBu = (delta * u).unsqueeze(-1) * B.transpose(1, 2).unsqueeze(1)  # [B, D, s, N]
    h = torch.einsum("bdtsn,bdsn->bdtn", decay, dBu)  # [B, D, L, N]
    y = torch.einsum("bdtn,bnt->bdt", h, C)  # [B, D, L]
    out = _finish(y, u, D, z, dtype_in)
    if return_last_state:
        last = h[:, :, -1] if length > 0 else u.new_zeros(u.shape[0], u.shape[1], A.shape[1])
        return out, last
    return out


def selective_scan(u: Tensor, delta: Tensor, A: Tensor, B: Tensor, C: Tensor, D: Optional[Tensor] = None,
                   z: Optional[Tensor] = None, delta_bias: Optional[Tensor] = None, delta_softplus: bool = False,
                   return_last_state: bool = False, backend: str = "auto") -> ScanOut:
    """Selective scan with ``selective_scan_fn``'s signature (plus ``backend``).

    :param u: [B, D, L] input.
    :param delta: [B, D, L] step sizes (pre-bias, pre-softplus when ``delta_softplus``).
    :param A: [D, N] (negative real) state matrix diagonal.
    :param B: [B, N, L] input-dependent input matrix.
    :param C: [B, N, L] input-dependent output matrix.
    :param D: [D] skip weights or None.
    :param z: [B, D, L] gate (output multiplied by silu(z)) or None.
    :param delta_bias: [D] added to delta before the softplus.
    :param return_last_state: also return the final state [B, D, N].
    :param backend: ``auto`` (cuda kernel if it imports and ``u`` is on CUDA, else sequential), ``sequential``,
        ``parallel`` or ``cuda``.
    :returns: [B, D, L] output in ``u``'s dtype, or ``(output, last_state)``.
    """
    if backend not in SCAN_BACKENDS:
        raise ValueError(f"selective_scan backend must be one of {SCAN_BACKENDS}, got {backend!r}")
    if u.dim() != 3 or delta.shape != u.shape:
        raise ValueError(f"selective_scan expects u and delta of shape [B, D, L], got {tuple(u.shape)} "
                         f"and {tuple(delta.shape)}")
    if A.shape[0] != u.shape[1] or B.dim() != 3 or C.dim() != 3:
        raise ValueError(f"selective_scan expects A [D, N], B and C [B, N, L]; got A {tuple(A.shape)}, "
                         f"B {tuple(B.shape)}, C {tuple(C.shape)} for u {tuple(u.shape)}")
    if backend == "auto":
        backend = "cuda" if (u.is_cuda and _cuda_selective_scan_fn is not None) else "sequential"
    if backend == "cuda":
        if _cuda_selective_scan_fn is None or not u.is_cuda:
            raise RuntimeError("selective_scan backend 'cuda' needs mamba_ssm installed and CUDA tensors "
                               f"(mamba_ssm imported: {_cuda_selective_scan_fn is not None}, "
                               f"tensor device: {u.device})")
        return _cuda_selective_scan_fn(u.contiguous(), delta.contiguous(), A.contiguous(), B.contiguous(),
                                       C.contiguous(), D, z=None if z is None else z.contiguous(),
                                       delta_bias=delta_bias, delta_softplus=delta_softplus,
                                       return_last_state=return_last_state)
    fn = selective_scan_parallel if backend == "parallel" else selective_scan_sequential
    return fn(u, delta, A, B, C, D, z=z, delta_bias=delta_bias, delta_softplus=delta_softplus,
              return_last_state=return_last_state)


class Mamba(nn.Module):
    """Mamba block ``[B, L, d_model] -> [B, L, d_model]`` (parameters as ``mamba_ssm`` ``Mamba``).

    :param d_model: model width.
    :param d_state: N, SSM state size per channel.
    :param d_conv: depthwise causal conv kernel width.
    :param expand: d_inner = expand * d_model.
    :param dt_rank: rank of the delta projection; ``"auto"`` or <= 0 -> ceil(d_model / 16) (as mamba_ssm).
    :param backend: scan back-end, see :func:`selective_scan`.
    """

    def __init__(self, d_model: int, d_state: int = 16, d_conv: int = 4, expand: int = 2,
                 dt_rank: Union[int, str] = "auto", dt_min: float = 0.001, dt_max: float = 0.1,
                 dt_init_floor: float = 1e-4, conv_bias: bool = True, bias: bool = False,
                 backend: str = "auto") -> None:
        super().__init__()
        if backend not in SCAN_BACKENDS:
            raise ValueError(f"Mamba backend must be one of {SCAN_BACKENDS}, got {backend!r}")
        if d_model < 1 or d_state < 1 or d_conv < 1 or expand < 1:
            raise ValueError(f"Mamba sizes must be >= 1, got d_model={d_model} d_state={d_state} "
                             f"d_conv={d_conv} expand={expand}")
        self.d_model = d_model
        self.d_state = d_state
        self.d_conv = d_conv
        self.expand = expand
        self.d_inner = int(expand * d_model)
        auto_rank = dt_rank == "auto" or (isinstance(dt_rank, int) and dt_rank <= 0)
        self.dt_rank = math.ceil(d_model / 16) if auto_rank else int(dt_rank)
        self.backend = backend

        # Registration order follows mamba_ssm so state_dict keys come out in the same order.
        self.in_proj = nn.Linear(d_model, 2 * self.d_inner, bias=bias)
        self.conv1d = nn.Conv1d(self.d_inner, self.d_inner, kernel_size=d_conv, groups=self.d_inner,
                                padding=d_conv - 1, bias=conv_bias)
        self.act = nn.SiLU()
        self.x_proj = nn.Linear(self.d_inner, self.dt_rank + 2 * d_state, bias=False)
        self.dt_proj = nn.Linear(self.dt_rank, self.d_inner, bias=True)
        # delta projection init as mamba_ssm: weight ~ U(+-dt_rank^-0.5), bias = softplus^-1(dt) with
        # dt log-uniform in [dt_min, dt_max] (floored), so initial step sizes span two decades.
        dt_init_std = self.dt_rank ** -0.5
        nn.init.uniform_(self.dt_proj.weight, -dt_init_std, dt_init_std)
        dt = torch.exp(torch.rand(self.d_inner) * (math.log(dt_max) - math.log(dt_min))
                       + math.log(dt_min)).clamp(min=dt_init_floor)
        inv_dt = dt + torch.log(-torch.expm1(-dt))  # inverse softplus
        with torch.no_grad():
            self.dt_proj.bias.copy_(inv_dt)
        self.dt_proj.bias._no_reinit = True  # type: ignore[attr-defined]
        # S4D-real init: A = -(1, 2, ..., N) for every channel, stored as log in fp32.
        a = torch.arange(1, d_state + 1, dtype=torch.float32).repeat(self.d_inner, 1)  # [D, N]
        self.A_log = nn.Parameter(torch.log(a))
        self.A_log._no_weight_decay = True  # type: ignore[attr-defined]
        self.D = nn.Parameter(torch.ones(self.d_inner))
        self.D._no_weight_decay = True  # type: ignore[attr-defined]
        self.out_proj = nn.Linear(self.d_inner, d_model, bias=bias)

    def causal_conv(self, x: Tensor) -> Tensor:
        """Depthwise causal conv of x [B, D, L] with ``conv1d``'s parameters: out_t = b + sum_j w_j x_{t-k+1+j}.

        On CPU it is computed as k shifted multiply-adds (mkldnn's conv has ~0.1 ms fixed cost for these tiny
        inputs); on CUDA ``nn.Conv1d`` runs. Both are the same function (tested).
        """
        length = x.shape[-1]
        if x.is_cuda:
            return self.conv1d(x)[..., :length]
        k = self.d_conv
        x_pad = F.pad(x, (k - 1, 0))  # [B, D, L + k - 1]
        w = self.conv1d.weight[:, 0]  # [D, k]
        out = x_pad[..., k - 1:] * w[:, k - 1:k]
        for j in range(k - 1):
            out = out + x_pad[..., j:j + length] * w[:, j:j + 1]
        if self.conv1d.bias is not None:
            out = out + self.conv1d.bias[:, None]
        return out

    def forward_inference(self, hidden_states: Tensor, mask: Optional[Tensor] = None) -> Tensor:
        """:meth:`forward` for inference (no autograd graph, any device but the CUDA kernel's): the same function,
        fewer and cheaper operations (module docstring, "Inference fast path"). Padded tokens' ``delta`` is set to
        exactly 0 after the softplus, which is what the reference's ``-1e4`` pre-softplus value gives.

        :param hidden_states: [B, L, d_model]. :param mask: [B, L] bool or None. :returns: [B, L, d_model].
        """
        if hidden_states.is_cuda and self.backend in ("auto", "cuda") and _cuda_selective_scan_fn is not None:
            return self.forward(hidden_states, mask)  # the fused kernel
        batch, length, _ = hidden_states.shape
        d_inner, n, k = self.d_inner, self.d_state, self.d_conv
        if mask is not None and mask.shape != (batch, length):
            raise ValueError(f"Mamba mask must be [B, L] = {(batch, length)}, got {tuple(mask.shape)}")
        u, z = F.linear(hidden_states, self.in_proj.weight, self.in_proj.bias).split(d_inner, dim=-1)  # [B, L, D]
        m = None if mask is None else mask.to(u.dtype).unsqueeze(-1)  # [B, L, 1]
        if m is not None:
            u = u * m  # padded tokens enter no conv window
        window = F.pad(u, (0, 0, k - 1, 0)).unfold(1, k, 1)  # [B, L, D, k]: x_{t-k+1} .. x_t
        u = (window * self.conv1d.weight[:, 0]).sum(-1)  # depthwise causal conv
        if self.conv1d.bias is not None:
            u = u + self.conv1d.bias
        u = F.silu(u)  # [B, L, D]
        dt, b_sel, c_sel = torch.split(F.linear(u, self.x_proj.weight), [self.dt_rank, n, n], dim=-1)
        delta = F.softplus(F.linear(dt, self.dt_proj.weight, self.dt_proj.bias))  # [B, L, D]
        if m is not None:
            delta = delta * m  # delta = 0: the state passes a padded step unchanged
        a_bar = torch.exp(delta.unsqueeze(-1) * -torch.exp(self.A_log.float()))  # [B, L, D, N]
        h = (delta * u).unsqueeze(-1) * b_sel.unsqueeze(-2)  # [B, L, D, N] = B_bar u, turned into h in place
        for t in range(1, length):
            h[:, t].addcmul_(a_bar[:, t], h[:, t - 1])  # h_t = A_bar_t h_{t-1} + B_bar_t u_t
        y = torch.einsum("bldn,bln->bld", h, c_sel)  # y_t = C_t h_t, [B, L, D]
        y = torch.addcmul(y, u, self.D) * F.silu(z)  # skip term and SiLU gate
        out = F.linear(y, self.out_proj.weight, self.out_proj.bias)  # [B, L, d_model]
        return out if m is None else out * m

    def forward(self, hidden_states: Tensor, mask: Optional[Tensor] = None) -> Tensor:
        """:param hidden_states: [B, L, d_model]. :param mask: [B, L] bool, True = valid token (None = all).

        :returns: [B, L, d_model]; padded tokens' rows are zero.
        """
        batch, length, _ = hidden_states.shape
        xz = self.in_proj(hidden_states).transpose(1, 2)  # [B, 2 D, L]
        x, z = xz.chunk(2, dim=1)  # [B, D, L] each
        m = None
        if mask is not None:
            if mask.shape != (batch, length):
                raise ValueError(f"Mamba mask must be [B, L] = {(batch, length)}, got {tuple(mask.shape)}")
            m = mask.to(x.dtype).unsqueeze(1)  # [B, 1, L]
            x = x * m  # padded tokens enter no conv window
        x = self.act(self.causal_conv(x))  # depthwise causal conv + SiLU, [B, D, L]
        x_dbl = self.x_proj(x.transpose(1, 2))  # [B, L, dt_rank + 2 N]
        dt, b_sel, c_sel = torch.split(x_dbl, [self.dt_rank, self.d_state, self.d_state], dim=-1)
        dt = F.linear(dt, self.dt_proj.weight).transpose(1, 2)  # [B, D, L]; bias added inside the scan
        if mask is not None:
            dt = torch.where(mask.unsqueeze(1), dt, torch.full_like(dt, _PAD_DELTA))  # delta -> 0: state kept
        A = -torch.exp(self.A_log.float())  # [D, N]
        y = selective_scan(x, dt, A, b_sel.transpose(1, 2).contiguous(), c_sel.transpose(1, 2).contiguous(),
                           self.D.float(), z=z, delta_bias=self.dt_proj.bias.float(), delta_softplus=True,
                           backend=self.backend)  # [B, D, L]
        out = self.out_proj(y.transpose(1, 2))  # [B, L, d_model]
        if m is not None:
            out = out * m.transpose(1, 2)
        return out
