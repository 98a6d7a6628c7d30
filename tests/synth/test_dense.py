"""Dense traffic (``LogConfig(dense=DenseTraffic())``, ``pidimt synth --dense-traffic``): platoon placement at the
drawn headways, the improved IDM's steady gap, braking leads, cut-ins into the ego's lane within the accepted gap
(hand-built straight two-lane road), and whole dense logs and benchmarks (deterministic, tags as before, loadable
by the devkit)."""
from __future__ import annotations

import math
import os

import numpy as np
import pytest

from nuplan_pidimt.synth import map_model as mm
from nuplan_pidimt.synth.benchmark import generate_benchmark, is_dense_log
from nuplan_pidimt.synth.cli import main
from nuplan_pidimt.synth.logdb import write_log_db
from nuplan_pidimt.synth.maps import families as fam
from nuplan_pidimt.synth.scenarios import LogConfig, simulate_log
from nuplan_pidimt.synth.tags import CHALLENGE_TYPES, ego_collisions
from nuplan_pidimt.synth.traffic.dense import (DenseTraffic, add_dense_traffic, chain_ahead, chain_behind,
                                               platoon_gaps_m, start_speed_mps, walk_lane_graph)
from nuplan_pidimt.synth.traffic.world import DT_S, CutIn, DriverParams, Leg, SimVehicle, SpeedEvent, _iidm_accel

from tests.helpers.synth import LIMIT_MPS, add_car, add_ego, lane_s_m, make_world, straight_road, tree_digest

TINY = LogConfig(duration_s=30.0, warmup_s=2.0, num_scenes=10)
TINY_DENSE = LogConfig(duration_s=30.0, warmup_s=2.0, num_scenes=10, dense=DenseTraffic())


def _run(w, seconds):
    for k in range(int(round(seconds / DT_S))):
        w.step(k * DT_S)


# ------------------------------------------------------------------------------------------ hand-computed pieces
def test_platoon_gaps_and_chains_hand_computed():
    # s0 + v T at 25 m/s: 2 + 25, 2.5 + 37.5, 3 + 50
    np.testing.assert_allclose(platoon_gaps_m(25.0, [1.0, 1.5, 2.0], [2.0, 2.5, 3.0]), [27.0, 40.0, 53.0])
    # ahead of a front bumper at 10 m: rear 37 -> centre 39.5 (5 m car), front 42; rear 82 -> centre 84 (4 m car)
    assert chain_ahead(10.0, [27.0, 40.0], [5.0, 4.0]) == pytest.approx([39.5, 84.0])
    # behind a rear bumper at 0 m: front -27 -> centre -29.5, rear -32; front -72 -> centre -74
    assert chain_behind(0.0, [27.0, 40.0], [5.0, 4.0]) == pytest.approx([-29.5, -74.0])
    # stop before the end of a 100 m lane at 2 m/s^2 with an 8 m margin: v <= sqrt(2 * 2 * (100 - 20 - 8)) = 16.97
    m, (l0, _) = straight_road(100.0)
    assert start_speed_mps(m, l0, 20.0, 25.0) == pytest.approx(math.sqrt(4.0 * 72.0))
    assert start_speed_mps(m, l0, 20.0, 10.0) == 10.0


