"""Comfort of simulated trajectories with the devkit's ``ego_is_comfortable`` bounds, batched.

Derivatives follow the devkit's ``state_extractors``: Savitzky-Golay smoothing of the acceleration and
Savitzky-Golay derivatives for jerk, yaw rate and yaw acceleration (mode 'interp': the edge windows' polynomial is
evaluated at the edge points), here in numpy over [N, T+1] arrays.
"""
from __future__ import annotations

import functools
import math
from typing import Optional

import numpy as np

from nuplan_pidimt.refine.config import ComfortConfig
from nuplan_pidimt.refine.types import StateIndex


@functools.lru_cache(maxsize=64)
def _savgol_coeffs(w: int, p: int, deriv: int, delta: float) -> np.ndarray:
    """[w, w]: row c = weights giving the deriv-th derivative at window position c (least-squares polynomial)."""
    pos = np.arange(w)
    coeffs = np.empty((w, w))
    for c in range(w):
        vander = np.vander(pos - c, p + 1, increasing=True).astype(np.float64)  # [w, p+1]
        coeffs[c] = np.linalg.pinv(vander)[deriv] * math.factorial(deriv) / delta ** deriv
    coeffs.setflags(write=False)
    return coeffs


def savgol(y: np.ndarray, window: int, poly_order: int, deriv: int = 0, delta: float = 1.0) -> np.ndarray:
    """Savitzky-Golay filter / derivative along the last axis (equals ``scipy.signal.savgol_filter`` with
    ``mode='interp'`` for odd windows).

    :param y: [..., n]; the window is shrunk to n when longer and an even window to the odd one below it (scipy
        centres even windows between samples; the devkit's 8-sample acceleration window becomes 7 here), and the
        order to window - 1.
    """
    y = np.asarray(y, dtype=np.float64)
    n = y.shape[-1]
    w = min(window, n)
    if w % 2 == 0:
        w -= 1
    p = min(poly_order, w - 1)
    if deriv > p:
        return np.zeros_like(y)
    half = w // 2
    pos = np.arange(w)
    coeffs = _savgol_coeffs(w, p, deriv, float(delta))
    start = np.clip(np.arange(n) - half, 0, n - w)  # window start per output point
    at = np.arange(n) - start  # evaluation position inside the window
    idx = start[:, None] + pos[None]  # [n, w]
    return np.einsum("...nw,nw->...n", y[..., idx], coeffs[at])


def comfort_metrics(states: np.ndarray, dt_s: float, rear_axle_to_center_m: float,
                    cfg: ComfortConfig) -> dict:
    """Comfort quantities of simulated states [N, T+1, len(StateIndex)] -> dict of [N, T+1] arrays.

    Longitudinal acceleration is at the box centre (the devkit adds d (omega^2 + omega_dot)); lateral acceleration is
    v * omega (the devkit's centre lateral acceleration of a kinematic bicycle is identically 0, so this is stricter).
    """
    v = states[..., StateIndex.VELOCITY]
    a = states[..., StateIndex.ACCELERATION]
    yaw_rate_state = states[..., StateIndex.YAW_RATE]
    yaw_accel_state = states[..., StateIndex.YAW_ACCEL]
    heading = np.unwrap(states[..., StateIndex.HEADING], axis=-1)
    lon_raw = a + rear_axle_to_center_m * (yaw_rate_state ** 2 + yaw_accel_state)
    lon = savgol(lon_raw, cfg.accel_window, cfg.poly_order)
    lat = savgol(v * yaw_rate_state, cfg.accel_window, cfg.poly_order)
    mag = savgol(np.abs(a), cfg.accel_window, cfg.poly_order)
    return {
        "lon_accel": lon,
        "lat_accel": lat,
        "jerk": savgol(mag, cfg.derivative_window, cfg.poly_order, deriv=1, delta=dt_s),
        "lon_jerk": savgol(lon, cfg.derivative_window, cfg.poly_order, deriv=1, delta=dt_s),
        "yaw_rate": savgol(heading, cfg.yaw_window, cfg.poly_order, deriv=1, delta=dt_s),
        "yaw_accel": savgol(heading, cfg.yaw_window, cfg.yaw_accel_poly_order, deriv=2, delta=dt_s),
    }


def is_comfortable(states: np.ndarray, dt_s: float, rear_axle_to_center_m: float, cfg: ComfortConfig,
                   history: Optional[np.ndarray] = None) -> np.ndarray:
    """[N] 1.0 where every comfort quantity stays within its bound over the whole horizon, else 0.0.

    :param states: [N, T+1, len(StateIndex)], row 0 = now.
    :param history: optional [H, len(StateIndex)] driven past states at ``dt_s`` (oldest first, ending one step
        before now). Its last ``round(cfg.history_s / dt_s)`` rows are put before every proposal, so the smoothing
        windows see the junction between what the ego did and what the proposal does; bounds are checked from now on.
    """
    h = 0 if history is None else min(cfg.history_steps(dt_s), len(history))
    if h > 0:
        past = np.broadcast_to(np.asarray(history, dtype=np.float64)[-h:], (states.shape[0], h, states.shape[2]))
        states = np.concatenate([past, states], axis=1)  # [N, h + T + 1, S]
    m = comfort_metrics(states, dt_s, rear_axle_to_center_m, cfg)
    if h > 0:
        m = {k: v[:, h:] for k, v in m.items()}
    ok = ((m["lon_accel"] >= cfg.min_lon_accel_mps2) & (m["lon_accel"] <= cfg.max_lon_accel_mps2)
          & (np.abs(m["lat_accel"]) <= cfg.max_abs_lat_accel_mps2)
          & (np.abs(m["jerk"]) <= cfg.max_abs_jerk_mps3)
          & (np.abs(m["lon_jerk"]) <= cfg.max_abs_lon_jerk_mps3)
          & (np.abs(m["yaw_rate"]) <= cfg.max_abs_yaw_rate_radps)
          & (np.abs(m["yaw_accel"]) <= cfg.max_abs_yaw_accel_radps2))
    return np.all(ok, axis=-1).astype(np.float64)
