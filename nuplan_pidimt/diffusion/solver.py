"""DPM-Solver++ (Lu et al. 2022, "DPM-Solver++: Fast Solver for Guided Sampling of Diffusion Probabilistic
Models"), multistep, data-prediction form, for the VP-SDE of :mod:`nuplan_pidimt.diffusion.sde`.

The probability-flow ODE in the half log-SNR ``lambda = log(alpha / sigma)`` has the exact solution
(DPM-Solver++ Eq. 9)

    x_t = (sigma_t / sigma_s) x_s + sigma_t * integral_{lambda_s}^{lambda_t} e^{lambda} x0_theta(x_lambda, lambda) d lambda

and the solver Taylor-expands the data prediction ``x0_theta`` in ``lambda`` around the newest step, estimating
its derivatives from the previous steps' predictions (multistep: one network call per step). With
``h = lambda_t - lambda_s``, ``phi_1 = expm1(-h)``, ``phi_2 = phi_1 / h + 1``, ``phi_3 = phi_2 / h - 1/2``:

    order 1 (= DDIM):  x_t = (sigma_t / sigma_s) x_s - alpha_t phi_1 x0_s
    order 2 (2M, Alg. 2 of the paper):
                       D = (1 + 1/(2 r)) x0_s - 1/(2 r) x0_prev,  r = h_prev / h,
                       x_t = (sigma_t / sigma_s) x_s - alpha_t phi_1 D
    order 3 (3M):      x_t = (sigma_t / sigma_s) x_s - alpha_t phi_1 x0_s + alpha_t phi_2 D1 - alpha_t phi_3 D2
                       with D1 ~ h x0' and D2 ~ h^2 x0'' from the last three predictions.

The order-3 coefficients are derived here from the Taylor integral (``int_0^h e^{u-h} u^2 / 2 du = -h^2 phi_3``),
so D2 below estimates ``h^2 x0''`` (not ``h^2 x0'' / 2``); the test suite checks the step is exact for a
quadratic ``x0(lambda)``.

Time steps run from ``t_start = 1`` to ``t_end = t_min``, equally spaced in lambda (``logSNR``, default) or in t.
The first steps of a multistep solver use lower orders (no history yet); with ``lower_order_final`` and fewer
than 10 steps the last steps drop order too, as in the DPM-Solver reference code, which keeps few-step sampling
stable. ``denoise_to_zero`` returns the data prediction at ``t_end`` (one extra network call).

The solver knows nothing of the network: it calls ``model_fn(x, t) -> prediction`` with ``t`` a [B] tensor,
``correction_fn(x) -> x`` after every update (Pi-DiMT clamps the current-state slice there) and, if given,
``data_fn(x0, t) -> x0`` on every data prediction before the solver uses it (a constraint on the denoised sample,
e.g. Pi-DiMT's collision constraint). It is deterministic for a given initial latent.
"""
from __future__ import annotations

from typing import Callable, List, Optional

import torch
from torch import Tensor

from nuplan_pidimt.diffusion.sde import VPSDE

ModelFn = Callable[[Tensor, Tensor], Tensor]
CorrectionFn = Callable[[Tensor], Tensor]
DataFn = Callable[[Tensor, Tensor], Tensor]


def solver_timesteps(sde: VPSDE, steps: int, spacing: str = "logSNR", t_start: float = 1.0,
                     t_end: Optional[float] = None) -> Tensor:
    """``steps + 1`` decreasing times from ``t_start`` to ``t_end`` (float64).

    :param spacing: ``logSNR`` (equal steps in lambda) or ``time_uniform``.
    """
    t_end = sde.t_min if t_end is None else float(t_end)
    if steps < 1:
        raise ValueError(f"solver steps must be >= 1, got {steps}")
    if not 0 < t_end < t_start <= 1.0:
        raise ValueError(f"solver needs 0 < t_end < t_start <= 1, got t_end={t_end}, t_start={t_start}")
    if spacing == "logSNR":
        lam_s = sde.lambda_(torch.tensor(t_start, dtype=torch.float64))
        lam_e = sde.lambda_(torch.tensor(t_end, dtype=torch.float64))
        lams = torch.linspace(float(lam_s), float(lam_e), steps + 1, dtype=torch.float64)
        ts = sde.inverse_lambda(lams)
        ts[0], ts[-1] = t_start, t_end  # exact end points (the inverse round-trips to ~1e-16)
        return ts
    if spacing == "time_uniform":
        return torch.linspace(t_start, t_end, steps + 1, dtype=torch.float64)
    raise ValueError(f"solver spacing must be logSNR|time_uniform, got {spacing!r}")