def test_walk_lane_graph_on_a_town():
    m = fam.build_town("us-ma-boston", 3)
    lane = m.lanes[sorted(m.lanes)[0]]
    assert walk_lane_graph(m, lane.fid, 5.0, 10.0)[:2] == (lane.fid, 15.0)
    # past the lane's end: onto the straight (else first) connector's entry lane, or snapped behind the connector
    conn = m.lane_connectors[min(lane.successor_fids, key=lambda c: (m.lane_connectors[c].turn_type != "straight",
                                                                      c))]
    nxt, s, choices, shift = walk_lane_graph(m, lane.fid, 0.0, lane.length_m + conn.length_m + 7.0)
    assert nxt == conn.entry_lane_fid and s == pytest.approx(7.0, abs=1e-6) and choices == {lane.fid: conn.fid}
    assert walk_lane_graph(m, lane.fid, 0.0, lane.length_m + 0.5 * conn.length_m)[0] is None
    nxt, s, _, shift = walk_lane_graph(m, lane.fid, 0.0, lane.length_m + 0.5 * conn.length_m, snap_m=4.0)
    assert nxt == conn.entry_lane_fid and s == 4.0 and shift == pytest.approx(0.5 * conn.length_m + 4.0, abs=1e-6)
    # backwards into the lane before
    nxt, s, choices, _ = walk_lane_graph(m, lane.fid, 3.0, -50.0, snap_m=4.0)
    assert nxt is not None and nxt != lane.fid and choices


def test_iidm_keeps_s0_plus_v_t_and_plain_idm_does_not():
    # at z = s*/s = 1 below the desired speed the improved IDM is in equilibrium; plain IDM still brakes
    assert _iidm_accel(20.0, 25.0, 1.0, 1.4, 2.0) == 0.0
    assert 1.4 * (1.0 - (20.0 / 25.0) ** 4 - 1.0) < -0.5
    # a follower behind a leader at a steady 20 m/s settles at s0 + v T = 2.5 + 20 * 1.2 = 26.5 m
    for iidm, lo, hi in ((True, 26.0, 27.0), (False, 32.0, 60.0)):
        m, (l0, _) = straight_road(3000.0)
        w = make_world(m)
        lead = add_car(w, l0, 300.0, 20.0, speed_factor=0.8)  # 0.8 x 25 m/s
        follow = add_car(w, l0, 260.0, 20.0, speed_factor=0.96, headway_s=1.2, min_gap_m=2.5, iidm=iidm)
        _run(w, 60.0)
        gap = lane_s_m(lead) - lead.rear_m - lane_s_m(follow) - follow.front_m
        assert lo < gap < hi, (iidm, gap)
        assert follow.v == pytest.approx(20.0, abs=0.05)


def test_braking_lead_event():
    m, (l0, _) = straight_road(3000.0)
    w = make_world(m)
    veh = add_car(w, l0, 100.0, 20.0, speed_factor=0.8)
    veh.speed_events = [SpeedEvent(t0_s=3.0, decel_mps2=3.0, speed_frac=0.5, hold_s=2.0)]
    speeds, accels = [], []
    for k in range(int(20.0 / DT_S)):
        w.step(k * DT_S)
        speeds.append(veh.v)
        accels.append(veh.a)
    speeds, accels = np.array(speeds), np.array(accels)
    t = np.arange(len(speeds)) * DT_S
    assert np.all(np.abs(speeds[t < 3.0] - 20.0) < 0.05)  # nothing before the event
    assert speeds.min() == pytest.approx(10.0, abs=0.4)  # to half its speed
    assert accels.min() >= -3.0 - 1e-9  # at most the event's deceleration
    ev = veh.speed_events[0]
    assert ev.done and ev.v_target_mps == pytest.approx(10.0, abs=0.1)
    # it takes (20 - 10) / 3 = 3.3 s (plus the jerk ramp) to brake, holds 2 s, then drives on
    assert 3.0 + 3.3 < ev.t_reached_s < 3.0 + 5.0
    assert speeds[-1] > 16.0


