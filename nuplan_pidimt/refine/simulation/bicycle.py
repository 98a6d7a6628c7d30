"""Kinematic bicycle model about the rear axle, batched: the devkit's ``KinematicBicycleModel.propagate_state``.

Per step of dt: first-order lags on the acceleration and steering commands, forward Euler on
x' = v cos(h), y' = v sin(h), h' = v tan(delta) / L, v' = a, delta' = steering rate; delta clipped.
"""
from __future__ import annotations

import numpy as np

from nuplan_pidimt.geometry.planar import wrap_angle
from nuplan_pidimt.refine.config import MotionModelConfig
from nuplan_pidimt.refine.types import StateIndex


def propagate_bicycle(state: np.ndarray, accel_cmd: np.ndarray, steering_rate_cmd: np.ndarray, dt_s: float,
                      wheel_base_m: float, cfg: MotionModelConfig) -> np.ndarray:
    """One step for a batch of states.

    :param state: [N, len(StateIndex)] current states.
    :param accel_cmd: [N] ideal acceleration [m/s^2]; :param steering_rate_cmd: [N] ideal steering rate [rad/s].
    :return: [N, len(StateIndex)] next states.
    """
    x, y, h = state[:, StateIndex.X], state[:, StateIndex.Y], state[:, StateIndex.HEADING]
    v, a, delta = state[:, StateIndex.VELOCITY], state[:, StateIndex.ACCELERATION], state[:, StateIndex.STEERING_ANGLE]
    # control lag (devkit _update_commands)
    a_new = dt_s / (dt_s + cfg.accel_time_constant_s) * (accel_cmd - a) + a
    ideal_delta = dt_s * steering_rate_cmd + delta
    delta_lag = dt_s / (dt_s + cfg.steering_angle_time_constant_s) * (ideal_delta - delta) + delta
    delta_rate = (delta_lag - delta) / dt_s
    # forward Euler with the current steering angle and speed
    out = np.empty_like(state)
    out[:, StateIndex.X] = x + v * np.cos(h) * dt_s
    out[:, StateIndex.Y] = y + v * np.sin(h) * dt_s
    out[:, StateIndex.HEADING] = wrap_angle(h + v * np.tan(delta) / wheel_base_m * dt_s)
    v_next = v + a_new * dt_s
    delta_next = np.clip(delta + delta_rate * dt_s, -cfg.max_steering_angle_rad, cfg.max_steering_angle_rad)
    yaw_rate = v_next * np.tan(delta_next) / wheel_base_m
    out[:, StateIndex.VELOCITY] = v_next
    out[:, StateIndex.ACCELERATION] = a_new
    out[:, StateIndex.STEERING_ANGLE] = delta_next
    out[:, StateIndex.STEERING_RATE] = delta_rate
    out[:, StateIndex.YAW_RATE] = yaw_rate
    out[:, StateIndex.YAW_ACCEL] = (yaw_rate - state[:, StateIndex.YAW_RATE]) / dt_s
    return out
