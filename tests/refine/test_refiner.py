"""The refiner end to end on hand-made scenes where the right answer is obvious."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from nuplan_pidimt.refine import (
    AgentsArray,
    AgentType,
    ProposalKind,
    RefineConfig,
    RefineInputs,
    StateIndex,
    load_refine_config,
    refine,
)
from nuplan_pidimt.refine.bench import straight_road_scene
from nuplan_pidimt.refine.types import VehicleDims

FRONT = VehicleDims().rear_axle_to_center_m + VehicleDims().length_m / 2


def with_agents(inputs: RefineInputs, states, sizes=None, types=None) -> RefineInputs:
    states = np.asarray(states, dtype=np.float64)
    sizes = np.tile([4.8, 2.0], (len(states), 1)) if sizes is None else sizes
    types = np.full(len(states), AgentType.VEHICLE) if types is None else types
    return dataclasses.replace(inputs, agents=AgentsArray(states, sizes, types))


def test_free_road_keeps_the_learned_plan():
    inputs = with_agents(straight_road_scene(with_learned=True, ego_speed_mps=10.0), np.zeros((0, 5)))
    # the learned plan accelerates at 2 m/s^2 to the speed limit (15 m/s): no IDM proposal makes more progress
    t = np.arange(81) * 0.1
    v = np.minimum(10.0 + 2.0 * t, 15.0)
    x = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * 0.1)])
    inputs.learned_trajectory = np.stack([x[1:], np.zeros(80), np.zeros(80)], axis=1)
    res = refine(inputs, RefineConfig())
    assert res.kind == ProposalKind.RAW_LEARNED and not res.emergency_brake
    np.testing.assert_allclose(res.trajectory[1:, :2], inputs.learned_trajectory[:, :2])
    assert res.trajectory.shape == (81, len(StateIndex))


def test_learned_plan_into_a_parked_car_is_replaced_by_a_stop():
    # the learned plan drives on at 10 m/s; a parked car sits 40 m ahead on the ego lane
    inputs = straight_road_scene(with_learned=True, ego_speed_mps=10.0)
    inputs = with_agents(inputs, [[40.0, 0.0, 0.0, 0.0, 0.0]])
    t = np.arange(1, 81) * 0.1
    inputs.learned_trajectory = np.stack([10.0 * t, np.zeros(80), np.zeros(80)], axis=1)
    res = refine(inputs, RefineConfig())
    raw = int(np.flatnonzero(res.proposal_kinds == ProposalKind.RAW_LEARNED)[0])
    assert res.metrics["no_at_fault_collision"][raw] == 0.0
    assert res.kind in (ProposalKind.CENTERLINE, ProposalKind.LEARNED_PATH)
    assert res.metrics["no_at_fault_collision"][res.best_index] == 1.0
    # the chosen IDM plan stops behind the car within [min gap, min gap + path resolution] of its rear (37.6 m)
    front_x = res.trajectory[:, StateIndex.X] + FRONT
    assert front_x.max() < 37.6
    assert res.trajectory[-1, StateIndex.VELOCITY] < 0.5


def test_emergency_brake_when_every_proposal_collides_soon():
    # 10 m/s with a stopped car 5 m ahead of the bumper: stopping takes 10^2 / (2 * 3) = 16.7 m with IDM's 3 m/s^2
    inputs = straight_road_scene(with_learned=True, ego_speed_mps=10.0)
    inputs = with_agents(inputs, [[FRONT + 5.0 + 2.4, 0.0, 0.0, 0.0, 0.0]])
    cfg = RefineConfig()
    res = refine(inputs, cfg)
    assert res.emergency_brake and res.kind == ProposalKind.EMERGENCY_BRAKE and res.best_index == -1
    v = res.trajectory[:, StateIndex.VELOCITY]
    assert v[0] == pytest.approx(10.0)
    np.testing.assert_allclose(np.diff(v)[:20], -cfg.emergency_decel_mps2 * cfg.dt_s, atol=1e-9)
    assert v[-1] == 0.0
    # no brake when the car is far enough to stop behind it
    far = with_agents(inputs, [[FRONT + 40.0 + 2.4, 0.0, 0.0, 0.0, 0.0]])
    assert not refine(far, cfg).emergency_brake


def test_refine_only_mode_is_pdm_closed_style():
    inputs = straight_road_scene(with_learned=False, ego_speed_mps=8.0)
    res = refine(inputs, RefineConfig(mode="refine_only"))
    assert len(res.scores) == 15
    assert np.all(res.proposal_kinds == ProposalKind.CENTERLINE)
    assert sorted(set(res.proposal_lateral_offsets_m)) == [-1.0, 0.0, 1.0]
    # a straight road: the offsets tie with the centerline, which wins the tie
    assert res.proposal_lateral_offsets_m[res.best_index] == 0.0
    # lead at 5 m/s 30 m ahead: the chosen plan never closes in on it
    lead_x = 30.0 + 5.0 * np.arange(81) * 0.1 - 2.4
    assert np.all(res.trajectory[:, StateIndex.X] + FRONT < lead_x)


def test_blocked_ego_lane_picks_a_lateral_offset_of_the_learned_path():
    # a broken-down static object occupies the right half of the ego lane 25 m ahead; the learned plan drives
    # straight through it, its +1 m (left) offset passes by
    inputs = straight_road_scene(with_learned=True, ego_speed_mps=6.0)
    inputs = with_agents(inputs, [[25.0, -1.4, 0.0, 0.0, 0.0]], sizes=np.array([[2.0, 1.2]]),
                         types=np.array([AgentType.STATIC_OBJECT]))
    t = np.arange(1, 81) * 0.1
    inputs.learned_trajectory = np.stack([6.0 * t, np.zeros(80), np.zeros(80)], axis=1)
    res = refine(inputs, RefineConfig())
    assert res.kind == ProposalKind.LEARNED_PATH
    progress = res.metrics["progress_m"]
    # the raw plan hits the object (static: 0.5); the centerline and the 0 / -1 m paths stop behind it (IDM); only
    # the +1 m path passes (its right side at y = -0.15 > -0.8, the object's left edge)
    raw = int(np.flatnonzero(res.proposal_kinds == ProposalKind.RAW_LEARNED)[0])
    assert res.metrics["no_at_fault_collision"][raw] == 0.5
    assert res.metrics["no_at_fault_collision"][res.best_index] == 1.0
    assert res.trajectory[-1, StateIndex.Y] == pytest.approx(1.0, abs=1e-6)
    assert res.proposal_lateral_offsets_m[res.best_index] == 1.0
    assert progress[res.best_index] > 25.0 > progress[res.proposal_kinds == ProposalKind.CENTERLINE].max()


def test_config_yaml_round_trip(tmp_path):
    import yaml

    cfg = RefineConfig(mode="refine_only")
    path = tmp_path / "refine.yaml"
    path.write_text(yaml.safe_dump(cfg.to_dict()))
    assert load_refine_config(str(path)) == cfg
    with pytest.raises(ValueError, match="unknown key"):
        RefineConfig.from_dict({"idm": {"min_gap": 1.0}})
    with pytest.raises(ValueError, match="mode"):
        RefineConfig(mode="pdm")


def test_default_yaml_is_the_default_config():
    from pathlib import Path

    default = Path(__file__).resolve().parents[2] / "config" / "refine" / "default.yaml"
    assert load_refine_config(str(default)) == RefineConfig()


def test_bad_inputs_name_the_problem():
    inputs = straight_road_scene()
    with pytest.raises(ValueError, match="ego_state"):
        dataclasses.replace(inputs, ego_state=np.zeros(5))
    with pytest.raises(ValueError, match="centerline"):
        dataclasses.replace(inputs, centerline=np.zeros((1, 3)))
    with pytest.raises(ValueError, match="predictions"):
        AgentsArray(np.zeros((2, 5)), np.ones((2, 2)), np.zeros(2), predictions=np.zeros((3, 10, 3)))


def test_core_never_imports_the_devkit():
    import subprocess
    import sys

    code = ("import sys, nuplan_pidimt.refine, nuplan_pidimt.refine.bench; "
            "bad = [m for m in sys.modules if m == 'nuplan' or m.startswith('nuplan.')]; "
            "print(bad); sys.exit(1 if bad else 0)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr


def test_idm_target_speed_follows_the_lane_limit_at_the_ego():
    # limit 10 m/s on the ego's stretch, unknown (-> 15 m/s) further on; free road, start at rest
    inputs = with_agents(straight_road_scene(with_learned=False, ego_speed_mps=0.0), np.zeros((0, 5)))
    limits = np.where(inputs.centerline[:, 0] < 100.0, 10.0, np.nan)
    res = refine(dataclasses.replace(inputs, centerline_speed_limits_mps=limits), RefineConfig(mode="refine_only"))
    assert res.proposal_speed_fractions[res.best_index] == 1.0
    # free-road IDM by hand: v' = 1.5 (1 - (v / 10)^4), Euler at 0.1 s
    v = 0.0
    for _ in range(80):
        v = v + 0.1 * 1.5 * (1 - (v / 10.0) ** 4)
    assert res.trajectory[-1, StateIndex.VELOCITY] == pytest.approx(v, abs=1e-6)
    unknown = refine(dataclasses.replace(inputs, centerline_speed_limits_mps=np.full(len(limits), np.nan)),
                     RefineConfig(mode="refine_only"))
    assert unknown.trajectory[-1, StateIndex.VELOCITY] > v + 1.0  # 15 m/s target


def test_without_lanes_direction_and_speed_gates_are_neutral():
    inputs = dataclasses.replace(straight_road_scene(with_learned=True), lanes=[])
    res = refine(inputs, RefineConfig())
    assert np.all(res.metrics["driving_direction"] == 1.0) and np.all(res.metrics["speed_limit"] == 1.0)
    assert np.all(np.isfinite(res.trajectory)) and res.scores.max() > 0.9


def test_tie_preference_decides_between_equal_scores():
    # the learned plan is the 10 m/s lane-keeping the ego does anyway, on an empty road with a 10 m/s limit:
    # raw plan, learned path x IDM at 1.0 and centerline x IDM at 1.0 all score 1 (same progress, no violation)
    inputs = with_agents(straight_road_scene(with_learned=True, ego_speed_mps=10.0), np.zeros((0, 5)))
    inputs.centerline_speed_limits_mps = np.full(len(inputs.centerline), 10.0)
    t = np.arange(1, 81) * 0.1
    inputs.learned_trajectory = np.stack([10.0 * t, np.zeros(80), np.zeros(80)], axis=1)
    learned = refine(inputs, RefineConfig())
    rules = refine(inputs, RefineConfig(tie_preference="rules"))
    np.testing.assert_allclose(learned.scores, rules.scores)
    best = learned.scores.max()
    tied = set(ProposalKind(int(k)) for k in learned.proposal_kinds[np.isclose(learned.scores, best, atol=0, rtol=0)])
    assert {ProposalKind.RAW_LEARNED, ProposalKind.CENTERLINE} <= tied
    assert learned.kind == ProposalKind.RAW_LEARNED
    assert rules.kind == ProposalKind.CENTERLINE and rules.proposal_lateral_offsets_m[rules.best_index] == 0.0
    with pytest.raises(ValueError, match="tie_preference"):
        RefineConfig(tie_preference="centerline")


def test_tie_tolerance_keeps_the_zero_offset_when_an_offset_gains_little(monkeypatch):
    # hand-made scores through a patched scorer: the +1 m learned path beats the 0 m one by 0.001
    from nuplan_pidimt.refine import refiner as refiner_module

    inputs = with_agents(straight_road_scene(with_learned=True, ego_speed_mps=10.0), np.zeros((0, 5)))
    base = refine(inputs, RefineConfig())
    kinds, offsets = base.proposal_kinds, base.proposal_lateral_offsets_m
    scores = np.full(len(kinds), 0.5)
    plus = int(np.flatnonzero((kinds == ProposalKind.LEARNED_PATH) & (offsets == 1.0))[0])
    zero = int(np.flatnonzero((kinds == ProposalKind.LEARNED_PATH) & (offsets == 0.0))[0])
    scores[plus], scores[zero] = 1.0, 0.999

    original = refiner_module.ProposalScorer.score

    def patched(self, states, learned=None):
        res = original(self, states, learned=learned)
        res.scores = scores.copy()
        return res

    monkeypatch.setattr(refiner_module.ProposalScorer, "score", patched)
    assert refine(inputs, RefineConfig()).best_index == plus  # exact: the best score wins
    assert refine(inputs, RefineConfig(tie_tolerance=0.01)).best_index == zero
    assert refine(inputs, RefineConfig(tie_tolerance=0.0005)).best_index == plus
    with pytest.raises(ValueError, match="tie_tolerance"):
        RefineConfig(tie_tolerance=-0.1)


def _curve_scene(oncoming_angle_rad: float) -> RefineInputs:
    """A two-way left-hand bend around the origin: the ego lane (radius 63.5 m, counter-clockwise, the outer lane)
    and the oncoming lane (radius 60 m, clockwise); the ego at angle 0 at 10 m/s, an oncoming car at 10 m/s on its
    lane at ``oncoming_angle_rad``."""
    import shapely

    from nuplan_pidimt.refine.types import LaneItem

    r_ego, r_onc = 63.5, 60.0
    theta = np.linspace(-0.5, 2.0, 400)
    ego_line = r_ego * np.stack([np.cos(theta), np.sin(theta)], axis=-1)
    onc_line = (r_onc * np.stack([np.cos(theta), np.sin(theta)], axis=-1))[::-1]
    lanes = [LaneItem(shapely.LineString(ego_line).buffer(1.75, cap_style="flat"), ego_line, 15.0, "ego"),
             LaneItem(shapely.LineString(onc_line).buffer(1.75, cap_style="flat"), onc_line, 15.0, "oncoming")]
    drivable = shapely.LineString((r_ego + r_onc) / 2 * np.stack([np.cos(theta), np.sin(theta)], axis=-1)).buffer(
        4.0, cap_style="flat")
    keep = theta >= 0.0
    centerline = np.concatenate([ego_line[keep], (theta[keep] + np.pi / 2)[:, None]], axis=1)
    ego = np.array([r_ego, 0.0, np.pi / 2, 10.0, 0.0, 0.0, 0.0, np.arctan(VehicleDims().wheel_base_m / r_ego),
                    10.0 / r_ego])
    a = oncoming_angle_rad
    h = a - np.pi / 2  # clockwise
    agents = AgentsArray(np.array([[r_onc * np.cos(a), r_onc * np.sin(a), h, 10.0 * np.cos(h), 10.0 * np.sin(h)]]),
                         np.array([[4.8, 2.0]]), np.array([AgentType.VEHICLE]))
    return RefineInputs(ego_state=ego, centerline=centerline, agents=agents, drivable_area=drivable,
                        centerline_speed_limits_mps=np.full(len(centerline), 15.0), lanes=lanes)


def test_lane_following_forecast_removes_the_phantom_collision_of_an_oncoming_car_on_a_bend():
    # the oncoming car on the inner lane, at 10 m/s along its tangent, reaches the ego's outer lane after
    # sqrt(63.5^2 - 60^2) = 20.8 m (2.1 s), at angle 0.65 - atan(20.8 / 60) = 0.32 rad, where the ego at 10 m/s is
    # after 0.32 * 63.5 / 10 = 2.0 s: with a constant-velocity forecast every proposal that keeps the lane meets it
    # and the refiner brakes; forecast along its lane it stays on its own and nothing collides
    inputs = _curve_scene(0.65)
    cv = refine(inputs, RefineConfig(mode="refine_only"))
    assert np.all(cv.metrics["no_at_fault_collision"][cv.proposal_kinds == ProposalKind.CENTERLINE] < 1.0)
    assert cv.emergency_brake
    lf = refine(inputs, RefineConfig(mode="refine_only", agent_forecast="lane_following"))
    assert np.all(lf.metrics["no_at_fault_collision"] == 1.0)
    assert not lf.emergency_brake and lf.scores.max() > 0.9