def test_cut_in_enters_the_ego_lane_ahead_within_the_gap():
    m, (l0, l1) = straight_road()
    w = make_world(m)
    ego = add_ego(w, l1, 50.0, 22.0)
    cutter = add_car(w, l0, 120.0, 20.0, speed_factor=0.8, lane_change_s=3.0)  # ahead, slower: the ego closes up
    plan = CutIn(target_idx=0, headway_s=(0.6, 1.2), not_before_s=2.0)
    w.cut_in_plan = plan
    min_gap = math.inf
    for k in range(int(40.0 / DT_S)):
        w.step(k * DT_S)
        if cutter.current_fid() == l1 or w.cut_ins:
            g, _ = w.leader_of(ego)
            min_gap = min(min_gap, g if g is not None else math.inf)
    assert len(w.cut_ins) == 1 and w.cut_in_plan is None
    t_cut, idx, gap, v_ego = w.cut_ins[0]
    assert idx == cutter.idx and t_cut >= 2.0
    # the gap it left in front of the ego: inside the accepted window of time headway, and >= 5 m
    assert 0.6 * v_ego - 1e-9 <= gap <= 1.2 * v_ego + 1e-9 and gap >= 5.0
    # ego front -> cutter rear at that moment, from the lane-change record: the cutter is the ego's leader now
    assert cutter.lane_change_events[0][1:] == (l0, l1)
    assert cutter.current_fid() == l1
    g, _ = w.leader_of(ego)
    assert g is not None and g > 0.0
    assert min_gap > 2.0  # no collision; the ego brakes, within its limits
    assert ego.a >= -4.0


def test_cut_in_waits_for_the_window():
    """A car far ahead in the next lane, as fast as the ego, never comes into the window: no cut-in."""
    m, (l0, l1) = straight_road()
    w = make_world(m)
    add_ego(w, l1, 50.0, 20.0, speed_factor=0.8)
    add_car(w, l0, 200.0, 20.0, speed_factor=0.8)
    w.cut_in_plan = CutIn(target_idx=0, headway_s=(0.6, 1.2))
    _run(w, 20.0)
    assert not w.cut_ins and w.cut_in_plan is not None
    with pytest.raises(ValueError, match="headway_s"):
        CutIn(0, (1.2, 0.6))


def test_platoons_placed_at_the_drawn_headways():
    m, (l0, l1) = straight_road(3000.0)
    w = make_world(m)
    ego = add_ego(w, l1, 400.0, 0.0)
    rng = np.random.default_rng(4)

    def add_vehicle(lane, s, *, dims, v_mps, tune, forced=None, legs=None, change_start=None, min_sep_m=0.0):
        veh = SimVehicle(w, len(w.vehicles), "vehicle", dims[0], dims[1], dims[2], legs or [Leg([lane])], s,
                         v_mps, tune(DriverParams()), change_start_lane_s=change_start)
        w.vehicles.append(veh)
        return veh

    cfg = DenseTraffic(braking_lead_prob=0.0, stop_and_go_prob=0.0)
    sp = mm.SpawnPoint(l1, 400.0, 400.0, -1.75, 0.0)
    info = add_dense_traffic(m, w, ego, [Leg([l1])], sp, rng, cfg, add_vehicle, lambda: (4.5, 1.9, 1.5, False),
                             set(), 2.0, 30.0, want_cut_in=False)
    v = info.platoon_speed_mps
    assert 0.85 * 0.95 * LIMIT_MPS <= v <= 0.95 * LIMIT_MPS + 1e-9 and ego.v == pytest.approx(v)
    assert len(info.ahead) >= 2 and len(info.behind) >= 2 and info.beside
    # ahead: each gap is its follower's s0 + v T (the ego's first), so every time headway lies in T + s0 / v
    chain = [ego] + [w.vehicles[i] for i in info.ahead]
    for follower, leader in zip(chain[:-1], chain[1:]):
        gap = (lane_s_m(leader) - leader.rear_m) - (lane_s_m(follower) + follower.front_m)
        assert gap == pytest.approx(follower.params.min_gap_m + v * follower.params.headway_s, abs=1e-6)
        assert 1.0 <= (gap - follower.params.min_gap_m) / v <= 2.0
    chain = [ego] + [w.vehicles[i] for i in info.behind]
    for leader, follower in zip(chain[:-1], chain[1:]):
        gap = (lane_s_m(leader) - leader.rear_m) - (lane_s_m(follower) + follower.front_m)
        assert gap == pytest.approx(follower.params.min_gap_m + v * follower.params.headway_s, abs=1e-6)
    assert all(abs(lane_s_m(w.vehicles[i]) - 400.0) <= cfg.platoon_reach_m for i in info.ahead + info.behind)
    assert all(w.vehicles[i].params.iidm for i in info.ahead + info.behind + info.beside) and ego.params.iidm
    assert {w.vehicles[i].current_fid() for i in info.beside} == {l0}
    # the platoon drives on (no disturbance): after 20 s no follower is closer than its own headway T, and a
    # leader pulls away only when it wants to drive faster than its follower
    _run(w, 20.0)
    for follower, leader in zip([ego] + [w.vehicles[i] for i in info.ahead[:-1]],
                                [w.vehicles[i] for i in info.ahead]):
        gap = (lane_s_m(leader) - leader.rear_m) - (lane_s_m(follower) + follower.front_m)
        assert gap / follower.v >= follower.params.headway_s
        if leader.params.speed_factor <= follower.params.speed_factor:
            assert gap / follower.v <= follower.params.headway_s + (follower.params.min_gap_m + 0.5) / follower.v


