"""`nuplan` console command: usage, the missing-devkit message, override detection, embedded-default overrides,
and the score summary read from a hand-made aggregator parquet. No devkit run here."""
from __future__ import annotations

import sys

import pytest

from nuplan_pidimt.nuplan import cli


def test_usage_and_unknown_script(capsys):
    assert cli.main([]) == 0
    assert "run_simulation" in capsys.readouterr().out
    assert cli.main(["run_everything"]) == 2
    assert "unknown script 'run_everything'" in capsys.readouterr().err


def test_missing_devkit_says_so_with_exit_code_2(monkeypatch, capsys):
    for name in [m for m in sys.modules if m == "nuplan" or m.startswith("nuplan.")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "nuplan", None)  # import nuplan -> ImportError
    assert cli.main(["run_simulation", "planner=pidimt"]) == 2
    err = capsys.readouterr().err
    assert "nuplan-devkit is not installed" in err and "pip install" in err


def test_override_detection():
    assert cli._has(["+simulation=closed_loop_reactive_agents"], "simulation")
    assert cli._has(["scenario_builder.data_root=/x"], "scenario_builder")
    assert cli._has(["planner=pidimt"], "planner")
    assert not cli._has(["planner_x=1", "worker=sequential"], "planner")
    assert not cli._has(["planner.pidimt.seed=1"], "planner", sub_keys=False)


def test_configured_data_leaves_overrides_alone(monkeypatch):
    monkeypatch.setenv("NUPLAN_DATA_ROOT", "/data")
    ov = ["+simulation=closed_loop_nonreactive_agents", "planner=pidimt"]
    assert cli.embedded_default(list(ov)) == (ov, {})
    monkeypatch.delenv("NUPLAN_DATA_ROOT")
    assert cli.embedded_default(["scenario_builder=nuplan_mini"]) == (["scenario_builder=nuplan_mini"], {})


def test_embedded_default_overrides(monkeypatch, tmp_path):
    monkeypatch.delenv("NUPLAN_DATA_ROOT", raising=False)
    monkeypatch.delenv("NUPLAN_EXP_ROOT", raising=False)
    monkeypatch.setenv("NUPLAN_PIDIMT_CACHE", str(tmp_path))
    root = tmp_path / "bench"
    for group in ("scenario_filter", "scenario_builder"):
        (root / "config" / group).mkdir(parents=True)
        (root / "config" / group / "synth_val.yaml").write_text("{}\n")
    monkeypatch.setattr(cli, "synthetic_benchmark", lambda seed, split="val": root)
    ov, env = cli.embedded_default(["planner.pidimt.solver_steps=5", "worker=ray_distributed"])
    assert env["NUPLAN_DATA_ROOT"] == str(root) and env["NUPLAN_MAPS_ROOT"] == str(root / "maps")
    assert env["NUPLAN_EXP_ROOT"] == str(tmp_path / "exp")
    assert "scenario_builder=synth_val" in ov and "scenario_filter=synth_val" in ov
    assert f"file://{root / 'config'}]" in next(o for o in ov if o.startswith("hydra.searchpath="))
    assert "planner=pidimt" in ov and "+simulation=closed_loop_nonreactive_agents" in ov
    assert "worker=sequential" not in ov and ov[-2:] == ["planner.pidimt.solver_steps=5", "worker=ray_distributed"]


def test_embedded_generalisation_split_is_one_override_away(monkeypatch, tmp_path):
    monkeypatch.delenv("NUPLAN_DATA_ROOT", raising=False)
    monkeypatch.setenv("NUPLAN_PIDIMT_CACHE", str(tmp_path))
    asked = []
    roots = {"val": tmp_path / "bench", "gen": tmp_path / "bench-gen"}
    for split, root in roots.items():
        for group in ("scenario_filter", "scenario_builder"):
            (root / "config" / group).mkdir(parents=True)
            (root / "config" / group / f"synth_{split}.yaml").write_text("{}\n")

    def fake_benchmark(seed, split="val"):
        asked.append(split)
        return roots[split]

    monkeypatch.setattr(cli, "synthetic_benchmark", fake_benchmark)
    ov, env = cli.embedded_default(["scenario_filter=synth_gen"])
    assert asked == ["gen"] and env["NUPLAN_DATA_ROOT"] == str(roots["gen"])
    assert "scenario_builder=synth_gen" in ov and "scenario_filter=synth_val" not in ov
    assert cli.embedded_split(["planner=pidimt"]) == "val"
    with pytest.raises(ValueError, match="synth_nope"):
        cli.embedded_default(["scenario_filter=synth_nope"])
    assert cli.main(["run_simulation", "scenario_filter=synth_nope"]) == 2


