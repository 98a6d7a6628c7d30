"""Hybrid MoE: routing to exactly k shallow experts, always-on deep experts, gate noise, dispatch parity."""
from __future__ import annotations

import dataclasses

import pytest
import torch
import torch.nn.functional as F

from nuplan_pidimt.config import MoEConfig
from nuplan_pidimt.model.moe import HybridMoE, set_training_progress

CFG = MoEConfig(num_shallow_experts=4, num_deep_experts=2, top_k=2, shallow_hidden_ratio=1.5,
                deep_hidden_ratio=1.0, deep_layers=2, gate_noise_std=1.0)
D = 12


def _moe(dispatch="index", seed=0, **kw):
    torch.manual_seed(seed)
    m = HybridMoE(D, dataclasses.replace(CFG, dispatch=dispatch, **kw))
    with torch.no_grad():  # non-zero biases so a wrongly dropped bias term would show
        for p in (m.shallow_b1, m.shallow_b2, m.deep_b_in, m.deep_b_hidden, m.deep_b_out):
            p.normal_(0, 0.3)
    return m


def _reference(m: HybridMoE, x: torch.Tensor) -> torch.Tensor:
    """Literal per-token reading of the hybrid MoE formula from the parameters."""
    idx, w = m.route(x)
    out = torch.zeros_like(x)
    for t in range(x.shape[0]):
        for j in range(m.top_k):
            e = int(idx[t, j])
            h = F.gelu(x[t] @ m.shallow_w1[e].T + m.shallow_b1[e])
            out[t] += w[t, j] * (h @ m.shallow_w2[e] + m.shallow_b2[e])
        deep = []
        for g in range(m.num_deep):
            h = F.gelu(x[t] @ m.deep_w_in[g].T + m.deep_b_in[g])
            for layer in range(m.deep_w_hidden.shape[1]):
                h = F.gelu(h @ m.deep_w_hidden[g, layer] + m.deep_b_hidden[g, layer])
            deep.append(h @ m.deep_w_out[g] + m.deep_b_out[g])
        out[t] += torch.stack(deep).mean(0)
    return out


@pytest.mark.parametrize("dispatch", ["index", "dense"])
def test_forward_matches_literal_formula(dispatch):
    m = _moe(dispatch).eval()
    x = torch.randn(9, D)
    with torch.no_grad():
        torch.testing.assert_close(m(x), _reference(m, x), atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("dispatch", ["index", "dense"])
def test_each_valid_token_reaches_exactly_k_shallow_experts(dispatch):
    m = _moe(dispatch).eval()
    x = torch.randn(10, D)
    with torch.no_grad():
        base = m(x)
        idx, _ = m.route(x)
        affected = torch.zeros(10, m.num_experts, dtype=torch.bool)
        for e in range(m.num_experts):  # perturb one shallow expert at a time; see whose output moves
            saved = m.shallow_w2[e].clone()
            m.shallow_w2[e] += 1.0
            affected[:, e] = (m(x) - base).abs().amax(-1) > 1e-6
            m.shallow_w2[e] = saved
    assert torch.equal(affected.sum(-1), torch.full((10,), m.top_k))
    expected = torch.zeros_like(affected).scatter(1, idx, True)
    assert torch.equal(affected, expected)


def test_deep_experts_always_run():
    m = _moe().eval()
    x = torch.randn(10, D)
    with torch.no_grad():
        base = m(x)
        for g in range(m.num_deep):
            saved = m.deep_w_out[g].clone()
            m.deep_w_out[g] += 0.5
            assert bool(((m(x) - base).abs().amax(-1) > 1e-6).all())
            m.deep_w_out[g] = saved


@pytest.mark.parametrize("dispatch", ["index", "dense"])
def test_padded_tokens_zero_output_and_excluded_from_load(dispatch):
    m = _moe(dispatch).eval()
    x = torch.randn(2, 5, D)
    mask = torch.tensor([[True, True, False, True, False], [False, True, True, True, True]])
    with torch.no_grad():
        y = m(x, mask)
        assert torch.equal(y[~mask], torch.zeros_like(y[~mask]))
        torch.testing.assert_close(y[mask], m(x[mask]), atol=1e-6, rtol=0)
        x2 = x.clone()
        x2[~mask] = 100.0
        assert torch.equal(m(x2, mask)[mask], y[mask])
        idx, _ = m.route(x[mask])
    expected = torch.bincount(idx.reshape(-1), minlength=m.num_experts).float() / int(mask.sum())
    m(x, mask)
    torch.testing.assert_close(m.last_expert_load, expected)
    assert abs(float(m.last_expert_load.sum()) - m.top_k) < 1e-6


def test_gate_noise_zero_in_eval_and_at_end_of_training():
    m = _moe()
    x = torch.randn(16, D)
    m.eval()
    with torch.no_grad():
        ref = m(x)
        assert m.gate_noise_scale == 0.0
        assert torch.equal(m(x), ref)
        m.train()
        m.set_progress(1.0)
        assert m.gate_noise_scale == 0.0
        assert torch.equal(m(x), ref)
        m.set_progress(0.25)
        assert m.gate_noise_scale == pytest.approx(0.75)
        m.set_progress(0.0)
        torch.manual_seed(0)
        noisy = [m.route(x)[0] for _ in range(5)]
        assert any(not torch.equal(noisy[0], r) for r in noisy[1:])  # noise changes some routing decisions
    with pytest.raises(ValueError, match="progress"):
        m.set_progress(1.5)


def test_index_and_dense_dispatch_agree_forward_and_backward():
    mi, md = _moe("index"), _moe("dense")
    md.load_state_dict(mi.state_dict())
    for m in (mi, md):
        m.train()
        m.set_progress(1.0)  # deterministic routing in training mode
    x = torch.randn(3, 7, D)
    mask = torch.rand(3, 7, generator=torch.Generator().manual_seed(1)) < 0.7
    xi, xd = x.clone().requires_grad_(), x.clone().requires_grad_()
    w = torch.randn(3, 7, D)
    yi, yd = mi(xi, mask), md(xd, mask)
    torch.testing.assert_close(yi, yd, atol=1e-5, rtol=1e-5)
    (yi * w).sum().backward()
    (yd * w).sum().backward()
    torch.testing.assert_close(xi.grad, xd.grad, atol=1e-5, rtol=1e-5)
    for (name, pi), (_, pd) in zip(mi.named_parameters(), md.named_parameters()):
        torch.testing.assert_close(pi.grad, pd.grad, atol=1e-5, rtol=1e-5, msg=f"grad of {name}")


def test_auto_dispatch_on_cpu_matches_both_paths():
    m = _moe("auto").eval()
    x = torch.randn(6, D)
    mi = _moe("index").eval()
    mi.load_state_dict(m.state_dict())
    with torch.no_grad():
        torch.testing.assert_close(m(x), mi(x), atol=1e-5, rtol=1e-5)


def test_set_training_progress_reaches_every_moe_layer():
    model = torch.nn.Sequential(_moe(), torch.nn.Linear(D, D), torch.nn.Sequential(_moe(seed=1)))
    assert set_training_progress(model, 0.4) == 2
    assert [m.progress for m in model.modules() if isinstance(m, HybridMoE)] == [0.4, 0.4]