# ------------------------------------------------------------------------------------------ whole logs
@pytest.fixture(scope="module")
def arterial():
    return fam.family_town("arterial", "us-ma-boston", 11)


@pytest.fixture(scope="module")
def dense_logs(arterial):
    return [simulate_log(arterial, f"synth_dense_{k}", 100 + k, TINY_DENSE) for k in range(3)]


def test_dense_log_deterministic(arterial, dense_logs, tmp_path):
    a, _, ta = dense_logs[0]
    b, _, tb = simulate_log(arterial, "synth_dense_0", 100, TINY_DENSE)
    write_log_db(str(tmp_path / "a.db"), a)
    write_log_db(str(tmp_path / "b.db"), b)
    assert open(tmp_path / "a.db", "rb").read() == open(tmp_path / "b.db", "rb").read()
    assert [(t.frame, t.type) for t in ta] == [(t.frame, t.type) for t in tb]
    plain, _, _ = simulate_log(arterial, "synth_dense_0", 100, TINY)
    assert len(plain.tracks) != len(a.tracks) or not np.array_equal(plain.ego.x_m, a.ego.x_m)


def test_dense_logs_are_dense_and_clean(dense_logs):
    hz = int(round(1.0 / 0.05))
    for log, rec, tags in dense_logs:
        info = rec.dense
        assert info is not None and info.ahead and info.lanes
        assert len(log.tracks) > 10
        e = log.ego
        # the expert's comfort bounds hold as in the default logs (devkit limits)
        assert e.ax_mps2.min() >= -4.05 and e.ax_mps2.max() <= 2.40
        assert np.max(np.abs(np.diff(e.ax_mps2))) / 0.05 <= 4.13
        coll = ego_collisions(log)
        for tag in tags:
            assert tag.type in CHALLENGE_TYPES
            assert not coll[max(0, tag.frame - 5 * hz): tag.frame + 20 * hz].any()
        for frame, _, gap, v in rec.cut_ins:
            assert 0 <= frame < log.num_frames and 0.6 * max(v, 1.0) - 1e-9 <= gap <= 1.4 * max(v, 1.0) + 1e-9


def test_dense_config_validation():
    with pytest.raises(ValueError, match="headway_s"):
        DenseTraffic(headway_s=(2.0, 1.0))
    with pytest.raises(ValueError, match="cut_in_prob"):
        DenseTraffic(cut_in_prob=1.5)
    with pytest.raises(ValueError, match="LogConfig.dense"):
        LogConfig(dense="yes")
    assert LogConfig().dense is None


