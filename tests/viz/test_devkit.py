"""`pidimt render` and `pidimt plot control` on real devkit simulation logs: a synthetic scenario, a few closed-loop
steps of a devkit planner (SimplePlanner) and of ``planner=pidimt_refine`` (the shipped network,
``debug_record: true``) saved with the devkit's own ``SimulationLog``, then the commands' outputs read back against
the logs: the ego's pixels at its logged pose, the plan in its colour along the logged trajectory, the network's
neighbour predictions drawn, one GIF frame per step; the control CSV equal to the logged accelerations and
steering, its rates to finite differences computed here; ``--failed`` by score.
"""
from __future__ import annotations

import csv
import json
import warnings
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("nuplan")
pytest.importorskip("matplotlib")

from hydra.utils import instantiate  # noqa: E402
from PIL import Image  # noqa: E402

from nuplan.planning.scenario_builder.nuplan_db.nuplan_scenario_builder import NuPlanScenarioBuilder  # noqa: E402
from nuplan.planning.scenario_builder.scenario_filter import ScenarioFilter  # noqa: E402
from nuplan.planning.simulation.simulation import Simulation  # noqa: E402
from nuplan.planning.simulation.simulation_log import SimulationLog  # noqa: E402
from nuplan.planning.simulation.simulation_setup import SimulationSetup  # noqa: E402
from nuplan.planning.simulation.simulation_time_controller.step_simulation_time_controller import \
    StepSimulationTimeController  # noqa: E402
from nuplan.planning.utils.multithreading.worker_sequential import Sequential  # noqa: E402

from nuplan_pidimt.viz.draw import COLORS, hex_rgb, world_to_pixel  # noqa: E402

from tests.helpers.devkit_config import compose_simulation  # noqa: E402

pytestmark = pytest.mark.devkit
STEPS = 12


def _scenario(root: Path):
    from nuplan_pidimt.synth.logdb import write_log_db
    from nuplan_pidimt.synth.maps.build import write_maps
    from nuplan_pidimt.synth.maps.families import build_town
    from nuplan_pidimt.synth.scenarios import LogConfig, simulate_log

    town = build_town("us-nv-las-vegas-strip", 21)
    write_maps(str(root / "maps"), [town])
    split = root / "nuplan-v1.1" / "splits" / "val"
    split.mkdir(parents=True, exist_ok=True)
    log, _, _ = simulate_log(town, "synth_log_0", 3, LogConfig())
    write_log_db(str(split / "synth_log_0.db"), log)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        cfg = compose_simulation(["+simulation=closed_loop_nonreactive_agents", "scenario_builder=nuplan",
                        f"scenario_builder.data_root={split}", f"scenario_builder.map_root={root / 'maps'}",
                        f"scenario_builder.sensor_root={root / 'nuplan-v1.1' / 'sensor_blobs'}",
                        "scenario_builder.verbose=false"], root)
        builder = instantiate(cfg.scenario_builder)
        assert isinstance(builder, NuPlanScenarioBuilder)
        flt = ScenarioFilter(scenario_types=None, scenario_tokens=None, log_names=None, map_names=None,
                             num_scenarios_per_type=None, limit_total_scenarios=None, timestamp_threshold_s=None,
                             ego_displacement_minimum_m=None, expand_scenarios=False, remove_invalid_goals=False,
                             shuffle=False)
        scenarios = sorted(builder.get_scenarios(flt, Sequential()), key=lambda s: s.token)
    assert scenarios
    # a moving ego: its plan and the proposals reach beyond its box (what the picture checks need)
    best = max(scenarios, key=lambda s: s.initial_ego_state.dynamic_car_state.speed)
    assert best.initial_ego_state.dynamic_car_state.speed > 3.0
    return best


def _simulate(scenario, planner, cfg, run_dir: Path):
    """STEPS closed-loop steps of ``planner``, saved where the devkit puts a log; returns the reloaded log."""
    setup = SimulationSetup(time_controller=StepSimulationTimeController(scenario),
                            observations=instantiate(cfg.observation, scenario=scenario),
                            ego_controller=instantiate(cfg.ego_controller, scenario=scenario), scenario=scenario)
    sim = Simulation(setup, simulation_history_buffer_duration=2.0)
    planner.initialize(sim.initialize())
    for _ in range(STEPS):
        sim.propagate(planner.compute_trajectory(sim.get_planner_input()))
    token = scenario.token
    path = (run_dir / "simulation_log" / planner.name() / scenario.scenario_type / scenario.log_name / token
            / f"{token}.msgpack.xz")
    path.parent.mkdir(parents=True)
    SimulationLog(file_path=path, scenario=scenario, planner=planner, simulation_history=sim.history).save_to_file()
    return SimulationLog.load_data(path)


