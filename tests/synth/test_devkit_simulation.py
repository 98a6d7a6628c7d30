"""The real devkit on a generated benchmark: scenario builder, map API, closed-loop simulation in NR and R."""
from __future__ import annotations

import glob
import os

import numpy as np
import pytest

pytest.importorskip("nuplan")

from nuplan_pidimt.synth.benchmark import generate_benchmark  # noqa: E402
from nuplan_pidimt.synth.logdb import read_log_db  # noqa: E402
from nuplan_pidimt.synth.scenarios import LogConfig  # noqa: E402
from nuplan_pidimt.synth.tags import CHALLENGE_TYPES  # noqa: E402

pytestmark = pytest.mark.devkit

SMALL = LogConfig(duration_s=30.0, warmup_s=2.0, num_scenes=10)


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("synth_devkit"))
    res = generate_benchmark(out, seed=5, split_sizes={"val": 4}, log_config=SMALL, workers=1)
    return out, res["val"]


def _builder(out):
    from nuplan.planning.scenario_builder.nuplan_db.nuplan_scenario_builder import NuPlanScenarioBuilder
    from nuplan.planning.scenario_builder.nuplan_db.nuplan_scenario_utils import ScenarioMapping
    mapping = ScenarioMapping({t: (15.0, -3.0) for t in CHALLENGE_TYPES}, subsample_ratio_override=0.5)
    return NuPlanScenarioBuilder(data_root=os.path.join(out, "nuplan-v1.1", "splits", "val"),
                                 map_root=os.path.join(out, "maps"),
                                 sensor_root=os.path.join(out, "nuplan-v1.1", "sensor_blobs"), db_files=None,
                                 map_version="nuplan-maps-v1.0", scenario_mapping=mapping, verbose=False)


def test_builder_enumerates_by_type(bench):
    from nuplan.planning.scenario_builder.scenario_filter import ScenarioFilter
    from nuplan.planning.utils.multithreading.worker_sequential import Sequential
    from nuplan.common.maps.maps_datatypes import SemanticMapLayer
    out, val = bench
    flt = ScenarioFilter(scenario_types=list(CHALLENGE_TYPES), scenario_tokens=[t for _, t, _ in val.scenarios],
                         log_names=list(val.logs), map_names=None, num_scenarios_per_type=None,
                         limit_total_scenarios=None, timestamp_threshold_s=None, ego_displacement_minimum_m=None,
                         expand_scenarios=False, remove_invalid_goals=True, shuffle=False)
    scenarios = _builder(out).get_scenarios(flt, Sequential())
    got = sorted((s.log_name, s.token, s.scenario_type) for s in scenarios)
    assert got == sorted(val.scenarios)
    for s in scenarios:
        assert s.get_number_of_iterations() == 151  # 15 s at 10 Hz, both ends included
        assert s.get_mission_goal() is not None
        ego = s.initial_ego_state
        db = read_log_db(os.path.join(out, "nuplan-v1.1", "splits", "val", s.log_name + ".db"))
        tag = next(t for t in db.tags if t.type == s.scenario_type)
        start = tag.frame - 60  # 3 s before the tag at 20 Hz
        assert abs(ego.rear_axle.x - db.ego.x_m[start]) < 1e-6 and abs(ego.rear_axle.y - db.ego.y_m[start]) < 1e-6
        assert abs(ego.dynamic_car_state.rear_axle_velocity_2d.x - db.ego.vx_mps[start]) < 1e-6
        # the route exists in the map and the ego starts on it
        m = s.map_api
        rbs = s.get_route_roadblock_ids()
        assert rbs
        for rb in rbs:
            assert (m.get_map_object(rb, SemanticMapLayer.ROADBLOCK) is not None
                    or m.get_map_object(rb, SemanticMapLayer.ROADBLOCK_CONNECTOR) is not None)
        assert m.is_in_layer(ego.rear_axle, SemanticMapLayer.DRIVABLE_AREA)
        assert len(list(s.get_future_tracked_objects(0, 8.0, num_samples=16))) == 16
        past = list(s.get_ego_past_trajectory(0, 2.0, num_samples=4))
        assert len(past) == 4
        lights = list(s.get_traffic_light_status_at_iteration(0))
        assert all(m.get_map_object(str(tl.lane_connector_id), SemanticMapLayer.LANE_CONNECTOR) is not None
                   for tl in lights)


def _simulate(out, mode, exp_root):
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra
    import nuplan.planning.script.run_simulation as rs
    os.environ.update(NUPLAN_DATA_ROOT=out, NUPLAN_MAPS_ROOT=os.path.join(out, "maps"), NUPLAN_EXP_ROOT=exp_root,
                      NUPLAN_DATA_STORE="local")
    config_dir = os.path.join(os.path.dirname(rs.__file__), "config", "simulation")
    challenge = {"nr": "closed_loop_nonreactive_agents", "r": "closed_loop_reactive_agents"}[mode]
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=config_dir, version_base=None):
        cfg = compose(config_name="default_simulation", overrides=[
            f"+simulation={challenge}", "planner=log_future_planner", "worker=sequential",
            f"hydra.searchpath=[file://{out}/config,pkg://nuplan.planning.script.config.common,"
            "pkg://nuplan.planning.script.experiments]",
            "scenario_builder=synth_val", "scenario_filter=synth_val", "scenario_filter.limit_total_scenarios=1",
            f"output_dir={exp_root}/{challenge}", f"job_name={challenge}", "experiment_name=synth_test",
            "main_callback=[time_callback,metric_file_callback,metric_aggregator_callback]",
        ])
    rs.run_simulation(cfg)
    files = glob.glob(os.path.join(exp_root, challenge, "aggregator_metric", "*.parquet"))
    assert files
    import pandas as pd
    df = pd.read_parquet(files[0])
    final = df[df["scenario"] == "final_score"]
    assert len(final) == 1 and int(final["num_scenarios"].iloc[0]) == 1
    return float(final["score"].iloc[0])


@pytest.mark.parametrize("mode", ["nr", "r"])
def test_one_scenario_closed_loop(bench, tmp_path, mode):
    out, _ = bench
    score = _simulate(out, mode, str(tmp_path))
    assert np.isfinite(score) and 0.0 <= score <= 1.0
    if mode == "nr":
        assert score > 0.6  # expert replay of a collision-free, TTC-clean log