def test_summary_reads_the_final_score_row(tmp_path):
    pd = pytest.importorskip("pandas")
    pytest.importorskip("pyarrow")
    df = pd.DataFrame({
        "scenario": ["tok1", "tok2", "final_score"], "log_name": ["a", "b", None],
        "scenario_type": ["x", "y", "final_score"], "num_scenarios": [1.0, 1.0, 2.0],
        "planner_name": ["PiDiMTPlanner"] * 3, "aggregator_type": ["weighted_average"] * 3,
        "no_ego_at_fault_collisions": [1.0, 0.5, 0.75], "ego_progress_along_expert_route": [0.9, 0.7, 0.8],
        "score": [0.9, 0.3, 0.6],
    })
    p = tmp_path / "closed_loop_nonreactive_agents_weighted_average_metrics_2026.parquet"
    df.to_parquet(p)
    text = cli.summarize_aggregator(p)
    assert "CLS (final score): 0.6000" in text and "scenarios: 2" in text
    assert "no_ego_at_fault_collisions" in text and "0.7500" in text and "0.8000" in text


def test_runner_report_summary(tmp_path):
    pd = pytest.importorskip("pandas")
    pytest.importorskip("pyarrow")
    df = pd.DataFrame({"succeeded": [True, True, False], "compute_trajectory_runtimes_median": [0.05, 0.07, 0.5],
                       "compute_trajectory_runtimes_p90": [0.08, 0.1, 0.9], "fallback_count": [0.0, 2.0, 1.0]})
    p = tmp_path / "runner_report.parquet"
    df.to_parquet(p)
    text = cli.summarize_runner_report(p)
    assert "3 simulations, 1 failed" in text
    assert "70.0 ms" in text and "100.0 ms" in text and "fallback steps               3" in text


# --- failures: counted and named, non-zero exit; planner problems before the first simulation ---------------------
def _runner_report(path, succeeded, errors):
    pd = pytest.importorskip("pandas")
    pytest.importorskip("pyarrow")
    path.parent.mkdir(parents=True, exist_ok=True)
    pd.DataFrame({"succeeded": succeeded, "error_message": errors,
                  "scenario_name": [f"tok{i}" for i in range(len(succeeded))],
                  "planner_name": ["PiDiMTPlanner"] * len(succeeded)}).to_parquet(path)
    return path


def test_runner_failures_give_the_count_and_the_first_reason(tmp_path):
    trace = "Traceback (most recent call last):\n  File \"x.py\", line 1\nRuntimeError: CUDA is not available\n"
    p = _runner_report(tmp_path / "runner_report.parquet", [True, False, False], [None, trace, "ValueError: b"])
    assert cli.runner_failures(p) == (2, 3, "tok1: RuntimeError: CUDA is not available")
    ok = _runner_report(tmp_path / "ok" / "runner_report.parquet", [True, True], [None, None])
    assert cli.runner_failures(ok) == (0, 2, None)