def to_data_prediction(sde: VPSDE, objective: str, x: Tensor, t: Tensor, out: Tensor) -> Tensor:
    """Convert a network output into x0: identity for ``x0``; ``(x - sigma_t eps) / alpha_t`` for ``eps``.

    :param t: [B] times; broadcast over the trailing dims of ``x`` [B, ...].
    """
    if objective == "x0":
        return out
    if objective == "eps":
        shape = (-1,) + (1,) * (x.dim() - 1)
        a = sde.alpha(t.to(torch.float64)).to(x.dtype).view(shape)
        s = sde.sigma(t.to(torch.float64)).to(x.dtype).view(shape)
        return (x - s * out) / a
    raise ValueError(f"objective must be x0|eps, got {objective!r}")


class DPMSolverPP:
    """Multistep DPM-Solver++ in data-prediction form.

    :param sde: the noise schedule.
    :param objective: what ``model_fn`` predicts: ``x0`` or ``eps`` (the unit-variance noise).
    :param order: 1, 2 (default) or 3.
    :param spacing: ``logSNR`` or ``time_uniform``.
    :param lower_order_final: use lower orders in the last steps when ``steps < 10``.
    """

    def __init__(self, sde: VPSDE, objective: str = "x0", order: int = 2, spacing: str = "logSNR",
                 lower_order_final: bool = True) -> None:
        if order not in (1, 2, 3):
            raise ValueError(f"DPMSolverPP order must be 1, 2 or 3, got {order}")
        if objective not in ("x0", "eps"):
            raise ValueError(f"DPMSolverPP objective must be x0|eps, got {objective!r}")
        self.sde = sde
        self.objective = objective
        self.order = order
        self.spacing = spacing
        self.lower_order_final = lower_order_final

    def step_orders(self, steps: int) -> List[int]:
        """The order used at each of the ``steps`` updates."""
        orders = []
        for i in range(1, steps + 1):
            o = min(self.order, i)  # warm-up: only i predictions exist at step i
            if self.lower_order_final and steps < 10:
                o = min(o, steps + 1 - i)
            orders.append(o)
        return orders

    def times(self, steps: int, t_start: float = 1.0, t_end: Optional[float] = None) -> Tensor:
        """The ``steps + 1`` times (float64) at which :meth:`sample` calls ``model_fn`` (the last one only with
        ``denoise_to_zero``): a model can prepare its per-time work for all of them at once."""
        return solver_timesteps(self.sde, steps, self.spacing, t_start, t_end)

    def sample(self, model_fn: ModelFn, x_start: Tensor, steps: int = 10,
               correction_fn: Optional[CorrectionFn] = None, t_start: float = 1.0, t_end: Optional[float] = None,
               denoise_to_zero: bool = True, data_fn: Optional[DataFn] = None) -> Tensor:
        """Integrate the probability-flow ODE from ``t_start`` to ``t_end``.

        :param model_fn: ``(x [B, ...], t [B]) -> prediction [B, ...]`` (x0 or eps per ``objective``).
        :param x_start: initial latent [B, ...] at ``t_start``.
        :param steps: solver updates (one network call each; +1 with ``denoise_to_zero``).
        :param correction_fn: applied to the state after every update (and to ``x_start``).
        :param data_fn: ``(x0 [B, ...], t [B]) -> x0`` applied to every data prediction (None: unchanged).
        :return: the sample [B, ...] (x at t_end, or the data prediction there with ``denoise_to_zero``).
        """
        sde = self.sde
        ts = solver_timesteps(sde, steps, self.spacing, t_start, t_end)  # [steps + 1] float64
        lams = sde.lambda_(ts)
        alphas, sigmas = sde.alpha(ts), sde.sigma(ts)
        orders = self.step_orders(steps)
        batch = x_start.shape[0]
        dtype = x_start.dtype

        def predict(x: Tensor, i: int) -> Tensor:
            t_vec = torch.full((batch,), float(ts[i]), dtype=dtype, device=x.device)
            x0 = to_data_prediction(sde, self.objective, x, t_vec, model_fn(x, t_vec))
            return x0 if data_fn is None else data_fn(x0, t_vec)

        x = x_start if correction_fn is None else correction_fn(x_start)
        preds: List[Tensor] = [predict(x, 0)]  # newest last
        for i in range(1, steps + 1):
            h = float(lams[i] - lams[i - 1])
            phi_1 = torch.expm1(torch.tensor(-h, dtype=torch.float64))
            ratio = float(sigmas[i] / sigmas[i - 1])
            a_t = float(alphas[i])
            order = orders[i - 1]
            x0_s = preds[-1]
            if order == 1:
                # DPM-Solver++ order 1 = DDIM: x_t = (sigma_t / sigma_s) x_s - alpha_t (e^{-h} - 1) x0_s
                x = ratio * x - a_t * float(phi_1) * x0_s
            elif order == 2:
                # DPM-Solver++(2M), Alg. 2: D = (1 + 1/(2r)) x0_s - 1/(2r) x0_prev, r = h_prev / h
                r = float(lams[i - 1] - lams[i - 2]) / h
                d = (1.0 + 0.5 / r) * x0_s - (0.5 / r) * preds[-2]
                x = ratio * x - a_t * float(phi_1) * d
            else:
                # DPM-Solver++(3M): second-order Taylor term of x0(lambda) from three predictions
                h_0 = float(lams[i - 1] - lams[i - 2])
                h_1 = float(lams[i - 2] - lams[i - 3])
                r0, r1 = h_0 / h, h_1 / h
                d1_0 = (x0_s - preds[-2]) / r0  # ~ h x0'(lambda_s - h_0 / 2)
                d1_1 = (preds[-2] - preds[-3]) / r1  # ~ h x0'(lambda_s - h_0 - h_1 / 2)
                d1 = d1_0 + (r0 / (r0 + r1)) * (d1_0 - d1_1)  # ~ h x0'(lambda_s)
                d2 = (2.0 / (r0 + r1)) * (d1_0 - d1_1)  # ~ h^2 x0''(lambda_s)
                phi_2 = phi_1 / h + 1.0
                phi_3 = phi_2 / h - 0.5
                x = (ratio * x - a_t * float(phi_1) * x0_s + a_t * float(phi_2) * d1
                     - a_t * float(phi_3) * d2)
            if correction_fn is not None:
                x = correction_fn(x)
            if i < steps or denoise_to_zero:
                preds.append(predict(x, i))
                if len(preds) > 3:
                    preds.pop(0)
        if denoise_to_zero:
            x = preds[-1]
            if correction_fn is not None:
                x = correction_fn(x)
        return x


def dpm_solver_pp_sample(model_fn: ModelFn, x_start: Tensor, sde: VPSDE, steps: int = 10, order: int = 2,
                         objective: str = "x0", spacing: str = "logSNR",
                         correction_fn: Optional[CorrectionFn] = None, denoise_to_zero: bool = True,
                         lower_order_final: bool = True, t_start: float = 1.0,
                         t_end: Optional[float] = None) -> Tensor:
    """Functional form of :meth:`DPMSolverPP.sample`."""
    solver = DPMSolverPP(sde, objective=objective, order=order, spacing=spacing,
                         lower_order_final=lower_order_final)
    return solver.sample(model_fn, x_start, steps=steps, correction_fn=correction_fn, t_start=t_start,
                         t_end=t_end, denoise_to_zero=denoise_to_zero)


__all__ = ["DPMSolverPP", "dpm_solver_pp_sample", "solver_timesteps", "to_data_prediction"]
