"""Scorer metrics on hand-made scenes with hand-computed answers."""
from __future__ import annotations

import numpy as np
import pytest
import shapely
from shapely.geometry import box

from nuplan_pidimt.refine.config import ComfortConfig, ScoringConfig
from nuplan_pidimt.refine.geometry import Path, box_corners
from nuplan_pidimt.refine.observation.forecast import forecast_agents
from nuplan_pidimt.refine.observation.occupancy import ObjectKind, Occupancy
from nuplan_pidimt.refine.scoring.comfort import is_comfortable, savgol
from nuplan_pidimt.refine.scoring.lanes import LaneIndex
from nuplan_pidimt.refine.scoring.scorer import ProposalScorer
from nuplan_pidimt.refine.types import AgentsArray, AgentType, LaneItem, StateIndex, VehicleDims

DT = 0.1
T = 40
DIMS = VehicleDims()
D = DIMS.rear_axle_to_center_m  # rear axle -> centre
HALF_LEN = DIMS.length_m / 2
EGO_LANE = box(-50, -1.75, 300, 1.75)
ONCOMING = box(-50, 1.75, 300, 5.25)
LANES = [LaneItem(EGO_LANE, np.array([[-50.0, 0.0], [300.0, 0.0]]), 15.0, "ego"),
         LaneItem(ONCOMING, np.array([[300.0, 3.5], [-50.0, 3.5]]), 15.0, "oncoming")]
AREA = box(-50, -2.25, 300, 5.75)
CENTERLINE = Path(np.array([[-50.0, 0.0], [300.0, 0.0]]))


def states_from(x, y, v, heading=None, accel=None):
    """[1, T+1, S] states of a rear-axle path; heading from the motion when not given."""
    x, y, v = (np.broadcast_to(np.asarray(a, dtype=np.float64), (T + 1,)).copy() for a in (x, y, v))
    st = np.zeros((1, T + 1, len(StateIndex)))
    st[0, :, StateIndex.X], st[0, :, StateIndex.Y], st[0, :, StateIndex.VELOCITY] = x, y, v
    st[0, :, StateIndex.HEADING] = 0.0 if heading is None else heading
    st[0, :, StateIndex.ACCELERATION] = np.gradient(v, DT) if accel is None else accel
    return st


def constant_speed(v, y=0.0, x0=0.0, heading=0.0):
    t = np.arange(T + 1) * DT
    return states_from(x0 + v * t * np.cos(heading), y + v * t * np.sin(heading), v, heading=heading)


def scorer(agents=None, reds=(), cfg=None):
    cfg = cfg if cfg is not None else ScoringConfig()
    agents = agents if agents is not None else AgentsArray.empty()
    occ = Occupancy(forecast_agents(agents, 80, DT), list(reds))
    return ProposalScorer(occ, AREA, LaneIndex(LANES), CENTERLINE, DIMS, DT, cfg)


def vehicle(x, y, vx=0.0, heading=0.0, kind=AgentType.VEHICLE, size=(4.8, 2.0)):
    return AgentsArray(np.array([[x, y, heading, vx, 0.0]]), np.array([size]), np.array([kind]))


def test_free_drive_scores_one():
    res = scorer().score(constant_speed(8.0))
    assert res.scores[0] == pytest.approx(1.0)
    assert res.progress_m[0] == pytest.approx(8.0 * 4.0)
    assert np.isinf(res.first_at_fault_s[0])


def test_at_fault_collision_with_stopped_vehicle_ahead():
    # stopped car centred at x = 30: its rear edge at 27.6; the ego front (rear axle + D + HALF_LEN) reaches it when
    # 10 t + D + HALF_LEN >= 27.6
    res = scorer(vehicle(30.0, 0.0)).score(constant_speed(10.0))
    assert res.metrics["no_at_fault_collision"][0] == 0.0
    assert res.scores[0] == 0.0
    t_hit = np.ceil((27.6 - D - HALF_LEN) / 10.0 / DT) * DT
    assert res.first_at_fault_s[0] == pytest.approx(t_hit)
    assert res.metrics["ttc"][0] == 0.0


