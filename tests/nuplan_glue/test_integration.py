"""Devkit integration: synthetic nuPlan-format scenarios through the devkit's own scenario builder, map API,
history buffer, observations, controllers and hydra configs.

* features from the scenario path == features from a simulation-path input at the same time (identical tensors);
* a short closed-loop simulation (a few iterations) in NR and R mode with a randomly initialised small model;
* ``planner=pidimt`` resolves in the devkit's simulation config through the search-path plugin.
"""
from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("nuplan")

import torch  # noqa: E402
from hydra.utils import instantiate  # noqa: E402

from nuplan.planning.scenario_builder.nuplan_db.nuplan_scenario_builder import NuPlanScenarioBuilder  # noqa: E402
from nuplan.planning.scenario_builder.scenario_filter import ScenarioFilter  # noqa: E402
from nuplan.planning.simulation.history.simulation_history_buffer import SimulationHistoryBuffer  # noqa: E402
from nuplan.planning.simulation.observation.observation_type import DetectionsTracks  # noqa: E402
from nuplan.planning.simulation.planner.abstract_planner import PlannerInitialization, PlannerInput  # noqa: E402
from nuplan.planning.simulation.simulation import Simulation  # noqa: E402
from nuplan.planning.simulation.simulation_setup import SimulationSetup  # noqa: E402
from nuplan.planning.simulation.simulation_time_controller.step_simulation_time_controller import \
    StepSimulationTimeController  # noqa: E402
from nuplan.planning.utils.multithreading.worker_sequential import Sequential  # noqa: E402

from nuplan_pidimt.checkpoint import Checkpoint, save_checkpoint  # noqa: E402
from nuplan_pidimt.config import FeatureConfig, get_preset  # noqa: E402
from nuplan_pidimt.features.builder import build_features  # noqa: E402
from nuplan_pidimt.model.pidimt import PiDiMT  # noqa: E402
from nuplan_pidimt.nuplan.feature_builder import corrected_route, raw_scene_from_scenario, \
    raw_scene_from_simulation, targets_from_scenario  # noqa: E402
from nuplan_pidimt.nuplan.map_reader import MapReader  # noqa: E402
from nuplan_pidimt.nuplan.planner import PiDiMTPlanner  # noqa: E402

from tests.helpers.devkit_config import compose_simulation  # noqa: E402

pytestmark = pytest.mark.devkit


def _write_dataset(root: Path) -> None:
    """One synthetic map + one log (the synth generator's pieces)."""
    from nuplan_pidimt.synth.logdb import write_log_db
    from nuplan_pidimt.synth.maps.build import write_maps
    from nuplan_pidimt.synth.maps.families import build_town
    from nuplan_pidimt.synth.scenarios import LogConfig, simulate_log

    town = build_town("us-nv-las-vegas-strip", 21)
    write_maps(str(root / "maps"), [town])
    split = root / "nuplan-v1.1" / "splits" / "val"
    split.mkdir(parents=True, exist_ok=True)
    log, _, tags = simulate_log(town, "synth_log_0", 3, LogConfig())
    assert tags, "the synthetic log has no tagged scenario"
    write_log_db(str(split / "synth_log_0.db"), log)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("synth")
    _write_dataset(root)
    return root


