"""VP-SDE marginals against numerical integration and known values; lambda inverse; perturbation; t sampling."""
from __future__ import annotations

import math

import pytest
import torch

from nuplan_pidimt.config import DiffusionConfig
from nuplan_pidimt.diffusion.sde import VPSDE


@pytest.fixture
def sde() -> VPSDE:
    return VPSDE.from_config(DiffusionConfig())


def test_known_values(sde: VPSDE) -> None:
    # log alpha(1) = -1/4 * 19.9 - 1/2 * 0.1 = -5.025; log alpha(0.5) = -0.0625 * 19.9 - 0.025 = -1.26875
    assert float(sde.log_alpha(1.0)) == pytest.approx(-5.025, abs=1e-12)
    assert float(sde.log_alpha(0.5)) == pytest.approx(-1.26875, abs=1e-12)
    assert float(sde.beta(0.0)) == pytest.approx(0.1) and float(sde.beta(1.0)) == pytest.approx(20.0)
    a = math.exp(-1.26875)
    assert float(sde.sigma(0.5)) == pytest.approx(math.sqrt(1 - a * a), abs=1e-12)
    assert float(sde.lambda_(0.5)) == pytest.approx(math.log(a / math.sqrt(1 - a * a)), abs=1e-12)


def test_marginals_match_numerical_integration_of_the_sde_moments(sde: VPSDE) -> None:
    # mean coefficient: d log alpha / dt = -beta / 2 ; variance of x_t | x_0: dV/dt = beta (1 - V), V(0) = 0 (RK4)
    n = 20000
    dt = 1.0 / n
    log_a, var = 0.0, 0.0
    beta = lambda t: 0.1 + 19.9 * t  # noqa: E731
    for i in range(n):
        t = i * dt
        log_a -= 0.25 * dt * (beta(t) + beta(t + dt))  # trapezoid (exact for linear beta)
        f = lambda tt, v: beta(tt) * (1.0 - v)  # noqa: E731
        k1 = f(t, var)
        k2 = f(t + dt / 2, var + dt / 2 * k1)
        k3 = f(t + dt / 2, var + dt / 2 * k2)
        k4 = f(t + dt, var + dt * k3)
        var += dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        if (i + 1) % 5000 == 0:
            tt = (i + 1) * dt
            assert float(sde.log_alpha(tt)) == pytest.approx(log_a, abs=1e-9)
            assert float(sde.sigma(tt)) ** 2 == pytest.approx(var, abs=1e-9)


def test_lambda_decreasing_and_inverse_round_trip(sde: VPSDE) -> None:
    t = torch.linspace(sde.t_min, 1.0, 2001, dtype=torch.float64)
    lam = sde.lambda_(t)
    assert bool((lam[1:] < lam[:-1]).all())
    assert float((sde.inverse_lambda(lam) - t).abs().max()) < 1e-12
    lam_grid = torch.linspace(-8.0, 8.0, 101, dtype=torch.float64)
    assert float((sde.lambda_(sde.inverse_lambda(lam_grid)) - lam_grid).abs().max()) < 1e-9


def test_sigma_accurate_for_small_t(sde: VPSDE) -> None:
    t = 1e-6
    # sigma^2 = 1 - alpha^2 ~ beta_min * t for small t
    assert float(sde.sigma(t)) ** 2 == pytest.approx(0.1 * t, rel=1e-4)


def test_perturb_broadcasts_and_checks_shapes(sde: VPSDE) -> None:
    x0 = torch.randn(3, 2, 5, 4)
    noise = torch.randn(3, 2, 5, 4)
    t = torch.tensor([0.1, 0.5, 0.9])
    xt = sde.perturb(x0, t, noise)
    for i in range(3):
        a, s = float(sde.alpha(float(t[i]))), float(sde.sigma(float(t[i])))
        assert torch.allclose(xt[i], a * x0[i] + s * noise[i], atol=1e-6)
    with pytest.raises(ValueError, match="t must have shape"):
        sde.perturb(x0, torch.tensor([0.1, 0.2]), noise)
    with pytest.raises(ValueError, match="noise shape"):
        sde.perturb(x0, t, noise[:, :1])


@pytest.mark.parametrize("schedule", ["uniform", "logit_normal"])
def test_sample_t_range_and_seed(schedule: str) -> None:
    sde = VPSDE(t_min=1e-3, t_schedule=schedule)
    t1 = sde.sample_t(20000, generator=torch.Generator().manual_seed(3))
    t2 = sde.sample_t(20000, generator=torch.Generator().manual_seed(3))
    assert torch.equal(t1, t2)
    assert float(t1.min()) >= 1e-3 and float(t1.max()) <= 1.0
    # both schedules are symmetric around the middle of [t_min, 1]; se of the mean <= 0.29 / sqrt(20000) = 0.002
    assert float(t1.mean()) == pytest.approx((1 + 1e-3) / 2, abs=0.01)
    if schedule == "uniform":
        assert float(t1.var()) == pytest.approx((1 - 1e-3) ** 2 / 12, rel=0.05)
    else:
        assert float(t1.var()) < (1 - 1e-3) ** 2 / 12 * 0.8  # concentrated in the middle


def test_bad_parameters_raise() -> None:
    with pytest.raises(ValueError, match="beta_min < beta_max"):
        VPSDE(beta_min=1.0, beta_max=0.5)
    with pytest.raises(ValueError, match="t_schedule"):
        VPSDE(t_schedule="cosine")
