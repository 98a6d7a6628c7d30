"""Batched kinematic bicycle + LQR tracker: hand-computed motions and tracking bounds."""
from __future__ import annotations

import numpy as np
import pytest

from nuplan_pidimt.refine.config import MotionModelConfig, TrackerConfig
from nuplan_pidimt.refine.simulation.bicycle import propagate_bicycle
from nuplan_pidimt.refine.simulation.tracker import fit_velocity_curvature_profiles, simulate
from nuplan_pidimt.refine.types import StateIndex

WB = 3.089
DT = 0.1


def _ego(x=0.0, y=0.0, h=0.0, v=0.0, steer=0.0):
    return np.array([x, y, h, v, 0.0, 0.0, 0.0, steer, v * np.tan(steer) / WB])


def test_bicycle_straight_constant_speed():
    state = np.zeros((1, len(StateIndex)))
    state[0, StateIndex.VELOCITY] = 10.0
    for _ in range(10):
        state = propagate_bicycle(state, np.zeros(1), np.zeros(1), DT, WB, MotionModelConfig())
    assert state[0, StateIndex.X] == pytest.approx(10.0)
    assert state[0, StateIndex.Y] == pytest.approx(0.0)
    assert state[0, StateIndex.VELOCITY] == pytest.approx(10.0)


def test_bicycle_acceleration_lag_and_yaw_rate():
    cfg = MotionModelConfig()
    state = np.zeros((1, len(StateIndex)))
    state[0, StateIndex.VELOCITY] = 5.0
    state[0, StateIndex.STEERING_ANGLE] = 0.1
    nxt = propagate_bicycle(state, np.array([2.0]), np.zeros(1), DT, WB, cfg)
    # first-order lag: a = dt / (dt + 0.2) * 2 = 2/3; v = 5 + 0.1 * 2/3; heading = 5 tan(0.1) / L * dt
    assert nxt[0, StateIndex.ACCELERATION] == pytest.approx(2.0 / 3.0)
    assert nxt[0, StateIndex.VELOCITY] == pytest.approx(5.0 + 0.1 * 2.0 / 3.0)
    assert nxt[0, StateIndex.HEADING] == pytest.approx(5.0 * np.tan(0.1) / WB * DT)
    assert nxt[0, StateIndex.X] == pytest.approx(0.5)


def _circle_reference(radius, speed, steps=80):
    s = speed * DT * np.arange(steps + 1)
    th = s / radius
    return np.stack([radius * np.sin(th), radius * (1 - np.cos(th)), th], axis=1)


def test_profile_fit_on_constant_speed_circle():
    ref = _circle_reference(30.0, 8.0)
    vel, curv = fit_velocity_curvature_profiles(ref[None], DT, TrackerConfig())
    # chord / dt on a circle: 2 R sin(ds / 2R) / dt ~ v; curvature: heading change / ds = 1 / R
    assert vel[0] == pytest.approx(np.full(80, 2 * 30.0 * np.sin(0.8 / 60.0) / DT), abs=1e-3)
    assert curv[0] == pytest.approx(np.full(80, 1 / 30.0), abs=2e-4)


def test_lqr_tracks_straight_reference_from_lateral_offset():
    ref = np.stack([10.0 * DT * np.arange(81), np.zeros(81), np.zeros(81)], axis=1)
    states = simulate(ref[None], _ego(y=0.5, v=10.0), 80, WB, TrackerConfig(), MotionModelConfig())
    lat = states[0, :, StateIndex.Y]
    assert abs(lat[-1]) < 0.05  # converged
    assert np.max(np.abs(lat)) <= 0.5 + 1e-6  # no overshoot beyond the initial error
    assert states[0, -1, StateIndex.VELOCITY] == pytest.approx(10.0, abs=0.1)


def test_lqr_tracks_constant_radius_reference():
    radius, speed = 30.0, 8.0
    ref = _circle_reference(radius, speed)
    steer0 = np.arctan(WB / radius)
    states = simulate(ref[None], _ego(v=speed, steer=steer0), 40, WB, TrackerConfig(), MotionModelConfig())
    xy = states[0, :, :2]
    radial_err = np.abs(np.hypot(xy[:, 0], xy[:, 1] - radius) - radius)  # distance from the reference circle
    assert radial_err.max() < 0.2
    along = np.linalg.norm(xy - ref[:41, :2], axis=1)
    assert along.max() < 0.5


def test_simulate_batches_independent_proposals():
    ref_a = np.stack([10.0 * DT * np.arange(81), np.zeros(81), np.zeros(81)], axis=1)
    ref_b = _circle_reference(30.0, 8.0)
    ego = _ego(v=9.0)
    both = simulate(np.stack([ref_a, ref_b]), ego, 40, WB, TrackerConfig(), MotionModelConfig())
    one = simulate(ref_b[None], ego, 40, WB, TrackerConfig(), MotionModelConfig())
    np.testing.assert_allclose(both[1], one[0], atol=1e-12)
