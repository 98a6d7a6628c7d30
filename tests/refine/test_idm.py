"""IDM of the refiner's proposals: hand-computed equilibria and stopping gaps."""
from __future__ import annotations

import numpy as np
import pytest

from nuplan_pidimt.refine.config import IDMConfig
from nuplan_pidimt.refine.geometry import Path
from nuplan_pidimt.refine.observation.forecast import forecast_agents
from nuplan_pidimt.refine.observation.occupancy import Occupancy
from nuplan_pidimt.refine.proposal.idm import PathLeadFinder, idm_accel, idm_rollout
from nuplan_pidimt.refine.types import AgentsArray, AgentType

CFG = IDMConfig()


def test_idm_accel_hand_values():
    # free road at half the target speed: a = 1.5 * (1 - 0.5^4) = 1.40625
    assert idm_accel(np.array([5.0]), np.array([10.0]), np.array([np.inf]), np.array([0.0]), CFG)[0] == \
        pytest.approx(1.5 * (1 - 0.5 ** 4))
    # standstill exactly at the min gap behind a stopped lead: s* = s0, a = 1.5 * (1 - 0 - 1) = 0
    assert idm_accel(np.array([0.0]), np.array([10.0]), np.array([1.0]), np.array([0.0]), CFG)[0] == \
        pytest.approx(0.0, abs=1e-12)
    # v = 5, lead stopped 20 m ahead: s* = 1 + 7.5 + 25 / (2 sqrt(4.5)), a = 1.5 (1 - (5/10)^4 - (s*/20)^2)
    s_star = 1 + 5 * 1.5 + 5 * 5 / (2 * np.sqrt(1.5 * 3.0))
    expected = 1.5 * (1 - 0.5 ** 4 - (s_star / 20) ** 2)
    assert idm_accel(np.array([5.0]), np.array([10.0]), np.array([20.0]), np.array([0.0]), CFG)[0] == \
        pytest.approx(expected)
    # clipped to the comfortable deceleration
    assert idm_accel(np.array([10.0]), np.array([10.0]), np.array([2.0]), np.array([0.0]), CFG)[0] == -3.0


def test_idm_stops_behind_stationary_lead_at_min_gap():
    lead_s = 40.0  # bumper-relative: the gap is lead_s - s

    def lead(t, s):
        return lead_s - s, np.zeros_like(s)

    s, v, a = idm_rollout(np.zeros(1), np.array([8.0]), np.array([10.0]), lead, steps=400, dt_s=0.1, cfg=CFG)
    gaps = lead_s - s[0]
    assert v[0, -1] < 0.05
    assert gaps[-1] == pytest.approx(CFG.min_gap_m, abs=0.15)  # equilibrium gap s0 = 1 m
    assert gaps.min() > 0.8
    assert np.all(a[0] >= -CFG.decel_max_mps2 - 1e-9) and np.all(a[0] <= CFG.accel_max_mps2 + 1e-9)


def test_idm_free_road_reaches_target_speed():
    def free(t, s):
        return np.full_like(s, np.inf), np.zeros_like(s)

    s, v, _ = idm_rollout(np.zeros(2), np.array([0.0, 12.0]), np.array([6.0, 6.0]), free, 300, 0.1, CFG)
    assert v[:, -1] == pytest.approx([6.0, 6.0], abs=0.05)  # accelerates from 0, slows from 12
    assert np.all(np.diff(v[0]) >= -1e-12)


def test_idm_with_occupancy_stops_before_parked_car():
    # straight path along x; a parked car whose rear edge is at x = 30 m; ego bumper at rear axle + 4 m
    path = Path(np.array([[0.0, 0.0], [200.0, 0.0]])).resampled(0.5)
    agents = AgentsArray(np.array([[32.4, 0.0, 0.0, 0.0, 0.0]]), np.array([[4.8, 2.0]]),
                         np.array([AgentType.VEHICLE]))
    occ = Occupancy(forecast_agents(agents, 300, 0.1))
    front = 4.0
    lead = PathLeadFinder([path], np.zeros(1, dtype=np.int64), occ, 2.0, front, 0.5)
    s, v, _ = idm_rollout(np.zeros(1), np.array([8.0]), np.array([10.0]), lead, 300, 0.1, CFG)
    gap = 30.0 - (s[0, -1] + front)
    assert v[0, -1] < 0.05
    # the lead edge is seen at the start of its 0.5 m segment: final gap in [s0, s0 + resolution]
    assert CFG.min_gap_m - 0.15 <= gap <= CFG.min_gap_m + 0.5 + 0.15
