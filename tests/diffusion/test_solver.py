"""DPM-Solver++ against a Gaussian data distribution with its closed-form x0 predictor, DDIM, convergence.

Gaussian data x0 ~ N(mu, s^2) (per channel). Under the VP-SDE marginal x_t = alpha_t x0 + sigma_t eps,
(x0, x_t) are jointly Gaussian with Cov(x0, x_t) = alpha_t s^2 and Var(x_t) = alpha_t^2 s^2 + sigma_t^2, so

    E[x0 | x_t] = mu + alpha_t s^2 / (alpha_t^2 s^2 + sigma_t^2) * (x_t - alpha_t mu).

The probability-flow ODE maps the marginal at t = 1, N(alpha_1 mu, alpha_1^2 s^2 + sigma_1^2), onto the marginal
at t_min; the final denoise-to-zero applies E[x0 | x_{t_min}], giving N(mu, k^2 v) with
v = alpha^2 s^2 + sigma^2 and k = alpha s^2 / v at t_min.
"""
from __future__ import annotations

import math

import pytest
import torch

from nuplan_pidimt.diffusion.sde import VPSDE
from nuplan_pidimt.diffusion.solver import DPMSolverPP, dpm_solver_pp_sample, solver_timesteps

SDE = VPSDE()
MU = torch.tensor([0.7, -1.2, 0.0, 2.0], dtype=torch.float64)  # per channel
S = torch.tensor([0.5, 1.0, 0.25, 2.0], dtype=torch.float64)


def _coeffs(t: torch.Tensor, x: torch.Tensor):
    shape = (-1,) + (1,) * (x.dim() - 1)
    tt = t.to(torch.float64).view(shape)
    return SDE.alpha(tt).to(x.dtype), SDE.sigma(tt).to(x.dtype)