@pytest.mark.devkit
@pytest.mark.parametrize("succeeded, score, extra, code, says", [
    ([True, False, False], True, [], 1, "2 of 3 simulations failed; first: tok1: RuntimeError: boom"),
    ([True, True], False, [], 1, "no score was produced"),
    ([True, True], False, ["run_metric=false"], 0, None),
    ([True, True], True, [], 0, None),
])
def test_run_simulation_exit_code_follows_the_runner_report(tmp_path, monkeypatch, capsys, succeeded, score, extra,
                                                            code, says):
    pytest.importorskip("nuplan.planning.script")
    pd = pytest.importorskip("pandas")
    monkeypatch.setenv("NUPLAN_DATA_ROOT", str(tmp_path / "data"))
    monkeypatch.setattr(cli, "preflight_simulation", lambda overrides: None)
    out = tmp_path / "exp"

    def fake_run(name, overrides):  # the devkit's outputs of a run whose simulations succeeded as given
        errors = [None if ok else "Traceback (most recent call last):\nRuntimeError: boom" for ok in succeeded]
        _runner_report(out / "runner_report.parquet", succeeded, errors)
        if score:
            (out / "aggregator_metric").mkdir(parents=True)
            pd.DataFrame({"scenario": ["final_score"], "planner_name": ["PiDiMTPlanner"], "num_scenarios": [2.0],
                          "score": [0.5]}).to_parquet(out / "aggregator_metric" / "agg.parquet")
        return 0

    monkeypatch.setattr(cli, "run_script", fake_run)
    assert cli.main(["run_simulation", f"output_dir={out}"] + extra) == code
    err = capsys.readouterr().err
    if says:
        assert says in err
    else:
        assert "failed" not in err


@pytest.mark.devkit
def test_planner_problems_stop_run_simulation_before_any_simulation(tmp_path, monkeypatch, capsys):
    pytest.importorskip("nuplan.planning.script")
    import torch

    from nuplan_pidimt.checkpoint import Checkpoint, save_checkpoint
    from nuplan_pidimt.model.pidimt import PiDiMT
    from nuplan_pidimt.training.testing import tiny_model_config

    model = PiDiMT(tiny_model_config())
    good = tmp_path / "good.pt"
    save_checkpoint(good, Checkpoint(model_cfg=model.cfg, state_dict=model.state_dict()))
    (tmp_path / "cut.pt").write_bytes(good.read_bytes()[:1000])
    base = ["+simulation=closed_loop_nonreactive_agents", "planner=pidimt"]
    assert cli.preflight_simulation(base + [f"planner.pidimt.checkpoint_path={good}",
                                            "planner.pidimt.device=cpu"]) is None
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    for override, problem in ((f"planner.pidimt.checkpoint_path={tmp_path / 'none.pt'}", "file not found"),
                              (f"planner.pidimt.checkpoint_path={tmp_path / 'cut.pt'}", "corrupt"),
                              ("planner.pidimt.device=cuda", "CUDA is not available"),
                              ("planner.pidimt.temperature=nan", "temperature must be a finite number")):
        extra = [override] if "checkpoint_path" in override else [override, f"planner.pidimt.checkpoint_path={good}"]
        found = cli.preflight_simulation(base + extra)
        assert found is not None and problem in found and found.startswith("planner.pidimt"), (override, found)

    def no_run(name, overrides):
        raise AssertionError("a simulation was started")

    monkeypatch.setenv("NUPLAN_DATA_ROOT", str(tmp_path / "data"))
    monkeypatch.setattr(cli, "run_script", no_run)
    assert cli.main(["run_simulation"] + base + ["planner.pidimt.device=cuda"]) == 2
    assert "CUDA is not available" in capsys.readouterr().err


@pytest.mark.devkit
def test_runner_reports_the_devkit_saves_are_recorded(tmp_path):
    utils = pytest.importorskip("nuplan.planning.script.utils")
    from nuplan.planning.simulation.runner.runner_report import RunnerReport

    report = RunnerReport(succeeded=False, error_message="Traceback\nValueError: bad", start_time=0.0, end_time=1.0,
                          planner_report=None, scenario_name="tok", planner_name="PiDiMTPlanner", log_name="log")
    original = utils.save_runner_reports
    with cli.recording_runner_reports() as saved:
        utils.save_runner_reports([report], tmp_path, "runner_report.parquet")  # as run_runners calls it
    assert utils.save_runner_reports is original
    assert saved == [tmp_path / "runner_report.parquet"]
    assert cli.runner_failures(saved[0]) == (1, 1, "tok: ValueError: bad")