def test_rear_ended_while_stopped_is_not_at_fault():
    # ego stands still; a car from behind at 5 m/s drives into it
    res = scorer(vehicle(-10.0, 0.0, vx=5.0)).score(states_from(0.0, 0.0, 0.0))
    assert res.num_collisions[0] == 1
    assert res.metrics["no_at_fault_collision"][0] == 1.0
    assert np.isinf(res.first_at_fault_s[0])


def test_rear_ended_while_moving_is_not_at_fault():
    res = scorer(vehicle(-9.0, 0.0, vx=9.0)).score(constant_speed(3.0))
    assert res.num_collisions[0] == 1
    assert res.metrics["no_at_fault_collision"][0] == 1.0


def test_static_object_collision_halves_the_score():
    obj = vehicle(20.0, 0.0, kind=AgentType.STATIC_OBJECT, size=(1.0, 1.0))
    res = scorer(obj).score(constant_speed(8.0))
    assert res.metrics["no_at_fault_collision"][0] == 0.5


def test_lateral_collision_fault_depends_on_lane_keeping():
    # an agent beside the ego in the neighbouring lane swerves into its left side; the ego keeps its lane
    def cut_in(y):
        return AgentsArray(np.array([[D, y, -0.5, 8.0 * np.cos(-0.5), 8.0 * np.sin(-0.5)]]),
                           np.array([[4.8, 2.0]]), np.array([AgentType.VEHICLE]))

    res = scorer(cut_in(3.2)).score(constant_speed(8.0))
    assert res.num_collisions[0] == 1
    assert np.isinf(res.first_at_fault_s[0]) and res.metrics["no_at_fault_collision"][0] == 1.0
    # the same contact (everything 1.75 m to the left) while the ego straddles both lanes is at fault
    res = scorer(cut_in(3.2 + 1.75)).score(constant_speed(8.0, y=1.75))
    assert res.metrics["no_at_fault_collision"][0] == 0.0


def test_red_light_acts_as_obstacle_unless_already_inside():
    red = box(20.0, -1.75, 25.0, 1.75)
    assert scorer(reds=[red]).score(constant_speed(8.0)).metrics["no_at_fault_collision"][0] == 0.0
    inside = box(-2.0, -1.75, 25.0, 1.75)  # the ego footprint already touches it at t = 0
    occ = Occupancy(forecast_agents(AgentsArray.empty(), 80, DT), [inside],
                    ego_polygon_now=box(-1.0, -1.0, 4.0, 1.0))
    s = ProposalScorer(occ, AREA, LaneIndex(LANES), CENTERLINE, DIMS, DT, ScoringConfig())
    assert s.score(constant_speed(8.0)).metrics["no_at_fault_collision"][0] == 1.0


def test_drivable_area_exit():
    t = np.arange(T + 1) * DT
    # drifting right at 1 m/s: the right corners pass y = -2.25 - 0.3 (area edge + tolerance) at y_rear < -1.4
    drifting = states_from(8.0 * t, -1.0 * t, 8.0, heading=np.arctan2(-1.0, 8.0))
    res = scorer().score(drifting)
    assert res.metrics["drivable_area"][0] == 0.0 and res.scores[0] == 0.0
    # 0.2 m over the edge is tolerated (devkit: 0.3 m)
    edge = constant_speed(8.0, y=-2.25 - 0.2 + DIMS.width_m / 2)
    assert scorer().score(edge).metrics["drivable_area"][0] == 1.0


@pytest.mark.parametrize("speed,expected", [(1.0, 1.0), (3.0, 0.5), (8.0, 0.0)])
def test_driving_against_traffic(speed, expected):
    # in the oncoming lane heading +x: 1 s windows hold 10 steps of progress: -speed m against its baseline
    res = scorer().score(constant_speed(speed, y=3.5))
    assert res.metrics["driving_direction"][0] == expected