@pytest.fixture(scope="module")
def sim_run(tmp_path_factory):
    """(run_dir, {planner name: SimulationLog}): a devkit planner (SimplePlanner: any planner's log) and
    ``pidimt_refine`` with its debug record, STEPS steps each, in one run folder."""
    from nuplan.planning.simulation.planner.simple_planner import SimplePlanner

    root = tmp_path_factory.mktemp("viz")
    scenario = _scenario(root)
    # the shipped network (pidimt_refine's default checkpoint): its neighbour predictions are worth drawing
    cfg = compose_simulation(["+simulation=closed_loop_nonreactive_agents", "planner=pidimt_refine",
                    "planner.pidimt_refine.device=cpu", "planner.pidimt_refine.solver_steps=2",
                    "+planner.pidimt_refine.debug_record=true"], root)
    run_dir = root / "exp"
    logs = {"SimplePlanner": _simulate(scenario, SimplePlanner(8.0, 0.25, np.array([0.5, 0.0]), max_velocity=8.0),
                                       cfg, run_dir)}
    ours = instantiate(cfg.planner.pidimt_refine)
    logs["PiDiMTRefinePlanner"] = _simulate(scenario, ours, cfg, run_dir)
    assert len(ours.debug_record) == STEPS and ours.fallback_reasons == {}
    return run_dir, logs


def _mask(img, color, tol=6):
    return np.all(np.abs(img.astype(int) - hex_rgb(color).astype(int)) <= tol, axis=-1)


def _near(mask, px, r=2):
    h, w = mask.shape
    return np.array([mask[max(y - r, 0):min(y + r + 1, h), max(x - r, 0):min(x + r + 1, w)].any()
                     for x, y in np.round(px).astype(int)])


def _step_image(folder: Path, step: int):
    info = json.loads((folder / "render.json").read_text())
    meta = next(i for i in info["images"] if i.get("step") == step)
    return info, meta, np.asarray(Image.open(folder / meta["file"]).convert("RGB"))


def test_render_draws_the_logged_ego_and_plan(sim_run, tmp_path, capsys):
    from nuplan_pidimt.viz.render import main

    run_dir, logs = sim_run
    out = tmp_path / "render"
    assert main([str(run_dir), "--out", str(out), "--steps", "0,8", "--size", "480", "--gif-size", "200"]) == 0
    sc = logs["SimplePlanner"].scenario
    printed = capsys.readouterr().out
    for planner in logs:  # one folder per planner, named by scenario type and token; the command says where
        folder = out / planner / f"{sc.scenario_type}_{sc.token}"
        assert (folder / "render.json").is_file() and str(folder) in printed
        assert Image.open(folder / "run.gif").n_frames == STEPS
    folder = out / "SimplePlanner" / f"{sc.scenario_type}_{sc.token}"
    info, meta, img = _step_image(folder, 8)
    assert info["steps"] == STEPS and info["expert"] is True and info["debug_record"] is False
    sample = logs["SimplePlanner"].simulation_history.data[8]
    size = (480, 480)
    centre = world_to_pixel(np.array([sample.ego_state.center.x, sample.ego_state.center.y]), meta["extent"], size)
    ego = _mask(img, COLORS["ego"])
    win = np.zeros_like(ego)
    c, r = np.round(centre).astype(int)
    win[r - 40:r + 41, c - 40:c + 41] = True  # the legend has an ego patch too
    rows, cols = np.nonzero(ego & win)
    assert len(rows) > 100
    assert np.hypot(cols.mean() - centre[0], rows.mean() - centre[1]) < 1.5
    plan = np.array([[s.rear_axle.x, s.rear_axle.y] for s in sample.trajectory.get_sampled_trajectory()])
    px = world_to_pixel(plan, meta["extent"], size)
    keep = (np.hypot(*(px - centre).T) > 30) & np.all((px > 5) & (px < 475), axis=1)
    assert keep.sum() >= 5  # the ego moves: its plan leaves the box
    assert _near(_mask(img, COLORS["plan"]), px[keep]).mean() > 0.9


def test_render_draws_our_planners_predictions(sim_run, tmp_path):
    from nuplan_pidimt.viz.render import main

    run_dir, logs = sim_run
    log = logs["PiDiMTRefinePlanner"]
    out = tmp_path / "render"
    assert main([str(run_dir), "--out", str(out), "--steps", "0", "--no-gif", "--scenario", log.scenario.token]) == 0
    info, meta, img = _step_image(out / "PiDiMTRefinePlanner" / f"{log.scenario.scenario_type}_{log.scenario.token}",
                                  0)
    assert info["debug_record"] is True and info["planner"] == "PiDiMTRefinePlanner"
    rec = log.planner.debug_record.by_iteration()[0]
    assert rec.neighbours is not None and rec.proposals is not None and rec.chosen is not None
    xy = rec.xy("neighbours")
    assert np.ptp(xy[:, :, 0]) + np.ptp(xy[:, :, 1]) > 5.0  # spread out: there is something to see
    pts = world_to_pixel(xy[:, ::4].reshape(-1, 2), meta["extent"], (640, 640))
    pts = pts[np.all((pts > 5) & (pts < 635), axis=1)]
    assert len(pts) >= 10
    pred = _mask(img, COLORS["prediction"], tol=45)
    # where a prediction runs, the map never shows: its colour, or something drawn over it
    above = [COLORS[k] for k in ("vehicle", "pedestrian", "bicycle", "other", "edge", "plan", "model_plan", "chosen",
                                 "ego", "proposal", "background")]
    covered = pred.copy()
    for col in above:
        covered |= _mask(img, col, tol=45)
    assert _near(covered, pts, 1).mean() > 0.95
    assert _near(pred, pts, 1).mean() > 0.5