def load_scenarios(root: Path):
    """The scenarios of ``root``'s val split through the devkit's own scenario-builder config (10 Hz)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        cfg = compose_simulation(["+simulation=closed_loop_nonreactive_agents", "scenario_builder=nuplan",
                        f"scenario_builder.data_root={root / 'nuplan-v1.1' / 'splits' / 'val'}",
                        f"scenario_builder.map_root={root / 'maps'}",
                        f"scenario_builder.sensor_root={root / 'nuplan-v1.1' / 'sensor_blobs'}",
                        "scenario_builder.verbose=false"], env_root=root)
        builder = instantiate(cfg.scenario_builder)  # the devkit's config: 10 Hz scenarios (subsample 0.5)
        assert isinstance(builder, NuPlanScenarioBuilder)
        scenario_filter = ScenarioFilter(scenario_types=None, scenario_tokens=None, log_names=None, map_names=None,
                                         num_scenarios_per_type=None, limit_total_scenarios=None,
                                         timestamp_threshold_s=None, ego_displacement_minimum_m=None,
                                         expand_scenarios=False, remove_invalid_goals=False, shuffle=False)
        scenarios = builder.get_scenarios(scenario_filter, Sequential())
    return sorted(scenarios, key=lambda s: s.token)


@pytest.fixture(scope="module")
def scenario(dataset):
    scenarios = load_scenarios(dataset)
    assert scenarios, "no scenario found in the synthetic log"
    return scenarios[0]


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> str:
    torch.manual_seed(0)
    model = PiDiMT(get_preset("small"))
    with torch.no_grad():
        for prm in model.parameters():
            prm.add_(0.02 * torch.randn_like(prm))
    path = tmp_path_factory.mktemp("ckpt") / "small_random.pt"
    save_checkpoint(path, Checkpoint(model_cfg=model.cfg, state_dict=model.state_dict(), ema_state_dict=None,
                                     norm_stats=model.normalizer.stats(), provenance={"note": "random, test"}))
    return str(path)


def _buffer_at(scenario, iteration: int, cfg: FeatureConfig) -> SimulationHistoryBuffer:
    """The buffer a simulation holds at ``iteration`` (log-replay ego), built as Simulation.initialize does."""
    size = int((2.0 + scenario.database_interval) / scenario.database_interval) + 1
    horizon = size * scenario.database_interval
    ego = list(scenario.get_ego_past_trajectory(iteration, horizon, num_samples=size))
    obs = list(scenario.get_past_tracked_objects(iteration, horizon, num_samples=size))
    buf = SimulationHistoryBuffer.initialize_from_list(size, ego, obs, scenario.database_interval)
    buf.append(scenario.get_ego_state_at_iteration(iteration), scenario.get_tracked_objects_at_iteration(iteration))
    return buf


@pytest.mark.parametrize("iteration", [0, 40])
def test_scenario_and_simulation_paths_give_identical_features(scenario, iteration):
    cfg = get_preset("small").features
    route = corrected_route(scenario.map_api, scenario.get_route_roadblock_ids(), scenario.initial_ego_state)
    assert route, "route correction returned an empty route"
    from_scenario = build_features(raw_scene_from_scenario(scenario, iteration, cfg), cfg)

    if iteration == 0:  # exactly what Simulation.initialize builds
        dbi = scenario.database_interval
        buf = SimulationHistoryBuffer.initialize_from_scenario(int((2.0 + dbi) / dbi) + 1, scenario, DetectionsTracks)
        buf.append(scenario.initial_ego_state, scenario.get_tracked_objects_at_iteration(0))
    else:
        buf = _buffer_at(scenario, iteration, cfg)
    init = PlannerInitialization(route_roadblock_ids=scenario.get_route_roadblock_ids(),
                                 mission_goal=scenario.get_mission_goal(), map_api=scenario.map_api)
    from nuplan.planning.simulation.simulation_time_controller.simulation_iteration import SimulationIteration

    inp = PlannerInput(SimulationIteration(scenario.get_time_point(iteration), iteration), buf,
                       list(scenario.get_traffic_light_status_at_iteration(iteration)))
    reader = MapReader(init.map_api)  # the planner's one lane cache
    from_sim = build_features(raw_scene_from_simulation(inp, init, cfg, route, map_reader=reader), cfg)

    assert set(from_scenario) == set(from_sim)
    for key in from_scenario:
        assert torch.equal(from_scenario[key], from_sim[key]), key
    # the features are not trivially empty: ego history, lanes, route lanes are real
    assert from_scenario["agents_past_mask"][0].all()
    assert from_scenario["lanes_mask"].any() and from_scenario["route_lanes_mask"].any()
    assert float(from_scenario["ego_current"][4]) == pytest.approx(
        scenario.get_ego_state_at_iteration(iteration).dynamic_car_state.rear_axle_velocity_2d.x, abs=1e-5)


def test_targets_from_scenario_follow_the_logged_ego(scenario):
    cfg = get_preset("small").features
    tg = targets_from_scenario(scenario, 0, cfg)
    assert tg["agents_future_mask"][0].all()
    fut = list(scenario.get_ego_future_trajectory(0, cfg.horizon_s, num_samples=cfg.future_steps))
    ego0 = scenario.initial_ego_state.rear_axle
    last = fut[-1].rear_axle
    dist = float(np.hypot(last.x - ego0.x, last.y - ego0.y))
    assert float(torch.linalg.norm(tg["agents_future"][0, -1, :2])) == pytest.approx(dist, abs=1e-3)


def test_planner_pidimt_resolves_through_the_plugin():
    cfg = compose_simulation(["+simulation=closed_loop_nonreactive_agents", "planner=pidimt",
                    "planner.pidimt.solver_steps=3", "planner.pidimt.device=cpu"])
    node = cfg.planner.pidimt
    assert node._target_ == "nuplan_pidimt.nuplan.planner.PiDiMTPlanner"
    planner = instantiate(node)
    assert isinstance(planner, PiDiMTPlanner) and planner._cfg.solver_steps == 3 and planner._model is None


@pytest.mark.parametrize("config_of, overrides, expected", [
    ("collision_guidance", [], {"enabled": True, "margin_m": 1.0, "max_accel_mps2": 2.0, "in_solver": True}),
    ("collision_guidance", ["planner.pidimt.collision_guidance=null"], None),
    ("collision_guidance", ["+planner.pidimt.collision_guidance.in_solver=false"],
     {"in_solver": False, "margin_m": 1.0}),
    ("collision_guidance", ["+planner.pidimt.collision_guidance.max_accel_mps2=null",
                            "+planner.pidimt.collision_guidance.margin_m=0.5"],
     {"max_accel_mps2": None, "margin_m": 0.5}),
    ("speed_smoothing", [], {"enabled": True, "onset_jerk_weight": 30.0, "jerk_weight": 10.0,
                             "accept_headway_s": 1.0}),
    ("speed_smoothing", ["planner.pidimt.speed_smoothing=null"], None),
    ("speed_smoothing", ["+planner.pidimt.speed_smoothing.accept_headway_s=0"],
     {"accept_headway_s": 0.0, "jerk_weight": 10.0})])
def test_sampler_options_resolve_from_the_overrides_the_readme_gives(config_of, overrides, expected):
    cfg = compose_simulation(["+simulation=closed_loop_nonreactive_agents", "planner=pidimt"] + overrides)
    got = getattr(instantiate(cfg.planner.pidimt)._cfg, config_of)
    if expected is None:
        assert got is None
    else:
        assert all(getattr(got, k) == v for k, v in expected.items()), got
    refine = instantiate(compose_simulation(["+simulation=closed_loop_nonreactive_agents", "planner=pidimt_refine"])
                         .planner.pidimt_refine)
    assert getattr(refine._cfg, config_of) is None  # the refinement was measured without either


@pytest.mark.parametrize("mode, planner_name", [
    ("closed_loop_nonreactive_agents", "pidimt"), ("closed_loop_reactive_agents", "pidimt"),
    ("closed_loop_nonreactive_agents", "pidimt_refine"), ("closed_loop_reactive_agents", "pdm_style_refine_only")])
def test_short_closed_loop_simulation(scenario, checkpoint, mode, planner_name):
    cfg = compose_simulation([f"+simulation={mode}", f"planner={planner_name}",
                    f"planner.{planner_name}.checkpoint_path={checkpoint}", f"planner.{planner_name}.device=cpu",
                    f"planner.{planner_name}.solver_steps=2"])
    planner = instantiate(cfg.planner[planner_name])
    setup = SimulationSetup(time_controller=StepSimulationTimeController(scenario),
                            observations=instantiate(cfg.observation, scenario=scenario),
                            ego_controller=instantiate(cfg.ego_controller, scenario=scenario), scenario=scenario)
    sim = Simulation(setup, simulation_history_buffer_duration=2.0)
    planner.initialize(sim.initialize())
    poses = []
    for _ in range(5):
        inp = sim.get_planner_input()
        traj = planner.compute_trajectory(inp)
        assert len(traj.get_sampled_trajectory()) == 81
        sim.propagate(traj)
        ego = sim.history_buffer.current_state[0]
        poses.append((ego.rear_axle.x, ego.rear_axle.y))
    assert planner.fallback_reasons == {}, planner.fallback_reasons
    assert np.all(np.isfinite(poses))
    report = planner.generate_planner_report()
    assert len(report.compute_trajectory_runtimes) == 5 and report.fallback_flags == [0.0] * 5