def test_speed_limit_gate_hand_computed():
    # 16 m/s in a 15 m/s lane for 4 s: loss = 1 * 4 / (2.23 * 4)
    res = scorer().score(constant_speed(16.0))
    assert res.metrics["speed_limit"][0] == pytest.approx(1.0 - 1.0 / 2.23)
    assert scorer().score(constant_speed(20.0)).metrics["speed_limit"][0] == 0.0


def test_comfort_violation_hard_braking():
    t = np.arange(T + 1) * DT
    v_hard = np.maximum(15.0 - 6.0 * t, 0.0)  # -6 m/s^2 < -4.05
    x_hard = np.concatenate([[0.0], np.cumsum(v_hard[:-1] * DT)])
    v_soft = np.maximum(15.0 - 2.0 * t, 0.0)
    x_soft = np.concatenate([[0.0], np.cumsum(v_soft[:-1] * DT)])
    hard, soft = states_from(x_hard, 0.0, v_hard), states_from(x_soft, 0.0, v_soft)
    assert is_comfortable(hard, DT, D, ComfortConfig())[0] == 0.0
    assert is_comfortable(soft, DT, D, ComfortConfig())[0] == 1.0
    res = scorer().score(np.concatenate([hard, soft]))
    assert res.metrics["comfort"].tolist() == [0.0, 1.0]


def test_ttc_violation_without_collision():
    # an agent 1 m/s slower directly ahead, gap g0 from the ego bumper to its rear: after t s the gap is g0 - t and
    # the constant-velocity projections touch within 0.9 s once g0 - t <= 0.9
    def run(gap0):
        lead_x = D + HALF_LEN + gap0 + 2.4
        return scorer(vehicle(lead_x, 0.0, vx=9.0)).score(constant_speed(10.0))

    far = run(6.0)  # gap 2 m at 4 s: TTC fine
    assert far.metrics["no_at_fault_collision"][0] == 1.0 and far.metrics["ttc"][0] == 1.0
    near = run(4.5)  # gap 0.5 m at 4 s: no collision, but TTC < 0.95 s from t = 3.6 s
    assert near.metrics["no_at_fault_collision"][0] == 1.0 and near.metrics["ttc"][0] == 0.0
    assert near.scores[0] == pytest.approx((5 * 1.0 + 5 * 0.0 + 2 * 1.0) / 12)
    # TTC is undefined for a stopped ego (devkit), so standing behind a parked car is fine
    parked = scorer(vehicle(D + HALF_LEN + 1.0 + 2.4, 0.0)).score(states_from(0.0, 0.0, 0.0))
    assert parked.metrics["ttc"][0] == 1.0


def test_progress_normalised_by_best_valid_proposal():
    states = np.concatenate([constant_speed(4.0), constant_speed(8.0), constant_speed(2.0)])
    res = scorer().score(states)
    assert res.metrics["progress"] == pytest.approx([0.5, 1.0, 0.25])
    assert res.scores == pytest.approx([(5 * 0.5 + 5 + 2) / 12, 1.0, (5 * 0.25 + 5 + 2) / 12])


def test_savgol_matches_scipy_for_odd_windows():
    scipy_signal = pytest.importorskip("scipy.signal")
    y = np.random.default_rng(0).normal(size=(3, 41))
    for w, p, d in [(15, 2, 1), (5, 3, 2), (7, 2, 0)]:
        np.testing.assert_allclose(savgol(y, w, p, d, DT),
                                   scipy_signal.savgol_filter(y, w, p, deriv=d, delta=DT, axis=-1), atol=1e-9)


