"""Road works closing a lane (``LogConfig(road_works=RoadWorks())``, ``pidimt synth --road-works``): plans change
lanes before them, drivers that cannot stop before them, the cones where they are drawn (hand-built straight road),
and whole logs (the ego gets past, deterministic)."""
from __future__ import annotations

import numpy as np
import pytest
from shapely.geometry import LineString, Point

from nuplan_pidimt.synth.logdb import write_log_db
from nuplan_pidimt.synth.maps import families as fam
from nuplan_pidimt.synth.maps import geometry as geo
from nuplan_pidimt.synth.scenarios import LogConfig, simulate_log
from nuplan_pidimt.synth.tags import ego_centre, ego_collisions
from nuplan_pidimt.synth.traffic.planning import plan_route
from nuplan_pidimt.synth.traffic.roadworks import CONE_INSET_M, Closure, RoadWorks, works_objects
from nuplan_pidimt.synth.traffic.world import DT_S, Leg

from tests.helpers.synth import add_car, add_ego, lane_s_m, make_world, straight_road

WIDTH_M = 3.5
START_M, END_M = 200.0, 260.0


@pytest.fixture()
def road():
    m, lanes = straight_road(1500.0, lanes=3, width_m=WIDTH_M)
    return m, lanes


def test_plan_changes_to_the_free_lane_before_the_works(road):
    m, (left, mid, right) = road
    blocked = {mid: (START_M, END_M)}
    legs, change_start = plan_route(m, mid, 10.0, 2000.0, np.random.default_rng(0), set(), blocked=blocked)
    # the first free lane beside it (the left one), from where the plan starts
    assert [leg.fids for leg in legs] == [[mid], [left]] and change_start == {0: 10.0}
    legs, _ = plan_route(m, mid, END_M + 5.0, 2000.0, np.random.default_rng(0), set(), blocked=blocked)
    assert [leg.fids for leg in legs] == [[mid]]  # past the works: stays
    legs, _ = plan_route(m, mid, 10.0, 2000.0, np.random.default_rng(0), set())
    assert [leg.fids for leg in legs] == [[mid]]  # without works: nothing changes


def test_driver_changes_before_the_works_and_one_without_a_change_stops(road):
    m, (left, mid, right) = road
    w = make_world(m)
    w.blocked = {mid: (START_M, END_M)}
    w.strict_leaders = True  # as in logs with road works: the queue at the cones is no leader of the free lane
    ego = add_ego(w, mid, 20.0, 15.0)
    ego.legs = [Leg([mid]), Leg([left])]
    stuck = add_car(w, mid, 120.0, 12.0)  # told nothing: drives on in its lane
    min_speed_ego = np.inf
    for k in range(int(40.0 / DT_S)):
        w.step(k * DT_S)
        for fid, ls in ego.occupancy():
            assert not (fid == mid and START_M - ego.front_m - 0.5 < ls < END_M), (k, ls)  # never in the works
        assert lane_s_m(stuck) + stuck.front_m <= START_M + 1e-6  # never past where they start
        min_speed_ego = min(min_speed_ego, ego.v)
    assert ego.lane_change_events and ego.lane_change_events[0][1:] == (mid, left)
    assert ego.current_fid() == left and min_speed_ego > 5.0  # changed in time, without stopping
    assert stuck.v < 0.05 and START_M - 1.0 - 0.5 < lane_s_m(stuck) + stuck.front_m  # waits at the cones


def test_stopped_driver_squeezes_out_when_a_gap_comes(road):
    m, (left, mid, right) = road
    w = make_world(m)
    w.blocked = {mid: (START_M, END_M)}
    w.strict_leaders = True
    add_ego(w, left, 20.0, 0.0, speed_factor=0.01)  # a parked ego far behind, out of the way
    veh = add_car(w, mid, START_M - 8.0, 0.0)  # already at the cones, standing
    veh.legs = [Leg([mid]), Leg([left])]
    for k in range(int(20.0 / DT_S)):
        w.step(k * DT_S)
    assert veh.lane_change_events and veh.current_fid() == left and veh.v > 3.0


def test_cones_where_drawn_hand_computed(road):
    m, (left, mid, right) = road
    cfg = RoadWorks()
    closure = Closure(mid, left, 0, START_M, END_M)
    objs = works_objects(m, closure, cfg)
    cones = [o for o in objs if o[0] == "traffic_cone"]
    barriers = [o for o in objs if o[0] == "barrier"]
    # the middle lane's centre is at y = -1.5 w; the free lane is on its left (+y): the taper runs from the right
    # edge (y = -1.5 w - (w/2 - inset)) at 200 m to the left edge (y = -1.5 w + (w/2 - inset)) at 212 m
    y0, edge = -1.5 * WIDTH_M, 0.5 * WIDTH_M - CONE_INSET_M
    assert cones[0][2:4] == pytest.approx((START_M, y0 - edge), abs=1e-6)
    assert cones[4][2:4] == pytest.approx((START_M + 12.0, y0 + edge), abs=1e-6)  # 12 m = 4 spacings of 3 m
    assert cones[2][2:4] == pytest.approx((START_M + 6.0, y0), abs=1e-6)  # half-way across
    assert cones[-1][2] == pytest.approx(START_M + 3.0 * 20) and len(cones) == 21  # every 3 m to 260 m
    assert all(o[3] == pytest.approx(y0 + edge) for o in cones[4:])
    assert len(barriers) == 1 and barriers[0][2:4] == pytest.approx((START_M + 14.0, y0), abs=1e-6)
    for _, (length, width, _), x, y, yaw in objs:
        box = geo.rectangle(np.array([x, y]), yaw, length, width)
        assert m.lanes[mid].polygon.contains(box) and not box.intersects(m.lanes[left].polygon)


