"""`pidimt table`: the grid runner (resume, checks, exit codes) on a fake devkit run, the tables it writes, and
one real run through the devkit on a generated synthetic benchmark."""
from __future__ import annotations

import csv
import json
import os
import re
from pathlib import Path

import pytest

from nuplan_pidimt import splits
from nuplan_pidimt.nuplan import table1

pd = pytest.importorskip("pandas")
pytest.importorskip("pyarrow")

TYPES = ("stopping_with_lead", "changing_lane")
NR, R = "closed_loop_nonreactive_agents", "closed_loop_reactive_agents"


@pytest.fixture
def synth_root(tmp_path) -> Path:
    """A folder shaped like `pidimt synth` output (only what the grid runner reads)."""
    root = tmp_path / "synth"
    for group in ("scenario_filter", "scenario_builder"):
        (root / "config" / group).mkdir(parents=True)
    for split in ("train", "val", "test"):
        (root / "config" / "scenario_filter" / f"synth_{split}.yaml").write_text(
            "scenario_tokens:\n  - '0123456789abcdef'\n  - '0123456789abcde0'\n  - '0123456789abcde1'\n")
        (root / "config" / "scenario_builder" / f"synth_{split}.yaml").write_text("data_root: x\n")
    return root


class FakeDevkit:
    """Stands in for `nuplan run_simulation`: writes the aggregator parquet and runner report a run leaves."""

    def __init__(self, scores=None, failed=0, counts=None):
        self.calls = []
        self.scores = scores or {}
        self.failed = failed
        self.counts = counts or {}

    def __call__(self, overrides, env, cwd, log_path):
        self.calls.append(list(overrides))
        planner = next(o.split("=", 1)[1] for o in overrides if o.startswith("planner="))
        mode = "r" if any("closed_loop_reactive_agents" in o for o in overrides) else "nr"
        score = self.scores.get((planner, mode), 0.5)
        n = self.counts.get(planner, 2)
        agg = Path(cwd) / "aggregator_metric"
        agg.mkdir(parents=True)
        pd.DataFrame({"scenario": ["tok1", "tok2"] + list(TYPES) + ["final_score"],
                      "log_name": ["l", "l", None, None, None],
                      "scenario_type": list(TYPES) + list(TYPES) + ["final_score"],
                      "num_scenarios": [None, None, 1.0, float(n - 1), float(n)],
                      "planner_name": [planner] * 5, "score": [score, score, score, score, score]}
                     ).to_parquet(agg / "closed_loop_nonreactive_agents_weighted_average_metrics_x.parquet")
        pd.DataFrame({"succeeded": [True] * (n - self.failed) + [False] * self.failed,
                      "error_message": [None] * (n - self.failed) + ["boom"] * self.failed}
                     ).to_parquet(Path(cwd) / "runner_report.parquet")
        Path(log_path).write_text(f"=== closed-loop score (devkit aggregator) ===\n  CLS (final score): {score:.4f}\n")
        return 0


def _run(synth_root, out, fake, *more):
    return table1.main(["--synth-root", str(synth_root), "--splits", "synth_val", "--planners",
                        "idm_planner,log_future_planner", "--modes", "nr,r", "--out", str(out), *more], runner=fake)