def _ttc_brute_force(s: ProposalScorer, states: np.ndarray) -> np.ndarray:
    """Reference TTC: every (proposal, time, k) projected box against the objects at t + k, one query each."""
    n, t1, _ = states.shape
    res = s.score(states)  # for the collision bookkeeping
    x, y, h, v = (states[..., i] for i in (StateIndex.X, StateIndex.Y, StateIndex.HEADING, StateIndex.VELOCITY))
    out = np.ones(n)
    for i in range(n):
        if np.isfinite(res.first_at_fault_s[i]):
            out[i] = 0.0
            continue
        for t in range(t1):
            if abs(v[i, t]) <= s.cfg.ttc_stopped_speed_mps:
                continue
            for k in range(1, 10):
                d = v[i, t] * k * DT
                cx = x[i, t] + (D + d) * np.cos(h[i, t])
                cy = y[i, t] + (D + d) * np.sin(h[i, t])
                poly = shapely.polygons(box_corners(cx, cy, h[i, t], DIMS.length_m, DIMS.width_m))
                _, objs = s.occ.query(np.array([poly]), np.array([t + k]))
                for o in objs:
                    if s.occ.kinds[o] == ObjectKind.RED_LIGHT:
                        continue
                    ox, oy = s.occ.poses[o, t, :2]
                    bearing = abs(np.arctan2(np.sin(np.arctan2(oy - y[i, t], ox - x[i, t]) - h[i, t]),
                                             np.cos(np.arctan2(oy - y[i, t], ox - x[i, t]) - h[i, t])))
                    if bearing <= np.deg2rad(150.0):
                        out[i] = 0.0
    return out


@pytest.mark.parametrize("seed", [1, 2, 5])
def test_ttc_fast_path_matches_brute_force(seed):
    rng = np.random.default_rng(seed)
    num = 6
    states = np.column_stack([rng.uniform(5, 120, num), rng.uniform(-3, 6, num), rng.uniform(-np.pi, np.pi, num),
                              rng.uniform(-3, 3, num), np.zeros(num)])
    types = rng.choice([AgentType.VEHICLE, AgentType.PEDESTRIAN, AgentType.STATIC_OBJECT], num)
    states[types == AgentType.STATIC_OBJECT, 3:] = 0.0
    agents = AgentsArray(states, np.tile([4.0, 1.8], (num, 1)), types)
    props = np.concatenate([constant_speed(sp, y=yy) for sp in (2.0, 6.0, 10.0) for yy in (-1.0, 0.0, 2.0)])
    s = scorer(agents)
    res = s.score(props)
    fast = res.metrics["ttc"]
    ref = _ttc_brute_force(s, props)
    assert 0 < fast.sum() < len(fast)  # the scene has both outcomes
    if seed == 2:  # a proposal without any at-fault collision still fails TTC here
        assert fast[2] == 0.0 and np.isinf(res.first_at_fault_s[2])
    np.testing.assert_array_equal(fast, ref)


def _braking_proposal_and_history(history_accel_mps2):
    """A proposal braking at -3 m/s^2 from 10 m/s, and 1.5 s of driven past at ``history_accel_mps2``."""
    t = np.arange(T + 1) * DT
    v = np.maximum(10.0 - 3.0 * t, 0.0)
    x = np.concatenate([[0.0], np.cumsum(v[:-1] * DT)])
    proposal = states_from(x, 0.0, v, accel=np.where(v > 0, -3.0, 0.0))
    h = 15
    tp = -np.arange(h, 0, -1) * DT  # [-1.5 .. -0.1] s
    hist = np.zeros((h, len(StateIndex)))
    hist[:, StateIndex.VELOCITY] = 10.0 + history_accel_mps2 * tp
    hist[:, StateIndex.X] = 10.0 * tp + 0.5 * history_accel_mps2 * tp ** 2
    hist[:, StateIndex.ACCELERATION] = history_accel_mps2
    return proposal, hist


