"""PiDiMTPlanner glue on devkit mocks: config validation, fallback with no lanes in range, determinism of the
model path, and the planner report. A randomly initialised `small` checkpoint stands in for the shipped one."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("nuplan")

import torch  # noqa: E402
from nuplan.common.actor_state.state_representation import StateSE2, StateVector2D  # noqa: E402
from nuplan.planning.scenario_builder.test.mock_abstract_scenario import MockAbstractMap, \
    MockAbstractScenario  # noqa: E402
from nuplan.planning.simulation.history.simulation_history_buffer import SimulationHistoryBuffer  # noqa: E402
from nuplan.planning.simulation.observation.observation_type import DetectionsTracks  # noqa: E402
from nuplan.planning.simulation.planner.abstract_planner import PlannerInitialization, PlannerInput  # noqa: E402
from nuplan.planning.simulation.simulation_time_controller.simulation_iteration import \
    SimulationIteration  # noqa: E402

from nuplan_pidimt.checkpoint import Checkpoint, CheckpointError, save_checkpoint  # noqa: E402
from nuplan_pidimt.config import get_preset  # noqa: E402
from nuplan_pidimt.model.pidimt import PiDiMT  # noqa: E402
from nuplan_pidimt.nuplan.planner import PiDiMTPlanner, PiDiMTPlannerConfig, PlannerMode  # noqa: E402

pytestmark = pytest.mark.devkit


class EmptyMap(MockAbstractMap):
    """A map with nothing in it (no lanes, no roadblocks)."""

    def get_all_map_objects(self, point, layer):  # type: ignore[no-untyped-def]
        return []

    def get_map_object(self, object_id, layer):  # type: ignore[no-untyped-def]
        return None


def random_checkpoint(path, preset: str = "small") -> str:
    torch.manual_seed(0)
    model = PiDiMT(get_preset(preset))
    with torch.no_grad():  # adaLN-Zero starts at a constant output: perturb so the plan depends on the noise
        for prm in model.parameters():
            prm.add_(0.05 * torch.randn_like(prm))
    save_checkpoint(path, Checkpoint(model_cfg=model.cfg, state_dict=model.state_dict(), ema_state_dict=None,
                                     norm_stats=model.normalizer.stats() if hasattr(model, "normalizer") else {},
                                     provenance={"note": "random weights, test only"}))
    return str(path)


def planner_input(speed_mps: float = 5.0):
    scenario = MockAbstractScenario(time_step=0.1, number_of_past_iterations=25, number_of_future_iterations=5,
                                    initial_velocity=StateVector2D(speed_mps, 0.0),
                                    initial_ego_state=StateSE2(100.0, 50.0, math.pi / 4))
    buffer = SimulationHistoryBuffer.initialize_from_scenario(22, scenario, DetectionsTracks)
    buffer.append(scenario.initial_ego_state, scenario.get_tracked_objects_at_iteration(0))
    init = PlannerInitialization(route_roadblock_ids=["1"], mission_goal=StateSE2(0, 0, 0), map_api=EmptyMap())
    it = SimulationIteration(scenario.get_time_point(0), 0)
    return init, PlannerInput(iteration=it, history=buffer, traffic_light_data=[]), scenario


def test_config_is_validated_in_init_and_nothing_is_loaded():
    with pytest.raises(ValueError, match="solver_steps"):
        PiDiMTPlanner(solver_steps=0)
    with pytest.raises(ValueError, match="mode"):
        PiDiMTPlanner(mode="dream")
    with pytest.raises(TypeError):
        PiDiMTPlanner(checkpoint="x.pt")  # unknown key
    with pytest.raises(ValueError, match="collision_guidance.*margin"):
        PiDiMTPlanner(collision_guidance={"margin": 1.0})  # unknown constraint key, named
    with pytest.raises(ValueError, match="margin_m"):
        PiDiMTPlanner(collision_guidance={"margin_m": -1.0})
    assert PiDiMTPlannerConfig(collision_guidance={"enabled": False}).collision_guidance is None
    assert PiDiMTPlannerConfig(collision_guidance={"margin_m": 1.0}).collision_guidance.margin_m == 1.0
    with pytest.raises(ValueError, match="speed_smoothing.*onset"):
        PiDiMTPlanner(speed_smoothing={"onset": 1.0})  # unknown smoothing key, named
    with pytest.raises(ValueError, match="speed_smoothing.*jerk_weight"):
        PiDiMTPlanner(speed_smoothing={"jerk_weight": -1.0})
    assert PiDiMTPlannerConfig(speed_smoothing=None).speed_smoothing is None
    assert PiDiMTPlannerConfig(speed_smoothing={"enabled": False}).speed_smoothing is None
    assert PiDiMTPlannerConfig(speed_smoothing={"onset_s": 0.5}).speed_smoothing.onset_s == 0.5
    assert PiDiMTPlannerConfig(carriageway=None).carriageway is None
    assert PiDiMTPlannerConfig(carriageway={"edge_margin_m": 0.2}).carriageway.edge_margin_m == 0.2
    p = PiDiMTPlanner(checkpoint_path="/does/not/exist.pt")
    assert p._model is None and p.requires_scenario is False
    assert p.observation_type() is DetectionsTracks


def test_missing_checkpoint_names_the_file():
    init, _, _ = planner_input()
    with pytest.raises(CheckpointError, match="does-not-exist.pt"):
        PiDiMTPlanner(checkpoint_path="/tmp/does-not-exist.pt", device="cpu").initialize(init)


def test_no_lanes_in_range_gives_a_stopping_fallback(tmp_path, caplog):
    init, inp, _ = planner_input(speed_mps=5.0)
    planner = PiDiMTPlanner(checkpoint_path=random_checkpoint(tmp_path / "m.pt"), device="cpu")
    planner.initialize(init)
    with caplog.at_level("WARNING"):
        traj = planner.compute_trajectory(inp)
        planner.compute_trajectory(inp)
    assert sum("no lanes in range" in r.getMessage() for r in caplog.records) == 1  # logged once
    assert planner.fallback_reasons == {"no lanes in range": 2}
    states = traj.get_sampled_trajectory()
    ego = inp.history.current_state[0]
    assert states[0] is ego and len(states) == 81
    assert states[-1].time_point.time_s == pytest.approx(ego.time_point.time_s + 8.0)
    # straight along the heading, 2 m/s^2 from 5 m/s: stops after 2.5 s and 6.25 m
    end, start = states[-1].rear_axle, ego.rear_axle
    assert math.hypot(end.x - start.x, end.y - start.y) == pytest.approx(6.25, abs=1e-6)
    assert math.atan2(end.y - start.y, end.x - start.x) == pytest.approx(math.pi / 4, abs=1e-6)
    speeds = np.array([s.dynamic_car_state.rear_axle_velocity_2d.x for s in states[1:]])
    assert speeds[0] == pytest.approx(4.8, abs=0.15) and abs(speeds[-1]) < 1e-6 and np.all(np.diff(speeds) <= 1e-6)
    acc = np.array([s.dynamic_car_state.rear_axle_acceleration_2d.x for s in states[5:20]])
    np.testing.assert_allclose(acc, -2.0, atol=0.05)
    report = planner.generate_planner_report()
    stats = report.compute_summary_statistics()
    assert report.fallback_flags == [1.0, 1.0] and stats["fallback_count"] == 2.0
    assert "compute_trajectory_runtimes_p90" in stats and stats["compute_trajectory_runtimes_median"] > 0


def test_model_path_is_deterministic_per_seed(tmp_path, monkeypatch):
    """With lanes forced 'in range' the model path runs: same seed + iteration -> identical trajectories."""
    import nuplan_pidimt.nuplan.planner as planner_mod
    from nuplan_pidimt.features.raw import MapLane

    lane = MapLane("L", "1", np.array([[90.0, 40.0], [130.0, 80.0]]), np.array([[88.0, 42.0], [128.0, 82.0]]),
                   np.array([[92.0, 38.0], [132.0, 78.0]]), 10.0)
    real = planner_mod.raw_scene_from_simulation

    def with_lane(*args, **kwargs):  # type: ignore[no-untyped-def]
        raw = real(*args, **kwargs)
        raw.lanes = [lane]
        return raw

    monkeypatch.setattr(planner_mod, "raw_scene_from_simulation", with_lane)
    init, inp, _ = planner_input()
    ckpt = random_checkpoint(tmp_path / "m.pt")
    runs = []
    for seed, temperature in ((3, 0.5), (3, 0.5), (4, 0.5), (3, 0.0), (4, 0.0)):
        p = PiDiMTPlanner(checkpoint_path=ckpt, device="cpu", seed=seed, solver_steps=2, temperature=temperature)
        p.initialize(init)
        states = p.compute_trajectory(inp).get_sampled_trajectory()
        assert p.fallback_reasons == {}, p.fallback_reasons
        runs.append(np.array([[s.rear_axle.x, s.rear_axle.y, s.rear_axle.heading] for s in states]))
    np.testing.assert_array_equal(runs[0], runs[1])
    assert not np.allclose(runs[0], runs[2])  # with noise the seed matters
    np.testing.assert_array_equal(runs[3], runs[4])  # temperature 0 (the default): no noise, no seed dependence
    assert np.all(np.isfinite(runs[0])) and runs[0].shape == (81, 3)

    # the reference path (fast_path=false) plans the same to float rounding; torch_compile compiles the model
    compiled = []
    monkeypatch.setattr(PiDiMT, "compile_inference", lambda self, *a, **k: compiled.append(self))
    for fast_path, torch_compile in ((False, False), (True, True)):
        p = PiDiMTPlanner(checkpoint_path=ckpt, device="cpu", seed=3, solver_steps=2, fast_path=fast_path,
                          torch_compile=torch_compile)
        p.initialize(init)
        states = p.compute_trajectory(inp).get_sampled_trajectory()
        plan = np.array([[s.rear_axle.x, s.rear_axle.y, s.rear_axle.heading] for s in states])
        np.testing.assert_allclose(plan, runs[3], atol=1e-4)
    assert len(compiled) == 1 and compiled[0] is p._model

    # phnn_steps: the model's PHNN refines that many frames; more than the features' horizon is refused up front
    p = PiDiMTPlanner(checkpoint_path=ckpt, device="cpu", solver_steps=2, phnn_steps=7, phnn_rest_steps=12,
                      phnn_rest_speed_mps=0.3, phnn_rest_max_travel_m=4.0, phnn_plan_brake_max_travel_m=6.0,
                      phnn_path_min_turn_radius_m=5.0)
    p.initialize(init)
    assert p._model.phnn.num_steps == 7 and p._model.phnn.q_mask.shape == (7,)
    assert p._model.phnn.rest_steps == 12 and p._model.phnn.rest_speed_mps == 0.3
    assert p._model.phnn.rest_max_travel_m == 4.0 and p._model.phnn.plan_brake_max_travel_m == 6.0
    assert p._model.phnn.path_min_turn_radius_m == 5.0
    p.compute_trajectory(inp)
    assert p.fallback_reasons == {}, p.fallback_reasons
    from nuplan_pidimt.nuplan.planner import check_planner_setup

    with pytest.raises(ValueError, match="num_steps"):
        check_planner_setup(checkpoint_path=ckpt, device="cpu", phnn_steps=10_000)
    # with use_phnn=false the PHNN settings are unused, not an error (planner=pidimt sets phnn_rest_steps)
    p = PiDiMTPlanner(checkpoint_path=ckpt, device="cpu", solver_steps=2, use_phnn=False, phnn_rest_steps=12)
    p.initialize(init)
    assert p._model.phnn.rest_steps is None


def test_one_mode_selects_model_and_refinement():
    """mode is the one switch: model (no refinement), model_refine, refine_only; the refinement's own mode follows
    it, and a refinement setting with mode=model is refused rather than ignored."""
    from nuplan_pidimt.nuplan.refine_adapter import RefineAdapterConfig
    from nuplan_pidimt.refine.config import RefineConfig

    model = PiDiMTPlannerConfig()
    assert model.mode is PlannerMode.MODEL and model.mode == "model" and model.refine is None
    assert not model.refine_enabled and model.refine_adapter is None and model.mode.uses_model
    refined = PiDiMTPlannerConfig(mode="model_refine", refine={"tie_tolerance": 0.02})
    assert refined.mode is PlannerMode.MODEL_REFINE and refined.refine_enabled and refined.mode.uses_model
    assert refined.refine == RefineConfig(mode="refine", tie_tolerance=0.02)
    assert refined.refine_adapter == RefineAdapterConfig()
    rules = PiDiMTPlannerConfig(mode="refine_only", refine_adapter={"map_radius_m": 60.0})
    assert rules.refine == RefineConfig(mode="refine_only") and not rules.mode.uses_model
    assert rules.refine_adapter == RefineAdapterConfig(map_radius_m=60.0)
    assert PiDiMTPlannerConfig(mode="model_refine", refine=RefineConfig(tie_tolerance=0.1)).refine.tie_tolerance == 0.1
    assert PiDiMTPlannerConfig(refine={}).refine is None  # an empty block sets nothing
    names = {m: PiDiMTPlanner(mode=m.value)._cfg.mode.planner_name for m in PlannerMode}
    assert [PiDiMTPlanner(mode=m.value).name() for m in PlannerMode] == list(names.values()) == \
        ["PiDiMTPlanner", "PiDiMTRefinePlanner", "PiDiMTRefineOnlyPlanner"]


@pytest.mark.parametrize("kwargs, message", [
    ({"mode": "model", "refine": {"tie_tolerance": 0.02}}, r"refine is set but mode=model .*model_refine"),
    ({"mode": "model", "refine_adapter": {"map_radius_m": 60.0}}, r"refine_adapter is set but mode=model"),
    ({"mode": "model_refine", "refine": {"enabled": True}}, r"refine\.enabled is no longer a setting.*mode=model"),
    ({"mode": "refine_only", "refine": {"mode": "refine_only"}}, r"refine\.mode is no longer a setting.*refine_only"),
    ({"mode": "model_refine", "refine": {"adapter": {}}}, r"refine\.adapter .*refine_adapter"),
    ({"mode": "model_refine", "refine": {"forecast": "predictions"}}, r"refine: .*unknown key.*forecast"),
    ({"mode": "model_refine", "refine": {"tie_tolerance": 2.0}}, r"refine: .*tie_tolerance"),
    ({"mode": "refine_only", "refine_adapter": {"map_radius_m": -1.0}}, r"refine_adapter: .*positive"),
    ({"mode": "refine", "refine": None}, r"mode must be one of \('model', 'model_refine', 'refine_only'\)"),
    ({"mode": "refine_only", "refine": "on"}, r"refine must be a mapping"),
])
def test_old_or_contradictory_mode_settings_fail_naming_the_new_key(kwargs, message):
    with pytest.raises(ValueError, match=message):
        PiDiMTPlannerConfig(**kwargs)


def test_contradictory_typed_refine_config_is_refused():
    from nuplan_pidimt.refine.config import RefineConfig

    with pytest.raises(ValueError, match="refine.mode='refine' contradicts mode=refine_only"):
        PiDiMTPlannerConfig(mode="refine_only", refine=RefineConfig())


def test_sub_configs_are_typed_at_construction():
    """Hydra's mappings become the sub-config dataclasses (None when off); an instance is kept; replace works."""
    import dataclasses

    from nuplan_pidimt.config import DEFAULT_TEMPERATURE, CarriagewayConfig, CollisionGuidanceConfig, \
        SpeedSmoothingConfig

    default = PiDiMTPlannerConfig()
    assert default.collision_guidance == CollisionGuidanceConfig(enabled=True)
    assert default.speed_smoothing == SpeedSmoothingConfig(enabled=True)
    assert default.carriageway is None and default.temperature == DEFAULT_TEMPERATURE == 0.0
    cfg = PiDiMTPlannerConfig(collision_guidance={"margin_m": 0.5}, speed_smoothing={}, carriageway={"enabled": True})
    assert cfg.collision_guidance == CollisionGuidanceConfig(enabled=True, margin_m=0.5) == cfg.collision_guidance
    assert cfg.speed_smoothing is None and cfg.carriageway == CarriagewayConfig(enabled=True)
    assert PiDiMTPlannerConfig(collision_guidance=CollisionGuidanceConfig(enabled=False)).collision_guidance is None
    moved = dataclasses.replace(cfg, seed=3)  # the typed values go through __post_init__ again unchanged
    assert moved == PiDiMTPlannerConfig(seed=3, collision_guidance={"margin_m": 0.5}, speed_smoothing=None,
                                        carriageway={"enabled": True})