def test_grid_runs_writes_the_tables_and_resumes(synth_root, tmp_path, capsys) -> None:
    out = tmp_path / "out"
    fake = FakeDevkit(scores={("idm_planner", "nr"): 0.9424, ("idm_planner", "r"): 0.8721,
                              ("log_future_planner", "nr"): 0.9975, ("log_future_planner", "r"): 0.8953})
    assert _run(synth_root, out, fake) == 0
    assert len(fake.calls) == 4
    first = fake.calls[0]
    assert "+simulation=closed_loop_nonreactive_agents" in first and "scenario_filter=synth_val" in first
    assert "worker=sequential" in first and f"output_dir={out / 'runs' / 'synth_val' / NR / 'idm_planner'}" in first
    md = (out / "table1.md").read_text()
    assert "| planner | synthetic val NR | synthetic val R |" in md
    assert "| `idm_planner` | 94.24 | 87.21 |" in md
    assert "| `log_future_planner` | 99.75 | 89.53 |" in md
    assert "| scenarios | 2 | 2 |" in md
    measured, published = md.split("## Published (not measured here)")
    assert "93.53" not in measured and "| **IDM** | 75.60 | 77.33 |" in published  # never mixed
    assert "## Per scenario type" in md and "| stopping_with_lead | 1 |" in md
    rows = list(csv.DictReader(open(out / "table1.csv")))
    assert [(r["planner"], r["mode"], r["cls_x100"]) for r in rows][:2] == [("idm_planner", "nr", "94.2400"),
                                                                           ("log_future_planner", "nr", "99.7500")]
    assert {r["status"] for r in rows} == {"ok"}
    data = json.loads((out / "table1.json").read_text())
    assert len(data["measured"]) == 4 and data["published"]["rows"]["Pi-DiMT w/ refine"][0] == 94.08
    assert data["versions"]["nuplan_pidimt"] and "scenario_counts" in data["versions"]
    cell = json.loads((out / "runs" / "synth_val" / R / "idm_planner" / "cell.json").read_text())
    assert cell["status"] == "ok" and cell["num_scenarios"] == 2 and cell["printed_cls"] == 0.8721
    capsys.readouterr()

    again = FakeDevkit()
    assert _run(synth_root, out, again) == 0
    assert again.calls == []  # resumable: nothing new runs
    assert "not run again" in capsys.readouterr().out
    assert "| `idm_planner` | 94.24 | 87.21 |" in (out / "table1.md").read_text()

    assert table1.main(["--synth-root", str(synth_root), "--splits", "synth_val", "--planners",
                        "idm_planner,log_future_planner", "--out", str(out), "--collect-only"], runner=again) == 0
    assert again.calls == []

    # other settings: the cells run again, the old runs are kept aside
    assert _run(synth_root, out, again, "--", "scenario_filter.limit_total_scenarios=2") == 0
    assert len(again.calls) == 4 and again.calls[0][-1] == "scenario_filter.limit_total_scenarios=2"
    assert list((out / "runs" / "synth_val" / NR).glob("idm_planner.old-*"))
    assert "Scenario subset" in (out / "table1.md").read_text()


def test_failed_simulations_fail_the_grid_and_rerun(synth_root, tmp_path, capsys) -> None:
    out = tmp_path / "out"
    assert _run(synth_root, out, FakeDevkit(failed=1)) == 1
    err = capsys.readouterr().err
    assert "1 of 2 simulations failed" in err
    cell = json.loads((out / "runs" / "synth_val" / NR / "idm_planner" / "cell.json").read_text())
    assert cell["status"] == "failed" and cell["failures"] == ["boom"]
    assert "(failed)" in (out / "table1.md").read_text()
    fixed = FakeDevkit()
    assert _run(synth_root, out, fixed) == 0 and len(fixed.calls) == 4  # failed cells are run again


def test_devkit_error_and_missing_parquet(synth_root, tmp_path, capsys) -> None:
    def crash(overrides, env, cwd, log_path):
        Path(log_path).write_text("Traceback ...\nValueError: bad\n")
        return 1

    assert _run(synth_root, tmp_path / "a", crash) == 1
    captured = capsys.readouterr()
    assert "run_simulation exited with 1" in captured.err and "ValueError: bad" in captured.out
    assert _run(synth_root, tmp_path / "b", lambda *a: 0) == 1
    assert "no aggregator parquet" in capsys.readouterr().err


def test_scenario_counts_must_agree(synth_root, tmp_path, capsys) -> None:
    assert _run(synth_root, tmp_path / "out", FakeDevkit(counts={"idm_planner": 3})) == 1
    assert "scenario counts differ between cells" in capsys.readouterr().err
    assert _run(synth_root, tmp_path / "out2", FakeDevkit(counts={"idm_planner": 4, "log_future_planner": 4})) == 1
    assert "more than the split's 3" in capsys.readouterr().err


def test_collect_only_names_missing_cells(synth_root, tmp_path, capsys) -> None:
    out = tmp_path / "out"
    assert table1.main(["--synth-root", str(synth_root), "--planners", "idm_planner", "--modes", "nr",
                        "--out", str(out), "--collect-only"]) == 1
    err = capsys.readouterr().err
    assert "synth_val NR idm_planner: no run in" in err and "synth_test NR idm_planner" in err  # default splits


