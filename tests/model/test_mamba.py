"""Mamba block and selective-scan back-ends: reference equivalence, hand-computed recurrence, mamba_ssm layout."""
from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from nuplan_pidimt.model.mamba import Mamba, cuda_scan_available, selective_scan

# mamba_ssm.modules.mamba_simple.Mamba(d_model=16) (d_state=16, d_conv=4, expand=2, dt_rank="auto" -> 1,
# bias=False, conv_bias=True): state_dict keys and shapes in order, read from the mamba_ssm source.
MAMBA_SSM_D16 = [
    ("A_log", (32, 16)),
    ("D", (32,)),
    ("in_proj.weight", (64, 16)),
    ("conv1d.weight", (32, 1, 4)),
    ("conv1d.bias", (32,)),
    ("x_proj.weight", (33, 32)),
    ("dt_proj.weight", (32, 1)),
    ("dt_proj.bias", (32,)),
    ("out_proj.weight", (16, 32)),
]


def _scan_inputs(b=2, d=5, n=3, length=7, seed=0):
    g = torch.Generator().manual_seed(seed)
    u = torch.randn(b, d, length, generator=g)
    delta = torch.randn(b, d, length, generator=g)
    a = -torch.rand(d, n, generator=g) * 2 - 0.1
    bb = torch.randn(b, n, length, generator=g)
    cc = torch.randn(b, n, length, generator=g)
    dd = torch.randn(d, generator=g)
    z = torch.randn(b, d, length, generator=g)
    bias = torch.randn(d, generator=g) * 0.5
    return u, delta, a, bb, cc, dd, z, bias


def _naive_scan(u, delta, A, B, C, D, z, delta_bias):
    """Independent, literal reading of the recurrence (indexing, not for speed)."""
    delta = F.softplus(delta + delta_bias[:, None])
    b, d, length = u.shape
    h = torch.zeros(b, d, A.shape[1])
    ys = []
    for t in range(length):
        h = torch.exp(delta[:, :, t, None] * A) * h + delta[:, :, t, None] * B[:, None, :, t] * u[:, :, t, None]
        ys.append((h * C[:, None, :, t]).sum(-1) + D * u[:, :, t])
    y = torch.stack(ys, -1)
    return y * F.silu(z), h


def test_state_dict_matches_mamba_ssm_layout():
    m = Mamba(16)
    assert [(k, tuple(v.shape)) for k, v in m.state_dict().items()] == MAMBA_SSM_D16
    # initialisation as mamba_ssm: A = -(1..N), D = 1, softplus(dt bias) in [dt_min, dt_max], |dt W| <= rank^-0.5
    torch.testing.assert_close(torch.exp(m.A_log.detach()), torch.arange(1, 17, dtype=torch.float32).repeat(32, 1))
    assert torch.equal(m.D.detach(), torch.ones(32))
    dt = F.softplus(m.dt_proj.bias.detach())
    assert float(dt.min()) >= 1e-3 * 0.999 and float(dt.max()) <= 0.1 * 1.001
    assert float(m.dt_proj.weight.detach().abs().max()) <= 1.0
    n_params = sum(p.numel() for p in m.parameters())
    e, r, n, d, k = 32, 1, 16, 16, 4
    assert n_params == d * 2 * e + e * k + e + e * (r + 2 * n) + r * e + e + e * n + e + e * d


def test_load_state_dict_roundtrip_between_instances():
    a, b = Mamba(16, d_state=4), Mamba(16, d_state=4)
    b.load_state_dict(a.state_dict())
    x = torch.randn(2, 5, 16)
    assert torch.equal(a(x), b(x))


def test_hand_computed_two_step_recurrence():
    # one channel, one state: A = -1, delta = 0.5 (no softplus), B = (1, 2), C = (3, 4), u = (1, -1), D = 0.1
    u = torch.tensor([[[1.0, -1.0]]])
    delta = torch.full((1, 1, 2), 0.5)
    A = torch.tensor([[-1.0]])
    B = torch.tensor([[[1.0, 2.0]]])
    C = torch.tensor([[[3.0, 4.0]]])
    h1 = 0.5 * 1.0 * 1.0
    h2 = math.exp(-0.5) * h1 + 0.5 * 2.0 * (-1.0)
    expected = torch.tensor([[[3.0 * h1 + 0.1 * 1.0, 4.0 * h2 + 0.1 * (-1.0)]]])
    for backend in ("sequential", "parallel"):
        y, last = selective_scan(u, delta, A, B, C, torch.tensor([0.1]), return_last_state=True, backend=backend)
        torch.testing.assert_close(y, expected, atol=1e-6, rtol=0)
        torch.testing.assert_close(last, torch.tensor([[[h2]]]), atol=1e-6, rtol=0)