# --- hardening: values that are not real numbers, set-up problems up front, an unusable ego state -----------------
@pytest.mark.parametrize("kwargs, field", [
    ({"temperature": float("nan")}, "temperature"),
    ({"temperature": float("inf")}, "temperature"),
    ({"solver_steps": 1.5}, "solver_steps"),
    ({"solver_steps": True}, "solver_steps"),
    ({"route_search_depth": -5}, "route_search_depth"),
    ({"route_search_depth": 0}, "route_search_depth"),
    ({"use_phnn": "yes"}, "use_phnn"),
    ({"phnn_steps": 0}, "phnn_steps"),
    ({"phnn_steps": 2.5}, "phnn_steps"),
    ({"phnn_rest_steps": 0}, "phnn_rest_steps"),
    ({"phnn_rest_speed_mps": float("nan")}, "phnn_rest_speed_mps"),
    ({"phnn_rest_speed_mps": 0.0}, "phnn_rest_speed_mps"),
    ({"phnn_rest_max_travel_m": float("inf")}, "phnn_rest_max_travel_m"),
    ({"phnn_plan_brake_max_travel_m": 0.0}, "phnn_plan_brake_max_travel_m"),
    ({"phnn_path_min_turn_radius_m": float("nan")}, "phnn_path_min_turn_radius_m"),
    ({"fallback_decel_mps2": float("nan")}, "fallback_decel_mps2"),
    ({"smoothing_window": 2.5}, "smoothing_window"),
    ({"num_threads": float("nan")}, "num_threads"),
    ({"seed": 0.5}, "seed"),
    ({"device": "gpu"}, "device"),
    ({"device": "cuda:x"}, "device"),
    ({"collision_guidance": {"margin_m": float("inf")}}, "collision_guidance.*margin_m"),
    ({"collision_guidance": {"in_solver": "yes"}}, "collision_guidance.*in_solver"),
    ({"speed_smoothing": {"jerk_weight": float("nan")}}, "speed_smoothing.*jerk_weight"),
    ({"carriageway": {"edge_margin_m": float("nan")}}, "carriageway.*edge_margin_m"),
    ({"carriageway": {"margin_m": 0.1}}, "carriageway.*margin_m"),
    ({"collision_guidance": "on"}, "collision_guidance"),
    ({"fast_path": "yes"}, "fast_path"),
    ({"torch_compile": 1}, "torch_compile"),
    ({"torch_compile": True, "fast_path": False}, "torch_compile.*fast_path"),
])
def test_settings_that_are_not_real_numbers_or_bools_are_refused(kwargs, field):
    with pytest.raises(ValueError, match=field):
        PiDiMTPlanner(**kwargs)