def test_default_splits_of_a_synthetic_benchmark(synth_root, tmp_path, monkeypatch, capsys) -> None:
    (synth_root / "config" / "scenario_filter" / "synth_gen.yaml").write_text("scenario_tokens: null\n")
    (synth_root / "config" / "scenario_builder" / "synth_gen.yaml").write_text("data_root: x\n")
    assert table1.synthetic_splits(synth_root) == ["synth_val", "synth_test", "synth_gen"]
    monkeypatch.setenv("NUPLAN_DATA_ROOT", str(synth_root))  # a `pidimt synth` folder as the data root
    assert table1.main(["--planners", "idm_planner", "--modes", "r", "--out", str(tmp_path / "o"),
                        "--dry-run"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 3 and "scenario_builder=synth_gen" in lines[2]
    assert "+simulation=closed_loop_reactive_agents" in lines[0]


def test_usage_errors(synth_root, tmp_path, monkeypatch, capsys) -> None:
    monkeypatch.setenv(splits.REGISTRY_ENV, str(tmp_path / "registry"))
    monkeypatch.delenv("NUPLAN_DATA_ROOT", raising=False)
    assert table1.main(["--modes", "x", "--dry-run"]) == 2
    assert table1.main(["--splits", "val14", "--data-root", str(tmp_path), "--dry-run"]) == 2
    assert "Val14 is not registered" in capsys.readouterr().err and "pidimt splits import" in \
        splits.not_imported_message("val14")
    assert table1.main(["--splits", "nope", "--dry-run"]) == 2
    assert "unknown split 'nope'" in capsys.readouterr().err
    assert table1.main(["--splits", "synth_gen", "--synth-root", str(synth_root), "--dry-run"]) == 2
    assert "its splits: synth_val, synth_test" in capsys.readouterr().err
    # Test14-random is shipped, but it needs the real data
    assert table1.main(["--splits", "test14_random", "--dry-run"]) == 2
    assert "needs the nuPlan dataset" in capsys.readouterr().err


def test_real_splits_pick_builder_and_log_folder(tmp_path, monkeypatch, capsys) -> None:
    monkeypatch.setenv(splits.REGISTRY_ENV, str(tmp_path / "registry"))
    data = tmp_path / "nuplan"
    (data / "nuplan-v1.1" / "splits" / "test").mkdir(parents=True)
    (data / "nuplan-v1.1" / "splits" / "test" / "a.db").write_text("")
    (data / "nuplan-v1.1" / "splits" / "val" / "sub").mkdir(parents=True)
    (data / "nuplan-v1.1" / "splits" / "val" / "sub" / "b.db").write_text("")
    monkeypatch.setenv("NUPLAN_DATA_ROOT", str(data))
    monkeypatch.delenv("NUPLAN_MAPS_ROOT", raising=False)
    assert table1.main(["--splits", "test14_random", "--planners", "idm_planner", "--modes", "nr",
                        "--dry-run", "--worker", "ray_distributed", "--", "worker.threads_per_node=4",
                        "number_of_gpus_allocated_per_simulation=0.25"]) == 0
    line = capsys.readouterr().out.strip()
    assert f"NUPLAN_MAPS_ROOT={data / 'maps'}" in line
    assert "scenario_builder=nuplan_challenge" in line and "scenario_filter=test14_random" in line
    assert f"scenario_builder.data_root={data / 'nuplan-v1.1' / 'splits' / 'test'}" in line
    assert line.endswith("worker=ray_distributed worker.threads_per_node=4 "
                         "number_of_gpus_allocated_per_simulation=0.25")
    # Val14's logs one folder too deep: the devkit would find none; said before anything runs
    (tmp_path / "registry" / "scenario_filter").mkdir(parents=True)
    (tmp_path / "registry" / "scenario_filter" / "val14.yaml").write_text("{}\n")
    assert table1.main(["--splits", "val14", "--dry-run"]) == 2
    err = capsys.readouterr().err
    assert "not recursive" in err and "--val-db-dir" in err
    assert table1.main(["--splits", "val14", "--planners", "idm_planner", "--modes", "nr", "--dry-run",
                        "--val-db-dir", str(data / "nuplan-v1.1" / "splits" / "val" / "sub")]) == 0
    line = capsys.readouterr().out.strip()
    assert "scenario_builder=nuplan " in line and "scenario_filter=val14" in line
    assert "worker=" not in line  # the devkit's default worker on real data


def test_count_checks_of_published_splits() -> None:
    s = table1.SplitRun("val14", "Val14", [], {}, False, "x", max_scenarios=1118, exact_scenarios=1118)
    rec = {("val14", m, p): {"status": "ok", "num_scenarios": 1000} for m in ("nr", "r") for p in ("a", "b")}
    problems, notes = table1.check_counts([s], rec, subset=False, allow_partial=False)
    assert problems and "1000 scenarios, the published split has 1118" in problems[0] and not notes
    problems, notes = table1.check_counts([s], rec, subset=False, allow_partial=True)
    assert not problems and notes
    assert table1.check_counts([s], rec, subset=True, allow_partial=False) == ([], [])


def test_published_rows_are_the_reference_table() -> None:
    assert len(table1.PUBLISHED_ROWS) == 14 and all(len(r) == 6 for r in table1.PUBLISHED_ROWS.values())
    text = table1.format_published(["pidimt_refine"])
    assert "| **Pi-DiMT w/ refine** | 94.08 | 91.46 | 80.19 | 81.69 | 95.83 | 93.13 |" in text
    assert text.splitlines()[0].startswith("| planner (published) | Val14 NR | Val14 R | Test14-hard NR")
    ref = Path(__file__).resolve().parents[3] / "shared" / "docs" / "REFERENCE.md"
    if ref.is_file():  # every figure as the reference gives it
        for name, row in table1.PUBLISHED_ROWS.items():
            pairs = " | ".join(f"{row[i]:.2f} / {row[i + 1]:.2f}" for i in (0, 2, 4))
            assert f"| {name} | {pairs} |" in ref.read_text(), name


# ----------------------------------------------------------------------------------------------- the real devkit
@pytest.mark.devkit
@pytest.mark.slow
def test_real_grid_on_a_generated_benchmark(tmp_path_factory, monkeypatch, capsys) -> None:
    """One cell through `nuplan run_simulation` (log replay, NR, one scenario): the table's CLS is the one the
    run printed, and the second invocation runs nothing."""
    pytest.importorskip("nuplan")
    from nuplan_pidimt.synth.benchmark import generate_benchmark
    from nuplan_pidimt.synth.scenarios import LogConfig

    root = tmp_path_factory.mktemp("synth_table")
    generate_benchmark(str(root), seed=4, split_sizes={"val": 2}, workers=1,
                       log_config=LogConfig(duration_s=30.0, warmup_s=2.0, num_scenes=10))
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    out = tmp_path_factory.mktemp("table_out")
    argv = ["--synth-root", str(root), "--splits", "synth_val", "--planners", "log_future_planner", "--modes", "nr",
            "--out", str(out), "--", "scenario_filter.limit_total_scenarios=1"]
    assert table1.main(argv) == 0
    cell_dir = out / "runs" / "synth_val" / NR / "log_future_planner"
    printed = re.findall(r"CLS \(final score\): ([0-9.]+)", (cell_dir / "run.log").read_text())
    cell = json.loads((cell_dir / "cell.json").read_text())
    assert printed and float(printed[-1]) == pytest.approx(cell["cls"], abs=5e-5)
    assert cell["num_scenarios"] == 1 and cell["failed_simulations"] == 0
    assert f"| `log_future_planner` | {100 * cell['cls']:.2f} |" in (out / "table1.md").read_text()
    capsys.readouterr()
    calls = []
    assert table1.main(argv, runner=lambda *a: calls.append(a) or 0) == 0
    assert calls == []
    assert os.path.isfile(out / "table1.json")


def test_tuplan_garage_planners_get_its_config_packages(synth_root, capsys) -> None:
    assert table1.main(["--synth-root", str(synth_root), "--splits", "synth_val", "--planners",
                        "pdm_closed_planner,idm_planner", "--modes", "nr", "--dry-run"]) == 0
    pdm, idm = capsys.readouterr().out.splitlines()
    assert "hydra.searchpath=[pkg://tuplan_garage.planning.script.config.common,pkg://tuplan_garage.planning.script." \
           f"config.simulation,pkg://nuplan.planning.script.config.common,pkg://nuplan.planning.script.experiments," \
           f"file://{synth_root / 'config'}]" in pdm
    assert "pkg://tuplan_garage" not in idm


@pytest.mark.devkit
def test_checkpoint_of_each_planner_is_recorded(tmp_path) -> None:
    pytest.importorskip("nuplan")
    assert table1.planner_checkpoint("idm_planner", []) is None  # not one of ours
    ckpt = tmp_path / "mine.pt"
    ckpt.write_bytes(b"weights")
    assert table1.planner_checkpoint("pidimt", [f"planner.pidimt.checkpoint_path={ckpt}"]) == ckpt
    assert table1.sha256_file(ckpt) == "9a129038d9a00aed0cf6a7ea059ca50a813449061ab87848cf1a13eafdf33b2c"
    assert table1.planner_checkpoint("pidimt_refine", []).is_file()