def gaussian_x0(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Closed-form E[x0 | x_t] for x0 ~ N(MU, S^2) along the last (channel) dim."""
    a, s = _coeffs(t, x)
    mu, sd = MU.to(x.dtype), S.to(x.dtype)
    return mu + a * sd ** 2 / (a * a * sd ** 2 + s * s) * (x - a * mu)


def gaussian_eps(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    a, s = _coeffs(t, x)
    return (x - a * gaussian_x0(x, t)) / s


def _final_law():
    a, s = float(SDE.alpha(SDE.t_min)), float(SDE.sigma(SDE.t_min))
    v = a * a * S ** 2 + s * s
    k = a * S ** 2 / v
    return MU, k * k * v  # mean, variance after denoise-to-zero


def _initial_latent(shape, seed: int) -> torch.Tensor:
    a1, s1 = float(SDE.alpha(1.0)), float(SDE.sigma(1.0))
    z = torch.randn(shape, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    return a1 * MU + torch.sqrt(a1 * a1 * S ** 2 + s1 * s1) * z


# variance error of DPM-Solver++(2M) on this problem from discretisation alone (measured exactly by the affine
# propagation in test_discretisation_error_converges: 10 steps 5.4-7.4 %, 20 steps 2.6 %)
DISC_VAR_ALLOWANCE = {10: 0.08, 20: 0.03}


@pytest.mark.parametrize("steps", [10, 20])
def test_gaussian_samples_match_analytic_mean_and_variance(steps: int) -> None:
    b, n_agents, frames = 6000, 2, 8  # 6000 * 2 * 7 = 84000 future samples per channel
    current = torch.tensor([0.3, -0.4, 1.0, 0.0], dtype=torch.float64)

    def clamp(x: torch.Tensor) -> torch.Tensor:
        return torch.cat([current.expand(x.shape[0], x.shape[1], 1, 4), x[:, :, 1:]], dim=2)

    x_start = _initial_latent((b, n_agents, frames, 4), seed=7)
    out = dpm_solver_pp_sample(gaussian_x0, x_start, SDE, steps=steps, order=2, correction_fn=clamp)
    # the clamped slice equals the current state exactly
    assert torch.equal(out[:, :, 0], current.expand(b, n_agents, 4))
    samples = out[:, :, 1:].reshape(-1, 4)
    n = samples.shape[0]
    mean, var = _final_law()
    # tolerances from the sample size: 5 standard errors (mean: sd / sqrt(n); variance: var * sqrt(2 / (n - 1)))
    tol_mean = 5.0 * torch.sqrt(var / n)
    assert bool(((samples.mean(0) - mean).abs() <= tol_mean).all()), (samples.mean(0), mean, tol_mean)
    rel_var = samples.var(0) / var - 1.0
    tol_var = 5.0 * math.sqrt(2.0 / (n - 1)) + DISC_VAR_ALLOWANCE[steps]
    assert bool((rel_var.abs() <= tol_var).all()), (rel_var, tol_var)


def _affine_law(order: int, steps: int, objective: str = "x0", dz: bool = True):
    """Exact mean / variance of the solver's output: the solver is affine in x_T for a Gaussian predictor."""
    solver = DPMSolverPP(SDE, objective=objective, order=order)
    fn = gaussian_x0 if objective == "x0" else gaussian_eps
    x = torch.stack([torch.zeros(4, dtype=torch.float64), torch.ones(4, dtype=torch.float64)])  # [2, 4]
    y = solver.sample(fn, x, steps=steps, denoise_to_zero=dz)
    slope, icpt = y[1] - y[0], y[0]
    a1, s1 = float(SDE.alpha(1.0)), float(SDE.sigma(1.0))
    return slope * a1 * MU + icpt, slope ** 2 * (a1 * a1 * S ** 2 + s1 * s1)


@pytest.mark.parametrize("order,min_ratio", [(1, 1.8), (2, 3.5), (3, 7.0)])
def test_discretisation_error_converges_at_the_solver_order(order: int, min_ratio: float) -> None:
    mean_ref, var_ref = _final_law()
    errs = []
    for steps in (20, 40, 80):
        mean, var = _affine_law(order, steps)
        assert float((mean - mean_ref).abs().max()) < 1e-9  # the exact predictor keeps the mean exactly
        errs.append(float((var / var_ref - 1.0).abs().max()))
    assert errs[0] / errs[1] > min_ratio and errs[1] / errs[2] > min_ratio, errs
    if order == 2:
        assert _affine_law(2, 10)[1].div(var_ref).sub(1).abs().max() < DISC_VAR_ALLOWANCE[10]
        assert _affine_law(2, 20)[1].div(var_ref).sub(1).abs().max() < DISC_VAR_ALLOWANCE[20]


def test_eps_objective_gives_the_same_sampler_as_x0() -> None:
    m_x0, v_x0 = _affine_law(2, 10, "x0")
    m_eps, v_eps = _affine_law(2, 10, "eps")
    assert torch.allclose(m_x0, m_eps, atol=1e-9) and torch.allclose(v_x0, v_eps, rtol=1e-9)


def test_order_one_is_ddim() -> None:
    def model_fn(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:  # any nonlinear data predictor
        return 0.8 * torch.tanh(x) + 0.3 * t.view(-1, 1) * x ** 2

    x_start = torch.randn(5, 6, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    steps = 10
    out = dpm_solver_pp_sample(model_fn, x_start, SDE, steps=steps, order=1, denoise_to_zero=False)
    # hand-written DDIM (eta = 0): x_s = alpha_s x0 + sigma_s (x_t - alpha_t x0) / sigma_t
    ts = solver_timesteps(SDE, steps)
    x = x_start.clone()
    for i in range(steps):
        t, s = float(ts[i]), float(ts[i + 1])
        x0 = model_fn(x, torch.full((5,), t, dtype=torch.float64))
        eps = (x - float(SDE.alpha(t)) * x0) / float(SDE.sigma(t))
        x = float(SDE.alpha(s)) * x0 + float(SDE.sigma(s)) * eps
    assert torch.allclose(out, x, atol=1e-10, rtol=1e-10)


def test_log_snr_spacing_and_step_orders() -> None:
    ts = solver_timesteps(SDE, 10)
    assert ts.shape == (11,) and float(ts[0]) == 1.0 and float(ts[-1]) == SDE.t_min
    dl = SDE.lambda_(ts)[1:] - SDE.lambda_(ts)[:-1]
    assert float((dl - dl[0]).abs().max()) < 1e-9 and float(dl[0]) > 0
    assert DPMSolverPP(SDE, order=2).step_orders(10) == [1] + [2] * 9
    assert DPMSolverPP(SDE, order=3).step_orders(20) == [1, 2] + [3] * 18
    assert DPMSolverPP(SDE, order=3).step_orders(5) == [1, 2, 3, 2, 1]  # lower-order final steps
    tu = solver_timesteps(SDE, 4, spacing="time_uniform")
    assert torch.allclose(tu, torch.linspace(1.0, SDE.t_min, 5, dtype=torch.float64))


def test_model_calls_and_determinism() -> None:
    calls = []

    def model_fn(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        calls.append(float(t[0]))
        assert t.shape == (x.shape[0],)
        return 0.5 * x

    x_start = torch.randn(3, 4, generator=torch.Generator().manual_seed(1))
    a = dpm_solver_pp_sample(model_fn, x_start, SDE, steps=10)
    assert len(calls) == 11  # steps + denoise-to-zero
    b = dpm_solver_pp_sample(model_fn, x_start, SDE, steps=10)
    assert torch.equal(a, b)
    calls.clear()
    dpm_solver_pp_sample(model_fn, x_start, SDE, steps=20, denoise_to_zero=False)
    assert len(calls) == 20 and calls[0] == 1.0


def test_correction_hook_runs_after_every_step() -> None:
    seen = []

    def model_fn(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        seen.append(x[:, 0].clone())
        return torch.zeros_like(x) + 3.0

    def clamp(x: torch.Tensor) -> torch.Tensor:
        y = x.clone()
        y[:, 0] = -1.0
        return y

    x_start = torch.randn(2, 3, generator=torch.Generator().manual_seed(2))
    out = dpm_solver_pp_sample(model_fn, x_start, SDE, steps=6, correction_fn=clamp)
    assert all(bool((s == -1.0).all()) for s in seen)  # every network input was corrected
    assert bool((out[:, 0] == -1.0).all()) and bool((out[:, 1:] == 3.0).all())


def test_bad_arguments_raise() -> None:
    with pytest.raises(ValueError, match="order"):
        DPMSolverPP(SDE, order=4)
    with pytest.raises(ValueError, match="steps"):
        solver_timesteps(SDE, 0)
    with pytest.raises(ValueError, match="spacing"):
        solver_timesteps(SDE, 3, spacing="karras")