def test_setup_check_reports_checkpoint_and_device_problems(tmp_path, monkeypatch):
    """What initialize() would fail on is found by check_planner_setup without a simulation."""
    from nuplan_pidimt.nuplan.planner import check_planner_setup

    good = random_checkpoint(tmp_path / "m.pt")
    assert check_planner_setup(checkpoint_path=good, device="cpu").checkpoint_path == good
    with pytest.raises(CheckpointError, match="file not found"):
        check_planner_setup(checkpoint_path=str(tmp_path / "missing.pt"), device="cpu")
    data = Path(good).read_bytes()
    (tmp_path / "cut.pt").write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="corrupt"):
        check_planner_setup(checkpoint_path=str(tmp_path / "cut.pt"), device="cpu")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(RuntimeError, match="CUDA is not available"):
        check_planner_setup(checkpoint_path=good, device="cuda")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    with pytest.raises(RuntimeError, match="cuda:7.*1 CUDA device"):
        check_planner_setup(checkpoint_path=good, device="cuda:7")
    assert check_planner_setup(mode="refine_only").mode is PlannerMode.REFINE_ONLY  # no model, nothing to load


def _with_current_ego(inp, x: float, y: float, heading: float):
    """``inp`` with one more history frame whose ego rear axle is at (x, y, heading), 0.1 s later."""
    from nuplan.common.actor_state.ego_state import EgoState
    from nuplan.common.actor_state.state_representation import TimePoint

    last = inp.history.current_state[0]
    state = EgoState.build_from_rear_axle(
        rear_axle_pose=StateSE2(x, y, heading), rear_axle_velocity_2d=StateVector2D(float("nan"), 0.0),
        rear_axle_acceleration_2d=StateVector2D(0.0, 0.0), tire_steering_angle=0.0,
        time_point=TimePoint(last.time_point.time_us + 100_000),
        vehicle_parameters=last.car_footprint.vehicle_parameters)
    inp.history.append(state, inp.history.current_state[1])
    return PlannerInput(iteration=SimulationIteration(state.time_point, 1), history=inp.history, traffic_light_data=[])