def test_control_csv_equals_the_logged_accelerations(sim_run, tmp_path):
    from nuplan_pidimt.viz.plot import main

    run_dir, logs = sim_run
    out = tmp_path / "control"
    assert main(["control", str(run_dir), str(run_dir), "--label", "x", "--label", "y", "--out", str(out)]) == 0
    sc = logs["SimplePlanner"].scenario
    assert (out / f"control_{sc.scenario_type}_{sc.token}.png").is_file()
    assert (out / "control_summary.png").is_file()
    all_rows = list(csv.DictReader(open(out / "control_timeseries.csv")))
    assert {r["run"] for r in all_rows} == {f"{lab}/{p}" for lab in "xy" for p in logs}  # a run per planner
    for planner, log in logs.items():
        rows = [r for r in all_rows if r["run"] == f"x/{planner}"]
        states = [s.ego_state for s in log.simulation_history.data]
        assert len(rows) == STEPS and [int(r["iteration"]) for r in rows] == list(range(STEPS))
        accel = np.array([s.dynamic_car_state.rear_axle_acceleration_2d.x for s in states])
        np.testing.assert_array_equal([float(r["lon_accel_mps2"]) for r in rows], accel)
        steer = np.array([s.tire_steering_angle for s in states])
        np.testing.assert_array_equal([float(r["steering_angle_rad"]) for r in rows], steer)
        t = np.array([(s.time_point.time_us - states[0].time_point.time_us) * 1e-6 for s in states])
        jerk = [(accel[i + 1] - accel[i - 1]) / (t[i + 1] - t[i - 1]) for i in range(1, STEPS - 1)]
        np.testing.assert_allclose([float(r["lon_jerk_mps3"]) for r in rows][1:-1], jerk, rtol=1e-9, atol=1e-9)
        head = np.unwrap([s.rear_axle.heading for s in states])
        yaw = [(head[i + 1] - head[i - 1]) / (t[i + 1] - t[i - 1]) for i in range(1, STEPS - 1)]
        np.testing.assert_allclose([float(r["yaw_rate_radps"]) for r in rows][1:-1], yaw, rtol=1e-9, atol=1e-9)
    assert np.ptp([float(r["lon_accel_mps2"]) for r in all_rows]) > 0.1  # not all zero
    summary = list(csv.DictReader(open(out / "control_summary.csv")))
    assert len(summary) == 4


def test_failed_renders_the_scenarios_below_the_threshold(sim_run, tmp_path, capsys):
    import pandas as pd

    from nuplan_pidimt.viz.render import main

    run_dir, logs = sim_run
    sc = logs["SimplePlanner"].scenario
    (run_dir / "aggregator_metric").mkdir(exist_ok=True)
    pd.DataFrame([{"scenario": sc.token, "log_name": sc.log_name, "scenario_type": sc.scenario_type,
                   "planner_name": "SimplePlanner", "score": 0.9},
                  {"scenario": sc.token, "log_name": sc.log_name, "scenario_type": sc.scenario_type,
                   "planner_name": "PiDiMTRefinePlanner", "score": 0.3},
                  {"scenario": "final_score", "log_name": None, "scenario_type": "final_score",
                   "planner_name": "PiDiMTRefinePlanner", "score": 0.3}]).to_parquet(
        run_dir / "aggregator_metric" / "closed_loop_weighted_average.parquet")
    try:
        out = tmp_path / "failed"
        assert main([str(run_dir), "--failed", "--threshold", "0.2", "--out", str(out), "--no-gif"]) == 0
        assert "0 scenario(s) scored below 0.2" in capsys.readouterr().out and not out.exists()
        assert main([str(run_dir), "--failed", "--out", str(out), "--no-gif", "--steps", "0"]) == 0
        (d,) = out.glob("*/*")  # the refine planner's, scored 0.3; not SimplePlanner's 0.9
        assert d.parent.name == "PiDiMTRefinePlanner"
        assert json.loads((d / "render.json").read_text())["score"] == 0.3
        assert sorted(p.name for p in d.iterdir()) == ["overview.png", "render.json", "step_0000.png"]
    finally:
        for p in (run_dir / "aggregator_metric").iterdir():
            p.unlink()
        (run_dir / "aggregator_metric").rmdir()