def test_history_comfort_catches_an_acceleration_jump():
    # +2 m/s^2 in the past, -3 m/s^2 from now: a 5 m/s^2 step. The Savitzky-Golay slope (window 15, poly 2 ->
    # the linear-fit weights i / sum(i^2), i = -7..7) of a step h at the window centre is h * 28 / 280 / dt = 5 m/s^3
    # > 4.13 (max |lon jerk|). The proposal alone has a constant deceleration: comfortable.
    proposal, hist = _braking_proposal_and_history(2.0)
    assert is_comfortable(proposal, DT, D, ComfortConfig())[0] == 1.0
    assert is_comfortable(proposal, DT, D, ComfortConfig(), history=hist)[0] == 1.0  # history_s = 0: ignored
    cfg = ComfortConfig(history_s=1.0)
    assert is_comfortable(proposal, DT, D, cfg, history=hist)[0] == 0.0
    from nuplan_pidimt.refine.scoring.comfort import comfort_metrics
    past = np.broadcast_to(hist[-10:], (1, 10, len(StateIndex)))
    jerk = comfort_metrics(np.concatenate([past, proposal], axis=1), DT, D, cfg)["lon_jerk"][0]
    assert np.min(jerk) == pytest.approx(-5.0, abs=0.6)
    # the same braking after a past already braking at -3 m/s^2 is smooth
    proposal, hist = _braking_proposal_and_history(-3.0)
    assert is_comfortable(proposal, DT, D, cfg, history=hist)[0] == 1.0
    # the scorer passes its history through
    past_accelerating = _braking_proposal_and_history(2.0)[1]
    s = ProposalScorer(Occupancy(forecast_agents(AgentsArray.empty(), 80, DT), []), AREA, LaneIndex(LANES),
                       CENTERLINE, DIMS, DT, ScoringConfig(comfort=cfg), ego_history=past_accelerating)
    assert s.score(proposal).metrics["comfort"][0] == 0.0


def test_history_comfort_ignores_a_violation_in_the_past_alone():
    # a past with a hard jerk 1 s ago but a smooth junction: bounds are checked from now on only
    proposal, hist = _braking_proposal_and_history(-3.0)
    hist[:3, StateIndex.ACCELERATION] = 2.0  # 1.5 .. 1.3 s ago: beyond the half-window (0.7 s) seen from now
    from nuplan_pidimt.refine.scoring.comfort import comfort_metrics
    whole = comfort_metrics(np.concatenate([hist[None], proposal], axis=1), DT, D, ComfortConfig())
    assert np.abs(whole["lon_jerk"][0, :15]).max() > 4.13  # the past alone does violate the bound
    assert is_comfortable(proposal, DT, D, ComfortConfig(history_s=1.5), history=hist)[0] == 1.0


def test_lateral_feasibility_gates_learned_proposals_only():
    # three copies of a straight drive at 8 m/s with yaw rate 1.0 rad/s at one step: |v * yaw rate| = 8 m/s^2.
    # With the bound at 7: the learned ones score 0, the rule one is untouched; with the bound at 9 nothing is gated.
    st = np.repeat(constant_speed(8.0), 3, axis=0)
    st[:, 20, StateIndex.YAW_RATE] = 1.0
    learned = np.array([True, False, True])
    gated = scorer(cfg=ScoringConfig(learned_max_lat_accel_mps2=7.0)).score(st, learned=learned)
    assert gated.metrics["lateral_feasibility"].tolist() == [0.0, 1.0, 0.0]
    assert gated.scores[0] == 0.0 and gated.scores[2] == 0.0 and gated.scores[1] == pytest.approx(1.0)
    loose = scorer(cfg=ScoringConfig(learned_max_lat_accel_mps2=9.0)).score(st, learned=learned)
    assert loose.metrics["lateral_feasibility"].tolist() == [1.0, 1.0, 1.0]
    off = scorer().score(st, learned=learned)  # default None: PDM-Closed, no gate
    assert off.metrics["lateral_feasibility"].tolist() == [1.0, 1.0, 1.0]
    # the current state (row 0) is not judged: it is where the ego already is
    st0 = constant_speed(8.0)
    st0[0, 0, StateIndex.YAW_RATE] = 5.0
    res = scorer(cfg=ScoringConfig(learned_max_lat_accel_mps2=7.0)).score(st0, learned=np.array([True]))
    assert res.metrics["lateral_feasibility"][0] == 1.0


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), float("inf")])
def test_lateral_feasibility_bound_must_be_a_positive_number(bad):
    with pytest.raises(ValueError, match="learned_max_lat_accel_mps2"):
        ScoringConfig(learned_max_lat_accel_mps2=bad)