@pytest.fixture(scope="module")
def dense_bench(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("dense_bench"))
    res = generate_benchmark(out, seed=2, split_sizes={"val": 2}, log_config=TINY, workers=1, dense_traffic=1.0,
                             families=("junctions",))
    return out, res


def test_dense_benchmark_same_seed_same_bytes(dense_bench, tmp_path):
    import json
    out, res = dense_bench
    assert res["val"].scenarios and res["val"].dense_logs == res["val"].logs
    summary = json.load(open(os.path.join(out, "benchmark.json")))
    assert summary["dense_traffic"] == {"fraction": 1.0, "logs": {"val": res["val"].logs}}
    again = str(tmp_path / "again")
    generate_benchmark(again, seed=2, split_sizes={"val": 2}, log_config=TINY, workers=1, dense_traffic=1.0,
                       families=("junctions",))
    assert tree_digest(again) == tree_digest(out)


def test_dense_fraction_and_arguments(tmp_path, capsys):
    picks = [is_dense_log(0, "train", i, 0.3) for i in range(400)]
    assert 0.2 < np.mean(picks) < 0.4
    assert not any(is_dense_log(0, "train", i, 0.0) for i in range(50))
    assert all(is_dense_log(0, "train", i, 1.0) for i in range(50))
    with pytest.raises(ValueError, match="dense_traffic"):
        generate_benchmark(str(tmp_path / "x"), split_sizes={"val": 1}, dense_traffic=1.5)
    assert main(["--out", str(tmp_path / "y"), "--dense-traffic", "2"]) == 2
    assert "--dense-traffic" in capsys.readouterr().err


@pytest.mark.devkit
def test_devkit_loads_dense_split(dense_bench):
    """The devkit's scenario builder enumerates the dense split's scenarios (on towns of the ``junctions`` family:
    5-leg and offset junctions) and reads their agents and routes."""
    pytest.importorskip("nuplan")
    from nuplan.common.maps.maps_datatypes import SemanticMapLayer
    from nuplan.planning.scenario_builder.nuplan_db.nuplan_scenario_builder import NuPlanScenarioBuilder
    from nuplan.planning.scenario_builder.nuplan_db.nuplan_scenario_utils import ScenarioMapping
    from nuplan.planning.scenario_builder.scenario_filter import ScenarioFilter
    from nuplan.planning.utils.multithreading.worker_sequential import Sequential
    out, res = dense_bench
    val = res["val"]
    mapping = ScenarioMapping({t: (15.0, -3.0) for t in CHALLENGE_TYPES}, subsample_ratio_override=0.5)
    builder = NuPlanScenarioBuilder(data_root=os.path.join(out, "nuplan-v1.1", "splits", "val"),
                                    map_root=os.path.join(out, "maps"),
                                    sensor_root=os.path.join(out, "nuplan-v1.1", "sensor_blobs"), db_files=None,
                                    map_version="nuplan-maps-v1.0", scenario_mapping=mapping, verbose=False)
    flt = ScenarioFilter(scenario_types=list(CHALLENGE_TYPES), scenario_tokens=[t for _, t, _ in val.scenarios],
                         log_names=list(val.logs), map_names=None, num_scenarios_per_type=None,
                         limit_total_scenarios=None, timestamp_threshold_s=None, ego_displacement_minimum_m=None,
                         expand_scenarios=False, remove_invalid_goals=True, shuffle=False)
    scenarios = builder.get_scenarios(flt, Sequential())
    assert sorted((s.log_name, s.token, s.scenario_type) for s in scenarios) == sorted(val.scenarios)
    for s in scenarios:
        assert s.get_number_of_iterations() == 151
        objs = s.get_tracked_objects_at_iteration(0).tracked_objects
        assert len(objs.get_agents()) >= 3  # dense: platoon around the ego
        assert s.map_api.is_in_layer(s.initial_ego_state.rear_axle, SemanticMapLayer.DRIVABLE_AREA)
        assert s.get_route_roadblock_ids()