def test_config_validation():
    with pytest.raises(ValueError, match="start_m"):
        RoadWorks(start_m=(10.0, 20.0))
    with pytest.raises(ValueError, match="lane_m"):
        RoadWorks(lane_m=50.0)
    with pytest.raises(ValueError, match="road_works"):
        LogConfig(road_works=1)
    assert LogConfig().road_works is None


TINY_WORKS = LogConfig(duration_s=30.0, warmup_s=2.0, num_scenes=10, road_works=RoadWorks())


@pytest.fixture(scope="module")
def arterial():
    return fam.family_town("arterial", "us-ma-boston", 11)


def test_log_with_road_works(arterial, tmp_path):
    log, rec, tags = simulate_log(arterial, "synth_works_0", 101, TINY_WORKS)
    cl = rec.road_works
    assert cl is not None and cl.start_m < cl.end_m
    lane = arterial.lanes[cl.lane_fid]
    cones = [t for t in log.tracks if t.category == "traffic_cone" and lane.polygon.contains(Point(t.x_m[0], t.y_m[0]))]
    assert len(cones) >= 10
    # the ego drives into the lane with the works, changes out before them, and never touches them
    assert cl.lane_fid in set(int(f) for f in rec.ego_fid) and rec.ego_lane_change_frames
    zone = LineString(geo.slice_by_s(lane.baseline, cl.start_m, cl.end_m, 1.0)).buffer(0.5 * lane.width_m - 0.3)
    assert not any(zone.contains(Point(x, y)) for x, y in ego_centre(log))
    assert not ego_collisions(log).any()
    again, _, _ = simulate_log(arterial, "synth_works_0", 101, TINY_WORKS)
    write_log_db(str(tmp_path / "a.db"), log)
    write_log_db(str(tmp_path / "b.db"), again)
    assert open(tmp_path / "a.db", "rb").read() == open(tmp_path / "b.db", "rb").read()


@pytest.mark.devkit
def test_devkit_sees_the_cones(tmp_path):
    """A benchmark with road works: the devkit's scenarios carry the cones as static objects in the closed lane."""
    pytest.importorskip("nuplan")
    import json
    import os

    from nuplan.common.actor_state.tracked_objects_types import TrackedObjectType
    from nuplan.planning.scenario_builder.nuplan_db.nuplan_scenario_builder import NuPlanScenarioBuilder
    from nuplan.planning.scenario_builder.nuplan_db.nuplan_scenario_utils import ScenarioMapping
    from nuplan.planning.scenario_builder.scenario_filter import ScenarioFilter
    from nuplan.planning.utils.multithreading.worker_sequential import Sequential

    from nuplan_pidimt.synth.benchmark import generate_benchmark
    from nuplan_pidimt.synth.tags import CHALLENGE_TYPES
    out = str(tmp_path / "works")
    res = generate_benchmark(out, seed=3, split_sizes={"val": 2}, workers=1, road_works=1.0, families=("arterial",),
                             log_config=LogConfig(duration_s=30.0, warmup_s=2.0, num_scenes=10))
    val = res["val"]
    summary = json.load(open(os.path.join(out, "benchmark.json")))
    assert summary["road_works"]["logs"]["val"] == val.road_works_logs == val.logs
    builder = NuPlanScenarioBuilder(data_root=os.path.join(out, "nuplan-v1.1", "splits", "val"),
                                    map_root=os.path.join(out, "maps"),
                                    sensor_root=os.path.join(out, "nuplan-v1.1", "sensor_blobs"), db_files=None,
                                    map_version="nuplan-maps-v1.0", verbose=False,
                                    scenario_mapping=ScenarioMapping({t: (15.0, -3.0) for t in CHALLENGE_TYPES},
                                                                     subsample_ratio_override=0.5))
    flt = ScenarioFilter(scenario_types=list(CHALLENGE_TYPES), scenario_tokens=[t for _, t, _ in val.scenarios],
                         log_names=list(val.logs), map_names=None, num_scenarios_per_type=None,
                         limit_total_scenarios=None, timestamp_threshold_s=None, ego_displacement_minimum_m=None,
                         expand_scenarios=False, remove_invalid_goals=True, shuffle=False)
    scenarios = builder.get_scenarios(flt, Sequential())
    assert len(scenarios) == len(val.scenarios)
    cones = [o for s in scenarios for o in s.get_tracked_objects_at_iteration(0).tracked_objects
             .get_tracked_objects_of_type(TrackedObjectType.TRAFFIC_CONE)]
    assert len(cones) >= 10