@pytest.mark.parametrize("pose", [(float("nan"), 50.0, 0.5), (100.0, 50.0, float("nan")), (float("inf"), 1.0, 0.0)])
def test_non_finite_ego_pose_stands_still_at_the_last_finite_pose(tmp_path, pose):
    init, inp, _ = planner_input(speed_mps=5.0)
    planner = PiDiMTPlanner(checkpoint_path=random_checkpoint(tmp_path / "m.pt"), device="cpu")
    planner.initialize(init)
    before = inp.history.current_state[0].rear_axle
    bad = _with_current_ego(inp, *pose)
    states = planner.compute_trajectory(bad).get_sampled_trajectory()  # must not raise
    assert planner.fallback_reasons == {"non-finite ego state": 1}
    assert planner.generate_planner_report().fallback_flags == [1.0]
    assert len(states) == 81 and states[0].time_point == bad.history.current_state[0].time_point
    for s in states:
        assert (s.rear_axle.x, s.rear_axle.y, s.rear_axle.heading) == pytest.approx((before.x, before.y,
                                                                                      before.heading))
        assert s.dynamic_car_state.rear_axle_velocity_2d.x == 0.0


def test_non_finite_ego_pose_with_no_finite_history_raises_a_clear_error(tmp_path):
    from nuplan_pidimt.nuplan.planner import PlannerFallback

    init, inp, _ = planner_input()
    planner = PiDiMTPlanner(checkpoint_path=random_checkpoint(tmp_path / "m.pt"), device="cpu")
    planner.initialize(init)
    bad = inp
    for _ in range(inp.history.size):
        bad = _with_current_ego(bad, float("nan"), float("nan"), float("nan"))
    with pytest.raises(PlannerFallback, match="non-finite ego state.*no earlier finite ego pose"):
        planner.compute_trajectory(bad)
    assert planner.fallback_reasons == {"non-finite ego state": 1}