@pytest.mark.parametrize("backend", ["sequential", "parallel"])
def test_scan_matches_naive_reference(backend):
    u, delta, a, bb, cc, dd, z, bias = _scan_inputs()
    y, last = selective_scan(u, delta, a, bb, cc, dd, z=z, delta_bias=bias, delta_softplus=True,
                             return_last_state=True, backend=backend)
    y_ref, h_ref = _naive_scan(u, delta, a, bb, cc, dd, z, bias)
    torch.testing.assert_close(y, y_ref, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(last, h_ref, atol=1e-5, rtol=1e-5)


def test_parallel_equals_sequential_forward_and_backward():
    """The closed-form (parallel) scan equals the sequential reference to 1e-5 (float32), gradients too."""
    inputs = [t.requires_grad_() for t in _scan_inputs(b=2, d=6, n=4, length=11, seed=3)]
    outs, grads = [], []
    for backend in ("sequential", "parallel"):
        for t in inputs:
            t.grad = None
        u, delta, a, bb, cc, dd, z, bias = inputs
        y = selective_scan(u, delta, a, bb, cc, dd, z=z, delta_bias=bias, delta_softplus=True, backend=backend)
        (y * torch.linspace(-1, 1, y.numel()).view_as(y)).sum().backward()
        outs.append(y.detach())
        grads.append([t.grad.clone() for t in inputs])
    torch.testing.assert_close(outs[0], outs[1], atol=1e-5, rtol=1e-5)
    for g_seq, g_par in zip(*grads):
        torch.testing.assert_close(g_seq, g_par, atol=1e-4, rtol=1e-4)


def test_sequential_backward_runs_for_long_sequence():
    u, delta, a, bb, cc, dd, z, bias = [t.requires_grad_() for t in _scan_inputs(b=2, d=8, n=4, length=64)]
    y = selective_scan(u, delta, a, bb, cc, dd, z=z, delta_bias=bias, delta_softplus=True, backend="sequential")
    y.sum().backward()
    assert all(torch.isfinite(t.grad).all() for t in (u, delta, a, bb, cc, dd, z, bias))


def test_scan_errors_name_the_problem():
    u, delta, a, bb, cc, *_ = _scan_inputs()
    with pytest.raises(ValueError, match="backend"):
        selective_scan(u, delta, a, bb, cc, backend="fft")
    with pytest.raises(ValueError, match="shape"):
        selective_scan(u, delta[..., :-1], a, bb, cc)
    if not cuda_scan_available() or not torch.cuda.is_available():
        with pytest.raises(RuntimeError, match="mamba_ssm"):
            selective_scan(u, delta, a, bb, cc, backend="cuda")


def test_causal_conv_equals_conv1d_module():
    m = Mamba(8, d_conv=4)
    x = torch.randn(3, m.d_inner, 9)
    torch.testing.assert_close(m.causal_conv(x), m.conv1d(x)[..., :9], atol=1e-6, rtol=1e-6)


def test_module_backends_agree():
    torch.manual_seed(0)
    seq, par = Mamba(16, d_state=4, backend="sequential"), Mamba(16, d_state=4, backend="parallel")
    par.load_state_dict(seq.state_dict())
    x = torch.randn(2, 11, 16)
    mask = torch.tensor([[True] * 11, [True] * 6 + [False] * 5])
    torch.testing.assert_close(seq(x, mask), par(x, mask), atol=1e-5, rtol=1e-5)


def test_padded_tokens_do_not_change_valid_outputs_any_mask():
    torch.manual_seed(1)
    m = Mamba(16, d_state=4)
    with torch.no_grad():  # larger step sizes so that the state clearly carries information across tokens
        m.dt_proj.bias.fill_(0.5)
    x = torch.randn(2, 9, 16)
    mask = torch.tensor([[True, False, True, True, False, False, True, True, False],
                         [True, True, True, False, True, False, True, False, False]])
    y = m(x, mask)
    x2 = x.clone()
    x2[~mask] = torch.randn(int((~mask).sum()), 16) * 10.0
    y2 = m(x2, mask)
    torch.testing.assert_close(y2[mask], y[mask], atol=1e-6, rtol=0)
    assert torch.equal(y[~mask], torch.zeros_like(y[~mask]))
    # and the valid outputs do depend on earlier valid tokens (the state is not trivially empty)
    x3 = x.clone()
    x3[0, 0] += 1.0
    assert not torch.allclose(m(x3, mask)[0, 6], y[0, 6], atol=1e-4)


def test_trailing_padding_equals_truncated_sequence():
    torch.manual_seed(2)
    m = Mamba(16, d_state=4)
    x = torch.randn(1, 8, 16)
    mask = torch.tensor([[True] * 5 + [False] * 3])
    torch.testing.assert_close(m(x, mask)[:, :5], m(x[:, :5]), atol=1e-6, rtol=0)


@pytest.mark.skipif(not (cuda_scan_available() and torch.cuda.is_available()),
                    reason="mamba_ssm CUDA kernel not importable or no CUDA device")
def test_cuda_kernel_matches_sequential():  # pragma: no cover - needs a GPU with mamba_ssm
    inputs = [t.cuda() for t in _scan_inputs(b=2, d=16, n=8, length=11, seed=5)]
    u, delta, a, bb, cc, dd, z, bias = inputs
    kw = dict(z=z, delta_bias=bias, delta_softplus=True, return_last_state=True)
    y_c, h_c = selective_scan(u, delta, a, bb, cc, dd, backend="cuda", **kw)
    y_s, h_s = selective_scan(u, delta, a, bb, cc, dd, backend="sequential", **kw)
    torch.testing.assert_close(y_c, y_s, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(h_c, h_s, atol=1e-4, rtol=1e-4)
    m = Mamba(16, d_state=4).cuda()
    x = torch.randn(2, 11, 16, device="cuda")
    mask = torch.ones(2, 11, dtype=torch.bool, device="cuda")
    mask[1, 7:] = False
    m.backend = "cuda"
    y_cuda = m(x, mask)
    m.backend = "sequential"
    torch.testing.assert_close(y_cuda, m(x, mask), atol=1e-4, rtol=1e-4)
